"""MJX's two physics backends side by side, in one run on one machine: the JAX backend against MuJoCo
Warp (`impl='warp'`) against C MuJoCo on the machine's cores (issue #16 item 3).

    python -m benchmarks.bench_backends                            # GPU: both tasks, 8192/32768/131072 worlds
    python -m benchmarks.bench_backends --quick --out /tmp/b.json  # CPU smoke test (QUICK)

Rows, for each task and backend (`--impls`; `warp_surfacevel` is the conveyor under warp with the belt
moving the cups through geom surfacevel instead of the friction emulation):
  expert    the compiled closed-loop rollout `jit(vmap(scan(expert -> env.step)))` of `--steps` control
            steps at each of `--batches` worlds (`bench_envs.bench_mjx`: compile time, best run, physics
            steps/s; at the smallest batch whole expert episodes give the expert's success). Under warp the
            contact buffer is sized for the batch (`naconmax` = the env's contacts per world x worlds).
  c_mujoco  `mujoco.rollout` on `--cpu-threads` threads over the SAME MjModel as the backend's rows
            (`bench_envs.bench_c`): the warp scenes collide true cylinders, so they are a different model
            from the JAX scenes and get their own C rows; 'replay' replays the backend's own expert
            episodes (the closed loop's contact load), 'held' holds the reset set-points.
  policy    closed-loop evaluation with the full-size SECD-D policy (random weights) in the loop
            (`bench_pipeline.bench_eval`) at `--policy-episodes` episodes: env control steps per second.
  first_use one child process per backend and task that builds the env and runs its first compiled
            control step, twice: with an empty Warp kernel cache (cold) and again with it (warm).

speedup[task][impl] = the backend's best physics steps/s over the batches / the best C MuJoCo row on
the same model, both from this run. Headline rows in benchmarks/results/summary.json (a GPU run
without --out): mjx_speedup_conveyor_cup, mjx_speedup_cup_place (the faster backend) and
eval_policy_ctrl_steps_per_s (the faster backend, the task with the lower figure).
Writes benchmarks/results/backends_<device>.json (or --out). Run from the repository root.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parent.parent
IMPLS = {"jax": {"impl": "jax"}, "warp": {"impl": "warp"},
         "warp_surfacevel": {"impl": "warp", "belt_surfacevel": True, "tasks": ("conveyor_cup",)}}
QUICK = {"batches": "4", "repeats": 1, "cpu_threads": min(2, os.cpu_count() or 1), "tasks": "cup_place",
         "policy_episodes": 4, "first_use": False, "steps": 10}


def env_overrides(task: str, impl: str, worlds: int | None = None) -> dict | None:
    """The env config overrides of backend `impl` on `task` for a batch of `worlds` (None: the env's
    default buffers), or None when the backend does not apply to the task."""
    import envs
    from envs.base import WARP_WORLDS

    spec = dict(IMPLS[impl])
    if task not in spec.pop("tasks", (task,)):
        return None
    if spec["impl"] == "warp" and worlds is not None:
        per_world = -(-envs.make(task, **spec).naconmax // WARP_WORLDS)
        spec["naconmax"] = per_world * max(worlds, 1)
    return spec


def first_use(task: str, impl: str, cache: str) -> dict:
    """Env build and first compiled control step of a fresh process, with WARP_CACHE_PATH = cache."""
    code = ("import json, time; t0 = time.perf_counter(); import jax, envs; "
            f"env = envs.make({task!r}, **{env_overrides(task, impl)!r}); t1 = time.perf_counter(); "
            "s = envs.batch_reset(env, jax.random.split(jax.random.PRNGKey(0), 64)); "
            "a = jax.numpy.zeros((64, envs.ACTION_SIZE)); "
            "s = jax.block_until_ready(jax.jit(jax.vmap(env.step))(s, a)); t2 = time.perf_counter(); "
            "print(json.dumps({'import_build_s': t1 - t0, 'first_step_s': t2 - t1}))")
    env = dict(os.environ, WARP_CACHE_PATH=cache, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=ROOT, timeout=1200)
    if p.returncode != 0:
        return {"error": p.stderr[-1500:]}
    return {**json.loads(p.stdout.strip().splitlines()[-1]), "process_s": time.perf_counter() - t0}


def run(a) -> dict:
    import jax
    import mujoco

    import envs
    from benchmarks import bench_envs
    from benchmarks.bench_pipeline import bench_eval
    from secd_jax.policies import NetworkConfig

    res = {**bench_envs._header(jax, mujoco), "command": " ".join(sys.argv), "expert": [], "c_mujoco": [],
           "policy": [], "first_use": {}, "model": {}}
    t_start = time.perf_counter()
    batches = [int(b) for b in a.batches.split(",") if b]
    net = NetworkConfig(down_dims=(16, 32), embed_dim=16, n_groups=8) if a.quick else \
        NetworkConfig(compute_dtype="bfloat16", fuse_film=True)
    for task in [t for t in a.tasks.split(",") if t]:
        for impl in [i for i in a.impls.split(",") if i]:
            if env_overrides(task, impl) is None:
                continue
            ep = None
            for i, b in enumerate(batches):
                if time.perf_counter() - t_start > a.budget_s:
                    res["expert"].append({"task": task, "impl": impl, "batch": b, "skipped": "time budget"})
                    continue
                try:
                    env = envs.make(task, **env_overrides(task, impl, b))
                    res["model"].setdefault(f"{task}/{impl}", bench_envs.model_options(env))
                    r, extra = bench_envs.bench_mjx(env, task, b, a.steps, a.repeats, episode=(i == 0))
                    if i == 0:
                        ep = (env, extra)
                    del extra
                except Exception as err:  # out of memory and the like: record and go on
                    r = {"task": task, "batch": b, "error": f"{type(err).__name__}: {str(err)[:300]}"}
                r["impl"] = impl
                res["expert"].append(r)
                print(json.dumps(r), file=sys.stderr, flush=True)
                jax.clear_caches()
            if ep is not None:
                env, extra = ep
                for ctrl in ("held", "replay"):
                    try:
                        r = bench_envs.bench_c(env, task, extra["reset_states"], a.cpu_threads, ctrl,
                                               actions=extra.get("actions"))
                    except Exception as err:
                        r = {"task": task, "ctrl": ctrl, "error": f"{type(err).__name__}: {str(err)[:300]}"}
                    r["impl"] = impl
                    res["c_mujoco"].append(r)
                    print(json.dumps(r), file=sys.stderr, flush=True)
                del ep, extra
            if time.perf_counter() - t_start < a.budget_s:
                try:
                    r = bench_eval(task, net, a.policy_episodes,
                                   env=envs.make(task, **env_overrides(task, impl, a.policy_episodes)))
                except Exception:
                    r = {"error": traceback.format_exc(limit=3)[-1500:]}
                res["policy"].append({"task": task, "impl": impl, **r})
                print(json.dumps(res["policy"][-1]), file=sys.stderr, flush=True)
                jax.clear_caches()
    if a.first_use:
        for task in [t for t in a.tasks.split(",") if t]:
            for impl in [i for i in a.impls.split(",") if i]:
                if env_overrides(task, impl) is None:
                    continue
                with tempfile.TemporaryDirectory() as cache:
                    res["first_use"][f"{task}/{impl}"] = {"cold": first_use(task, impl, cache),
                                                          "warm": first_use(task, impl, cache)}
                print(json.dumps(res["first_use"][f"{task}/{impl}"]), file=sys.stderr, flush=True)
    res["speedup"] = speedups(res)
    res["wall_s"] = time.perf_counter() - t_start
    return res


def speedups(res: dict) -> dict:
    """{task: {impl: {best MJX row, best C row on the same model, ratio}}} from one run's rows."""
    out: dict = {}
    for r in res["expert"]:
        if "physics_steps_per_s" not in r:
            continue
        task, impl = r["task"], r["impl"]
        cs = [c for c in res["c_mujoco"] if c.get("task") == task and c.get("impl") == impl and "physics_steps_per_s" in c]
        if not cs:
            continue
        c = max(cs, key=lambda c: c["physics_steps_per_s"])
        cur = out.setdefault(task, {}).get(impl)
        if cur is None or r["physics_steps_per_s"] > cur["mjx_physics_steps_per_s"]:
            out[task][impl] = {"batch": r["batch"], "mjx_physics_steps_per_s": r["physics_steps_per_s"],
                               "c_physics_steps_per_s": c["physics_steps_per_s"], "c_ctrl": c["ctrl"],
                               "c_threads": c["threads"], "over_c": r["physics_steps_per_s"] / c["physics_steps_per_s"]}
    return out


