"""MJX environment throughput vs C MuJoCo, in one run on one machine.

    python benchmarks/bench_envs.py --batches 1024,8192,32768 --steps 240 --cpu-threads 16

For each task (conveyor_cup, cup_place) and each batch size B it times the compiled closed-loop rollout
`jit(vmap(scan(expert -> env.step)))` over `--steps` control steps (10 physics substeps each) and
reports, separately, the compile time (first call) and the steady-state time (best of `--repeats`):
  physics_steps_per_s = B * steps * substeps / t
  expert_episodes_per_s = B / (t * episode_length / steps)
A batch that does not fit (out of memory) is recorded with its error and the sweep goes on; the
largest batch that ran is reported. The C MuJoCo reference rolls out the same scene (same MJCF; open
loop, constant set-points; without the belt's xfrc emulation, which C cannot take per step through
`mujoco.rollout`) with `mujoco.rollout` on `--cpu-threads` threads.

Prints one JSON document and writes benchmarks/results/envs_<device>.json. Needs jax, mujoco and
mujoco-mjx (3.17.0) importable; run from the repository root (or with it on PYTHONPATH).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _device_name(jax) -> str:
    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{d.platform}-{kind}".lower().replace(" ", "_")


def bench_mjx(task: str, batch: int, steps: int, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    import envs
    from envs.experts import make_expert

    env = envs.make(task)
    run = envs.rollout_fn(env, make_expert(env), steps)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    states = envs.batch_reset(env, keys)
    args = (jnp.ones(batch, jnp.float32), jnp.zeros(batch, jnp.float32))
    step_keys = jax.random.split(jax.random.PRNGKey(1), batch)
    t0 = time.perf_counter()
    out = run(states, step_keys, *args)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0  # includes one execution
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(states, step_keys, *args))
        times.append(time.perf_counter() - t0)
    t = min(times)
    sub = env.config.n_substeps
    success = float(jnp.mean(out[0].info["success"].astype(jnp.float32)))
    del out
    return {
        "task": task,
        "batch": batch,
        "control_steps": steps,
        "substeps": sub,
        "compile_plus_first_run_s": compile_s,
        "compile_s": max(compile_s - t, 0.0),
        "run_s": t,
        "physics_steps_per_s": batch * steps * sub / t,
        "control_steps_per_s": batch * steps / t,
        "expert_episodes_per_s": batch / (t * env.config.episode_length / steps),
        "success_within_steps": success,
    }


def bench_c(task: str, batch: int, steps: int, threads: int) -> dict:
    import jax
    import mujoco
    import numpy as np
    from mujoco import rollout

    import envs

    env = envs.make(task)
    m = env.mj_model
    s = jax.device_get(envs.batch_reset(env, jax.random.split(jax.random.PRNGKey(0), batch)))
    nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d = mujoco.MjData(m)
    init = np.zeros((batch, nstate))
    for b in range(batch):
        d.qpos[:] = s.data.qpos[b]
        d.qvel[:] = s.data.qvel[b]
        d.mocap_pos[:] = s.data.mocap_pos[b]
        mujoco.mj_getState(m, d, init[b], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    ctrl = np.asarray(s.data.ctrl)[:, None, :]  # held set-points
    nstep = steps * env.config.n_substeps
    datas = [mujoco.MjData(m) for _ in range(threads)]
    rollout.rollout(m, datas, init[:threads], ctrl[:threads], nstep=10)  # warm up the pool
    t0 = time.perf_counter()
    rollout.rollout(m, datas, init, ctrl, nstep=nstep)
    t = time.perf_counter() - t0
    return {"task": task, "batch": batch, "physics_steps": nstep, "threads": threads, "run_s": t,
            "physics_steps_per_s": batch * nstep / t}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", default="1024,8192,32768")
    p.add_argument("--steps", type=int, default=240, help="control steps per timed rollout")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--cpu-threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--cpu-batch", type=int, default=0, help="C MuJoCo rollouts (default 64 per thread)")
    p.add_argument("--tasks", default="conveyor_cup,cup_place")
    p.add_argument("--out", default="", help="results JSON path (default benchmarks/results/envs_<device>.json)")
    a = p.parse_args(argv)
    try:
        import jax
        import mujoco
        from mujoco import mjx  # noqa: F401
    except ImportError as err:
        print(json.dumps({"error": f"missing dependency: {err}; install mujoco==3.17.0 mujoco-mjx==3.17.0"}))
        return 2
    batches = [int(b) for b in a.batches.split(",") if b]
    tasks = [t for t in a.tasks.split(",") if t]
    res = {"device": _device_name(jax), "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
           "mujoco": mujoco.__version__, "host": platform.node(), "cpu_count": os.cpu_count(),
           "mjx": [], "c_mujoco": [], "largest_batch": {}}
    for task in tasks:
        for b in batches:
            try:
                r = bench_mjx(task, b, a.steps, a.repeats)
                res["largest_batch"][task] = max(res["largest_batch"].get(task, 0), b)
            except Exception as err:  # out of memory and the like: record and continue
                r = {"task": task, "batch": b, "error": f"{type(err).__name__}: {str(err)[:300]}"}
            res["mjx"].append(r)
            print(json.dumps(r), file=sys.stderr, flush=True)
        cb = a.cpu_batch or 64 * a.cpu_threads
        r = bench_c(task, cb, a.steps, a.cpu_threads)
        res["c_mujoco"].append(r)
        print(json.dumps(r), file=sys.stderr, flush=True)
    ratios = {}
    for task in tasks:
        c = next(r for r in res["c_mujoco"] if r["task"] == task)["physics_steps_per_s"]
        ok = [r for r in res["mjx"] if r["task"] == task and "error" not in r]
        if ok:
            big = max(ok, key=lambda r: r["batch"])
            ratios[task] = {"batch": big["batch"], "mjx_over_c": big["physics_steps_per_s"] / c,
                            "compile_s": big["compile_s"]}
    res["speedup_at_largest_batch"] = ratios
    out = pathlib.Path(a.out) if a.out else ROOT / "benchmarks" / "results" / f"envs_{res['device']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
