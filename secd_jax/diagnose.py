"""Diagnostics for a trained closed-loop policy that fails: `secd diagnose --checkpoint RUN/best.npz`.

Each diagnostic is a function that returns a JSON-serialisable dict:

    expert_parity(env)                      the scripted expert through the ONE evaluator vs through the
                                            demo generator (same expert, two harnesses: they must agree)
    open_loop_error(prep, params, tr, va)   the policy's chunk error on demonstration windows, train vs
                                            held-out split, in action units, per action group
    replay_demos(env, path)                 recorded actions replayed open loop from the recorded first
                                            state: determinism and action scaling
    demo_multimodality(store)               the spread of action chunks among nearest-neighbour observations
                                            of other demos, and how often it splits into two modes
    positive_neighbours(store)              how alike the chunks of batch and dataset neighbours are to an
                                            observation's own (SECD's neighbour positives)
    alignment_targets(store, norm, cfg)     how far the optimum of SECD's clock and curve losses decodes
                                            from the demonstration chunks (corners the L knots cut)
    placement_margin(env, path)             how far from the goal the demonstrations leave the cup, against
                                            the success radius (expert precision)
    data_consistency(env, path, keys)       observation field order in the file, the dataset and the env;
                                            recorded obs vs the env's obs of the recorded state; the
                                            normaliser round trip
    failure_phases(env, rollout)            where each failed Cup Place episode went wrong
    expert_agreement(env, rollout)          the policy's actions against the scripted expert's labels in
                                            the states the policy visits, per phase (approach, grasp,
                                            carry, release)
    learning_curves(run_dirs, png[, train_metric])  success vs step per run and seed, Wilson band shaded
                                            (and a training metric such as drift_scale below it)
    contact_sheets(env, rollout, dir)       PNG contact sheets of the first failing episodes

`main(argv)` (prog "secd diagnose") loads a checkpoint, runs them all and writes DIR/diagnose.json:

    secd diagnose --checkpoint RUN/best.npz [--episodes 200] [--out DIR] [--seed-index 0] [--demos PATH]

State rows everywhere are the evaluator's / demo writer's layout concat(qpos, qvel, mocap_pos) [S];
the qpos layout is that of `envs.gripper` (robot 8, then 7 per cup).

RoboMimic checkpoints (`robomimic/<task>`, an env simulated on the host: `evaluate.host_simulated`)
take the same path with switches where the simulator matters: the closed-loop evaluation (success,
the observation range monitor) runs in the runner's robosuite workers; the demo replay, the recorded
observations against robosuite's observation of each recorded state and the normaliser round trip run
there too, every demo in its own model (its model_file); contact sheets re-run the failing episodes
with the workers rendering. The open-loop error, the multimodality and the learning curves need no
simulator. Expert parity (an MJX harness comparison) is skipped, and the Cup Place phase and placement
classifications give counts only; `report["skipped"]` names each such section with its reason.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import math
import os
import pathlib
import sys
from typing import Any, Mapping, Sequence

import numpy as np

from secd_jax.data.episodes import DEMO_EXTRAS, EXECUTED_ACTIONS, read_robomimic_hdf5, stepped_actions

# robosuite steps with lite physics: the observation a step returns reads the kinematics from before its
# last physics substep, while observing a restored state forwards it first. So a RoboMimic file's
# recorded obs and robosuite's obs of the recorded state differ by one substep (2 ms) of motion (a few
# 1e-4 on the scripted Lift demos); data_consistency compares them within this bound, far below what a
# field in the wrong order or units gives.
HOST_STATE_OBS_TOL = 1e-2
# Cup Place phase thresholds (metres / R_zz), see `failure_phases`.
LIFT_HEIGHT = 0.02  # the cup counts as lifted once its centre is this far above its resting height
UPRIGHT_RZZ = 0.95  # the success predicate's uprightness bound
# Action groups of the gripper envs' 10-D action (envs.gripper): dpos, rot6d, gripper closure.
RESET_TOL = 1e-6  # a float32 state written as float64: 0.065 comes back as 0.0649999976
ACTION_GROUPS = {"dpos": (0, 3), "rot6d": (3, 9), "gripper": (9, 10)}
PHASES = ("success", "never_grasped", "tipped", "timed_out_near_goal", "held_at_timeout", "released_off_coaster",
          "dropped")
# The demo datasets a replay reads: a DART file (`secd demos --perturb`) stepped its simulator with its
# executed_actions, not with its labels.
_EXTRAS_STEPPED = DEMO_EXTRAS + (EXECUTED_ACTIONS,)
_OPTIONAL_STEPPED = ("states", EXECUTED_ACTIONS)


def _py(x: Any) -> Any:
    """Nested numpy / jax values -> plain Python (json.dumps-able); non-finite floats -> None."""
    if isinstance(x, Mapping):
        return {str(k): _py(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_py(v) for v in x]
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        x = np.asarray(x)
        return _py(x.tolist()) if x.ndim else _py(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, np.generic):
        return _py(x.item())
    return x


def _wilson(successes: int, trials: int) -> list[float]:
    from secd_jax import stats

    return list(stats.wilson_interval(int(successes), int(trials)))


def _layout(env) -> dict[str, int]:
    m = env.mj_model
    return {"qpos": int(m.nq), "qvel": int(m.nv), "mocap_pos": int(3 * m.nmocap)}


def _split_state(states: np.ndarray, layout: Mapping[str, int]):
    """states [..., S] -> qpos [..., nq], qvel [..., nv], mocap_pos [..., nmocap * 3]."""
    nq, nv = layout["qpos"], layout["qvel"]
    return states[..., :nq], states[..., nq:nq + nv], states[..., nq + nv:nq + nv + layout["mocap_pos"]]


# ------------------------------------------------------------------------------------ expert parity
def expert_parity(env, *, num_episodes: int = 64, n_execute: int = 8, seed: int = 100_000,
                  batch: int | None = None) -> dict[str, Any]:
    """The scripted expert (at its full noise scale 1.0, harder than the demonstrations' default
    `envs.demos.DEMO_NOISE`) in the closed-loop evaluator vs in
    `envs.demos.generate`, success rates side by side with 95% Wilson intervals.

    Both harnesses run the same expert on the same env; a gap between them is a harness bug (episode
    length, termination, the n_execute cadence, state freezing), not a policy problem. The evaluator
    runs `num_episodes` fixed-seed episodes (`EvalConfig(seed=seed)`); `generate` keeps drawing batches
    until it has `num_episodes` successes, so its rate is successes / attempts over every attempt.
    `agree` is True when the two intervals overlap.
    """
    import jax

    from envs import demos, experts
    from secd_jax import evaluate

    expert = experts.make_expert(env)
    planner = evaluate.expert_planner(lambda state, key: expert(state, key, 1.0))
    cfg = evaluate.EvalConfig(num_episodes=num_episodes, n_execute=n_execute, seed=seed)
    res = jax.device_get(evaluate.make_rollout(env, planner, cfg)(None, evaluate.episode_keys(cfg)))
    k = int(np.asarray(res["success"]).sum())
    lengths = np.asarray(res["length"])
    _, stats = demos.generate(env, num_episodes, batch=batch or num_episodes, seed=seed, noise=1.0, progress=False)
    ev = {"episodes": num_episodes, "successes": k, "success_rate": k / num_episodes,
          "success_ci95": _wilson(k, num_episodes), "mean_length": float(lengths.mean()),
          "mean_length_success": float(lengths[np.asarray(res["success"])].mean()) if k else None}
    gen = {"attempts": int(stats["attempts"]), "successes": int(stats["successes"]),
           "success_rate": float(stats["success_rate"]),
           "success_ci95": _wilson(stats["successes"], stats["attempts"])}
    agree = ev["success_ci95"][0] <= gen["success_ci95"][1] and gen["success_ci95"][0] <= ev["success_ci95"][1]
    return _py({"env": env.name, "noise": 1.0, "seed": seed, "evaluator": ev, "generator": gen, "agree": bool(agree)})


# ---------------------------------------------------------------------------------- open-loop error
def _window_errors(err: np.ndarray, n_obs: int, n_execute: int) -> dict[str, Any]:
    """err [W, H, Da] (prediction - recorded, action units) -> RMSE / mean |error| per segment and group."""
    h, da = err.shape[1], err.shape[2]
    segments = {"executed": (n_obs - 1, min(h, n_obs - 1 + n_execute)), "chunk": (0, h)}
    groups = {"all": (0, da), **(ACTION_GROUPS if da == 10 else {})}
    out = {}
    for seg, (t0, t1) in segments.items():
        out[seg] = {g: {"rmse": float(np.sqrt(np.mean(err[:, t0:t1, a:b] ** 2))),
                        "mae": float(np.mean(np.abs(err[:, t0:t1, a:b])))} for g, (a, b) in groups.items()}
    out["executed_plan_indices"] = list(segments["executed"])  # half-open [first, end)
    return out


def open_loop_error(prep, params, train_store, val_store, *, num_windows: int = 256, key, n_execute: int = 8,
                    batch_size: int = 64) -> dict[str, Any]:
    """Open-loop chunk error of `params` on demonstration windows of the training and validation splits.

    prep: `secd_jax.experiment.Prepared` (policy + normalisers); train_store / val_store: the
    `secd_jax.data.split_store` halves of `experiment.load_store(cfg, env, path, prep.obs_keys)` (val may be None).
    Windows are the trainer's (DP windows, no temporal offset, the chunk starting at the first
    observation frame): obs [W, n_obs, Do] are normalised with the run's obs normaliser, ONE sample per
    window is unnormalised with the action normaliser and compared with the recorded actions [W, H, Da].
    Up to `num_windows` windows per split (all when there are fewer, else drawn without replacement).

    Reported in the policy's action units (dpos in [-1, 1] action units, or set-point metres with
    task.action_repr='setpoint'; rot6d entries; gripper closure) for the
    executed part of the chunk (plan indices n_obs-1 .. n_obs-1+n_execute-1, what the evaluator runs)
    and for the whole chunk, overall and per action group. A train error far below the validation error
    means memorising; both high means underfitting (or a data / normaliser bug, see data_consistency).
    """
    import jax
    import jax.numpy as jnp

    from secd_jax import data as data_lib, normalizer

    policy = prep.policy
    obs_norm, action_norm = prep.normalizers["obs"], prep.normalizers["action"]
    sample = jax.jit(lambda p, o, k: policy.sample_fn(p, o, k))
    out: dict[str, Any] = {"num_windows_requested": num_windows, "n_execute": n_execute, "units": "action"}
    for name, store, k_split in (("train", train_store, 0), ("val", val_store, 1)):
        if store is None:
            out[name] = None
            continue
        if store.image_keys:
            raise ValueError(f"open_loop_error handles state observations only; the store has images {store.image_keys}")
        # Actions stay raw (only obs are normalised): the targets are exactly the recorded actions.
        ds = data_lib.to_device(store, horizon=policy.horizon, n_obs_steps=policy.n_obs_steps)
        ds = data_lib.normalize_dataset(ds, obs_norm, None)
        k_pick, k_sample = jax.random.split(jax.random.fold_in(key, k_split))
        w = ds.num_windows
        ids = np.arange(w) if w <= num_windows else np.sort(np.asarray(
            jax.random.choice(k_pick, w, (num_windows,), replace=False)))
        errs = []
        for i in range(0, len(ids), batch_size):
            chunk = ids[i:i + batch_size]
            # pad to a fixed batch so every call hits one compiled program
            padded = np.concatenate([chunk, np.full(batch_size - len(chunk), chunk[0])]).astype(np.int32)
            batch = data_lib.gather_windows(ds, jnp.asarray(padded))
            pred = sample(params, batch["obs"], jax.random.fold_in(k_sample, i))
            pred = normalizer.unnormalize(action_norm, pred)
            errs.append(np.asarray(pred - batch["actions"], np.float64)[:len(chunk)])
        err = np.concatenate(errs)
        out[name] = {"episodes": store.num_episodes, "windows": int(len(ids)), "windows_available": w,
                     **_window_errors(err, policy.n_obs_steps, n_execute)}
    if out.get("train") and out.get("val"):
        tr, va = out["train"]["executed"]["all"]["rmse"], out["val"]["executed"]["all"]["rmse"]
        out["val_over_train_rmse"] = va / tr if tr > 0 else None
    return _py(out)


# ------------------------------------------------------------------------- state restoration / obs
# The observation field that holds the position controller's TCP set-point (a controller state, not
# part of the simulator state rows): taken from the demo file where one is needed.
from envs.gripper import SETPOINT_OBS_KEY as SETPOINT_KEY  # noqa: E402


def _obs_args(env) -> tuple[str, ...]:
    """Names of `env.obs_dict`'s arguments after (qpos, qvel): what besides the simulator state the
    observation is computed from. Known: goal (Cup Place's coaster xy), setpoint (the TCP set-point)."""
    names = tuple(inspect.signature(env.obs_dict).parameters)[2:]
    unknown = [n for n in names if n not in ("goal", "setpoint")]
    if unknown:
        raise TypeError(f"{env.name}.obs_dict takes {unknown}, which secd_jax.diagnose does not know how to supply")
    return names


def _obs_fields(env, qpos, qvel, mocap, setpoint):
    """The env's observation dict {key: [size]} of one state (qpos [nq], qvel [nv], mocap [3 nmocap],
    setpoint [3]: the TCP set-point, used only by envs that observe it)."""
    extra = {"goal": lambda: mocap.reshape(-1, 3)[0, :2], "setpoint": lambda: setpoint}
    return env.obs_dict(qpos, qvel, *[extra[n]() for n in _obs_args(env)])


def _flat_obs(env, fields: Mapping[str, Any]):
    """The flat observation as the envs build it (the obs dict's values in its own order)."""
    import jax.numpy as jnp

    return jnp.concatenate([jnp.asarray(v).reshape(-1) for v in fields.values()]).astype(jnp.float32)


def reset_convention_error(env, state_row: np.ndarray) -> float:
    """How far a state row [S] is from a state `env.reset` produces (robot at rest, hinges zero, fingers
    open): 0 for the first row of every episode `envs.demos.generate` writes. Measured in qpos / qvel units."""
    from envs import assets, gripper

    qpos, qvel, _ = _split_state(np.asarray(state_row, np.float64), _layout(env))
    return float(max(np.abs(qvel[:gripper.N_ROBOT_Q]).max(), np.abs(qpos[3:6]).max(),
                     np.abs(qpos[6:8] - assets.FINGER_OPEN).max()))


def restore_reset_state(env, template, state_row, setpoint=None):
    """The env State whose physics is `state_row` [S] and whose info is what `env.reset` would have set.

    Only qpos, qvel and mocap_pos are in a state row; the controller state in `info` (the TCP set-point,
    the actuator targets `ctrl`, the last gripper command `grip`) is not. For the FIRST row of an episode
    (a reset state) it follows from qpos: reset sets setpoint = TCP position, ctrl = home_ctrl(setpoint),
    grip = 0. setpoint [3]: the recorded set-point where the file has one (None = the TCP position).
    The goal is the coaster's mocap xy (Cup Place) or the fixed basket (Conveyor Cup, whose active cups
    are the ones on the belt: reset parks the inactive ones beside it). info["rng"] (the expert's
    per-episode randomisation) is not recoverable and not needed to replay recorded actions.
    `template`: any State of the env (its mjx.Data supplies the derived fields, all zero after reset,
    exactly as in the recorded episode). Pure; vmappable over rows.
    """
    import jax.numpy as jnp

    from envs import gripper

    lay = _layout(env)
    nq, nv, nm = lay["qpos"], lay["qvel"], lay["mocap_pos"]
    row = jnp.asarray(state_row)
    dtype = template.data.qpos.dtype
    qpos, qvel = row[:nq].astype(dtype), row[nq:nq + nv].astype(dtype)
    sp = qpos[:3] if setpoint is None else jnp.asarray(setpoint).astype(dtype)
    ctrl = gripper.home_ctrl(sp).astype(template.info["ctrl"].dtype)
    repl = {"qpos": qpos, "qvel": qvel, "ctrl": ctrl}
    mocap = row[nq + nv:nq + nv + nm].astype(dtype)
    if nm:
        repl["mocap_pos"] = mocap.reshape(-1, 3)
    data = template.data.replace(**repl)
    info = dict(template.info)
    info.update(step=jnp.zeros_like(info["step"]), ctrl=ctrl, setpoint=sp.astype(info["setpoint"].dtype),
                grip=jnp.zeros_like(info["grip"]), success=jnp.zeros_like(info["success"]),
                truncated=jnp.zeros_like(info["truncated"]))
    if "goal" in _obs_args(env):
        info["goal"] = mocap.reshape(-1, 3)[0, :2].astype(info["goal"].dtype)
    if "active" in info:  # Conveyor Cup: inactive cups are parked off the belt (|y| > belt half-width)
        from envs import assets

        n = info["active"].shape[0]
        ys = jnp.stack([qpos[gripper.N_ROBOT_Q + 7 * i + 1] for i in range(n)])
        active = jnp.abs(ys) < assets.BELT_HALF_WIDTH
        info.update(active=active, is_pair=jnp.any(active[1:]) if n > 1 else jnp.zeros_like(info["is_pair"]),
                    delivered=jnp.zeros_like(info["delivered"]), failed=jnp.zeros_like(info["failed"]))
    obs = _flat_obs(env, _obs_fields(env, qpos, qvel, mocap, sp))
    # metrics are logging only (step recomputes them): the template's are kept
    return template.replace(data=data, obs=obs, reward=jnp.zeros_like(template.reward),
                            done=jnp.zeros_like(template.done), info=info)


def _env_meta(env, meta: Mapping[str, Any]) -> list[str]:
    """Fields of env.config that differ from a demo file's env_args['env_kwargs'] (JSON-normalised); for
    a RoboMimic env, its env_args' env_kwargs (read from its dataset by resolve_task) against the file's,
    and 'env_name' when the two name different robosuite envs.

    An MJX config field the file does not name counts as differing only when the env's value is not the
    field's default: files written before a field existed (e.g. `impl`, added with the Warp backend) were
    made with its default."""
    from secd_jax import evaluate

    theirs = json.loads(json.dumps(meta.get("env_kwargs", {})))
    if evaluate.host_simulated(env):
        diff = [] if meta.get("env_name") == env.env_args.get("env_name") else ["env_name"]
        mine = json.loads(json.dumps(env.env_args.get("env_kwargs", {})))
    else:
        diff, mine = [], json.loads(json.dumps(dataclasses.asdict(env.config)))
        defaults = json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(env.config)
                                          if f.default is not dataclasses.MISSING}))
        theirs = {**{k: v for k, v in defaults.items() if k in mine}, **theirs}
    return diff + sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))


