"""Batched demonstration generation with the scripted experts, written as RoboMimic-layout HDF5 files.

    secd-demos --task conveyor_cup --episodes 200 --out data/conveyor.hdf5 [--batch 256] [--seed 0]
               [--noise 0.3] [--perturb 0.05] [--grasp-offset 0.015] [--set belt_speed=0.2 --set pair_prob=1.0]
               [--no-states]

Generation runs the compiled `jit(vmap(scan(expert -> step)))` of `envs.rollout_fn` over chunks of
`chunk` control steps (the progress bar advances per chunk), keeps the successful episodes, trims each
one after its first success step, and writes them in the RoboMimic layout:

  data                      attrs: total (samples), env_args (JSON: env_name, env_kwargs, obs_keys,
                                   obs_sizes, state_layout, ...), complete (bool, written LAST)
  data/demo_i               attrs: num_samples; datasets:
      obs/<key> [T, size]   one dataset per observation field (see the env module docstring)
      actions   [T, 10]     the action taken at step t (with --perturb: the expert's label at step t)
      executed_actions [T, 10]  only with --perturb > 0 or a centred-label --grasp-offset: the action the env was stepped with
      states    [T, S]      simulator state before step t: concat(qpos, qvel, mocap_pos) (layout in
                            env_args["state_layout"]; RoboMimic stores MuJoCo's flat state here).
                            Left out with --no-states: about half the file. Training reads only obs
                            and actions; rendering and `secd diagnose`'s replay and data-consistency
                            checks need the states and say so when they are missing
      rewards   [T]         reward after step t (1.0 once the task is solved)
      dones     [T]         done after step t (1 at the last step of a trimmed successful episode)

A file is written to `<out>.tmp-<pid>` and renamed into place after `complete` is set, so an interrupted
run never leaves a file that looks complete. This module only writes: the one reader is
`secd_jax.data.episodes.read_robomimic_hdf5` (demo by demo, with states/rewards/dones) and
`from_robomimic_hdf5` (an EpisodeStore for training); they raise `IncompleteDemoFileError` on a
truncated file or one whose `complete` flag is false (files from RoboMimic itself carry no such flag
and are accepted after a structural check).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import time
from typing import Any, Iterator

import h5py
import numpy as np

from secd_jax import _io, _validate as V
from secd_jax.data.episodes import EXECUTED_ACTIONS


# ----------------------------------------------------------------------------------------- writing
def env_args(env) -> dict:
    """JSON-serialisable description of the env that produced the demos (RoboMimic's `env_args`)."""
    cfg = dataclasses.asdict(env.config)
    m = env.mj_model
    return {
        "env_name": env.name,
        "type": "secd_jax.mjx",
        "env_kwargs": cfg,
        "obs_keys": list(env.obs_keys),
        "obs_sizes": dict(env.obs_sizes),
        "action_size": int(env.action_size),
        "state_layout": {"qpos": int(m.nq), "qvel": int(m.nv), "mocap_pos": int(3 * m.nmocap)},
        "control_hz": 1.0 / env.config.ctrl_dt,
    }


def write_demos(path: str, episodes: list[dict], meta: dict) -> None:
    """Write episodes atomically. episodes[i]: obs {key: [T, size]}, actions [T, Da], states [T, S]
    (None or absent: not written, as with `--no-states`), rewards [T], dones [T], and optionally
    model_file (the episode's MJCF, a demo attribute as in RoboMimic's files: the RoboMimic tasks draw
    object sizes per episode)."""
    path = os.fspath(path)
    tmp = os.fspath(_io.temp_path(path))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    try:
        with h5py.File(tmp, "w") as f:
            grp = f.create_group("data")
            grp.attrs["complete"] = False
            grp.attrs["env_args"] = json.dumps(meta)
            total = 0
            for i, ep in enumerate(episodes):
                T = int(np.shape(ep["actions"])[0])
                d = grp.create_group(f"demo_{i}")
                d.attrs["num_samples"] = T
                if ep.get("model_file"):
                    d.attrs["model_file"] = ep["model_file"]
                for k, v in ep["obs"].items():
                    d.create_dataset(f"obs/{k}", data=np.asarray(v, np.float32))
                d.create_dataset("actions", data=np.asarray(ep["actions"], np.float32))
                if ep.get(EXECUTED_ACTIONS) is not None:
                    d.create_dataset(EXECUTED_ACTIONS, data=np.asarray(ep[EXECUTED_ACTIONS], np.float32))
                if ep.get("states") is not None:
                    d.create_dataset("states", data=np.asarray(ep["states"], np.float64))
                d.create_dataset("rewards", data=np.asarray(ep["rewards"], np.float32))
                d.create_dataset("dones", data=np.asarray(ep["dones"], np.int64))
                total += T
            grp.attrs["total"] = total
            f.flush()
            grp.attrs["complete"] = True  # last: a crash before this line leaves complete=False
        _io.commit(tmp, path)  # fsync'ed, then renamed: a crash leaves the old file or the whole new one
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# -------------------------------------------------------------------------------------- generation
def _episodes_from_batch(env, traj: dict, keep_failures: bool = False, post_success_steps: int = 0) -> Iterator[dict]:
    """traj arrays [B, T, ...] (numpy) -> successful episodes trimmed `post_success_steps` control steps
    after their first success (0: at it; the expert goes on: fingers open, then it rises and hovers)."""
    succ = traj["success"]
    for b in range(succ.shape[0]):
        if succ[b].any():
            T = min(int(np.argmax(succ[b])) + 1 + post_success_steps, succ.shape[1])
        elif keep_failures:
            T = succ.shape[1]
        else:
            continue
        states = np.concatenate([traj["qpos"][b, :T], traj["qvel"][b, :T], traj["mocap_pos"][b, :T]], -1)
        # RoboMimic's convention: 1 on the demo's last row only. The env's own done is 1 from the first
        # success on, which would mark every kept post-success step as an episode end.
        dones = np.zeros(T, np.int64)
        dones[-1] = 1
        yield {
            "obs": env.split_obs(traj["obs"][b, :T]),
            "actions": traj["action"][b, :T],
            EXECUTED_ACTIONS: traj["executed"][b, :T] if "executed" in traj else None,
            "states": states,
            "rewards": traj["reward"][b, :T],
            "dones": dones,
        }


# Control steps a generated demonstration keeps after its first success (the expert's release and
# retreat). Ending at the success leaves the placed-but-held state out of the data, and a policy that
# sets the cup down a step early or late then parks there (README, Task results). The one default of
# `secd demos --post-success`, `generate` and `TaskConfig.demo_post_success`.
POST_SUCCESS_STEPS = 10

# The scripted expert's noise scale for demonstrations (`envs.experts`: per-episode parameters, 3 mm of
# step noise on its target and 0.03 of the action range on its increments at scale 1). That noise is
# recorded in the actions, and a generative policy learns to reproduce the spread, not only its mean:
# at 0.3 instead of 1.0 the quickstart's 5000-step job ended at 0.90 instead of 0.78, and the FULL Cup
# Place with the same small network reached 0.75 / 0.90 instead of 0.39 / 0.29 at steps 3000 / 6000
# (experiments/results/diagnostics/quickstart_demo_noise_cpu.json, cup_place_full_small_cpu.json).
# 0 / 0.1 / 0.3 did not differ within their intervals; what matters is staying well below 1.0. The
# expert itself keeps its full-scale default (`experts.make_expert`). The one default of `secd demos
# --noise`, `generate` and `TaskConfig.demo_noise`.
DEMO_NOISE = 0.3


# DART ("DART: Noise Injection for Robust Imitation Learning", Laskey et al., CoRL 2017): the env is
# stepped with the expert's action plus a perturbation while the file records the expert's own action
# as the label. The demonstrations then show the expert correcting states its clean rollouts never
# reach, which are the states a learned policy's own errors lead to. The perturbation is a TCP offset
# command held for PERTURB_HOLD control steps (0.2 s at 20 Hz), because a chunked policy's error
# persists over the commands of its chunk; the rotation and gripper commands are not perturbed.
# Measured on the quickstart it did not pay: the expert survives only small pushes (success 0.90 at
# perturb 0.07, 0.41 at 0.1) and the policy trained on such data did worse (0.56 against 0.78 final,
# experiments/results/diagnostics/quickstart_dart_cpu.json). Off by default.
PERTURB_HOLD = 4
_PERTURB_STREAM = 0x0DA27  # fold_in tag: the perturbation's keys are independent of the expert's


@functools.lru_cache(maxsize=None)
def perturbed_expert(env, grasp_offset: float = 0.0, centred_labels: bool = False):
    """policy(state, key, noise, random_prob, perturb) -> (executed [10], label [10]) for `envs.rollout_fn`.

    label = the scripted expert's action (`envs.experts.make_expert`); executed = label with
    perturb * N(0, 1) added to its dpos (units of the action range, clipped to [-1, 1]), the same draw
    for the PERTURB_HOLD steps of a block (keyed on the episode's info["rng"] and info["step"] //
    PERTURB_HOLD, so it needs no carried state). perturb = 0 executes the label itself.

    grasp_offset: the executed expert grasps off the cup's axis (`make_expert(env, grasp_offset)`).
    centred_labels: the label is then the on-axis expert's action in the same state and with the same
    key, DART for the grasp: the approach is labelled towards the axis (and a close that far off it as
    "not yet") while the env goes to the offset grasp; once the cup is held both experts act alike
    (the carry aims the cup wherever it sits), so the labels show the placement compensating.
    """
    import jax
    import jax.numpy as jnp

    from envs.experts import make_expert

    actor = make_expert(env, grasp_offset)
    labeller = make_expert(env, 0.0) if centred_labels else actor

    def policy(state, key, noise, random_prob, perturb):
        acted = actor(state, key, noise, random_prob)
        label = labeller(state, key, noise, random_prob)
        k = jax.random.fold_in(jax.random.fold_in(state.info["rng"], _PERTURB_STREAM), state.info["step"] // PERTURB_HOLD)
        dpos = jnp.clip(acted[:3] + perturb * jax.random.normal(k, (3,)), -1.0, 1.0)
        return jnp.concatenate([dpos, acted[3:]]).astype(label.dtype), label

    return policy


GRASP_LABELS = ("centred", "executed")


def generate(env, episodes: int, *, batch: int = 256, seed: int = 0, noise: float = DEMO_NOISE, chunk: int = 40,
             max_batches: int | None = None, progress: bool = True,
             post_success_steps: int = POST_SUCCESS_STEPS, perturb: float = 0.0,
             grasp_offset: float = 0.0, grasp_labels: str = "centred") -> tuple[list[dict], dict]:
    """Roll out the expert in batches until `episodes` successful episodes are collected.

    post_success_steps: control steps kept after the first success (the expert's release and retreat),
    so that the demonstrations show what follows a placement, not only the step that completes it.
    perturb: DART perturbation scale (`perturbed_expert`; 0 = none). With perturb > 0 each episode's
    `actions` are the expert's labels and `executed_actions` what the env was stepped with.
    grasp_offset: the expert grasps each cup off its axis by up to this much (m, uniform) and places it
    compensating (`envs.experts.make_expert`; 0 = on the axis). grasp_labels: 'centred' records the
    on-axis expert's actions as the labels (`perturbed_expert(centred_labels=True)`, with
    `executed_actions`), 'executed' the off-axis expert's own.

    Returns (episodes, stats) with stats = attempts, successes, success_rate, seconds.
    """
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    import envs
    from envs.experts import MAX_GRASP_OFFSET, make_expert

    V.check_int("episodes", episodes, min_value=1)
    V.check_int("batch", batch, min_value=1)
    V.check_int("chunk", chunk, min_value=1)
    V.check_float("noise", noise, low=0.0, high=10.0)
    V.check_int("post_success_steps", post_success_steps, min_value=0)
    V.check_float("perturb", perturb, low=0.0, high=2.0)
    V.check_float("grasp_offset", grasp_offset, low=0.0, high=MAX_GRASP_OFFSET)
    if grasp_labels not in GRASP_LABELS:
        raise ValueError(f"grasp_labels must be one of {', '.join(GRASP_LABELS)}; got {grasp_labels!r}")
    horizon = env.config.episode_length
    n_chunks = -(-horizon // chunk)
    max_batches = max_batches or 4 * (-(-episodes // batch)) + 2
    centred = grasp_offset > 0 and grasp_labels == "centred"
    labelled = perturb > 0 or centred  # executed and recorded actions differ: the file keeps both
    policy = perturbed_expert(env, grasp_offset, centred) if labelled else make_expert(env, grasp_offset)
    run = envs.rollout_fn(env, policy, chunk)
    root = jax.random.PRNGKey(seed)
    out: list[dict] = []
    attempts = succ_total = 0
    t0 = time.time()
    bar = tqdm(total=episodes, desc=f"{env.name} demos", unit="ep", disable=not progress)
    for bi in range(max_batches):
        kb = jax.random.fold_in(root, bi)
        states = envs.batch_reset(env, jax.random.split(jax.random.fold_in(kb, 0), batch))
        args = (jnp.full(batch, noise, jnp.float32), jnp.zeros(batch, jnp.float32))
        if labelled:
            args += (jnp.full(batch, perturb, jnp.float32),)
        parts = []
        for ci in range(n_chunks):
            keys = jax.random.split(jax.random.fold_in(kb, ci + 1), batch)
            states, tr = run(states, keys, *args)
            parts.append(jax.device_get(tr))
            bar.set_postfix(batch=bi, step=min((ci + 1) * chunk, horizon))
        traj = {k: np.concatenate([p[k] for p in parts], 1)[:, :horizon] for k in parts[0]}
        attempts += batch
        succ_total += int(traj["success"].any(1).sum())
        new = list(_episodes_from_batch(env, traj, post_success_steps=post_success_steps))[: episodes - len(out)]
        out.extend(new)
        bar.update(len(new))
        if len(out) >= episodes:
            break
    bar.close()
    stats = {"attempts": attempts, "successes": succ_total, "success_rate": succ_total / max(attempts, 1),
             "seconds": time.time() - t0}
    return out, stats


def _parse_overrides(items: list[str]) -> dict[str, Any]:
    """`--set field=value` items -> env config overrides, through the config module's one parser."""
    from secd_jax.config import parse_override

    return dict(parse_override(item, "--set") for item in items or [])


def main(argv: list[str] | None = None) -> int:
    import envs
    from envs.experts import MAX_GRASP_OFFSET

    p = argparse.ArgumentParser(prog="secd-demos", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=envs.registered() + ROBOMIMIC_TASKS,
                   help="an MJX task, or robomimic/lift|can|square|transport (robosuite, scripted; needs the [robomimic] extra)")
    p.add_argument("--episodes", type=int, default=200, help="successful episodes to write")
    p.add_argument("--out", required=True, help="output .hdf5 path")
    p.add_argument("--batch", type=int, default=256, help="parallel environments per rollout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=DEMO_NOISE,
                   help=f"expert noise scale (0 = deterministic; default {DEMO_NOISE}, 1 = the expert's full scale)")
    p.add_argument("--chunk", type=int, default=40, help="control steps per compiled rollout call")
    p.add_argument("--post-success", type=int, default=POST_SUCCESS_STEPS, metavar="STEPS",
                   help=f"control steps kept after each episode's first success (default {POST_SUCCESS_STEPS})")
    p.add_argument("--perturb", type=float, default=0.0,
                   help="DART perturbation of the executed TCP commands (units of the action range, held "
                        f"{PERTURB_HOLD} steps); the file records the expert's labels (default 0 = none)")
    p.add_argument("--grasp-offset", type=float, default=0.0, metavar="M",
                   help="the expert grasps each cup off its axis by up to M metres (uniform, across the fingers) "
                        f"and places it compensating, as a policy's off-centre grasp needs (default 0; at most {MAX_GRASP_OFFSET})")
    p.add_argument("--grasp-labels", choices=GRASP_LABELS, default="centred",
                   help="with --grasp-offset: record the on-axis expert's actions as labels (centred, DART for the "
                        "grasp; the file keeps executed_actions) or the off-axis expert's own (executed)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="env config override")
    p.add_argument("--workers", type=int, default=None, help="robomimic tasks: worker processes (default: every core)")
    p.add_argument("--no-states", action="store_true",
                   help="leave out the simulator states (about half the file): training reads only obs and "
                        "actions; rendering and secd diagnose's replay and consistency checks need them")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    a = p.parse_args(argv)
    if os.path.exists(a.out) and not a.overwrite:
        raise ValueError(f"{a.out} exists; pass --overwrite to replace it (nothing was written)")
    if a.episodes < 1:
        raise ValueError(f"--episodes must be >= 1; got {a.episodes}")
    if a.task in ROBOMIMIC_TASKS:
        return _robomimic_main(a, p)
    env = envs.make(a.task, **_parse_overrides(a.set))
    eps, stats = generate(env, a.episodes, batch=a.batch, seed=a.seed, noise=a.noise, chunk=a.chunk,
                          progress=not a.no_progress, post_success_steps=a.post_success, perturb=a.perturb,
                          grasp_offset=a.grasp_offset, grasp_labels=a.grasp_labels)
    meta = dict(env_args(env), generator={"seed": a.seed, "noise": a.noise, "post_success_steps": a.post_success,
                                          "states": not a.no_states, "perturb": a.perturb, "grasp_offset": a.grasp_offset,
                                          "grasp_labels": a.grasp_labels if a.grasp_offset else None, **stats})
    write_demos(a.out, _without_states(eps) if a.no_states else eps, meta)
    print(json.dumps({"out": a.out, "episodes": len(eps), **stats}))
    return 0 if len(eps) == a.episodes else 1


def _without_states(episodes: list[dict]) -> list[dict]:
    """`--no-states`: the episodes with their simulator states dropped (write_demos then writes none)."""
    return [{**ep, "states": None} for ep in episodes]


ROBOMIMIC_TASKS = ("robomimic/lift", "robomimic/can", "robomimic/square", "robomimic/transport")


def _robomimic_main(a, parser) -> int:
    """`secd demos --task robomimic/...`: scripted robosuite episodes (envs.robomimic.demos). The MJX
    generator's --batch, --chunk, --noise, --perturb and --set do not apply and are refused."""
    mjx_only = [f"--{n.replace('_', '-')}" for n in ("batch", "chunk", "noise", "set", "perturb", "grasp_offset", "grasp_labels")
                if getattr(a, n) != parser.get_default(n)]
    if mjx_only:
        raise ValueError(f"{', '.join(mjx_only)} apply to the MJX tasks only, not {a.task}")
    from envs.robomimic import demos as robomimic_demos

    eps, stats, env_args = robomimic_demos.generate(a.task, a.episodes, seed=a.seed, workers=a.workers,
                                                    post_success_steps=a.post_success, progress=not a.no_progress)
    meta = dict(env_args, generator={"seed": a.seed, "post_success_steps": a.post_success, "expert": "scripted waypoints",
                                     "states": not a.no_states, **stats})
    write_demos(a.out, _without_states(eps) if a.no_states else eps, meta)
    print(json.dumps({"out": a.out, "episodes": len(eps), **stats}))
    return 0 if len(eps) == a.episodes else 1


if __name__ == "__main__":
    raise SystemExit(main())
