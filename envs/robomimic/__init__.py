"""RoboMimic tasks (Lift, Can, Square, Transport) in closed loop over robosuite 1.5.2.

    secd demos --task robomimic/lift --episodes 200 --out data/lift.hdf5      # scripted expert (lift, can, square, transport)
    secd train --preset robomimic_lift task.demos=data/lift.hdf5
    secd train --preset robomimic_square task.demos=PATH/square/ph/low_dim_v141.hdf5   # a RoboMimic PH file
    secd eval --checkpoint runs/robomimic_lift/best.npz

A RoboMimic task is named `robomimic/<task>` (TASKS). Its env is the one the dataset was recorded in,
built from the dataset's own `env_args` (env name, robots, controller config; `suite` says how old
controller configs map onto robosuite 1.5), with the policy's observation keys in the order it was
trained on and the dataset's actions as the env's actions (`task.action_repr='delta'`).

`resolve_task(task_cfg)` reads the dataset ONCE, before a run starts, and writes what the env needs
into `task.env` (env_args as JSON, observation sizes, action size, horizon), so the run's config (in
every checkpoint) rebuilds the env without the dataset: `secd eval` never reads it. `RobomimicEnv` is
that description: it imports no robosuite (only the worker processes of `runner` do), and its
`make_rollout` is the evaluator's switch to the host runner (`secd_jax.evaluate.make_rollout`).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Mapping

PREFIX = "robomimic/"

# task -> (robosuite env name, robots, the paper's rollout horizon in control steps, observation keys)
# Horizons and keys are Diffusion Policy's RoboMimic low-dim settings (its configs' max_steps and
# low_dim obs keys), which the SECD paper follows.
_ARM = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
TASKS = {
    "lift": ("Lift", ("Panda",), 400, ("object",) + _ARM),
    "can": ("PickPlaceCan", ("Panda",), 400, ("object",) + _ARM),
    "square": ("NutAssemblySquare", ("Panda",), 400, ("object",) + _ARM),
    "transport": ("TwoArmTransport", ("Panda", "Panda"), 700,
                  ("object",) + _ARM + tuple(k.replace("robot0", "robot1") for k in _ARM)),
}
CONTROL_HZ = 20  # RoboMimic's control rate: every PH dataset is recorded at 20 Hz
VIDEO_CAMERA = "agentview"  # the camera of RoboMimic's own rollout videos; every task's scene has it

# task.env fields of a resolved RoboMimic task (resolve_task writes them)
ENV_FIELDS = ("env_args", "obs_sizes", "action_size", "horizon")


def is_task(name: str) -> bool:
    return isinstance(name, str) and name.startswith(PREFIX)


def task_key(name: str) -> str:
    """'robomimic/lift' -> 'lift' (ValueError for an unknown task)."""
    key = name[len(PREFIX):] if is_task(name) else name
    if key not in TASKS:
        raise ValueError(f"unknown RoboMimic task {name!r}; tasks: {', '.join(PREFIX + t for t in TASKS)}")
    return key


def default_obs_keys(name: str) -> tuple[str, ...]:
    return TASKS[task_key(name)][3]


@dataclasses.dataclass(frozen=True)
class RobomimicConfig:
    """episode_length: control steps per evaluation episode (the dataset's horizon); ctrl_dt: seconds
    per control step (from env_kwargs control_freq)."""

    episode_length: int
    ctrl_dt: float


class RobomimicEnv:
    """What the trainer and evaluator need of a RoboMimic env, without robosuite: name, env_args,
    obs_keys (the policy's, in order), obs_sizes, action_size, config (episode_length, ctrl_dt),
    obs_slices(), video_camera; `make_rollout` runs it (envs.robomimic.runner)."""

    video_camera = VIDEO_CAMERA

    def __init__(self, name: str, env_args: Mapping, obs_sizes: Mapping[str, int], action_size: int, horizon: int):
        from envs.robomimic import suite

        self.name = name
        self.env_args = suite.parse_env_args(dict(env_args), where=name)
        self.env_args_json = json.dumps(self.env_args, sort_keys=True)
        self.obs_sizes = {str(k): int(v) for k, v in obs_sizes.items()}
        self.action_size = int(action_size)
        hz = float(self.env_args.get("env_kwargs", {}).get("control_freq", CONTROL_HZ))
        self.config = RobomimicConfig(episode_length=int(horizon), ctrl_dt=1.0 / hz)

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return tuple(self.obs_sizes)

    @property
    def observation_size(self) -> int:
        return sum(self.obs_sizes.values())

    def obs_slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for k, n in self.obs_sizes.items():
            out[k] = slice(i, i + n)
            i += n
        return out

    def make_rollout(self, planner, cfg, *, record_qpos: bool = False, info_keys: tuple = (), record_frames=None):
        from envs.robomimic import runner

        return runner.make_rollout(self, planner, cfg, record_qpos=record_qpos, info_keys=info_keys,
                                   record_frames=record_frames)

    def __repr__(self) -> str:
        return f"RobomimicEnv({self.name}: {self.env_args['env_name']}, obs {self.obs_sizes}, {self.action_size}-D actions)"


def make_env(task_cfg) -> RobomimicEnv:
    """The RobomimicEnv of a resolved TaskConfig (resolve_task); a task whose env fields are missing
    was never resolved against a dataset."""
    task_key(task_cfg.name)
    env = dict(task_cfg.env)
    missing = [f for f in ENV_FIELDS if f not in env]
    if missing:
        raise ValueError(f"{task_cfg.name}: task.env lacks {missing}; a RoboMimic task is built from its dataset: "
                         "pass task.demos=PATH.hdf5")
    unknown = sorted(set(env) - set(ENV_FIELDS))
    if unknown:
        raise ValueError(f"{task_cfg.name}: unknown task.env field(s) {unknown}; RoboMimic tasks take {list(ENV_FIELDS)}")
    sizes = json.loads(env["obs_sizes"]) if isinstance(env["obs_sizes"], str) else env["obs_sizes"]
    keys = tuple(task_cfg.obs_keys or sizes)
    absent = [k for k in keys if k not in sizes]
    if absent:
        raise ValueError(f"{task_cfg.name}: task.obs_keys {absent} are not among the dataset's observation keys "
                         f"{list(sizes)}")
    return RobomimicEnv(task_cfg.name, json.loads(env["env_args"]), {k: sizes[k] for k in keys},
                        env["action_size"], env["horizon"])


def resolve_task(task_cfg):
    """task_cfg with task.env filled from its dataset (task.demos): env_args (JSON), the observation
    sizes of the policy's keys (task.obs_keys, default the task's), the action size and the horizon
    (env_kwargs 'horizon' when the dataset records one, else the task's). Already-resolved configs and
    non-RoboMimic tasks come back unchanged.

    Errors name the problem: no task.demos, a dataset without env_args, an env name that is not the
    task's or not robosuite's, missing observation keys, action_repr other than 'delta'."""
    if not is_task(task_cfg.name):
        return task_cfg
    key = task_key(task_cfg.name)
    if task_cfg.action_repr != "delta":
        raise ValueError(f"{task_cfg.name}: task.action_repr must be 'delta' (the dataset's own actions); got "
                         f"{task_cfg.action_repr!r}")
    if task_cfg.env and all(f in dict(task_cfg.env) for f in ENV_FIELDS):
        return task_cfg
    if not task_cfg.demos:
        raise ValueError(f"{task_cfg.name} needs a dataset: pass task.demos=PATH.hdf5 (a RoboMimic low-dim file, or "
                         f"one from `secd demos --task {task_cfg.name} --out PATH.hdf5`)")
    from secd_jax.data import episodes

    from envs.robomimic import suite

    path = str(task_cfg.demos)
    keys = tuple(task_cfg.obs_keys or default_obs_keys(task_cfg.name))
    f = episodes.read_robomimic_hdf5(path, keys, max_episodes=1, extras=())
    env_args = suite.parse_env_args(f["metadata"].get("env_args"), where=path)
    want = TASKS[key][0]
    if env_args["env_name"] != want:
        raise ValueError(f"{path}: env_args env_name is {env_args['env_name']!r} but {task_cfg.name} is robosuite's "
                         f"{want!r}")
    demo = f["demos"][0]
    sizes = {k: int(demo["obs"][k].reshape(demo["obs"][k].shape[0], -1).shape[1]) for k in keys}
    horizon = int(env_args.get("env_kwargs", {}).get("horizon", TASKS[key][2]))
    env = dict(task_cfg.env)
    env.update(env_args=json.dumps(env_args, sort_keys=True), obs_sizes=json.dumps(sizes),
               action_size=int(demo["actions"].shape[1]), horizon=horizon)
    return dataclasses.replace(task_cfg, env=tuple(sorted(env.items())), obs_keys=keys)