# ------------------------------------------------------------------------------------- demo replay
def _no_states(demos_path, what: str) -> str:
    return (f"{demos_path} records no simulator states (written with `secd demos --no-states`?), so its demos "
            f"cannot be {what}")


def replay_demos(env, demos_path, *, episodes: int = 8, tol: float = 1e-3, workers: int | None = None) -> dict[str, Any]:
    """Replay the recorded actions of the first `episodes` demos open loop from each demo's first state.

    MJX envs: the simulator is restored to row 0 of `states` (qpos, qvel, mocap_pos) with the
    controller state a reset leaves (`restore_reset_state`); the recorded actions [T, Da] are then
    stepped through `env.step` in one jit(vmap(scan)). RoboMimic (a host-simulated env): each demo is
    loaded in its own model (its model_file attribute: robosuite draws object sizes per episode) at
    its flat MuJoCo state row 0 (time, qpos, qvel), RoboMimic's reset_to, and stepped by the runner's
    workers (`workers` of them; `envs.robomimic.demos.replay_observed`). Per episode: max |replayed
    obs - recorded obs| over the T recorded observations (overall and per field), the first step whose
    error exceeds `tol`, max |replayed qpos - recorded qpos| and whether the replay succeeds too
    (success at the T-th step, latched in MJX, as in the recording).

    An exact replay shows the simulator is deterministic and the recorded actions are in the units
    `env.step` takes; a replay that drifts slowly is physics / batch-size round-off amplified by
    contacts; one that fails from step 1 means the actions were scaled or ordered differently.
    `limitation` says what restoration could not reproduce. MJX: the TCP set-point comes from the
    file's obs/tcp_setpoint where it is recorded (else the TCP position, exact at a reset); the actuator
    targets and the last gripper command are set as a reset leaves them, which is exact only when row 0
    is a reset state (`first_state_reset_error` ~ 0, true for files written by `envs.demos.generate`;
    None for RoboMimic, whose state rows are the whole simulator state).
    """
    from secd_jax import evaluate

    host = evaluate.host_simulated(env)
    f = read_robomimic_hdf5(str(demos_path), extras=_EXTRAS_STEPPED, optional=_OPTIONAL_STEPPED)
    eps = f["demos"][:episodes]
    if not eps:
        raise ValueError(f"{demos_path} holds no demos")
    if any(e["states"] is None for e in eps):
        return {"skipped": _no_states(demos_path, "replayed")}
    lengths = np.array([len(e["actions"]) for e in eps])
    t_max = int(lengths.max())
    slices = env.obs_slices()
    # fields of the env's observation that the file records (an older file may lack some)
    common = [k for k in env.obs_keys if all(k in e["obs"] for e in eps)]
    missing = [k for k in env.obs_keys if k not in common]
    rec = np.full((len(eps), t_max, sum(env.obs_sizes.values())), np.nan, np.float32)
    for i, e in enumerate(eps):
        for k in common:
            rec[i, :lengths[i], slices[k]] = e["obs"][k]
    if host:
        replayed, succ, qpos, rec_qpos, restoration, limitation, reset_err = _replay_host(
            env, demos_path, f["names"][:len(eps)], eps, workers)
    else:
        replayed, succ, qpos, rec_qpos, restoration, limitation, reset_err = _replay_mjx(env, f, eps, common, lengths)
    cols = np.concatenate([np.arange(slices[k].start, slices[k].stop) for k in common])
    per_ep = []
    for i, e in enumerate(eps):
        T = int(lengths[i])
        err = np.abs(np.asarray(replayed[i][:T], np.float64) - rec[i, :T])
        step_err = err[:, cols].max(-1)
        over = np.flatnonzero(step_err > tol)
        # recorded state row t (t >= 1) is the state after action t - 1: replayed qpos[t - 1]
        q_err = np.abs(np.asarray(qpos[i][:T - 1], np.float64) - rec_qpos[i][1:T])
        per_ep.append({
            "episode": i, "steps": T,
            "max_abs_obs_error": float(err[:, cols].max()),
            "per_field_max_abs": {k: float(err[:, slices[k]].max()) for k in common},
            "first_step_over_tol": int(over[0]) if over.size else None,
            "max_abs_qpos_error": float(q_err.max()) if T > 1 else 0.0,
            "recorded_success": bool(np.asarray(e["rewards"])[-1] > 0),
            "replay_success": bool(succ[i][T - 1]),
            "first_state_reset_error": reset_err[i],
        })
    if missing:
        limitation += f" The file does not record the env's observation field(s) {missing}: not compared."
    n_ok = sum(p["replay_success"] for p in per_ep)
    return _py({
        "demos": str(demos_path), "episodes": len(eps), "tol": tol,
        "max_abs_obs_error": max(p["max_abs_obs_error"] for p in per_ep),
        # velocities react most to contact round-off; positions say whether the replay went elsewhere
        "max_abs_obs_error_without_velocities": max(
            max((v for k, v in p["per_field_max_abs"].items() if not k.endswith("_vel")), default=0.0) for p in per_ep),
        "replay_successes": n_ok, "recorded_successes": sum(p["recorded_success"] for p in per_ep),
        "exact_within_tol": all(p["first_step_over_tol"] is None for p in per_ep),
        "restoration": restoration,
        "fields_compared": common, "fields_missing_in_file": missing,
        "limitation": limitation, "per_episode": per_ep,
    })


