"""Scripted RoboMimic datasets: the waypoint experts (`envs.robomimic.experts`) in the runner's worker
processes, written by `envs.demos.write_demos` in RoboMimic's layout.

    secd demos --task robomimic/lift --episodes 200 --out data/lift.hdf5 [--seed 0] [--workers N]   # lift, can, square, transport

The file is what RoboMimic's low-dim datasets hold: data/demo_i/{obs/<key>, actions, rewards, dones,
states} plus the demo's `model_file` attribute (its MJCF: robosuite draws object sizes per episode, so
a replay needs the episode's own model, as RoboMimic's `reset_to` does) and `env_args` (env name,
robots, robosuite 1.5's composite OSC_POSE controller config of the Panda, control_freq 20, horizon).
Every low-dim observation robosuite gives is stored (RoboMimic's names), so a policy may choose its
keys. Only successful episodes are kept; the expert's success rate over all attempts is reported.

`replay(env, model_file, states, actions)` re-executes a demo's actions from its first state in its own
model and returns the per-step success: the check that the file reproduces its successes.
`replay_observed` is the same replay with the observations and joint positions it passes through, and
`observe_states` the env's observation of every recorded state (no stepping): what `secd diagnose`
compares with the recorded observations (the runner's workers run both, `model_files` reads the
models). A demo without a model_file is restored in the model of a fresh reset.
"""

from __future__ import annotations

import time

import numpy as np

from envs import robomimic
from envs.robomimic import experts, suite


def scripted_env_args(task: str) -> dict:
    """env_args of a scripted dataset of `task` ('lift', 'can', 'square', 'transport'): robosuite 1.5's default Panda controller
    (BASIC composite, OSC_POSE arm, GRIP gripper) with the world input frame, recorded in full."""
    suite.import_robosuite()
    from robosuite.controllers import load_composite_controller_config

    env_name, robots, horizon, _ = robomimic.TASKS[task]
    ctrl = load_composite_controller_config(robot="Panda")
    for part in ctrl["body_parts"].values():
        for arm in (part.values() if "type" not in part else [part]):
            if isinstance(arm, dict) and arm.get("type") == "OSC_POSE":
                arm["input_ref_frame"] = "world"
    kwargs = {"robots": list(robots), "control_freq": robomimic.CONTROL_HZ, "controller_configs": ctrl,
              "horizon": horizon, **{k: v for k, v in suite.FORCED_KWARGS.items()}}
    if len(robots) == 2:
        kwargs["env_configuration"] = "opposed"  # RoboMimic's Transport: the arms face each other across two tables
    return {"env_name": env_name, "type": 1, "env_kwargs": kwargs}  # type 1: RoboMimic's robosuite env type


def generate(task_name: str, episodes: int, *, seed: int = 0, workers: int | None = None,
             post_success_steps: int = 10, max_attempts: int | None = None,
             progress: bool = True) -> tuple[list[dict], dict, dict]:
    """Roll out the expert of `task_name` ('robomimic/lift') in parallel until `episodes` successes.

    Attempt i starts from the reset of seed (seed, i) (suite.reset). Returns (episodes, stats: attempts,
    successes, success_rate, seconds, env_steps_per_second, env_args)."""
    from tqdm import tqdm

    from envs.robomimic import runner

    task = robomimic.task_key(task_name)
    if task not in experts.SCRIPTED:
        raise ValueError(f"{task_name} has no scripted expert; scripted: "
                         f"{', '.join(robomimic.PREFIX + t for t in experts.SCRIPTED)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1; got {episodes}")
    env_args = scripted_env_args(task)
    horizon = env_args["env_kwargs"]["horizon"]
    max_attempts = max_attempts or 4 * episodes + 8
    pool = runner.Pool(env_args, robomimic.default_obs_keys(task), runner.worker_count(workers), 1, expert_task=task)
    out, attempts, successes, steps = [], 0, 0, 0
    t0 = time.time()
    bar = tqdm(total=episodes, desc=f"{task_name} demos", unit="ep", disable=not progress)
    try:
        while len(out) < episodes and attempts < max_attempts:
            n = min(pool.slots, max_attempts - attempts)
            res = pool.round({s: [("expert", seed * 1_000_003 + attempts + s, horizon, post_success_steps)]
                              for s in range(n)})
            attempts += n
            for s in range(n):
                ep = res[s][0]
                steps += len(ep["actions"])
                if ep["success"]:
                    successes += 1
                    if len(out) < episodes:
                        out.append(ep)
                        bar.update(1)
    finally:
        bar.close()
        pool.close()
    seconds = time.time() - t0
    stats = {"attempts": attempts, "successes": successes, "success_rate": successes / max(attempts, 1),
             "seconds": seconds, "env_steps": steps, "env_steps_per_second": steps / max(seconds, 1e-9),
             "workers": pool.workers}
    return out, stats, env_args


def model_files(path, names) -> list[str | None]:
    """The `model_file` attribute (the episode's MJCF) of demos `names` of a RoboMimic file (None where absent)."""
    import h5py

    with h5py.File(path, "r") as f:
        return [f[f"data/{n}"].attrs.get("model_file") for n in names]


def _load_model(env, model_file: str | None) -> None:
    env.reset()
    if model_file:
        env.reset_from_xml_string(model_file)


def observe_states(env, model_file: str | None, states: np.ndarray, obs_keys) -> tuple[dict, np.ndarray]:
    """({key: [T, size]} in RoboMimic's names, flat [T, Do] in `obs_keys` order) of the env's observation
    at each recorded flat state [T, S] of one demo, in its own model `model_file`."""
    _load_model(env, model_file)
    fields, flat = {k: [] for k in obs_keys}, []
    for row in states:
        raw = suite.restore_state(env, row)
        for k, v in suite.dataset_obs(raw, obs_keys).items():
            fields[k].append(v)
        flat.append(suite.flat_obs(raw, obs_keys))
    return {k: np.stack(v) for k, v in fields.items()}, np.stack(flat)


def replay_observed(env, model_file: str | None, states: np.ndarray, actions: np.ndarray, obs_keys) -> dict:
    """A demo's actions [T, Da] re-executed from states[0] in its own model: obs [T, Do] (`obs_keys`,
    before each action, as the file records them), success [T] after each action, qpos [T, nq] after
    each action (recorded states[t + 1, 1:1 + nq]: a flat state is time, qpos, qvel)."""
    _load_model(env, model_file)
    raw = suite.restore_state(env, states[0])
    obs, qpos = [], []
    success = np.zeros(len(actions), bool)
    for t, a in enumerate(actions):
        obs.append(suite.flat_obs(raw, obs_keys) if obs_keys else np.zeros(0, np.float32))
        raw, _, _, _ = env.step(np.asarray(a, np.float64))
        success[t] = env._check_success()
        qpos.append(np.array(env.sim.data.qpos, np.float64))
    return {"obs": np.stack(obs), "success": success, "qpos": np.stack(qpos)}


def replay(env, model_file: str, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """[T] bool success after each re-executed action of a demo, from states[0] in model `model_file`."""
    return replay_observed(env, model_file, states, actions, ())["success"]
