"""Throughput of the main job's two compiled programs on one device.

    python -m benchmarks.bench_pipeline [--quick] [--task cup_place]      # from the repository root

1. Training: full-size SECD-D, B = 100 observations x K = 8 candidates, batches drawn on the device from
   a synthetic dataset (200 episodes x 150 steps), `steps_per_iter` steps per compiled scan; one seed,
   and 4 seeds in one program (vmap). Reports optimiser steps/s and samples/s (B x K per step).
2. Closed-loop evaluation: the task's MJX env and the full-size policy (random weights) in one
   jit(vmap(scan)); 1024 and 8192 parallel episodes of the full episode length. Reports env control
   steps/s with the policy in the loop (and the compile time separately).
Writes benchmarks/results/pipeline_<platform>.json. `--quick` (a CPU smoke test: widths 16/32, 5 steps per
scan, one evaluation of 8 episodes (each batch size is its own MJX compilation, a few minutes on
2 CPU cores); the persistent compilation cache of benchmarks/_quick.py, XLA's optimisations
kept) writes only to an explicit --out.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
import traceback

import jax
import numpy as np

from benchmarks import _quick
from secd_jax import data as data_lib, evaluate, normalizer, train
from secd_jax.policies import NetworkConfig, SECDConfig, secd


def synthetic_store(obs_dim: int, episodes: int = 200, length: int = 150):
    rng = np.random.default_rng(0)
    n = episodes * length
    obs = np.cumsum(rng.normal(size=(n, obs_dim)).astype(np.float32) * 0.05, axis=0)
    actions = np.cumsum(rng.normal(size=(n, 10)).astype(np.float32) * 0.05, axis=0)
    return data_lib.EpisodeStore(obs={"state": obs}, actions=actions, episode_ends=np.arange(1, episodes + 1) * length,
                                 obs_keys=("state",))


def training_setup(net: NetworkConfig, *, batch: int = 100, steps_per_iter: int, seeds: int = 1):
    """(policy, TrainConfig, normalised device dataset, sampler) of full-task-shaped SECD-D training on
    the synthetic store (K = 8 candidates, 23 observation dims, 10 action dims)."""
    store = synthetic_store(23)
    pol = secd.make(SECDConfig(variant="D", num_candidates=8, network=net), {"state": (23,)}, 10)
    ds = data_lib.to_device(store)
    ds = data_lib.normalize_dataset(ds, normalizer.fit(store.state_obs()), normalizer.fit(store.actions))
    cfg = train.TrainConfig(steps=10**6, batch_size=batch, steps_per_iter=steps_per_iter, seeds=seeds)
    sampler = lambda d, k: data_lib.sample_batch(d, k, cfg.batch_size)
    return pol, cfg, ds, sampler


def bench_train(net: NetworkConfig, seeds: int, steps_per_iter: int, iters: int) -> dict:
    pol, cfg, ds, sampler = training_setup(net, steps_per_iter=steps_per_iter, seeds=seeds)
    state = train.init_states(pol, cfg, jax.random.PRNGKey(0))
    it = train.make_seeded_iteration(pol, cfg, sampler)
    t0 = time.perf_counter()
    state, _ = it(state, ds)
    jax.block_until_ready(state.step)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(iters):
        state, _ = it(state, ds)
    jax.block_until_ready(state.step)
    dt = time.perf_counter() - t0
    steps = iters * steps_per_iter
    return {"seeds": seeds, "compile_plus_first_iter_s": compile_s, "steps_per_s_per_seed": steps / dt,
            "samples_per_s_total": steps * seeds * 800 / dt, "ms_per_step_per_seed": dt / steps * 1e3}


def bench_eval(task: str, net: NetworkConfig, episodes: int, env=None) -> dict:
    """Closed-loop evaluation throughput of `episodes` episodes of `task` (or of the given env, e.g. another
    physics backend) with the full policy in the loop."""
    import envs

    env = envs.make(task) if env is None else env
    pol = secd.make(SECDConfig(variant="D", network=net), {"state": (env.observation_size,)}, 10)
    params = jax.jit(pol.init)(jax.random.PRNGKey(0))
    d = env.observation_size
    ident = lambda dim: normalizer.fit(np.stack([-np.ones(dim), np.ones(dim)]).astype(np.float32))
    planner = evaluate.policy_planner(pol, ident(d), ident(10))
    cfg = evaluate.EvalConfig(num_episodes=episodes)
    rollout = evaluate.make_rollout(env, planner, cfg)
    keys = evaluate.episode_keys(cfg)
    t0 = time.perf_counter()
    jax.block_until_ready(rollout(params, keys))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = jax.block_until_ready(rollout(params, keys))
    dt = time.perf_counter() - t0
    steps = int(np.asarray(res["length"]).sum())
    full = episodes * env.config.episode_length
    return {"episodes": episodes, "episode_length": env.config.episode_length, "compile_plus_first_s": first,
            "seconds": dt, "env_steps_per_s_executed": steps / dt, "env_steps_per_s_scheduled": full / dt,
            "policy_calls_per_s": float(np.asarray(res["policy_calls"]).sum()) / dt}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny network and batches (a CPU smoke test)")
    p.add_argument("--task", default="cup_place")
    p.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    net = NetworkConfig(compute_dtype=None if a.dtype == "float32" else a.dtype, fuse_film=True)
    if a.quick:
        net = NetworkConfig(down_dims=(16, 32), embed_dim=16, n_groups=8)
        quick_setup = _quick.configure(disable_optimizations=False)  # see benchmarks/_quick.py
    out = {"benchmark": "training and closed-loop evaluation throughput", "device": str(jax.devices()[0]),
           "dtype": a.dtype, "network": net.down_dims}
    if a.quick:
        out["quick"] = quick_setup
    spi, iters = (5, 2) if a.quick else (50, 4)
    for seeds in (1, 4):
        try:
            out[f"train_{seeds}_seed"] = bench_train(net, seeds, spi, iters)
            print(json.dumps(out[f"train_{seeds}_seed"]), file=sys.stderr, flush=True)
        except Exception:
            out[f"train_{seeds}_seed"] = {"error": traceback.format_exc(limit=3)}
    for episodes in ((8,) if a.quick else (1024, 8192)):
        try:
            out[f"eval_{episodes}"] = bench_eval(a.task, net, episodes)
            print(json.dumps(out[f"eval_{episodes}"]), file=sys.stderr, flush=True)
        except Exception:
            out[f"eval_{episodes}"] = {"error": traceback.format_exc(limit=3)}
    text = json.dumps(out, indent=1)
    print(text)
    path = pathlib.Path(a.out or pathlib.Path(__file__).parent / "results" / f"pipeline_{jax.devices()[0].platform}.json")
    if not a.quick or a.out:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")


if __name__ == "__main__":
    main()