def _replay_mjx(env, f, eps, common, lengths):
    """replay_demos' MJX replay: (replayed obs before each action [E][T, Do], success [E][T], qpos after
    each action [E][T, nq], recorded qpos [E][T, nq], restoration, limitation, reset errors [E])."""
    import jax
    import jax.numpy as jnp

    from envs import base

    layout = _layout(env)
    nq = layout["qpos"]
    meta_layout = f["env_args"].get("state_layout")
    if meta_layout is not None and dict(meta_layout) != layout:
        raise ValueError(f"{f['metadata']['path']}: state_layout {meta_layout} does not match {env.name}'s {layout}")
    t_max = int(lengths.max())
    rows = np.stack([e["states"][0] for e in eps])
    actions = np.zeros((len(eps), t_max, env.action_size), np.float32)
    for i, e in enumerate(eps):
        actions[i, :lengths[i]] = stepped_actions(e)
    reset_err = [reset_convention_error(env, r) for r in rows]
    from_file = SETPOINT_KEY in common
    setpoints = np.stack([e["obs"][SETPOINT_KEY][0] for e in eps]) if from_file else rows[:, :3]

    template = base.jit_reset(env)(jax.random.PRNGKey(0))

    def one(row, sp, acts):
        s0 = restore_reset_state(env, template, row, sp)

        def body(s, a):
            s2 = env.step(s, a)
            return s2, (s2.obs, s2.info["success"], s2.data.qpos)

        _, (obs, succ, qpos) = jax.lax.scan(body, s0, acts)
        return s0.obs, obs, succ, qpos

    obs0, obs, succ, qpos = jax.device_get(jax.jit(jax.vmap(one))(
        jnp.asarray(rows), jnp.asarray(setpoints, jnp.float32), jnp.asarray(actions)))
    # replayed obs before action t: obs0 for t = 0, then the obs after action t - 1
    replayed = np.concatenate([obs0[:, None], obs[:, :-1]], 1)
    rec_qpos = [np.asarray(e["states"])[:, :nq] for e in eps]
    limitation = ("info['rng'] (the expert's per-episode randomisation) is not in the file; it does not "
                  "affect replaying recorded actions.")
    if not from_file:
        limitation += (f" The file records no {SETPOINT_KEY}: the TCP set-point was taken as the measured TCP "
                       "position (exact for a reset state).")
    if max(reset_err) > RESET_TOL:
        limitation += (" Row 0 of some demos is not a reset state: their actuator targets (ctrl) and last "
                       "gripper command were set as a reset leaves them, so their replay starts from a different "
                       "controller state than the recording (see first_state_reset_error).")
    restoration = ("first state row; set-point " + (f"from obs/{SETPOINT_KEY}[0]" if from_file else "= TCP position")
                   + ", ctrl = home_ctrl(set-point), grip = 0 (as reset leaves them); goal from mocap_pos")
    return replayed, succ, qpos, rec_qpos, restoration, limitation, reset_err


def _replay_host(env, demos_path, names, eps, workers):
    """replay_demos' RoboMimic replay in the runner's workers (same returns as _replay_mjx)."""
    from envs.robomimic import demos as rdemos, runner

    models = rdemos.model_files(demos_path, names)
    got = runner.run_commands(env, [("replay_demo", m, e["states"], stepped_actions(e)) for m, e in zip(models, eps)],
                              workers)
    # a flat robosuite state row is (time, qpos, qvel)
    rec_qpos = [np.asarray(e["states"])[:, 1:1 + g["qpos"].shape[1]] for e, g in zip(eps, got)]
    limitation = ("The controllers' state is not in the state rows: they are rebuilt at the restored joints as a "
                  "reset builds them (suite.restore_state), exact when row 0 is a reset state, as in RoboMimic's and "
                  "`secd demos`' files.")
    unmodelled = [i for i, m in enumerate(models) if not m]
    if unmodelled:
        limitation += (f" Demos {unmodelled} have no model_file attribute: they were restored in the model of a "
                       "fresh reset, whose object sizes may differ from the recording's.")
    restoration = "each demo's own model (model_file) at its first flat state row (time, qpos, qvel), RoboMimic's reset_to"
    return ([g["obs"] for g in got], [g["success"] for g in got], [g["qpos"] for g in got], rec_qpos, restoration,
            limitation, [None] * len(eps))


