"""What a device mesh costs: the trainer's scanned iteration without a mesh (today's `train.devices=1`
path), on a 1-device mesh, and on an N-device mesh of the same global batch, timed side by side.

    python -m benchmarks.bench_parallel                       # this machine's devices (paper-size SECD-D)
    python -m benchmarks.bench_parallel --cpu-devices 8       # 8 forced host devices, the quickstart's network

The programs are compiled first, then timed in alternating rounds (A B C A B C ...) so that a noisy
machine slows every case alike; each case's figure is the median round. Ratios are against the
no-mesh program of the same run. On the CPU the forced devices share the same cores, so N devices
measure the partitioning and collective overhead, not a speed-up. Writes
benchmarks/results/parallel_<platform>.json (or --out).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import sys
import time


def _file_tag(device) -> str:
    """'cpu', or 'gpu_<chip>' as the other GPU results files are named (gpu_h100, gpu_h200)."""
    if device.platform == "cpu":
        return "cpu"
    kind = getattr(device, "device_kind", "").lower()
    chip = re.search(r"\b([a-z]\d{2,4}[a-z]?)\b", kind)
    return f"{device.platform}_{chip.group(1) if chip else re.sub(r'[^a-z0-9]+', '_', kind).strip('_') or 'unknown'}"


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cpu-devices", type=int, default=None, help="force this many CPU devices (sets XLA_FLAGS)")
    p.add_argument("--batch", type=int, default=None, help="global batch (default 100 on a GPU, 32 on the CPU)")
    p.add_argument("--steps-per-iter", type=int, default=None)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--out", default=None)
    return p.parse_args(argv)


def main(argv=None):
    a = _parse(argv)
    if a.cpu_devices:  # before JAX starts
        os.environ["JAX_PLATFORMS"] = "cpu"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={a.cpu_devices}").strip()
    import jax
    import numpy as np

    from benchmarks.bench_pipeline import training_setup
    from secd_jax import parallel, train
    from secd_jax.policies import NetworkConfig

    platform = jax.devices()[0].platform
    cpu = platform == "cpu"
    if cpu:  # the quickstart's network: the paper's is minutes per step on 2 cores
        net = NetworkConfig(down_dims=(32, 64), embed_dim=32, n_groups=8)
    else:
        net = NetworkConfig(compute_dtype=None if a.dtype == "float32" else a.dtype, fuse_film=True)
    batch = a.batch or (32 if cpu else 100)
    spi = a.steps_per_iter or (10 if cpu else 50)
    n_all = jax.device_count()
    pol, cfg, ds, sampler = training_setup(net, batch=batch, steps_per_iter=spi)

    cases = {"no_mesh": None, "mesh_1": parallel.make_mesh(1)}
    if n_all > 1:
        cases[f"mesh_{n_all}"] = parallel.make_mesh(n_all)
    progs = {}
    for name, mesh in cases.items():
        state = train.init_states(pol, cfg, jax.random.PRNGKey(0))
        data = ds
        if mesh is not None:
            state, data = parallel.replicate(state, mesh), parallel.replicate(ds, mesh)
        it = train.make_seeded_iteration(pol, cfg, sampler, mesh)
        t0 = time.perf_counter()
        state, metrics = it(state, data)
        jax.block_until_ready(state.step)
        progs[name] = {"it": it, "state": state, "data": data, "compile_plus_first_s": time.perf_counter() - t0,
                       "first_loss": float(np.asarray(metrics["loss"]).mean()), "rounds_s": []}
        print(f"{name}: compiled in {progs[name]['compile_plus_first_s']:.1f} s", file=sys.stderr, flush=True)
    for r in range(a.rounds):
        for name, p in progs.items():
            t0 = time.perf_counter()
            p["state"], _ = p["it"](p["state"], p["data"])
            jax.block_until_ready(p["state"].step)
            p["rounds_s"].append(time.perf_counter() - t0)
        print(f"round {r + 1}/{a.rounds}: " + ", ".join(f"{k} {p['rounds_s'][-1] * 1e3 / spi:.2f} ms/step"
                                                        for k, p in progs.items()), file=sys.stderr, flush=True)
    from experiments.results import git_commit

    out = {"benchmark": "device-mesh overhead of the scanned training iteration (secd_jax.parallel)",
           "commit": git_commit(pathlib.Path(__file__).resolve().parents[1]), "device": str(jax.devices()[0]), "device_kind": getattr(jax.devices()[0], "device_kind", platform),
           "devices": n_all, "forced_cpu_devices": a.cpu_devices, "network": list(net.down_dims),
           "dtype": None if cpu else a.dtype, "batch": batch, "num_candidates": 8, "steps_per_iter": spi,
           "rounds": a.rounds, "cases": {}}
    base = float(np.median(progs["no_mesh"]["rounds_s"]))
    for name, p in progs.items():
        med = float(np.median(p["rounds_s"]))
        out["cases"][name] = {"ms_per_step_median": med * 1e3 / spi, "ratio_to_no_mesh": med / base,
                              "rounds_ms_per_step": [t * 1e3 / spi for t in p["rounds_s"]],
                              "compile_plus_first_s": p["compile_plus_first_s"], "first_iter_loss": p["first_loss"]}
    text = json.dumps(out, indent=1)
    print(text)
    path = pathlib.Path(a.out or pathlib.Path(__file__).parent / "results" / f"parallel_{_file_tag(jax.devices()[0])}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")
    if not a.out and not cpu:  # a GPU run's headline: what a 1-device mesh costs against today's path
        from benchmarks import summary

        summary.update([{"name": "train_mesh1_ratio_to_no_mesh", "value": out["cases"]["mesh_1"]["ratio_to_no_mesh"],
                         "unit": "x (time per step, 1-device mesh / no mesh, same run)",
                         "device": out["device_kind"], "commit": out["commit"], "source": summary.source_of(path)}])


if __name__ == "__main__":
    main()
