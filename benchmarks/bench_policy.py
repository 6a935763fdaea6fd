"""SECD policy speed on one GPU, with the field's PyTorch U-Net timed side by side in the same run.

    PYTHONPATH=. python benchmarks/bench_policy.py [--quick]      # JSON to stdout and results/policy_<platform>.json

JAX (this project): full-size SECD-D (widths 256/512/1024, kernel 5, Da 10, G 46 = 2 x 23 obs dims)
  - parameter count
  - `sample` at batch 1 (one latent, one network evaluation, decode), median of 200 jitted calls, for
    float32 and bfloat16 compute and both convolution implementations
  - one full training step, B = 100 observations x K = 8 candidates (forward + backward + AdamW + EMA),
    float32 and bfloat16: ms and samples/s
PyTorch (reference, benchmarks/torch_unet.py = DP's ConditionalUnet1D, checked against the golden file):
  - forward at batch 1, eager and captured in a CUDA graph
  - a training step on 800 samples (forward + MSE backward + torch.optim.AdamW), eager float32 and
    bfloat16 autocast
Ratios are computed from numbers of the same run on the same card.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from secd_jax import train  # noqa: E402
from secd_jax.policies import NetworkConfig, SECDConfig, secd  # noqa: E402

OBS_DIM, ACTION_DIM, H = 23, 10, 16


def _median_ms(fn, n, warmup=10):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def jax_section(quick: bool) -> dict:
    out = {"device": str(jax.devices()[0]), "jax": jax.__version__}
    key = jax.random.PRNGKey(0)
    obs1 = jax.random.normal(key, (1, 2, OBS_DIM))
    n_lat = 50 if quick else 200
    variants = [("float32", "xla", False), ("float32", "im2col", False), ("bfloat16", "xla", True), ("bfloat16", "im2col", True)]
    if quick:
        variants = variants[:1] + variants[2:3]
    out["sample_batch1_ms"] = {}
    for dtype, impl, fuse in variants:
        name = f"{dtype}/{impl}{'/fused_film' if fuse else ''}"
        try:
            net = NetworkConfig(compute_dtype=None if dtype == "float32" else dtype, conv_impl=impl, fuse_film=fuse)
            pol = secd.make(SECDConfig(variant="D", network=net), {"state": (OBS_DIM,)}, ACTION_DIM)
            params = jax.jit(pol.init)(key)
            if "parameters" not in out:
                out["parameters"] = pol.param_count(params)
            if dtype == "bfloat16":  # pre-cast the network weights once: no per-call weight conversion
                params = dict(params, unet=jax.tree.map(lambda x: x.astype(jnp.bfloat16), params["unet"]))
            fn = jax.jit(pol.sample_fn)
            t0 = time.perf_counter()
            jax.block_until_ready(fn(params, obs1, key))
            compile_s = time.perf_counter() - t0
            ms = _median_ms(lambda: jax.block_until_ready(fn(params, obs1, key)), n_lat)
            out["sample_batch1_ms"][name] = {"median_ms": ms, "compile_s": compile_s}
            print(f"sample {name}: {ms:.3f} ms", file=sys.stderr, flush=True)
        except Exception as exc:  # keep the other numbers
            out["sample_batch1_ms"][name] = {"error": f"{type(exc).__name__}: {exc}"}
    out["train_step"] = {}
    batch = {
        "obs": jax.random.normal(key, (100, 2, OBS_DIM)),
        "actions": jnp.clip(jax.random.normal(key, (100, H, ACTION_DIM)) * 0.3, -1, 1),
    }
    tcfg = train.TrainConfig(steps=100_000, batch_size=100)
    for dtype, impl in (("float32", "xla"), ("bfloat16", "xla"), ("bfloat16", "im2col")):
        name = f"{dtype}/{impl}"
        try:
            net = NetworkConfig(compute_dtype=None if dtype == "float32" else dtype, conv_impl=impl, fuse_film=True)
            pol = secd.make(SECDConfig(variant="D", network=net), {"state": (OBS_DIM,)}, ACTION_DIM)
            state = train.init_state(pol, tcfg, key)
            step = jax.jit(train.make_step(pol, tcfg), donate_argnums=(0,))
            t0 = time.perf_counter()
            state, m = step(state, batch)
            jax.block_until_ready(state)
            compile_s = time.perf_counter() - t0
            holder = [state]

            def run():
                holder[0], _ = step(holder[0], batch)
                jax.block_until_ready(holder[0].step)

            ms = _median_ms(run, 20 if quick else 50, warmup=5)
            out["train_step"][name] = {"ms": ms, "samples_per_s": 800 / (ms / 1e3), "compile_s": compile_s}
            print(f"train {name}: {ms:.2f} ms", file=sys.stderr, flush=True)
        except Exception as exc:
            out["train_step"][name] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


def torch_section(quick: bool) -> dict:
    try:
        import torch
    except ImportError:
        return {"error": "torch not installed"}
    from benchmarks import torch_unet

    if not torch.cuda.is_available():
        return {"error": "no CUDA device for torch"}
    dev = torch.device("cuda")
    out = {"torch": torch.__version__}
    model = torch_unet.ConditionalUnet1D(
        input_dim=ACTION_DIM, global_cond_dim=2 * OBS_DIM, diffusion_step_embed_dim=256, down_dims=(256, 512, 1024),
        kernel_size=5, n_groups=8, cond_predict_scale=True,
    ).to(dev)
    out["parameters"] = sum(p.numel() for p in model.parameters())
    x = torch.randn(1, H, ACTION_DIM, device=dev)
    t = torch.zeros(1, device=dev)
    c = torch.randn(1, 2 * OBS_DIM, device=dev)
    n = 50 if quick else 200
    with torch.no_grad():
        sync = torch.cuda.synchronize
        out["forward_batch1_eager_ms"] = _median_ms(lambda: (model(x, t, c), sync()), n)
        g = torch.cuda.CUDAGraph()
        s = torch.cuda.Stream()
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            for _ in range(3):
                model(x, t, c)
        torch.cuda.current_stream().wait_stream(s)
        with torch.cuda.graph(g):
            static_out = model(x, t, c)
        out["forward_batch1_cuda_graph_ms"] = _median_ms(lambda: (g.replay(), sync()), n)
    xb = torch.randn(800, H, ACTION_DIM, device=dev)
    tb = torch.zeros(800, device=dev)
    cb = torch.randn(800, 2 * OBS_DIM, device=dev)
    target = torch.randn_like(xb)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)

    def step(autocast):
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=autocast):
            loss = torch.nn.functional.mse_loss(model(xb, tb, cb).float(), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        torch.cuda.synchronize()

    out["train_step_800_eager_float32_ms"] = _median_ms(lambda: step(False), 20 if quick else 50, warmup=5)
    out["train_step_800_eager_bf16_autocast_ms"] = _median_ms(lambda: step(True), 20 if quick else 50, warmup=5)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer repeats and variants (smoke test)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    result = {"benchmark": "SECD policy vs PyTorch DP U-Net"}
    for name, fn in (("jax", jax_section), ("torch", torch_section)):
        try:
            result[name] = fn(a.quick)
        except Exception:
            result[name] = {"error": traceback.format_exc()}
    j, t = result.get("jax", {}), result.get("torch", {})
    ratios = {}
    try:
        best_sample = min(v["median_ms"] for v in j["sample_batch1_ms"].values() if "median_ms" in v)
        ratios["sample_vs_torch_eager"] = t["forward_batch1_eager_ms"] / best_sample
        ratios["sample_vs_torch_cuda_graph"] = t["forward_batch1_cuda_graph_ms"] / best_sample
        ratios["train_throughput_float32_vs_torch_eager"] = t["train_step_800_eager_float32_ms"] / j["train_step"]["float32/xla"]["ms"]
        best_bf16 = min(v["ms"] for k, v in j["train_step"].items() if k.startswith("bfloat16") and "ms" in v)
        ratios["train_throughput_bf16_vs_torch_eager"] = t["train_step_800_eager_float32_ms"] / best_bf16
        ratios["train_throughput_bf16_vs_torch_bf16_autocast"] = t["train_step_800_eager_bf16_autocast_ms"] / best_bf16
    except (KeyError, ValueError, TypeError):
        pass
    result["ratios"] = ratios
    text = json.dumps(result, indent=1)
    print(text)
    plat = jax.devices()[0].platform
    path = pathlib.Path(a.out or pathlib.Path(__file__).parent / "results" / f"policy_{plat}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")


if __name__ == "__main__":
    main()