# -------------------------------------------------------------------------------- data consistency
def _setpoint_checks(env, eps: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Recorded TCP set-points vs the reset convention (row 0 = TCP position) and the controller's update
    sp[t+1] = clip(sp[t] + action_scale * clip(dpos[t], -1, 1), workspace) (envs.gripper.action_to_ctrl),
    with dpos from the actions the env was stepped with (`stepped_actions`: a DART file's executed ones)."""
    cfg = env.config
    first = max(float(np.abs(np.asarray(e["obs"][SETPOINT_KEY][0], np.float64) - np.asarray(e["states"][0][:3])).max())
                for e in eps)
    out: dict[str, Any] = {"source": "file", "first_row_vs_tcp_max_abs": first, "update_rule_max_abs_error": None}
    if all(hasattr(cfg, k) for k in ("action_scale", "workspace_lo", "workspace_hi")):
        err = 0.0
        for e in eps:
            sp = np.asarray(e["obs"][SETPOINT_KEY], np.float32)
            dpos = np.clip(np.nan_to_num(np.asarray(stepped_actions(e), np.float32)[:, :3], nan=0.0, posinf=0.0, neginf=0.0),
                           -1.0, 1.0)
            nxt = np.clip(sp[:-1] + np.float32(cfg.action_scale) * dpos[:-1], np.float32(cfg.workspace_lo),
                          np.float32(cfg.workspace_hi))
            if len(sp) > 1:
                err = max(err, float(np.abs(nxt.astype(np.float64) - sp[1:]).max()))
        out["update_rule_max_abs_error"] = err
    return out


def _mjx_state_obs(env, eps, rows, present, mismatches, warnings, tol):
    """data_consistency's MJX half: (the env's obs dict {key: [N, size]} and flat obs [N, Do] of every
    recorded state row [N, S] (one jit(vmap)), the set-point report or None); appends to mismatches /
    warnings."""
    import jax
    import jax.numpy as jnp

    q, v, m = (jnp.asarray(a, jnp.float32) for a in _split_state(rows, _layout(env)))
    setpoint_report = None
    sp = q[:, :3]
    if "setpoint" in _obs_args(env):
        # The set-point is controller state, not in the state rows: the recorded one stands in, and is
        # checked against the reset convention (row 0) and the controller's own update rule.
        if SETPOINT_KEY in present:
            sp = jnp.asarray(np.concatenate([e["obs"][SETPOINT_KEY] for e in eps]), jnp.float32)
            setpoint_report = _setpoint_checks(env, eps)
            if setpoint_report["first_row_vs_tcp_max_abs"] > RESET_TOL:  # data that starts mid-episode
                warnings.append(f"recorded {SETPOINT_KEY} at row 0 is not the TCP position (off by "
                                f"{setpoint_report['first_row_vs_tcp_max_abs']:.3g}): episodes do not start at a reset")
            rec_err = setpoint_report.get("update_rule_max_abs_error")
            if rec_err is not None and rec_err > tol:
                mismatches.append(f"recorded {SETPOINT_KEY}[t+1] != clip({SETPOINT_KEY}[t] + action_scale * dpos[t]) "
                                  f"by up to {rec_err:.3g}: actions and set-points disagree on the action scale")
        else:
            mismatches.append(f"{env.name} observes its TCP set-point but the file records no obs/{SETPOINT_KEY}")
    fields_fn = jax.jit(jax.vmap(lambda q, v, m, s: _obs_fields(env, q, v, m, s)))
    flat_fn = jax.jit(jax.vmap(lambda q, v, m, s: _flat_obs(env, _obs_fields(env, q, v, m, s))))
    fields = jax.device_get(fields_fn(q, v, m, sp))
    flat = np.asarray(flat_fn(q, v, m, sp))
    return fields, flat, setpoint_report


def _host_state_obs(env, demos_path, names, eps, workers, warnings):
    """data_consistency's RoboMimic half: robosuite's observation ({key: [N, size]}, flat [N, Do]) at every
    recorded flat state, each demo in its own model, in the runner's workers."""
    from envs.robomimic import demos as rdemos, runner

    models = rdemos.model_files(demos_path, names)
    unmodelled = [i for i, m in enumerate(models) if not m]
    if unmodelled:
        warnings.append(f"demos {unmodelled} have no model_file attribute: their states were observed in the model "
                        "of a fresh reset, whose object sizes may differ from the recording's")
    got = runner.run_commands(env, [("observe", m, e["states"]) for m, e in zip(models, eps)], workers)
    return ({k: np.concatenate([g[0][k] for g in got]) for k in env.obs_keys}, np.concatenate([g[1] for g in got]))


def data_consistency(env, demos_path, obs_keys: Sequence[str], *, dataset_obs_keys: Sequence[str] | None = None,
                     normalizers: Mapping[str, Any] | None = None, episodes: int = 8, tol: float = 1e-5,
                     workers: int | None = None) -> dict[str, Any]:
    """Observation field order and content across the demo file, the dataset and the env.

    obs_keys: the fields the POLICY sees, in its order (the planner feeds the env observation's columns
    `experiment.obs_indices(env, obs_keys)`); dataset_obs_keys: the order the training dataset was
    built with (`load_dataset(path, obs_keys=...)`, default obs_keys): the two must give the same
    columns. Checks, for the first `episodes` demos:
      orders       env_args['obs_keys'], each demo's obs group names (HDF5 lists them alphabetically:
                   reported, compared as sets; a RoboMimic file records every low-dim key robosuite
                   gives, so there the policy's keys must be among them), the dataset's keys and the
                   env's `obs_slices()`;
      fields       recorded obs/<key>[t] vs `env.obs_dict` of the recorded state row t, field by field,
                   and the env's flat observation sliced by `obs_slices()` (catches a flat order that
                   differs from obs_sizes); RoboMimic: robosuite's observation at the recorded flat
                   state, each demo in its own model, computed in the runner's `workers`
                   (`envs.robomimic.demos.observe_states`);
      setpoint     for envs that observe their TCP set-point (controller state, not in the state rows):
                   the recorded one is used for the fields above and checked against the controller's
                   update sp[t+1] = clip(sp[t] + action_scale * dpos[t]) (the action scale, from the file
                   alone) and, as a warning, against the reset convention at row 0;
      dataset      the dataset's state vector of every frame vs the policy's columns of the env
                   observation computed from the recorded states;
      env_config   env_args['env_kwargs'] vs the env's config (demos from another task setting; RoboMimic:
                   vs the env_args the run was resolved with);
      normalizers  (if given) their widths and `unnormalize(normalize(x)) == x` on the dataset within a
                   float32 bound (4 eps (|x| + |offset / scale|) per element).
    `ok` is True when every check passes; `mismatches` lists the failures in words, `warnings` what is
    unusual but not wrong. The obs-of-a-state comparisons (fields, dataset) use `tol`, for RoboMimic at
    least HOST_STATE_OBS_TOL (`state_obs_tol`: robosuite's stepping observations lag their state by a
    physics substep); the normaliser round trip its own float32 bound.
    """
    from secd_jax import data as data_lib, evaluate, experiment, normalizer

    host = evaluate.host_simulated(env)
    obs_keys = tuple(obs_keys)
    ds_keys = tuple(obs_keys if dataset_obs_keys is None else dataset_obs_keys)
    f = read_robomimic_hdf5(str(demos_path), extras=_EXTRAS_STEPPED, optional=_OPTIONAL_STEPPED)
    meta, eps = f["env_args"], f["demos"][:episodes]
    # a file without states (`secd demos --no-states`) gets the checks that need none: orders, sizes, env
    # config, the dataset and the normalisers; the obs-of-a-state comparisons are named as not run
    has_states = all(e["states"] is not None for e in eps)
    slices = env.obs_slices()
    mismatches: list[str] = []
    warnings: list[str] = []
    file_keys = list(meta.get("obs_keys", []))
    group_keys = [list(e["obs"]) for e in eps]
    if file_keys and file_keys != list(env.obs_keys):
        mismatches.append(f"file env_args obs_keys {file_keys} != env obs order {list(env.obs_keys)}")
    for i, g in enumerate(group_keys):
        absent = sorted(set(env.obs_keys) - set(g))
        if host and absent:
            mismatches.append(f"demo {i} records no obs group(s) {absent} that the policy reads")
        elif not host and set(g) != set(env.obs_keys):
            mismatches.append(f"demo {i} obs groups {sorted(g)} != env fields {sorted(env.obs_keys)}")
    for k, n in meta.get("obs_sizes", {}).items():
        if k in env.obs_sizes and int(n) != env.obs_sizes[k]:
            mismatches.append(f"file obs_sizes[{k}] = {n} but the env's is {env.obs_sizes[k]}")
    config_diff = _env_meta(env, meta)
    if config_diff:
        mismatches.append(f"demo env config differs from the env's in {config_diff}")

    # recorded obs vs the env's observation of the recorded states (no physics: obs are functions of state)
    present = [k for k in env.obs_keys if all(k in e["obs"] for e in eps)]
    setpoint_report = None
    state_tol = max(tol, HOST_STATE_OBS_TOL) if host else tol  # the bound of every obs-of-a-state comparison
    field_err: dict[str, Any] = {k: None for k in env.obs_keys}
    flat_err: dict[str, Any] = {k: None for k in env.obs_keys}
    if has_states:
        rows = np.concatenate([np.asarray(e["states"]) for e in eps])  # every checked frame: one call, one compile
        if host:
            fields, flat = _host_state_obs(env, demos_path, f["names"][:len(eps)], eps, workers, warnings)
        else:
            fields, flat, setpoint_report = _mjx_state_obs(env, eps, rows, present, mismatches, warnings, tol)
    else:
        warnings.append(_no_states(demos_path, "checked against the env's observation of them") + ": the field, "
                        "set-point and dataset-column checks were not run")
    for k in (present if has_states else []):
        recd = np.concatenate([np.asarray(e["obs"][k], np.float64) for e in eps])
        mine = np.asarray(fields[k], np.float64).reshape(len(rows), -1)
        if mine.shape != recd.shape or flat[:, slices[k]].shape != recd.shape:
            mismatches.append(f"recorded obs/{k} is {list(recd.shape[1:])}-D, the env's {mine.shape[1]}-D")
            continue
        field_err[k] = float(np.abs(mine - recd).max())
        flat_err[k] = float(np.abs(flat[:, slices[k]] - recd).max())
        if field_err[k] > state_tol:
            mismatches.append(f"recorded obs/{k} differs from the env's observation of the recorded state by "
                              f"{field_err[k]:.3g}")
        if flat_err[k] > state_tol:
            mismatches.append(f"the env's flat obs at obs_slices()[{k!r}] differs from recorded obs/{k} by "
                              f"{flat_err[k]:.3g} (flat order != obs_sizes order?)")

    # the dataset's state vector vs the columns the planner feeds the policy
    try:
        store = data_lib.load_dataset(demos_path, obs_keys=ds_keys)
    except ValueError as exc:  # e.g. a field the policy sees is not in the file
        mismatches.append(f"the dataset cannot be built with obs_keys {list(ds_keys)}: {exc}")
        return _py({"demos": str(demos_path), "episodes_checked": len(eps), "tol": tol, "state_obs_tol": state_tol,
                    "ok": False, "state_checks": has_states,
                    "mismatches": mismatches, "warnings": warnings, "orders": {"file_env_args": file_keys,
                    "file_obs_groups": group_keys[0] if group_keys else [], "dataset": None,
                    "policy": list(obs_keys), "env": list(slices)}, "field_max_abs_error": field_err,
                    "flat_obs_max_abs_error": flat_err, "setpoint": setpoint_report,
                    "env_config_differences": config_diff})
    idx = experiment.obs_indices(env, obs_keys)
    ds_err = 0.0
    n_check = min(len(eps), store.num_episodes)
    state_obs = store.state_obs()
    if state_obs.shape[1] != len(idx):
        mismatches.append(f"dataset state vector is {state_obs.shape[1]}-D, the policy's env columns {len(idx)}-D")
        ds_err = None
    elif not has_states:
        ds_err = None
    else:
        # against the env's observation computed from the recorded states (what the planner would slice)
        offsets = np.concatenate([[0], np.cumsum([len(e["states"]) for e in eps])])
        for j in range(n_check):
            lo, hi = int(store.episode_starts[j]), int(store.episode_ends[j])
            env_obs = flat[offsets[j]:offsets[j + 1]][:, idx].astype(np.float64)
            if env_obs.shape != state_obs[lo:hi].shape:
                mismatches.append(f"dataset episode {j} has {hi - lo} frames, demo {j} {len(env_obs)}")
                continue
            ds_err = max(ds_err, float(np.abs(state_obs[lo:hi] - env_obs).max()))
        if ds_err > state_tol:
            col = [f"{k}" for k in ds_keys]
            mismatches.append(f"dataset columns (order {col}) differ from the env observation's policy columns "
                              f"(order {list(obs_keys)}) by {ds_err:.3g}")

    norm_report = None
    if normalizers is not None:
        norm_report = {}
        for name, x in (("obs", state_obs), ("action", store.actions)):
            p = normalizers[name]
            scale, offset = np.asarray(p["scale"], np.float64), np.asarray(p["offset"], np.float64)
            if scale.shape[-1] != x.shape[-1]:
                mismatches.append(f"{name} normaliser is {scale.shape[-1]}-D, the dataset's {name} {x.shape[-1]}-D")
                norm_report[name] = {"ok": False, "width": int(scale.shape[-1]), "data_width": int(x.shape[-1])}
                continue
            x32 = np.asarray(x, np.float32)
            y = np.asarray(normalizer.normalize(p, x32))
            back = np.asarray(normalizer.unnormalize(p, y), np.float64)
            err = np.abs(back - x32)
            with np.errstate(divide="ignore", invalid="ignore"):  # a zero scale has no inverse: it fails below
                bound = 4 * np.finfo(np.float32).eps * (np.abs(x32) + np.abs(offset / scale)) + 1e-30
                ratio = float((err / bound).max())
            ok = bool((err <= bound).all())
            if not ok:
                mismatches.append(f"{name} normaliser round trip off by up to {float(err.max()):.3g}")
            norm_report[name] = {"ok": ok, "max_abs_error": float(err.max()), "max_error_over_bound": ratio,
                                 "normalized_min": float(y.min()), "normalized_max": float(y.max())}

    return _py({
        "demos": str(demos_path), "episodes_checked": len(eps), "tol": tol, "state_obs_tol": state_tol,
        "ok": not mismatches, "state_checks": has_states,
        "mismatches": mismatches, "warnings": warnings,
        "orders": {"file_env_args": file_keys, "file_obs_groups": group_keys[0] if group_keys else [],
                   "dataset": list(store.obs_keys), "policy": list(obs_keys), "env": list(slices)},
        "field_max_abs_error": field_err, "flat_obs_max_abs_error": flat_err, "setpoint": setpoint_report,
        "dataset_max_abs_error": ds_err,
        "env_config_differences": config_diff, "normalizers": norm_report,
    })


# --------------------------------------------------------------------------------- failure phases
def placement_margin(env, demos_path, *, max_episodes: int | None = None) -> dict[str, Any]:
    """How precisely the demonstrations place the cup, against the success radius r (Cup Place).

    Per demo, d = |cup_pos[:2] - goal_pos| (metres) at the first step whose reward is 1 (the latched
    success) and at the last recorded step (after the kept post-success steps, `demo_post_success`).
    An expert whose placements land near r teaches a policy that fails on its own small errors; a
    margin of several millimetres leaves room for them. Reports the distribution of both distances,
    their fraction above r/2, and the margin r - max(d). Other envs: not classified.
    """
    if env.name != "cup_place":
        return {"env": env.name, "classified": False, "note": "placement margin is defined for cup_place"}

    f = read_robomimic_hdf5(demos_path, ("cup_pos", "goal_pos"), max_episodes=max_episodes,
                            extras=("rewards",), optional=())
    at_success, at_end = [], []
    for ep in f["demos"]:
        cup, goal, reward = (np.asarray(ep["obs"]["cup_pos"]), np.asarray(ep["obs"]["goal_pos"]),
                             np.asarray(ep["rewards"]))
        d = np.linalg.norm(cup[:, :2] - goal[:, :2], axis=-1)
        hit = np.flatnonzero(reward >= 1.0)
        # the reward after step t is stored on row t, whose observation is from before that step: the
        # next row (or the last one) shows the state that earned it
        at_success.append(float(d[min(int(hit[0]) + 1, len(d) - 1)]) if hit.size else float("nan"))
        at_end.append(float(d[-1]))
    r = float(env.config.success_radius)

    def dist(x):
        x = np.asarray(x)
        x = x[np.isfinite(x)]
        return {"mean": float(x.mean()), "p50": float(np.median(x)), "p90": float(np.percentile(x, 90)),
                "max": float(x.max()), "above_half_radius": float((x > r / 2).mean())}

    return _py({"env": env.name, "classified": True, "episodes": len(at_end), "success_radius": r,
                "without_success_reward": int(np.isnan(at_success).sum()),
                "at_success": dist(at_success), "at_end": dist(at_end), "margin": r - float(np.max(at_end))})


def _chunks(actions: np.ndarray, episode_ends: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's H-step chunk of `actions` [N, Da] `[N, H, Da]` (the last action repeated past an
    episode's end), and each frame's episode index [N]."""
    ends = np.asarray(episode_ends)
    starts = np.concatenate([[0], ends[:-1]])
    episode = np.repeat(np.arange(len(ends)), ends - starts)
    idx = np.arange(len(actions))[:, None] + np.arange(horizon)[None]
    return actions[np.minimum(idx, ends[episode][:, None] - 1)], episode


def _standardised_frames(store, horizon: int, action_min_range: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every frame's observation (fields concatenated, each dimension divided by its standard deviation)
    `[N, F]`, its H-step action chunk in min-max normalised units ([-1, 1], range floor
    `action_min_range`) flattened `[N, H*Da]`, and its episode index `[N]`."""
    obs = np.concatenate([np.asarray(store.obs[k], np.float64).reshape(len(store.actions), -1) for k in store.obs_keys], -1)
    obs = obs / (obs.std(0) + 1e-6)
    act = np.asarray(store.actions, np.float64)
    lo, hi = act.min(0), act.max(0)
    half = np.maximum(hi - lo, action_min_range) / 2
    act = (act - (lo + hi) / 2) / half
    chunks, episode = _chunks(act, np.asarray(store.episode_ends), horizon)
    return obs, chunks.reshape(len(act), -1), episode


def policy_obs_features(store, obs_norm, n_obs_steps: int) -> np.ndarray:
    """`[N, n_obs_steps * Do]` every frame's observation as SECD's neighbour positives measure it
    (positive_space='obs'): the state vector normalised with the run's `obs_norm`, over the history
    ending at the frame (clamped at its episode's first frame), oldest first."""
    from secd_jax import normalizer

    x = np.asarray(normalizer.normalize(obs_norm, store.state_obs()), np.float64)
    ends = np.asarray(store.episode_ends)
    starts = np.concatenate([[0], ends[:-1]])
    first = np.repeat(starts, ends - starts)
    idx = np.maximum(np.arange(len(x))[:, None] - np.arange(n_obs_steps - 1, -1, -1)[None], first[:, None])
    return x[idx].reshape(len(x), -1)


def positive_neighbours(store, *, batch_size: int = 100, num_positives: int = 4, horizon: int = 16, anchors: int = 1000,
                        seed: int = 0, action_min_range: float = 0.05, features: np.ndarray | None = None) -> dict[str, Any]:
    """How alike the chunks of an observation's neighbour positives are to its own chunk, for neighbours
    found in a training batch (`SECDConfig.positives='neighbors'`, `losses.neighbor_positives`) and in
    the whole training set (the nearest frames of other episodes), against random frames.

    store: an `EpisodeStore` as for `demo_multimodality`, in its spaces (standardised observations,
    min-max normalised chunks); features: `[N, F]` points to find the neighbours in instead of the
    standardised frames, e.g. `policy_obs_features` (the space the trainer uses). Per anchor frame: a uniform batch of `batch_size` - 1 other frames (as
    the trainer draws), its `num_positives` - 1 nearest frames in that batch, the as many nearest
    frames of other episodes in the store, and as many random frames. For each source, the medians over
    anchors of the neighbours' mean observation distance and of the RMS difference (normalised action
    units) between the anchor's chunk and each neighbour's chunk. Positives whose chunk difference is
    near the random frames' are other situations, not other ways of acting in this one.
    """
    if num_positives < 2:
        raise ValueError(f"num_positives must be >= 2 (the paired chunk plus neighbours); got {num_positives}")
    obs, chunks, episode = _standardised_frames(store, horizon, action_min_range)
    if features is not None:
        features = np.asarray(features, np.float64)
        if features.ndim != 2 or len(features) != len(obs):
            raise ValueError(f"features must have shape [N, F] with N = {len(obs)} frames; got {list(features.shape)}")
        obs = features
    n, k = len(chunks), num_positives - 1
    if not k < batch_size <= n:
        raise ValueError(f"batch_size must lie in ({k}, {n}] (the store's frames); got {batch_size}")
    rng = np.random.default_rng(seed)
    picks = rng.choice(n, size=min(anchors, n), replace=False)
    rows = {"batch": ([], []), "dataset": ([], []), "random": ([], [])}

    def record(source, i, idx):
        rows[source][0].append(float(np.linalg.norm(obs[idx] - obs[i], axis=-1).mean()))
        rows[source][1].append(float(np.sqrt(np.mean((chunks[idx] - chunks[i]) ** 2))))

    for i in picks:
        others = rng.choice(n - 1, size=batch_size - 1, replace=False)
        others = others + (others >= i)  # any frame but the anchor itself
        d = np.linalg.norm(obs[others] - obs[i], axis=-1)
        record("batch", i, others[np.argsort(d)[:k]])
        d = np.linalg.norm(obs - obs[i], axis=-1)
        d[episode == episode[i]] = np.inf
        record("dataset", i, np.argpartition(d, k)[:k])
        record("random", i, others[:k])
    return _py({"anchors": len(picks), "batch_size": batch_size, "num_positives": num_positives, "horizon": horizon,
                **{src: {"obs_distance_median": float(np.median(a)), "chunk_rms_difference_median": float(np.median(b))}
                   for src, (a, b) in rows.items()}})


def demo_multimodality(store, *, horizon: int = 16, neighbours: int = 8, anchors: int = 2000, seed: int = 0,
                       split_ratio: float = 0.8, min_share: float = 0.25, action_min_range: float = 0.05) -> dict[str, Any]:
    """Are the demonstrations multimodal: do nearby observations of different demos get different chunks?

    store: an `EpisodeStore` (obs {key: [N, ...]}, actions [N, Da], episode_ends [E]), e.g.
    `experiment.load_store` (actions as the policy learns them). Per anchor frame (`anchors` of them,
    drawn at random), its `neighbours` nearest frames of OTHER episodes in the observation space
    (fields concatenated, each dimension scaled by its standard deviation) and the H-step action chunks
    [H, Da] starting at each (the last action repeated past an episode's end), in the min-max normalised
    action units the policy learns ([-1, 1], range floor `action_min_range`). The anchor's chunk and its
    neighbours' form a set of k + 1 chunks:
      spread: RMS distance of the set's chunks from their mean (normalised units);
      split: 2-means (Lloyd, from the set's farthest pair) explains more than `split_ratio` of the set's
        variance and its smaller cluster holds >= `min_share` of the chunks, i.e. two distinct ways of
        acting from nearly the same observation (the expert's modes, or a coverage gap);
      obs_distance: the neighbours' mean distance (standardised units), how local the comparison is.
    A unimodal expert gives small spreads and split fractions near 0.
    """
    obs, chunks, episode = _standardised_frames(store, horizon, action_min_range)
    ends = np.asarray(store.episode_ends)
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(chunks), size=min(anchors, len(chunks)), replace=False)
    spreads, splits, dists = [], [], []
    for i in picks:
        d = np.linalg.norm(obs - obs[i], axis=-1)
        d[episode == episode[i]] = np.inf
        nb = np.argpartition(d, neighbours)[:neighbours]
        dists.append(float(d[nb].mean()))
        c = np.concatenate([chunks[i:i + 1], chunks[nb]])  # [k+1, H*Da]
        centred = c - c.mean(0)
        total = float((centred ** 2).sum())
        spreads.append(float(np.sqrt(total / len(c) / c.shape[1])))
        pair = np.linalg.norm(c[:, None] - c[None], axis=-1)
        a, b = np.unravel_index(np.argmax(pair), pair.shape)
        centres = c[[a, b]]
        for _ in range(10):
            lab = np.argmin(np.linalg.norm(c[:, None] - centres[None], axis=-1), axis=1)
            centres = np.stack([c[lab == j].mean(0) if np.any(lab == j) else centres[j] for j in (0, 1)])
        within = float(sum(((c[lab == j] - centres[j]) ** 2).sum() for j in (0, 1)))
        share = min(np.mean(lab == 0), np.mean(lab == 1))
        splits.append(total > 0 and 1 - within / total > split_ratio and share >= min_share)
    spreads = np.asarray(spreads)
    return _py({"anchors": len(picks), "neighbours": neighbours, "horizon": horizon, "episodes": len(ends),
                "spread": {"p50": float(np.median(spreads)), "p90": float(np.percentile(spreads, 90)),
                           "max": float(spreads.max())},
                "split_fraction": float(np.mean(splits)), "obs_distance_mean": float(np.mean(dists)),
                "split_ratio": split_ratio, "min_share": min_share})


def alignment_targets(store, action_norm, policy_cfg, *, windows: int = 4096, seed: int = 0,
                      jump_share: float = 0.3) -> dict[str, Any]:
    """How far the optimum of SECD's clock and curve losses decodes from the demonstration chunks.

    store: `experiment.load_store` (actions as the policy learns them); action_norm: the run's action
    NormParams; policy_cfg: its `SECDConfig` (horizon, eps, eta, L = num_knots, J = num_curve_samples,
    variant: B reads the targets on the uniform clock). Per chunk (up to `windows`, drawn at random),
    phi* and Q* from the normalised chunk (`alignment.progress_targets` / `curve_targets`), decoded
    by `alignment.target_decode` and unnormalised, against the recorded chunk: the decoded actions the
    alignment terms pull towards while the drifting term pulls towards the chunk itself. Where a single
    step takes more than `jump_share` of the clock (a gripper flip, in Cup Place) the chunk is a 'jump'
    chunk. Errors per step, Euclidean over each action group, in action units (set-point metres for
    dpos with task.action_repr='setpoint'): median / p90 / p99 / max over jump and other chunks, for
    the run's L and J and for twice both (what more knots would buy).
    """
    import jax.numpy as jnp

    from secd_jax import alignment, clock, normalizer

    h = policy_cfg.horizon
    chunks, _ = _chunks(np.asarray(store.actions, np.float32), store.episode_ends, h)
    rng = np.random.default_rng(seed)
    if len(chunks) > windows:
        chunks = chunks[np.sort(rng.choice(len(chunks), windows, replace=False))]
    norm = jnp.asarray(normalizer.normalize(action_norm, jnp.asarray(chunks)))
    uniform = policy_cfg.variant == "B"
    phi = (jnp.broadcast_to(clock.uniform_nodes(h), norm.shape[:2]) if uniform
           else alignment.progress_targets(norm, policy_cfg.eps, policy_cfg.eta))
    biggest = np.asarray(jnp.max(jnp.diff(phi, axis=-1), axis=-1))
    jump = biggest > jump_share
    da = chunks.shape[-1]
    groups = {"all": (0, da), **(ACTION_GROUPS if da == 10 else {})}
    knots = policy_cfg.num_knots or h
    samples = policy_cfg.num_curve_samples or h

    def errors(n_knots, n_samples):
        dec = normalizer.unnormalize(action_norm, alignment.target_decode(norm, phi, n_knots, n_samples))
        err = np.asarray(dec, np.float64) - chunks
        out = {}
        for name, (a, b) in groups.items():
            per_step = np.linalg.norm(err[..., a:b], axis=-1)  # [W, H]
            out[name] = {which: None if not m.any() else {
                "p50": float(np.median(per_step[m])), "p90": float(np.percentile(per_step[m], 90)),
                "p99": float(np.percentile(per_step[m], 99)), "max": float(per_step[m].max())}
                for which, m in (("jump", jump), ("other", ~jump))}
        return {"num_knots": n_knots, "num_curve_samples": n_samples, "error": out}

    return _py({"variant": policy_cfg.variant, "uniform_clock": uniform, "windows": len(chunks), "horizon": h,
                "jump_share": jump_share, "jump_fraction": float(jump.mean()),
                "largest_clock_step": {"jump_p50": float(np.median(biggest[jump])) if jump.any() else None,
                                       "other_p50": float(np.median(biggest[~jump])) if (~jump).any() else None,
                                       "uniform": 1.0 / (h - 1)},
                "run": errors(knots, samples), "doubled": errors(2 * knots, 2 * samples),
                "units": "action (set-point metres for dpos with task.action_repr='setpoint')"})


def failure_phases(env, rollout_result: Mapping[str, Any]) -> dict[str, Any]:
    """Where each episode of a `make_rollout(..., record_qpos=True)` rollout went wrong (Cup Place).

    rollout_result: states [E, T, S] (qpos, qvel, mocap_pos after each step; rows after an episode ended
    repeat its final state), length [E], success [E]. Per episode, with z the cup centre height, rest
    the height of an upright cup standing on the table (assets.CUP_HALF_HEIGHT), d the final cup-coaster
    distance in xy, R_zz the final uprightness, "held" = not `gripper.cup_released` and the final step
    t_end = length - 1, the FIRST matching category of:

      success               the rollout's latched success
      never_grasped         max z over the episode <= rest + LIFT_HEIGHT (2 cm): never lifted
                            (a cup knocked over without being lifted lands here, flagged tipped_at_end)
      tipped                lifted, and at the end R_zz <= 0.95 (not upright)
      timed_out_near_goal   lifted, upright, d < success_radius at the end, yet no success: still held,
                            still moving or not resting on the table
      held_at_timeout       lifted, upright, d >= success_radius, still held at the end (carried, or set
                            down in the wrong place without letting go)
      released_off_coaster  lifted, upright, d >= success_radius, released, and the last release (a held
                            step followed by a released one) happened with the fingers opened clear of
                            the cup while z <= rest + LIFT_HEIGHT: set down and let go in the wrong place
      dropped               lifted, upright, d >= success_radius, released, any other way: the grip was
                            lost while the fingers were still closed (the TCP moved off the cup), or the
                            fingers opened with the cup still lifted, or no held step preceded the release

    Every episode gets exactly one category. Other envs: success / failure counts only
    (`classified` False). Also returned: the final distance statistics over all and failed episodes,
    and per episode when the cup first tipped (`tip_step`, the first step with R_zz <= 0.95, and
    whether it was held then) and where it was first let go (`first_release_step`,
    `first_release_distance` from the coaster in xy, `first_release_height`, the TCP's xy
    `first_release_tcp_error` from it, and `grasp_offset`, the cup's xy offset
    from the TCP on the last held step); `set_down` (`_set_down`) sums those first set-downs. `tipped_how` sums the
    tipped episodes: those first set down (released at z <= rest + LIFT_HEIGHT before the tip) with
    the statistics of that set-down's distance, those tipped while held, and the others.
    """
    import jax

    from envs import assets, gripper

    res = {k: np.asarray(v) for k, v in rollout_result.items()}
    success = res["success"].astype(bool)
    n = int(success.shape[0])
    counts_sf = {"success": int(success.sum()), "failure": int(n - success.sum())}
    if env.name != "cup_place":
        return _py({"env": env.name, "classified": False, "episodes": n, "counts": counts_sf,
                    "note": f"phase classification is defined for cup_place only; {env.name} gets success/failure counts"})
    if "states" not in res:
        raise ValueError("failure_phases needs a rollout made with make_rollout(..., record_qpos=True) (no 'states')")
    states, length = res["states"], np.maximum(res["length"].astype(int), 1)
    layout = _layout(env)
    qpos, qvel, mocap = _split_state(states.astype(np.float32), layout)

    def per_step(q, v):
        pos, _, vel, rzz = gripper.cup_state(q, v, 0)
        return pos, vel, rzz, ~gripper.cup_released(q, pos)

    pos, vel, rzz, held = (np.asarray(a) for a in jax.device_get(jax.jit(jax.vmap(jax.vmap(per_step)))(qpos, qvel)))
    goal = mocap[:, 0, :2]
    rest, radius = assets.CUP_HALF_HEIGHT, env.config.success_radius
    open_clear = qpos[..., 6] > assets.CUP_RADIUS + assets.FINGER_RADIUS + 0.005  # gripper.cup_released's bound
    episodes, counts = [], {p: 0 for p in PHASES}
    dists = np.empty(n)
    for e in range(n):
        T = int(length[e])
        t = T - 1
        z = pos[e, :T, 2]
        d = float(np.linalg.norm(pos[e, t, :2] - goal[e]))
        dists[e] = d
        lifted = bool(z.max() > rest + LIFT_HEIGHT)
        h = held[e, :T]
        rel = np.flatnonzero(h[:-1] & ~h[1:]) + 1  # steps at which a held cup became released
        t_rel = int(rel[-1]) if rel.size else None
        t_first = int(rel[0]) if rel.size else None
        tips = np.flatnonzero(rzz[e, :T] <= UPRIGHT_RZZ)
        t_tip = int(tips[0]) if tips.size else None
        if success[e]:
            cat = "success"
        elif not lifted:
            cat = "never_grasped"
        elif rzz[e, t] <= UPRIGHT_RZZ:
            cat = "tipped"
        elif d < radius:
            cat = "timed_out_near_goal"
        elif h[-1]:
            cat = "held_at_timeout"
        elif t_rel is not None and open_clear[e, t_rel] and z[t_rel] <= rest + LIFT_HEIGHT:
            cat = "released_off_coaster"
        else:
            cat = "dropped"
        counts[cat] += 1
        episodes.append({"episode": e, "phase": cat, "length": T, "final_distance": d,
                         "max_lift": float(z.max() - rest), "final_rzz": float(rzz[e, t]),
                         "held_at_end": bool(h[-1]), "release_step": t_rel,
                         "release_height": None if t_rel is None else float(z[t_rel] - rest),
                         "final_speed": float(np.linalg.norm(vel[e, t])),
                         "tipped_at_end": bool(rzz[e, t] <= UPRIGHT_RZZ),
                         "first_release_step": t_first,
                         "first_release_distance": None if t_first is None else float(np.linalg.norm(pos[e, t_first, :2] - goal[e])),
                         "first_release_height": None if t_first is None else float(z[t_first] - rest),
                         # where the cup sat in the fingers on the last held step: cup xy - TCP xy
                         "grasp_offset": None if t_first is None else (pos[e, t_first - 1, :2] - qpos[e, t_first - 1, :2]).tolist(),
                         "first_release_tcp_error": None if t_first is None else (qpos[e, t_first, :2] - goal[e]).tolist(),
                         "tip_step": t_tip, "tipped_while_held": None if t_tip is None else bool(h[t_tip])})
    fail = ~success
    tipped = [ep for ep in episodes if ep["phase"] == "tipped"]
    set_down = [ep for ep in tipped if ep["first_release_step"] is not None and ep["first_release_step"] < ep["tip_step"]
                and ep["first_release_height"] <= LIFT_HEIGHT]
    while_held = [ep for ep in tipped if ep["tipped_while_held"] and ep not in set_down]

    def stats(x):
        if x.size == 0:
            return None
        return {"mean": float(x.mean()), "median": float(np.median(x)), "min": float(x.min()), "max": float(x.max()),
                "within_radius": float((x < radius).mean())}

    return _py({"env": env.name, "classified": True, "episodes": n, "success_radius": radius,
                "lift_height": LIFT_HEIGHT, "counts": counts,
                "failure_fractions": {p: (counts[p] / int(fail.sum()) if fail.any() else 0.0) for p in PHASES if p != "success"},
                "final_distance": {"all": stats(dists), "failed": stats(dists[fail])},
                "set_down": _set_down(episodes, radius),
                "tipped_how": {"tipped": len(tipped), "after_first_set_down": len(set_down),
                               "first_set_down_distance": stats(np.array([ep["first_release_distance"] for ep in set_down])),
                               "while_held": len(while_held), "other": len(tipped) - len(set_down) - len(while_held)},
                "per_episode": episodes})


def _set_down(episodes: Sequence[Mapping[str, Any]], radius: float) -> dict[str, Any] | None:
    """Where the first set-downs (first release at z <= rest + LIFT_HEIGHT) landed, and how much of the
    cup's error is the TCP's and how much where the cup sat in the fingers.

    cup_distance / tcp_distance: medians and 90th percentiles (m) of the cup's and the TCP's xy distance
    from the coaster; grasp_offset: of |cup xy - TCP xy| on the last held step; beyond_radius (then
    success / tipped): the cups set down outside the success radius and what became of them.
    compensation [2]: per axis, the least-squares slope of the TCP's error (TCP - goal) on the grasp
    offset; -1 means the placement moves the TCP to put the CUP on the goal, 0 that it aims the TCP and
    ignores where the cup sits (None below 5 set-downs or below 1 mm of spread in the offset).
    """
    sd = [ep for ep in episodes if ep["first_release_step"] is not None and ep["first_release_height"] <= LIFT_HEIGHT]
    if not sd:
        return None
    cup = np.array([ep["first_release_distance"] for ep in sd])
    off = np.array([ep["grasp_offset"] for ep in sd])
    err = np.array([ep["first_release_tcp_error"] for ep in sd])
    tcp = np.linalg.norm(err, axis=-1)
    beyond = cup >= radius
    phases = np.array([ep["phase"] for ep in sd])

    def q(x):
        return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90))}

    comp = None
    if len(sd) >= 5:
        comp = []
        for j in range(2):
            spread = off[:, j].std()  # below 1 mm (y: the fingers centre the cup) the slope is noise
            comp.append(None if spread < 1e-3 else float(np.polyfit(off[:, j], err[:, j], 1)[0]))
    return {"set_downs": len(sd), "cup_distance": q(cup), "tcp_distance": q(tcp),
            "grasp_offset": q(np.linalg.norm(off, axis=-1)), "grasp_offset_mean": off.mean(0).tolist(),
            "grasp_offset_std": off.std(0).tolist(), "beyond_radius": int(beyond.sum()),
            "beyond_radius_then_success": int((beyond & (phases == "success")).sum()),
            "beyond_radius_then_tipped": int((beyond & (phases == "tipped")).sum()),
            "compensation": comp}


