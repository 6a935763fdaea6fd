"""SECD policy speed on one GPU, with the field's PyTorch U-Net timed side by side in the same run.

    python -m benchmarks.bench_policy            # from the repository root: JSON to stdout and results/policy_<platform>.json
    python -m benchmarks.bench_policy --quick    # smoke test (QUICK_PLAN, widths 16/32); JSON to stdout (and --out)

JAX (this project): full-size SECD-D (widths 256/512/1024, kernel 5, Da 10, G 46 = 2 x 23 obs dims), in
one child process per XLA flag set (XLA reads XLA_FLAGS once per process):
  - `sample` at batch 1 (one latent, one network evaluation, decode): median latency of `--n-sample`
    jitted calls, each waited for; also the pipelined time per call (100 calls queued, one wait), which
    is the device time when the host keeps ahead of the GPU, and `dispatch_only_ms`, a one-kernel
    program of the same arguments (the host's share: argument flattening, dispatch, a launch, the wait)
  - one full training step, B = 100 observations x K = 8 candidates (forward + backward + AdamW + EMA):
    median ms and samples/s
  - for every variant the kernel-launching instructions of the compiled (optimised) HLO, and for the
    variants named by --profile a jax.profiler trace: GPU kernels per call, GPU busy time, top kernels
Variant names: {float32|bfloat16}/{xla|im2col}[/split][/bf16params][/scan][/flat]
  xla|im2col   UNetConfig.conv_impl (same numbers)
  split        UNetConfig.split_skip: no skip concatenation in the up path (weight slices; same numbers)
  bf16params   training only: parameters, AdamW moments and EMA STORED in bfloat16 (no float32 master
               copy: different optimiser numerics, a speed probe, not a recommended setting)
  scan         training only: the trainer's own `make_iteration`, SCAN_STEPS steps in one lax.scan per
               call (one dispatch and one wait per 20 steps, as `secd train` runs); ms = call time / 20.
               Without it every step is its own jitted call, waited for (the launch-bound worst case).
  flat         parameters as a few flat buffers (`secd_jax.flat`; same numbers). sample: one weight buffer
               per dtype, sliced inside the program (2 arguments instead of ~200 leaves). train: params,
               AdamW moments and EMA flat; with scan the trainer's `TrainConfig.flat_update` (converted
               once per call), without it the state is KEPT flat between calls
               (`train.make_step(layout=...)`), so each call passes ~10 buffers instead of ~800 leaves.
Every variant uses fuse_film (one matrix product for all FiLM projections; same numbers).
PyTorch (reference, benchmarks/torch_unet.py = DP's ConditionalUnet1D, checked against the golden file),
in its own child process: forward at batch 1 (eager and CUDA graph), a training step on 800 samples
(forward + MSE backward + torch.optim.AdamW), eager float32 and bfloat16 autocast.
Ratios are computed from numbers of the same run on the same card.

--quick (a smoke test that also runs on a CPU): QUICK_PLAN, a few repeats, training batches of 8
observations (JAX) and 64 samples (PyTorch; the result keys keep the full run's names, `train_batch`
says the size), widths 16/32 for both U-Nets unless --widths is given, JAX set up as
benchmarks/_quick.py says; without a GPU the PyTorch child runs on the CPU on one thread, without a
CUDA graph (`forward_batch1_cuda_graph_ms` null). It writes a file only to an explicit --out.

Measured (results/policy_gpu_h100.json, H100): RECOMMENDED_XLA_FLAGS (command buffers also for runs of
fewer than 5 kernels) made every variant faster: f32 im2col train 16.3 -> 14.8 ms, bf16 im2col train
11.1 -> 10.8 ms, f32 im2col sample 0.89 -> 0.80 ms; without command buffers sample takes 1.24-1.27 ms.
Suggested for users: export XLA_FLAGS=--xla_gpu_graph_min_graph_size=1 before importing jax.

Flag sets (--flag-sets, names from FLAG_SETS): each is first probed in a tiny child (an unknown flag makes
XLA abort) and skipped with the probe's error if it does not start. Every set also gets
--xla_gpu_per_fusion_autotune_cache_dir (if the probe accepts it) so later children reuse the GEMM
autotuning of earlier ones (compile time only; the chosen kernels are the same).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import gzip
import json
import os
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parent.parent
MODULE = "benchmarks.bench_policy"  # children run as `python -m benchmarks.bench_policy` from ROOT

OBS_DIM, ACTION_DIM, H = 23, 10, 16
SCAN_STEPS = 20  # training steps per call for the '/scan' variants (the trainer's lax.scan)

# XLA_FLAGS per set. XLA's GPU defaults (debug_options_flags.cc) already enable command buffers (CUDA
# graphs) for FUSION, CUBLAS, CUBLASLT, CUSTOM_CALL and CUDNN with xla_gpu_graph_min_graph_size=5.
FLAG_SETS = {
    "default": "",
    "no_cmdbuf": "--xla_gpu_enable_command_buffer=",
    "cmdbuf_min1": "--xla_gpu_graph_min_graph_size=1",
    "cmdbuf_all_min1": "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,"
                       "DYNAMIC_SLICE_FUSION --xla_gpu_graph_min_graph_size=1",
    "triton_gemm_any": "--xla_gpu_triton_gemm_any=true",
    "cublaslt": "--xla_gpu_enable_cublaslt=true",
}
AUTOTUNE_CACHE_FLAG = "--xla_gpu_per_fusion_autotune_cache_dir={}"
RECOMMENDED_XLA_FLAGS = FLAG_SETS["cmdbuf_min1"]
FULL_WIDTHS, QUICK_WIDTHS = "256,512,1024", "16,32"  # --widths defaults (full run, --quick)
K = 8  # SECD's candidates per observation in training (SECDConfig.num_candidates): 100 x 8 = 800 samples
TRAIN_OBS, QUICK_TRAIN_OBS = 100, 8  # training batch (observations; torch: x K samples), full run / --quick

DEFAULT_PLAN = {
    "default": {
        "sample": ["float32/xla", "float32/im2col", "bfloat16/xla", "bfloat16/im2col", "float32/im2col/split",
                   "bfloat16/im2col/split"],
        "train": ["float32/xla", "float32/im2col", "bfloat16/im2col", "bfloat16/im2col/split",
                  "bfloat16/im2col/bf16params"],
        "profile": ["sample:bfloat16/im2col", "train:bfloat16/im2col", "train:float32/xla"],
    },
    "cmdbuf_min1": {"sample": ["float32/im2col", "bfloat16/im2col", "float32/im2col/flat", "bfloat16/im2col/flat"],
                    "train": ["float32/im2col", "bfloat16/im2col", "float32/im2col/scan", "bfloat16/im2col/scan",
                              "bfloat16/im2col/flat", "bfloat16/im2col/scan/flat"]},
    "no_cmdbuf": {"sample": ["float32/im2col", "bfloat16/im2col"], "train": []},
    "triton_gemm_any": {"sample": ["bfloat16/im2col"], "train": ["bfloat16/im2col"]},
}
QUICK_PLAN = {
    "default": {"sample": ["float32/xla", "float32/im2col/split", "float32/im2col/flat"],
                "train": ["float32/im2col/bf16params", "float32/im2col/flat", "float32/im2col/scan/flat"],
                "profile": ["sample:float32/xla"]},
    "no_cmdbuf": {"sample": ["float32/im2col"], "train": []},
}


def _median_ms(fn, n, warmup=10):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


# ----------------------------------------------------------------------------------------- HLO / profile
_FREE_OPS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "opt-barrier",
             "partition-id", "replica-id", "add-dependency"}


def hlo_kernel_stats(text: str) -> dict:
    """Instructions of the optimised module's ENTRY computation that launch work (fusions, library
    calls, copies, ...), by opcode; bitcasts, tuples and parameters are free and not counted."""
    lines = text.splitlines()
    try:
        start = next(i for i, l in enumerate(lines) if l.startswith("ENTRY"))
    except StopIteration:
        return {"error": "no ENTRY computation"}
    ops = collections.Counter()
    kinds = collections.Counter()
    targets = collections.Counter()
    for line in lines[start + 1:]:
        if line.startswith("}"):
            break
        if " = " not in line:
            continue
        rhs = line.split(" = ", 1)[1].lstrip()
        if rhs.startswith("("):  # tuple shape: skip the balanced parentheses
            depth = 0
            for j, ch in enumerate(rhs):
                depth += ch == "("
                depth -= ch == ")"
                if depth == 0:
                    rhs = rhs[j + 1:]
                    break
        else:
            rhs = rhs.split(" ", 1)[1] if " " in rhs else ""
        m = re.match(r"\s*([a-z][a-z0-9\-]*)\(", rhs)
        if not m or m.group(1) in _FREE_OPS:
            continue
        op = m.group(1)
        ops[op] += 1
        if op == "fusion":
            k = re.search(r"kind=(k\w+)", rhs)
            kind = k.group(1) if k else "?"
            if '"__triton_gemm"' in rhs or "__triton" in rhs:
                kind += "/triton"
            elif "__cublas" in rhs or "__cudnn" in rhs:
                kind += "/library"
            kinds[kind] += 1
        elif op == "custom-call":
            t = re.search(r'custom_call_target="([^"]+)"', rhs)
            targets[t.group(1) if t else "?"] += 1
    return {"launching_instructions": sum(ops.values()), "by_opcode": dict(ops), "fusion_kinds": dict(kinds),
            "custom_call_targets": dict(targets)}


def profile_calls(fn, n: int, trace_dir: str) -> dict:
    """jax.profiler trace of `n` calls of fn (each waited for); GPU kernels per call, busy time, top kernels.

    Note: XLA does not use command buffers (CUDA graphs) while the profiler is active by default, so the
    kernel count is the un-graphed one; per-kernel durations are what the GPU spends."""
    import jax

    fn()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        for _ in range(n):
            fn()
    paths = sorted(pathlib.Path(trace_dir).rglob("perfetto_trace.json.gz"), key=os.path.getmtime)
    if not paths:
        return {"error": f"no perfetto trace under {trace_dir}"}
    ev = json.load(gzip.open(paths[-1]))["traceEvents"]
    pname = {e["pid"]: e["args"]["name"] for e in ev if e.get("ph") == "M" and e.get("name") == "process_name"}
    gpu = {pid for pid, nm in pname.items() if "GPU" in nm or "gpu" in nm or "device:" in nm.lower()}
    kern = [e for e in ev if e.get("ph") == "X" and e.get("pid") in gpu]
    by = collections.defaultdict(lambda: [0, 0.0])
    for e in kern:
        by[e["name"]][0] += 1
        by[e["name"]][1] += float(e.get("dur", 0.0))
    busy = sum(float(e.get("dur", 0.0)) for e in kern)
    top = sorted(by.items(), key=lambda kv: -kv[1][1])[:15]
    return {
        "calls": n,
        "gpu_processes": sorted(pname[p] for p in gpu),
        "gpu_events_per_call": len(kern) / n,
        "gpu_busy_us_per_call": busy / n,
        "top_kernels": [{"name": k[:120], "count_per_call": c / n, "us_per_call": d / n} for k, (c, d) in top],
        "example_event": {k: v for k, v in kern[0].items() if k != "args"} | {"args": kern[0].get("args")} if kern else None,
    }


# ------------------------------------------------------------------------------------------- JAX child
# Dense peak of the matrix units per second, for the MFU (model FLOPs utilisation) of a training step:
# NVIDIA's data-sheet figures for the SXM cards, without sparsity. float32 is priced at the TF32 peak:
# JAX's default matmul precision lets float32 products and convolutions run in TF32 on these cards.
PEAK_FLOPS = {"NVIDIA H100 80GB HBM3": {"bfloat16": 989.4e12, "float32": 494.7e12},
              "NVIDIA H200": {"bfloat16": 989.4e12, "float32": 494.7e12}}


def _flops(compiled) -> float | None:
    """FLOPs of one call of a compiled program, from XLA's cost analysis (None where it gives none)."""
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        value = float(cost.get("flops", 0.0))
        return value if value > 0 else None
    except Exception:  # an analysis a backend does not offer must not cost the timings
        return None