def summary_rows(res: dict, source: str) -> list[dict]:
    """The headline rows: per task the faster backend's speed-up over C MuJoCo, and the policy-in-the-loop
    control steps/s of the faster backend on the slower task."""
    device = res["device"]
    commit = res.get("commit", "unknown")
    rows = []
    for task, by_impl in sorted(res["speedup"].items()):
        impl, best = max(by_impl.items(), key=lambda kv: kv[1]["over_c"])
        rows.append({"name": f"mjx_speedup_{task}", "value": best["over_c"],
                     "unit": f"x C MuJoCo ({impl} at {best['batch']} worlds / C on {best['c_threads']} threads, same model, same run)",
                     "device": device, "commit": commit, "source": source})
    per_task: dict = {}
    for r in res["policy"]:
        if "env_steps_per_s_scheduled" in r:
            cur = per_task.get(r["task"])
            if cur is None or r["env_steps_per_s_scheduled"] > cur["env_steps_per_s_scheduled"]:
                per_task[r["task"]] = r
    if per_task:
        r = min(per_task.values(), key=lambda r: r["env_steps_per_s_scheduled"])
        rows.append({"name": "eval_policy_ctrl_steps_per_s", "value": r["env_steps_per_s_scheduled"],
                     "unit": f"control steps/s ({r['task']}, {r['impl']}, {r['episodes']} episodes, full-size SECD-D in the loop)",
                     "device": device, "commit": commit, "source": source})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--impls", default="jax,warp,warp_surfacevel")
    p.add_argument("--tasks", default="conveyor_cup,cup_place")
    p.add_argument("--batches", default="8192,32768,131072")
    p.add_argument("--steps", type=int, default=20, help="control steps per timed rollout (divides the episodes)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--cpu-threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--policy-episodes", type=int, default=8192)
    p.add_argument("--no-first-use", dest="first_use", action="store_false")
    p.add_argument("--budget-s", type=float, default=500.0, help="start no new timed row after this many seconds")
    p.add_argument("--out", default="")
    p.add_argument("--quick", action="store_true", help="CPU smoke test: QUICK defaults; explicit flags win")
    a = p.parse_args(argv)
    if a.quick:
        p.set_defaults(**QUICK)
        a = p.parse_args(argv)
    unknown = [i for i in a.impls.split(",") if i and i not in IMPLS]
    if unknown:
        p.error(f"unknown backend(s) {unknown}; choose from {list(IMPLS)}")
    from benchmarks import _quick, summary
    from experiments.results import git_commit

    if a.quick:
        _quick.configure()
    res = run(a)
    res["commit"] = git_commit(ROOT)
    out = pathlib.Path(a.out) if a.out else None if a.quick else ROOT / "benchmarks" / "results" / f"backends_{res['device']}.json"
    text = json.dumps(res, indent=1)
    print(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
        if not a.out and not res["device"].startswith("cpu"):
            summary.update(summary_rows(res, summary.source_of(out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