# Phases of a step in `expert_agreement`: (TCP holds the cup before the step, the expert's label closes).
AGREEMENT_PHASES = {"approach": (False, False), "grasp": (False, True), "carry": (True, True), "release": (True, False)}


def expert_labeler(env):
    """label_fn(state) -> the scripted expert's action [Da] at noise 0 (its mid-value episode parameters,
    no step noise) for `evaluate.make_rollout(..., label_fn=...)`; None for an env without an expert."""
    import jax

    from envs import experts

    try:
        expert = experts.make_expert(env)
    except ValueError:
        return None
    key = jax.random.PRNGKey(0)  # noise 0: the key draws nothing that is used
    return lambda state: expert(state, key, noise=0.0)


def expert_agreement(env, rollout_result: Mapping[str, Any]) -> dict[str, Any]:
    """Where the policy departs from the scripted expert in the states the POLICY visits (DAgger's view):
    per phase, the policy's executed env action against the expert's label in the same state.

    rollout_result: from `make_rollout(..., record_qpos=True, label_fn=expert_labeler(env))`: actions /
    labels [E, T, Da] (env actions: dpos [3] in units of env.config.action_scale, rot6d [6], gripper
    closure [1]), states [E, T, S], length [E], success [E]. A step's phase comes from the state before
    it (the reset state's stand-in at t = 0 is the first recorded row) and the expert's gripper label:
    approach (no cup held, expert keeps the fingers open), grasp (none held, expert closes), carry
    (held, expert keeps them closed), release (held, expert opens). Per phase and for all / failed
    episodes: steps, the set-point disagreement (policy - expert) in cm: |xy| median / p90, its mean
    per axis (a bias) and |z| median, and the fraction of steps whose gripper commands disagree (at 0.5),
    split into the policy closing where the expert opens and the other way round.
    The expert at noise 0 uses its episode parameters' mid values (hover, carry and grasp heights), so
    z and the approach carry that difference too; the xy targets of grasp and carry are the cup's axis
    and the goal whatever those parameters are.
    """
    import jax

    from envs import gripper

    res = {k: np.asarray(v) for k, v in rollout_result.items()}
    for name in ("actions", "labels", "states"):
        if name not in res:
            raise ValueError(f"expert_agreement needs a rollout made with record_qpos=True and label_fn (no {name!r})")
    act, lab = res["actions"].astype(np.float64), res["labels"].astype(np.float64)
    n, t_max = act.shape[:2]
    length = np.minimum(res["length"].astype(int), t_max)
    live = np.arange(t_max)[None, :] < length[:, None]
    qpos, _, _ = _split_state(res["states"].astype(np.float32), _layout(env))
    held_after = np.asarray(jax.device_get(jax.jit(jax.vmap(jax.vmap(
        lambda q: ~gripper.cup_released(q, q[gripper.N_ROBOT_Q:gripper.N_ROBOT_Q + 3]))))(qpos)))
    held = np.concatenate([held_after[:, :1], held_after[:, :-1]], axis=1)  # the state each action was chosen in
    (p0, p1), g = ACTION_GROUPS["dpos"], ACTION_GROUPS["gripper"][0]
    closes, policy_closes = lab[..., g] > 0.5, act[..., g] > 0.5
    d = (act[..., p0:p1] - lab[..., p0:p1]) * float(env.config.action_scale) * 100.0  # set-point disagreement, cm
    success = res["success"].astype(bool)

    def summary(mask):
        if not mask.any():
            return None
        dxy, dz = np.linalg.norm(d[..., :2][mask], axis=-1), np.abs(d[..., 2][mask])
        return {"steps": int(mask.sum()), "xy_cm": {"median": float(np.median(dxy)), "p90": float(np.percentile(dxy, 90))},
                "xy_bias_cm": d[..., :2][mask].mean(0).tolist(), "z_cm_median": float(np.median(dz)),
                "gripper_disagreement": float((policy_closes != closes)[mask].mean()),
                "policy_closes_expert_opens": float((policy_closes & ~closes)[mask].mean()),
                "policy_opens_expert_closes": float((~policy_closes & closes)[mask].mean())}

    out = {}
    for name, (h, c) in AGREEMENT_PHASES.items():
        mask = live & (held == h) & (closes == c)
        out[name] = {"all": summary(mask), "failed": summary(mask & ~success[:, None])}
    return _py({"env": env.name, "episodes": int(n), "failed_episodes": int((~success).sum()),
                "action_scale_m": float(env.config.action_scale), "phases": out})