def mfu(flops_per_step: float | None, ms: float, device_kind: str, dtype: str = "bfloat16") -> float | None:
    """flops_per_step / (ms / 1e3) over the card's dense peak (PEAK_FLOPS); None off the table."""
    peak = PEAK_FLOPS.get(device_kind, {}).get(dtype)
    if not flops_per_step or not peak or ms <= 0:
        return None
    return flops_per_step / (ms / 1e3) / peak


def _parse_variant(name: str) -> dict:
    parts = name.split("/")
    if len(parts) < 2 or parts[0] not in ("float32", "bfloat16") or parts[1] not in ("xla", "im2col"):
        raise ValueError(f"variant {name!r}: expected {{float32|bfloat16}}/{{xla|im2col}}[/split][/bf16params][/scan][/flat]")
    extra = set(parts[2:])
    bad = extra - {"split", "bf16params", "scan", "flat"}
    if bad:
        raise ValueError(f"variant {name!r}: unknown options {sorted(bad)}")
    if "scan" in extra and "bf16params" in extra:
        raise ValueError(f"variant {name!r}: 'scan' times the trainer's own iteration, which has no bf16params mode")
    if "flat" in extra and "bf16params" in extra:
        raise ValueError(f"variant {name!r}: 'flat' keeps the float32 master state; bf16params stores another")
    return {"dtype": parts[0], "impl": parts[1], "split": "split" in extra, "bf16params": "bf16params" in extra,
            "scan": "scan" in extra, "flat": "flat" in extra}