# -------------------------------------------------------------------------------- learning curves
def _eval_rows(path: pathlib.Path) -> list[dict]:
    rows = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        row = json.loads(line)
        if row.get("kind") == "eval":
            rows[int(row["step"])] = row  # a resumed run may log a step twice: the last one counts
    return [rows[s] for s in sorted(rows)]


def _train_metric(path: pathlib.Path, name: str) -> tuple[list[int], list[list[float]]]:
    """(steps, per-seed values) of the scalar training metric `name` in a metrics file's train rows."""
    rows = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            row = json.loads(line)
            if row.get("kind") == "train" and name in row:
                rows[int(row["step"])] = np.ravel(np.asarray(row[name], float))  # one value per seed
    steps = sorted(rows)
    return steps, [[float(rows[t][s]) for t in steps] for s in range(len(rows[steps[0]]) if steps else 0)]


def learning_curves(run_dirs: Sequence[Any], out_png, train_metric: str | None = None) -> dict[str, Any]:
    """Success rate vs training step of every run and seed (metrics.jsonl eval rows), Wilson band shaded.

    run_dirs: run directories (each with metrics.jsonl); out_png: the plot (written when any run has an
    evaluation). train_metric: also a panel of that scalar training metric of the train rows below
    the success panel, on the same step axis (e.g. 'drift_scale': the drifting estimator's S, which
    grows as the candidates of an observation spread apart). Returns the curves: per run and seed the
    steps, success rates and 95% interval bounds (and `train_metric` {step, value} when asked).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = []
    for rd in run_dirs:
        rd = pathlib.Path(rd)
        metrics = rd / "metrics.jsonl"
        if not metrics.exists():
            runs.append({"run": str(rd), "error": f"no metrics.jsonl in {rd}", "seeds": []})
            continue
        rows = _eval_rows(metrics)
        n_seeds = max((len(r["per_seed"]) for r in rows), default=0)
        seeds = []
        for s in range(n_seeds):
            pts = [(r["step"], r["per_seed"][s]) for r in rows if s < len(r["per_seed"])]
            seeds.append({"seed": s, "step": [p[0] for p in pts],
                          "success_rate": [p[1]["success_rate"] for p in pts],
                          "ci95_low": [p[1]["success_ci95"][0] for p in pts],
                          "ci95_high": [p[1]["success_ci95"][1] for p in pts],
                          "episodes": [p[1].get("episodes") for p in pts]})
        if train_metric is not None:
            steps, values = _train_metric(metrics, train_metric)
            for s, seed in enumerate(seeds):
                seed["train_metric"] = {"step": steps, "value": values[s] if s < len(values) else []}
        runs.append({"run": str(rd), "evaluations": len(rows), "seeds": seeds})
    out = {"png": None, "runs": runs, "train_metric": train_metric}
    if any(s["step"] for r in runs for s in r["seeds"]):
        panels = 1 if train_metric is None else 2
        fig, axes = plt.subplots(panels, 1, figsize=(6, 4 * panels), dpi=120, sharex=True, squeeze=False)
        ax = axes[0, 0]
        for r in runs:
            for s in r["seeds"]:
                label = f"{pathlib.Path(r['run']).name} seed {s['seed']}"
                line, = ax.plot(s["step"], s["success_rate"], marker="o", ms=3, lw=1.2, label=label)
                ax.fill_between(s["step"], s["ci95_low"], s["ci95_high"], color=line.get_color(), alpha=0.2, lw=0)
                if train_metric is not None and s["train_metric"]["step"]:
                    axes[1, 0].plot(s["train_metric"]["step"], s["train_metric"]["value"], lw=1.2, color=line.get_color())
        ax.set_ylabel("closed-loop success (95% Wilson band)")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7, loc="best")
        if train_metric is not None:
            axes[1, 0].set_ylabel(f"{train_metric} (training batches)")
        axes[-1, 0].set_xlabel("optimiser step")
        fig.tight_layout()
        out_png = pathlib.Path(out_png)
        out_png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out_png)
        plt.close(fig)
        out["png"] = str(out_png)
    return _py(out)


# --------------------------------------------------------------------------------- contact sheets
# The first failed attempt to create a render context in this process. MuJoCo 3.17 aborts the whole
# process (libc++abi "recursive initialization") when a context is created again after one failed, so
# a failure is remembered and reported instead of retried.
_RENDER_FAILURE: list[str] = []


def contact_sheets(env, rollout_result: Mapping[str, Any], out_dir, max_episodes: int = 4,
                   episode_frames=None) -> dict[str, Any]:
    """Contact-sheet PNGs of the first `max_episodes` failing episodes of a rollout.

    MJX: the rollout was made with record_qpos=True and its states are rendered here. A host-simulated
    env (RoboMimic) records no replayable states: `episode_frames(episodes [k]) -> (frames [k] of
    [T, H, W, 3], success [k])` runs those episodes again with the workers rendering (same episode keys;
    `rerun_success` says how each re-run ended, since a batch of another size may round differently).
    Rendering needs an OpenGL backend (MUJOCO_GL=egl or osmesa, read when mujoco is first imported);
    without one the error is returned as {"error": ...} with the sheets written before it. After one
    failure in this process no later call renders in it again (see _RENDER_FAILURE); the workers'
    re-runs render in their own processes and are tried whatever this process remembers.
    """
    from envs import render

    res = {k: np.asarray(v) for k, v in rollout_result.items() if k != "frames"}
    if "states" not in res and episode_frames is None:
        raise ValueError("contact_sheets needs a rollout made with make_rollout(..., record_qpos=True) (no 'states')")
    failing = np.flatnonzero(~res["success"].astype(bool))[:max_episodes]
    out: dict[str, Any] = {"episodes": failing.tolist(), "sheets": []}
    if failing.size == 0:
        out["note"] = "no failing episodes" if max_episodes > 0 else "max_episodes is 0"
        return out
    # Only a context made in this process can abort it; the workers' rendering (episode_frames) runs in
    # other processes, so a failure remembered here neither blocks it nor is added to by it.
    if _RENDER_FAILURE and episode_frames is None:
        out["error"] = f"{_RENDER_FAILURE[0]} (an earlier render in this process failed; not retried)"
        return out
    out_dir = pathlib.Path(out_dir)
    try:
        if episode_frames is not None:
            frames_of, rerun_success = episode_frames(failing.tolist())
            out["rerun_success"] = [bool(x) for x in rerun_success]
            out["note"] = "failing episodes re-run with the workers rendering (same episode keys)"
        for j, e in enumerate(failing):
            if episode_frames is not None:
                frames = frames_of[j]
            else:
                T = max(int(res["length"][e]), 1)
                frames = render.render_states(env.mj_model, res["states"][e][:T], _layout(env), width=320, height=240)
            path = out_dir / f"episode_{int(e)}_failure.png"
            render.write_png(render.contact_sheet(frames), str(path))
            out["sheets"].append(str(path))
    except Exception as exc:  # no GL backend on this machine: report it, keep the other diagnostics
        out["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0]
        if episode_frames is None:
            _RENDER_FAILURE.append(out["error"])
    return _py(out)


# ------------------------------------------------------------------------------------------- main
EXPERT_PARITY_HOST = ("expert parity compares the scripted expert through the MJX evaluator with the MJX demo "
                      "generator; the RoboMimic runner executes policy chunks only (its scripted experts run in the "
                      "demo generator alone), so there is no second harness to compare with")


def skipped_sections(report: Mapping[str, Any]) -> dict[str, str]:
    """{section: why} of the report's sections that did not run ({"skipped": why}) or ran without their
    env-specific part ({"classified": False, "note": why}: Cup Place's failure phases and placements)."""
    return {k: v.get("skipped") or v.get("note", "") for k, v in report.items()
            if isinstance(v, Mapping) and ("skipped" in v or v.get("classified") is False)}


def find_demos(explicit: str | None, cfg, run_dir: pathlib.Path) -> tuple[pathlib.Path | None, list[str]]:
    """The demonstrations file for the data diagnostics: --demos, else the config's task.demos, else
    RUN/demos.hdf5 (where `secd train` generates them); (None, paths looked at) when none exists."""
    looked = []
    for cand in (explicit, cfg.task.demos, run_dir / "demos.hdf5"):
        if cand:
            p = pathlib.Path(cand)
            looked.append(str(p))
            if p.exists():
                return p, looked
            if cand is explicit:
                raise SystemExit(f"secd diagnose: --demos {p} does not exist")
    return None, looked


def _summary_lines(report: Mapping[str, Any]) -> list[str]:
    lines = []
    ev = report["evaluation"]
    lines.append(f"closed loop: {ev['successes']}/{ev['episodes']} successes (95% CI [{ev['success_ci95'][0]:.3f}, "
                 f"{ev['success_ci95'][1]:.3f}]), mean length {ev['mean_length']:.1f}")
    fp = report["failure_phases"]
    if fp.get("classified"):
        parts = ", ".join(f"{k} {v}" for k, v in fp["counts"].items() if v)
        fd = fp["final_distance"]["failed"]
        where = f"; failed episodes end {fd['median'] * 100:.1f} cm (median) from the goal" if fd else ""
        lines.append(f"failure phases: {parts}{where}")
        th = fp.get("tipped_how")
        if th and th["tipped"]:
            sd = th["first_set_down_distance"]
            first = (f"{th['after_first_set_down']} after first being set down {sd['median'] * 100:.1f} cm (median) "
                     f"from the goal ({sd['within_radius']:.0%} of those within the radius)") if sd else "none after a set-down"
            lines.append(f"tipped cups: {first}, {th['while_held']} while held, {th['other']} otherwise")
        sdn = fp.get("set_down")
        if sdn:
            comp = ", ".join("n/a" if c is None else f"{c:+.2f}" for c in sdn["compensation"] or [None, None])
            lines.append(f"first set-downs: {sdn['set_downs']}, cup {sdn['cup_distance']['median'] * 100:.2f} cm (median) from "
                         f"the goal, TCP {sdn['tcp_distance']['median'] * 100:.2f} cm, cup {sdn['grasp_offset']['median'] * 100:.2f} cm "
                         f"off the TCP; {sdn['beyond_radius']} beyond the radius ({sdn['beyond_radius_then_success']} then placed, "
                         f"{sdn['beyond_radius_then_tipped']} tipped); TCP-error slope on the grasp offset x / y {comp} "
                         "(-1 = compensates)")
    else:
        lines.append(f"failure phases: {fp['counts']} ({fp['note']})")
    ea = report.get("expert_agreement", {})
    if "phases" in ea:
        parts = []
        for name, entry in ea["phases"].items():
            a = entry["all"]
            if a:
                parts.append(f"{name} {a['xy_cm']['median']:.2f} cm (bias x {a['xy_bias_cm'][0]:+.2f}, y "
                             f"{a['xy_bias_cm'][1]:+.2f}), gripper {a['gripper_disagreement']:.0%}")
        lines.append("policy - expert set-point in the policy's states (median |xy|): " + "; ".join(parts))
    cs = report["contact_sheets"]
    lines.append(f"contact sheets: {len(cs['sheets'])} written" + (f"; skipped: {cs['error']}" if "error" in cs else "")
                 + (f" ({cs['note']})" if "note" in cs else ""))
    ep = report["expert_parity"]
    if "skipped" in ep:
        lines.append(f"expert parity: skipped ({ep['skipped']})")
    else:
        lines.append(f"expert parity: evaluator {ep['evaluator']['success_rate']:.3f} {_ci(ep['evaluator'])} vs demo "
                     f"generator {ep['generator']['success_rate']:.3f} {_ci(ep['generator'])}: "
                     f"{'agree' if ep['agree'] else 'DISAGREE'}")
    data = report["data"]
    if data.get("demos") is None:
        lines.append(f"data diagnostics: {data['note']}")
    else:
        ol = report["open_loop_error"]
        if "error" in ol:
            lines.append(f"open-loop error: not run ({ol['error']})")
        else:
            tr = ol["train"]["executed"]["all"]["rmse"]
            va = ol["val"]["executed"]["all"]["rmse"] if ol.get("val") else None
            lines.append(f"open-loop RMSE of the executed chunk (action units): train {tr:.4f}, "
                         + (f"val {va:.4f}" if va is not None else "no validation split"))
        rp = report["replay_demos"]
        lines.append(f"demo replay: skipped ({rp['skipped']})" if "skipped" in rp else
                     f"demo replay: {rp['replay_successes']}/{rp['episodes']} replays succeed "
                     f"({rp['recorded_successes']} recorded), max |obs error| {rp['max_abs_obs_error']:.2e}")
        pm = report.get("placement_margin", {})
        if pm.get("classified"):
            lines.append(f"demo placements: cup ends {pm['at_end']['p50'] * 100:.2f} cm (median), "
                         f"{pm['at_end']['max'] * 100:.2f} cm (max) from the goal, radius {pm['success_radius'] * 100:.1f} cm")
        mm = report.get("demo_multimodality")
        if mm:
            lines.append(f"demo multimodality: chunk spread among {mm['neighbours']} neighbours {mm['spread']['p50']:.3f} "
                         f"(median, normalised units); {mm['split_fraction']:.1%} of neighbourhoods split in two")
        pn = report.get("positive_neighbours")
        if pn and "skipped" in pn:
            lines.append(f"neighbour positives: not measured ({pn['skipped']})")
        elif pn:
            lines.append(f"neighbour positives (P = {pn['num_positives']}, trained from the {pn.get('trained_with', 'batch')}): "
                         f"their chunks differ from the anchor's by "
                         f"{pn['batch']['chunk_rms_difference_median']:.3f} (median RMS, normalised units) in batches of "
                         f"{pn['batch_size']}, {pn['dataset']['chunk_rms_difference_median']:.3f} for the nearest frames of "
                         f"the whole set, {pn['random']['chunk_rms_difference_median']:.3f} for random frames")
        at = report.get("alignment_targets")
        if at and "skipped" not in at:
            def _p90(run):
                e = run["error"].get("dpos") or run["error"]["all"]
                return "n/a" if e["jump"] is None else f"{e['jump']['p90']:.4f}"
            lines.append(f"alignment targets: one step takes > {at['jump_share']:.0%} of the clock in "
                         f"{at['jump_fraction']:.0%} of chunks; there the clock and curve losses' optimum decodes "
                         f"{_p90(at['run'])} (p90, action units, dpos) off the chunk at L = J = {at['run']['num_knots']}, "
                         f"{_p90(at['doubled'])} at {at['doubled']['num_knots']}")
        dc = report["data_consistency"]
        partial = "" if dc.get("state_checks", True) else " (without the state checks: the demos record no states)"
        lines.append(f"data consistency: ok{partial}" if dc["ok"] else f"data consistency{partial}: "
                     f"{len(dc['mismatches'])} MISMATCH(ES): " + "; ".join(dc["mismatches"][:3]))
    lc = report["learning_curves"]
    n_eval = sum(r.get("evaluations", 0) for r in lc["runs"])
    lines.append(f"learning curves: {n_eval} evaluation(s)" + (f" -> {lc['png']}" if lc["png"] else " (nothing to plot)"))
    return lines


def _ci(d: Mapping[str, Any]) -> str:
    lo, hi = d["success_ci95"]
    return f"[{lo:.3f}, {hi:.3f}]"


def main(argv: list[str] | None = None) -> int:
    # The GL backend is read when mujoco is first imported; default to EGL (as `secd render` does) so the
    # contact sheets can render on a headless machine. Once mujoco is loaded the setting has no effect.
    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")
    p = argparse.ArgumentParser(prog="secd diagnose", description="Diagnostics of a trained closed-loop policy "
                                "(see secd_jax.diagnose); writes DIR/diagnose.json and prints a summary.")
    p.add_argument("--checkpoint", required=True, help="ckpt_*.npz or best.npz of a run directory")
    p.add_argument("--episodes", type=int, default=200, help="closed-loop evaluation episodes")
    p.add_argument("--out", help="output directory (default: the checkpoint's folder / diagnose)")
    p.add_argument("--seed-index", type=int, default=0, help="which trained seed to diagnose")
    p.add_argument("--demos", help="demonstrations HDF5 for the data diagnostics (default: task.demos or RUN/demos.hdf5)")
    p.add_argument("--expert-episodes", type=int, default=64, help="episodes of the expert parity check")
    p.add_argument("--replay-episodes", type=int, default=8, help="demos replayed open loop / checked for consistency")
    p.add_argument("--windows", type=int, default=256, help="demonstration windows per split for the open-loop error")
    p.add_argument("--sheets", type=int, default=4, help="contact sheets of failing episodes")
    a = p.parse_args(argv)
    for name in ("episodes", "expert_episodes", "replay_episodes", "windows"):
        if getattr(a, name) < 1:
            raise SystemExit(f"secd diagnose: --{name.replace('_', '-')} must be >= 1")

    import jax

    from secd_jax import checkpoint, config as config_lib, data as data_lib, evaluate, experiment

    path = pathlib.Path(a.checkpoint)
    if not path.exists() or not path.with_suffix(".json").exists():
        raise SystemExit(f"secd diagnose: no checkpoint at {path} (needs {path.name} and {path.with_suffix('.json').name})")
    arrays, meta = checkpoint.load(path)
    cfg = config_lib.from_dict(meta["config"])
    if not 0 <= a.seed_index < cfg.train.members:
        raise SystemExit(f"secd diagnose: --seed-index must lie in [0, {cfg.train.members - 1}]")
    run_dir = path.parent
    out_dir = pathlib.Path(a.out) if a.out else run_dir / "diagnose"
    out_dir.mkdir(parents=True, exist_ok=True)

    prep, params = experiment.trained_policy(cfg, arrays, seed_index=a.seed_index, where=str(path))
    env = prep.env
    report: dict[str, Any] = {"checkpoint": str(path), "step": meta["step"], "seed_index": a.seed_index,
                              "task": cfg.task.name, "policy": prep.policy.name}
    member_policy = cfg.policy  # the settings this model trained with: a sweep member's own values
    if cfg.train.sweep:
        from secd_jax import sweep as sweep_lib

        report["sweep_member"], member_cfg = sweep_lib.member_of(cfg, a.seed_index)
        member_policy = member_cfg.policy

    experiment.log(f"closed-loop evaluation: {a.episodes} episodes")
    host = evaluate.host_simulated(env)  # RoboMimic: robosuite in the runner's workers, no MJX state rows
    ecfg = dataclasses.replace(cfg.eval, num_episodes=a.episodes)
    keys = evaluate.episode_keys(ecfg)
    labeler = None if host else expert_labeler(env)  # the expert's labels ride along; the policy acts alone
    res = jax.device_get(evaluate.make_rollout(env, prep.planner, ecfg, record_qpos=not host, label_fn=labeler)(params, keys))
    report["evaluation"] = _py(experiment.evaluation_summary(prep, res))
    report["failure_phases"] = failure_phases(env, res)
    report["expert_agreement"] = (expert_agreement(env, res) if labeler is not None else
                                  {"skipped": "labels need an MJX rollout and a scripted expert; "
                                   + ("this env is simulated on the host" if host else f"{env.name} has none")})
    rerun = None
    if host:
        def rerun(episodes):  # the failing episodes again, with the workers rendering (same keys)
            rcfg = dataclasses.replace(ecfg, num_episodes=len(episodes))
            r = evaluate.make_rollout(env, prep.planner, rcfg, record_frames=(320, 240, env.video_camera))(
                params, keys[np.asarray(episodes)])
            return r["frames"], r["success"]
    report["contact_sheets"] = contact_sheets(env, res, out_dir / "sheets", max_episodes=a.sheets, episode_frames=rerun)

    if host:
        report["expert_parity"] = {"skipped": EXPERT_PARITY_HOST}
    else:
        experiment.log(f"expert parity: {a.expert_episodes} episodes through the evaluator and the demo generator")
        report["expert_parity"] = expert_parity(env, num_episodes=a.expert_episodes, n_execute=cfg.eval.n_execute,
                                                seed=cfg.eval.seed)

    demos_path, looked = find_demos(a.demos, cfg, run_dir)
    if demos_path is None:
        report["data"] = {"demos": None, "looked_at": looked,
                          "note": f"no demonstrations file available (looked at {', '.join(looked)}): open-loop "
                                  "error, demo replay and data consistency were not run; pass --demos PATH"}
    else:
        experiment.log(f"data diagnostics on {demos_path}")
        same = str(demos_path) in {str(cfg.task.demos), str(run_dir / "demos.hdf5")}
        report["data"] = {"demos": str(demos_path), "training_file": same,
                          "note": "the run's own demonstrations: train/val is the training split" if same else
                                  "not the run's demonstrations file: its split is not the one trained on"}
        # consistency first: it reports a file that does not fit the env (e.g. a missing field) instead of raising
        report["data_consistency"] = data_consistency(env, demos_path, prep.obs_keys, normalizers=prep.normalizers,
                                                      episodes=a.replay_episodes, workers=cfg.eval.workers)
        report["replay_demos"] = replay_demos(env, demos_path, episodes=a.replay_episodes, workers=cfg.eval.workers)
        report["placement_margin"] = placement_margin(env, demos_path)
        try:
            store = experiment.load_store(cfg, env, demos_path, prep.obs_keys)  # actions as the policy learned them
        except ValueError as exc:
            report["open_loop_error"] = {"error": f"the policy's fields cannot be read from {demos_path}: {exc}"}
        else:
            report["demo_multimodality"] = demo_multimodality(store, horizon=prep.policy.horizon)
            if getattr(cfg.policy, "positives", "paired") == "neighbors" and cfg.policy.num_positives > 1:
                try:  # in the space the trainer measured neighbours in ('embedding' runs: the observations)
                    report["positive_neighbours"] = positive_neighbours(
                        store, batch_size=min(cfg.train.batch_size, len(store.actions)),
                        num_positives=cfg.policy.num_positives, horizon=prep.policy.horizon,
                        features=policy_obs_features(store, prep.normalizers["obs"], cfg.policy.n_obs_steps))
                    # which of the two sources the run trained with; the "dataset" figures here are of
                    # the whole demos file (both splits), the run's index of its training split only
                    report["positive_neighbours"].update(space="obs", trained_with=cfg.policy.neighbor_source)
                except ValueError as exc:  # e.g. a demos file too small for the batch
                    report["positive_neighbours"] = {"skipped": str(exc)}
            if any(getattr(member_policy, "effective_lambdas", (0.0, 0.0))):
                report["alignment_targets"] = alignment_targets(store, prep.normalizers["action"], member_policy)
            else:
                report["alignment_targets"] = {"skipped": f"{prep.policy.name} trains without SECD's clock and curve "
                                                          "alignment losses"}
            train_store, val_store = data_lib.split_store(store)
            report["open_loop_error"] = open_loop_error(prep, params, train_store, val_store, num_windows=a.windows,
                                                        key=jax.random.PRNGKey(0), n_execute=cfg.eval.n_execute)
    report["learning_curves"] = learning_curves([run_dir], out_dir / "learning_curves.png")
    report["skipped"] = skipped_sections(report)

    (out_dir / "diagnose.json").write_text(json.dumps(_py(report), indent=1) + "\n")
    for line in _summary_lines(report):
        print(line)
    print(f"report: {out_dir / 'diagnose.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