def _policy(v: dict, widths: tuple[int, ...]):
    from secd_jax.policies import NetworkConfig, SECDConfig, secd

    net = NetworkConfig(down_dims=widths, compute_dtype=None if v["dtype"] == "float32" else v["dtype"],
                        conv_impl=v["impl"], fuse_film=True, split_skip=v["split"])
    return secd.make(SECDConfig(variant="D", network=net), {"state": (OBS_DIM,)}, ACTION_DIM)


def jax_child(plan: dict, quick: bool, trace_root: str, widths: tuple[int, ...]) -> dict:
    import jax
    import jax.numpy as jnp

    from secd_jax import train

    out = {"device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "down_dims": list(widths)}
    key = jax.random.PRNGKey(0)
    obs1 = jax.random.normal(key, (1, 2, OBS_DIM))
    n_lat = 50 if quick else 300
    profiles = set(plan.get("profile", []))
    out["sample_batch1"] = {}
    for name in plan.get("sample", []):
        try:
            v = _parse_variant(name)
            pol = _policy(v, widths)
            params = jax.jit(pol.init)(key)
            out.setdefault("parameters", pol.param_count(params))
            if v["dtype"] == "bfloat16":  # pre-cast the network weights once: no per-call weight conversion
                params = dict(params, unet=jax.tree.map(lambda x: x.astype(jnp.bfloat16), params["unet"]))
            sample_fn = pol.sample_fn
            if v["flat"]:  # the weights as one buffer per dtype, sliced inside the program
                from secd_jax import flat

                layout = flat.layout_of(params)
                params = layout.flatten(params)
                sample_fn = lambda p, o, k: pol.sample_fn(layout.unflatten(p), o, k)  # noqa: E731
            fn = jax.jit(sample_fn)
            t0 = time.perf_counter()
            compiled = fn.lower(params, obs1, key).compile()
            compile_s = time.perf_counter() - t0
            jax.block_until_ready(fn(params, obs1, key))
            call = lambda: jax.block_until_ready(fn(params, obs1, key))  # noqa: E731
            ms = _median_ms(call, n_lat)
            ms2 = _median_ms(call, n_lat)  # the same version twice: the spread says what is noise
            outs = [fn(params, obs1, key) for _ in range(10)]
            jax.block_until_ready(outs)
            t0 = time.perf_counter()
            outs = [fn(params, obs1, key) for _ in range(100)]
            jax.block_until_ready(outs)
            pipelined = (time.perf_counter() - t0) * 10.0
            del outs
            # the host's share: a program of the same arguments that launches one tiny kernel, waited for
            # (argument flattening, dispatch, one launch, the wait)
            trivial = jax.jit(lambda p, o, k: o[0, 0, 0] * 2.0)
            jax.block_until_ready(trivial(params, obs1, key))
            dispatch = _median_ms(lambda: jax.block_until_ready(trivial(params, obs1, key)), n_lat)
            r = {"median_ms": min(ms, ms2), "median_ms_runs": [ms, ms2], "pipelined_ms_per_call": pipelined,
                 "dispatch_only_ms": dispatch, "argument_leaves": len(jax.tree.leaves((params, obs1, key))),
                 "compile_s": compile_s, "hlo": hlo_kernel_stats(compiled.as_text())}
            if f"sample:{name}" in profiles:
                try:
                    r["profile"] = profile_calls(call, 20, os.path.join(trace_root, "s_" + name.replace("/", "_")))
                except Exception as exc:  # a missing CUPTI must not cost the timings
                    r["profile"] = {"error": f"{type(exc).__name__}: {exc}"[:500]}
            out["sample_batch1"][name] = r
            print(f"sample {name}: {r['median_ms']:.3f} ms (pipelined {pipelined:.3f}), "
                  f"{r['hlo'].get('launching_instructions')} launching HLO ops", file=sys.stderr, flush=True)
        except Exception as exc:  # keep the other numbers
            out["sample_batch1"][name] = {"error": f"{type(exc).__name__}: {exc}"[:1000]}
            print(f"sample {name}: {out['sample_batch1'][name]['error']}", file=sys.stderr, flush=True)
    out["train_step"] = {}
    nb = QUICK_TRAIN_OBS if quick else TRAIN_OBS
    if quick:
        out["train_batch"] = {"observations": nb, "samples": nb * K}
    batch = {
        "obs": jax.random.normal(key, (nb, 2, OBS_DIM)),
        "actions": jnp.clip(jax.random.normal(key, (nb, H, ACTION_DIM)) * 0.3, -1, 1),
    }
    tcfg = train.TrainConfig(steps=100_000, batch_size=nb)
    for name in plan.get("train", []):
        try:
            v = _parse_variant(name)
            pol = _policy(v, widths)
            state = train.init_state(pol, tcfg, key)
            base_step = train.make_step(pol, tcfg)
            if v["bf16params"]:
                cast = lambda t: jax.tree.map(  # noqa: E731
                    lambda x: x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x, t)
                state = state._replace(params=cast(state.params), opt=cast(state.opt), ema=cast(state.ema))

                def step_fn(s, b):
                    # keep the stored dtypes (the update fuses the final convert)
                    new, m = base_step(s, b)
                    return jax.tree.map(lambda a, ref: a.astype(ref.dtype), new, s), m
            elif v["scan"]:
                # The trainer's own iteration: SCAN_STEPS steps in one lax.scan (one dispatch, one wait),
                # as `secd train` runs them; the batch is passed as `data` and returned by the sampler.
                iteration = train.make_iteration(
                    pol, dataclasses.replace(tcfg, steps_per_iter=SCAN_STEPS, flat_update=v["flat"]),
                    lambda data, _key: data)

                def step_fn(s, b):
                    new, metrics = iteration(s, b)
                    return new, jax.tree.map(lambda x: x[-1], metrics)
            elif v["flat"]:  # the state stays flat between calls: a few buffers in, a few out
                from secd_jax import flat

                layout = flat.layout_of(state.params, tcfg.adamw())
                state = train.flat_state(layout, state)
                step_fn = train.make_step(pol, tcfg, layout=layout)
            else:
                step_fn = base_step
            per_call = SCAN_STEPS if v["scan"] else 1
            step = jax.jit(step_fn, donate_argnums=(0,))
            t0 = time.perf_counter()
            compiled = step.lower(state, batch).compile()
            compile_s = time.perf_counter() - t0
            hlo = hlo_kernel_stats(compiled.as_text())
            flops = _flops(compiled)
            del compiled
            state, m = step(state, batch)
            jax.block_until_ready(state)
            holder = [state]

            def run():
                holder[0], _ = step(holder[0], batch)
                jax.block_until_ready(holder[0].step)

            n_tr = 3 if quick else 50
            n_tr = n_tr if per_call == 1 or quick else max(5, 2 * n_tr // per_call)
            ms = _median_ms(run, n_tr, warmup=5 if per_call == 1 and not quick else 1) / per_call
            ms2 = _median_ms(run, n_tr, warmup=0) / per_call
            best = min(ms, ms2)
            pipelined = None
            if per_call == 1:
                # SCAN_STEPS calls queued back to back, one wait: the protocol of torch's loop of as many
                # steps (the issue's "equal-length loop with one wait"); the host may run ahead of the GPU
                def queued():
                    for _ in range(SCAN_STEPS):
                        holder[0], _ = step(holder[0], batch)
                    jax.block_until_ready(holder[0].step)

                pipelined = _median_ms(queued, 1 if quick else 5, warmup=1) / SCAN_STEPS
            r = {"ms": best, "pipelined_ms_per_step": pipelined, "ms_runs": [ms, ms2], "samples_per_s": nb * K / (best / 1e3), "compile_s": compile_s,
                 "steps_per_call": per_call, "loss_finite": bool(jnp.isfinite(m["loss"])), "hlo": hlo,
                 # XLA's cost analysis counts a while loop's body once, so a scanned program's figure
                 # is already one step's (checked: /scan gives 1/20 of 20 steps' FLOPs if divided)
                 "flops_per_step": flops}
            r["mfu"] = mfu(r["flops_per_step"], best, out["device_kind"], v["dtype"])
            if f"train:{name}" in profiles:
                try:
                    r["profile"] = profile_calls(run, 5, os.path.join(trace_root, "t_" + name.replace("/", "_")))
                except Exception as exc:
                    r["profile"] = {"error": f"{type(exc).__name__}: {exc}"[:500]}
            out["train_step"][name] = r
            del holder, state
            print(f"train {name}: {best:.2f} ms, {hlo.get('launching_instructions')} launching HLO ops",
                  file=sys.stderr, flush=True)
        except Exception as exc:
            out["train_step"][name] = {"error": f"{type(exc).__name__}: {exc}"[:1000]}
            print(f"train {name}: {out['train_step'][name]['error']}", file=sys.stderr, flush=True)
    return out


# ----------------------------------------------------------------------------------------- torch child
def torch_child(quick: bool, widths: tuple[int, ...] = (256, 512, 1024)) -> dict:
    """The PyTorch reference on CUDA, full size (256/512/1024). With `quick`: the given widths, and on
    the CPU when there is no CUDA device (eager only: no CUDA graph)."""
    try:
        import torch
    except ImportError:
        return {"error": "torch not installed"}
    from benchmarks import torch_unet

    cuda = torch.cuda.is_available()
    if not cuda and not quick:
        return {"error": "no CUDA device for torch"}
    dev = torch.device("cuda" if cuda else "cpu")
    if not cuda:
        torch.set_num_threads(1)  # a shared CPU: OpenMP threads that spin-wait on a busy core are slower
    out = {"torch": torch.__version__, "device": torch.cuda.get_device_name(0) if cuda else "cpu",
           "allow_tf32": {"matmul": torch.backends.cuda.matmul.allow_tf32, "cudnn": torch.backends.cudnn.allow_tf32}}
    down_dims = tuple(widths) if quick else (256, 512, 1024)
    model = torch_unet.ConditionalUnet1D(
        input_dim=ACTION_DIM, global_cond_dim=2 * OBS_DIM, diffusion_step_embed_dim=256, down_dims=down_dims,
        kernel_size=5, n_groups=8, cond_predict_scale=True,
    ).to(dev)
    if quick:
        out["down_dims"] = list(down_dims)
    out["parameters"] = sum(p.numel() for p in model.parameters())
    x = torch.randn(1, H, ACTION_DIM, device=dev)
    t = torch.zeros(1, device=dev)
    c = torch.randn(1, 2 * OBS_DIM, device=dev)
    n = 50 if quick else 300
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    with torch.no_grad():
        out["forward_batch1_eager_ms"] = _median_ms(lambda: (model(x, t, c), sync()), n)
        if cuda:
            g = torch.cuda.CUDAGraph()
            s = torch.cuda.Stream()
            s.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(s):
                for _ in range(3):
                    model(x, t, c)
            torch.cuda.current_stream().wait_stream(s)
            with torch.cuda.graph(g):
                model(x, t, c)
            out["forward_batch1_cuda_graph_ms"] = _median_ms(lambda: (g.replay(), sync()), n)
        else:
            out["forward_batch1_cuda_graph_ms"] = None  # no CUDA graph without CUDA
    nb = (QUICK_TRAIN_OBS if quick else TRAIN_OBS) * K  # samples (the keys below say 800, the full run's)
    if quick:
        out["train_batch"] = {"samples": nb}
    xb = torch.randn(nb, H, ACTION_DIM, device=dev)
    tb = torch.zeros(nb, device=dev)
    cb = torch.randn(nb, 2 * OBS_DIM, device=dev)
    target = torch.randn_like(xb)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)

    def step(autocast, wait=True):
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=autocast):
            loss = torch.nn.functional.mse_loss(model(xb, tb, cb).float(), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if wait:
            sync()

    def loop(autocast):
        # SCAN_STEPS steps queued back to back, one wait: the counterpart of the JAX '/scan' variants
        for _ in range(SCAN_STEPS):
            step(autocast, wait=False)
        sync()

    nt, nl = (3, 1) if quick else (50, 5)
    out["train_step_800_eager_float32_ms"] = _median_ms(lambda: step(False), nt, warmup=1 if quick else 5)
    out["train_step_800_eager_bf16_autocast_ms"] = _median_ms(lambda: step(True), nt, warmup=1 if quick else 5)
    out["train_step_800_eager_float32_ms_rerun"] = _median_ms(lambda: step(False), nt, warmup=1 if quick else 2)
    out[f"train_step_800_eager_float32_ms_loop{SCAN_STEPS}"] = (
        _median_ms(lambda: loop(False), nl, warmup=0 if quick else 1) / SCAN_STEPS)
    out[f"train_step_800_eager_bf16_autocast_ms_loop{SCAN_STEPS}"] = (
        _median_ms(lambda: loop(True), nl, warmup=0 if quick else 1) / SCAN_STEPS)
    return out


# -------------------------------------------------------------------------------------------- parent
def _run_child(args: list[str], env: dict, timeout: float) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-m", MODULE, *args, "--child-out", path], env=env, timeout=timeout,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        log = p.stdout
        if p.returncode != 0 or not os.path.getsize(path):
            return {"error": f"child exited {p.returncode}", "log_tail": log[-3000:], "wall_s": time.perf_counter() - t0}
        res = json.loads(pathlib.Path(path).read_text())
        res["wall_s"] = time.perf_counter() - t0
        sys.stderr.write(log[-4000:])
        return res
    except subprocess.TimeoutExpired as exc:
        return {"error": f"child timed out after {timeout:.0f} s",
                "log_tail": (exc.stdout or "")[-3000:] if isinstance(exc.stdout, str) else ""}
    finally:
        os.unlink(path)


def _probe(flags: str) -> str | None:
    """None if a process with these XLA_FLAGS starts and runs a jitted add, else its error."""
    env = dict(os.environ, XLA_FLAGS=flags)
    code = "import jax, jax.numpy as jnp; print(float(jax.jit(lambda x: x + 1)(jnp.float32(1))))"
    try:
        p = subprocess.run([sys.executable, "-c", code], env=env, timeout=120, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    except subprocess.TimeoutExpired:
        return "probe timed out"
    return None if p.returncode == 0 and "2.0" in p.stdout else (p.stdout[-600:] or f"exit {p.returncode}")


def ratios_from(result: dict) -> dict:
    t = result.get("torch", {})
    out = {"note": "torch time / jax time, so > 1 = JAX faster; per flag set and variant"}
    if "forward_batch1_eager_ms" not in t:
        return out
    tf32, tbf = t["train_step_800_eager_float32_ms"], t["train_step_800_eager_bf16_autocast_ms"]
    graph = t.get("forward_batch1_cuda_graph_ms")  # None where torch ran without CUDA (--quick on a CPU)
    best = {"sample": (None, float("inf")), "train_float32": (None, float("inf")), "train_bfloat16": (None, float("inf"))}
    for fs, res in result.get("jax", {}).items():
        for name, r in res.get("sample_batch1", {}).items():
            if "median_ms" in r:
                out[f"{fs}:sample:{name}"] = {"vs_torch_eager": t["forward_batch1_eager_ms"] / r["median_ms"],
                                              "vs_torch_cuda_graph": graph / r["median_ms"] if graph else None}
                if r["median_ms"] < best["sample"][1]:
                    best["sample"] = (f"{fs}:{name}", r["median_ms"])
        for name, r in res.get("train_step", {}).items():
            if "ms" in r:
                # a scanned JAX step is compared with torch steps queued the same way (one wait per
                # SCAN_STEPS steps) when the torch child measured that; per-step waits otherwise
                ref32, refbf, ref = tf32, tbf, "per-step wait"
                loop32 = t.get(f"train_step_800_eager_float32_ms_loop{SCAN_STEPS}")
                if "scan" in name.split("/") and loop32:
                    ref32, refbf = loop32, t[f"train_step_800_eager_bf16_autocast_ms_loop{SCAN_STEPS}"]
                    ref = f"torch loop of {SCAN_STEPS} steps, one wait"
                out[f"{fs}:train:{name}"] = {"throughput_vs_torch_eager_float32": ref32 / r["ms"],
                                             "throughput_vs_torch_bf16_autocast": refbf / r["ms"],
                                             "torch_reference": ref}
                k = "train_float32" if name.startswith("float32") else "train_bfloat16"
                if r["ms"] * tf32 / ref32 < best[k][1] and "bf16params" not in name:
                    # ranked by throughput ratio (the JAX time expressed against the per-step torch time)
                    best[k] = (f"{fs}:{name}", r["ms"] * tf32 / ref32, r["ms"], ref32)
    summary = {}
    if best["sample"][0]:
        summary["sample_best"] = {"variant": best["sample"][0], "ms": best["sample"][1], "target_ms": 0.3,
                                  "met": best["sample"][1] <= 0.3,
                                  "vs_torch_cuda_graph": graph / best["sample"][1] if graph else None}
    for k, target in (("train_float32", 2.5), ("train_bfloat16", 4.0)):
        if best[k][0]:
            _, _, ms, ref32 = best[k]
            x = ref32 / ms
            summary[k + "_best"] = {"variant": best[k][0], "ms": ms, "torch_eager_float32_ms": ref32,
                                    "throughput_vs_torch_eager_float32": x, "target": target, "met": x >= target}
    out["summary"] = summary
    return out


def summary_rows(result: dict, source: str) -> list[dict]:
    """This benchmark's rows of benchmarks/results/summary.json (issue #15's names), from one run:
    sample_b1_ms, the best waited batch-1 sample; train_bf16_speedup_per_call, torch's loop of
    SCAN_STEPS bf16-autocast steps with one wait over the best bf16 JAX step called once per step,
    SCAN_STEPS calls with one wait (a run from before that timing: both sides waited every step);
    train_bf16_speedup_scanned, torch's loop of SCAN_STEPS bf16 steps with one wait over the best
    trainer-scanned bf16 JAX step (also SCAN_STEPS steps, one wait). bf16params (a speed probe with
    other numerics) is left out. A figure the run lacks gives no row."""
    t = result.get("torch", {})
    commit = result.get("commit") or "unknown"
    rows = []
    samples, per_call, scanned = [], [], []
    for fs, res in result.get("jax", {}).items():
        kind = res.get("device_kind")
        for name, r in res.get("sample_batch1", {}).items():
            if "median_ms" in r:
                samples.append((r["median_ms"], f"{fs}:{name}", kind))
        for name, r in res.get("train_step", {}).items():
            parts = name.split("/")
            if "ms" not in r or parts[0] != "bfloat16" or "bf16params" in parts:
                continue
            if "scan" in parts:
                scanned.append((r["ms"], f"{fs}:{name}", kind))
            else:
                per_call.append((r["ms"], f"{fs}:{name}", kind, r.get("pipelined_ms_per_step")))
    if samples:
        ms, variant, kind = min(samples)
        rows.append({"name": "sample_b1_ms", "value": ms, "device": kind, "commit": commit, "source": source,
                     "unit": f"ms (batch-1 sample of the full network, 1 NFE, each call waited for; {variant})"})
    loop_ref = t.get(f"train_step_800_eager_bf16_autocast_ms_loop{SCAN_STEPS}")
    queued = [(q, v, k) for _, v, k, q in per_call if q]
    if queued and loop_ref:  # both sides: SCAN_STEPS steps, each its own call, one wait at the end
        ms, variant, kind = min(queued)
        rows.append({"name": "train_bf16_speedup_per_call", "value": loop_ref / ms, "device": kind, "commit": commit,
                     "source": source, "unit": f"x (torch loop of {SCAN_STEPS} bf16-autocast steps, one wait / "
                                               f"{SCAN_STEPS} JAX bf16 steps each its own call, one wait, same run; {variant})"})
    elif per_call and t.get("train_step_800_eager_bf16_autocast_ms"):  # a run from before the queued timing
        ms, variant, kind, _ = min(per_call)
        rows.append({"name": "train_bf16_speedup_per_call", "value": t["train_step_800_eager_bf16_autocast_ms"] / ms,
                     "device": kind, "commit": commit, "source": source,
                     "unit": f"x (torch bf16-autocast step / JAX bf16 step, both waited for every step, same run; {variant})"})
    ref = loop_ref
    if scanned and ref:
        ms, variant, kind = min(scanned)
        rows.append({"name": "train_bf16_speedup_scanned", "value": ref / ms, "device": kind, "commit": commit,
                     "source": source, "unit": f"x (torch loop of {SCAN_STEPS} bf16-autocast steps, one wait / JAX "
                                               f"trainer scan of {SCAN_STEPS} steps, one wait, same run; {variant})"})
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny plan, fewer repeats (smoke test)")
    p.add_argument("--out", default=None)
    p.add_argument("--flag-sets", default=None, help="comma list of FLAG_SETS names (default: the plan's)")
    p.add_argument("--plan", default=None, help="JSON {flag_set: {sample: [...], train: [...], profile: [...]}}")
    p.add_argument("--budget-s", type=float, default=560.0, help="stop starting children after this many seconds")
    p.add_argument("--previous", default=None, help="JSON file whose content is kept under 'previous_session'")
    p.add_argument("--widths", default=None,
                   help=f"U-Net down_dims (default {FULL_WIDTHS}; with --quick {QUICK_WIDTHS} for JAX and PyTorch)")
    p.add_argument("--summary-from", default=None, metavar="RESULTS.json",
                   help="run nothing: write this results file's rows into benchmarks/results/summary.json")
    p.add_argument("--child", choices=("jax", "torch"), default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-plan", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.widths is None:
        a.widths = QUICK_WIDTHS if a.quick else FULL_WIDTHS
    widths = tuple(int(w) for w in a.widths.split(","))

    if a.summary_from:
        from benchmarks import summary

        path = pathlib.Path(a.summary_from)
        rows = summary_rows(json.loads(path.read_text()), summary.source_of(path))
        if not rows:
            raise SystemExit(f"{path}: no sample or bf16 training figures to summarise")
        summary.update(rows)
        print(summary.table(rows))
        return

    if a.child:
        try:
            if a.child == "jax":
                if a.quick:
                    from benchmarks import _quick

                    _quick.configure()
                res = jax_child(json.loads(a.child_plan), a.quick, tempfile.mkdtemp(prefix="jaxprof_"), widths)
            else:
                res = torch_child(a.quick, widths)
        except Exception:
            res = {"error": traceback.format_exc()[-3000:]}
        pathlib.Path(a.child_out).write_text(json.dumps(res))
        return

    t_start = time.perf_counter()
    plan = json.loads(a.plan) if a.plan else (QUICK_PLAN if a.quick else DEFAULT_PLAN)
    sets = a.flag_sets.split(",") if a.flag_sets else list(plan)
    quick = ["--quick"] if a.quick else []
    from experiments.results import git_commit

    result = {"benchmark": "SECD policy vs PyTorch DP U-Net (benchmarks/bench_policy.py)", "flag_sets": {},
              "plan": plan, "commit": git_commit(ROOT)}
    prev = None
    if a.previous and pathlib.Path(a.previous).exists():
        prev = json.loads(pathlib.Path(a.previous).read_text())
    out_path = pathlib.Path(a.out) if a.out else None

    def write():
        result["ratios"] = ratios_from(result)
        if prev is not None:
            result["previous_session"] = prev
        text = json.dumps(result, indent=1)
        if out_path is not None:
            out_path.parent.mkdir(parents=True, exist_ok=True)
            out_path.write_text(text + "\n")
        return text

    result["torch"] = _run_child(["--child", "torch", "--widths", a.widths, *quick], dict(os.environ), timeout=240)
    print(f"torch: {json.dumps({k: v for k, v in result['torch'].items() if 'ms' in k})}", file=sys.stderr, flush=True)
    write()
    cache_dir = tempfile.mkdtemp(prefix="xla_autotune_")
    cache_flag = AUTOTUNE_CACHE_FLAG.format(cache_dir)
    use_cache = _probe(cache_flag) is None
    result["autotune_cache_flag_accepted"] = use_cache
    result["jax"] = {}
    for fs in sets:
        left = a.budget_s - (time.perf_counter() - t_start)
        if left < 45:
            result["flag_sets"][fs] = {"skipped": f"time budget ({a.budget_s:.0f} s) used up"}
            continue
        flags = FLAG_SETS[fs]
        err = _probe(flags) if flags else None
        full = (flags + " " + cache_flag).strip() if use_cache else flags
        result["flag_sets"][fs] = {"xla_flags": flags, "accepted": err is None, **({"probe_error": err} if err else {})}
        if err is not None:
            print(f"flag set {fs}: rejected: {err[-300:]}", file=sys.stderr, flush=True)
            write()
            continue
        env = dict(os.environ, XLA_FLAGS=full)
        child_plan = {k: plan[fs].get(k, []) for k in ("sample", "train", "profile")}
        print(f"--- flag set {fs}: {flags or '(XLA defaults)'}", file=sys.stderr, flush=True)
        result["jax"][fs] = _run_child(["--child", "jax", "--child-plan", json.dumps(child_plan), "--widths", a.widths, *quick], env,
                                       timeout=max(left - 10, 30))
        write()
    result["wall_s"] = time.perf_counter() - t_start
    text = write()
    print(text)
    if out_path is None and not a.quick:
        import jax

        plat = jax.devices()[0].platform
        path = ROOT / "benchmarks" / "results" / f"policy_{plat}.json"
        path.write_text(text + "\n")
        if plat == "gpu":
            from benchmarks import summary

            summary.update(summary_rows(result, summary.source_of(path)))


if __name__ == "__main__":
    main()
