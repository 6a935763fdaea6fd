"""robosuite, for the RoboMimic tasks: the ONE place that imports it, the two MuJoCo 3.17 mends, and the
robosuite env built from a dataset's `env_args` as RoboMimic builds it.

    robosuite = suite.import_robosuite()          # robosuite 1.5.2, mended for the pinned MuJoCo
    env = suite.make_env(env_args)                # env_args: the dataset's (JSON-parsed) attribute
    obs = suite.flat_obs(env, raw_obs, obs_keys)  # [Do] the policy's fields, in its order

Only this module and the worker processes of `envs.robomimic.runner` (which call `make_env`) ever
import robosuite; the core package never does.

MuJoCo 3.17 mends (robosuite 1.5.2 was released against MuJoCo 3.3; both mends are monkeypatches
applied by `import_robosuite`, robosuite's files are not touched):
- `robosuite.utils.binding_utils.MjModel.get_joint_qpos_addr` / `get_joint_qvel_addr` check
  `jnt_type[i] in (mjJNT_HINGE, mjJNT_SLIDE)`; `jnt_type[i]` is a numpy int32 and under 3.17 the enum's
  `__eq__` is no longer reached from the tuple's `in` (`np.int32(3) in (HINGE, SLIDE)` is False while
  `np.int32(3) == HINGE` is True), so every robot load fails its assertion. The mended methods compare
  `int(jnt_type[i])`.
- `robosuite.controllers.parts.controller.Controller.update` calls `mujoco.mj_fullM(m, dst, d.qM)`;
  3.17's signature is `mj_fullM(m, d, dst)` and `MjData.qM` is gone. The mended `update` is the same
  method with that one call changed.

Old controller configs (the RoboMimic PH datasets were recorded with robosuite 1.2, whose
`controller_configs` is ONE part-controller dict such as {"type": "OSC_POSE", "kp": 150, "damping": 1,
"damping_limits": [0, 10], "control_delta": true, "output_max": [0.05]*3 + [0.5]*3, ...}); robosuite
1.5 wants a composite controller. `composite_controller_config` maps it the way robosuite 1.5's own
`refactor_composite_controller_config` does (a "BASIC" composite, the old dict as the arm's part
controller, a "GRIP" gripper), plus three renames robosuite 1.5 does not make:
  damping -> damping_ratio, damping_limits -> damping_ratio_limits (1.5 ignores the old names and
  uses its defaults, which equal the PH values, so this keeps a changed value from being dropped), and
  control_delta -> input_type ("delta" / "absolute": 1.5 ignores control_delta, so an absolute-action
  dataset would otherwise be driven as deltas);
and it sets input_ref_frame = "world": robosuite <= 1.4 interpreted OSC deltas in the world frame, 1.5
defaults to the robot base frame. The two agree for Lift, Can and Square (the Panda's base is not
rotated) but not for Transport, whose two arms face each other. A composite config (a dataset
recorded with robosuite >= 1.5) passes unchanged.
"""

from __future__ import annotations

import copy
import inspect
import json
from typing import Any, Mapping, Sequence

import numpy as np

ROBOSUITE_VERSION = "1.5.2"
INSTALL_HINT = ("pip install -e '.[robomimic]' && pip install --no-deps robosuite==1.5.2 (robosuite 1.5.2 pins "
                "mink==0.0.5, which pins numpy<2 while jax 0.10 needs numpy>=2; robosuite runs these tasks "
                "without mink, so it is installed without its dependencies and the extra supplies the rest)")

# RoboMimic's low-dim observation key 'object' is robosuite's 'object-state' (RoboMimic's EnvRobosuite
# renames it the same way); every other key has the same name in both.
OBS_ALIASES = {"object": "object-state"}

# The keyword arguments the runner always sets, whatever the dataset says: no rendering (state-based
# tasks), object observations on, no episode end at robosuite's horizon (the evaluator ends episodes on
# success or at its own horizon), and robosuite's hard reset (the model is rebuilt at every reset, so
# the randomly sized objects, e.g. Lift's cube, are drawn from the episode's seed as its placement is:
# episode e is the same in every worker, and the sizes vary over episodes as in RoboMimic's evaluation).
FORCED_KWARGS = {"has_renderer": False, "has_offscreen_renderer": False, "use_camera_obs": False,
                 "use_object_obs": True, "ignore_done": True, "hard_reset": True, "reward_shaping": False}
# Keys of env_kwargs the runner manages itself and never passes to robosuite.
RUNNER_KWARGS = ("horizon",)

_ORIGINAL: dict[str, Any] = {}
_robosuite = None


# ------------------------------------------------------------------------------------------ mends
def _joint_addr(model, name: str, addresses, free_dim: int, ball_dim: int):
    """The mended body of get_joint_qpos_addr / get_joint_qvel_addr (robosuite returns the address of a
    1-D joint, or (start, end) for a free or ball joint)."""
    import mujoco

    joint_id = model.joint_name2id(name)
    joint_type = int(model.jnt_type[joint_id])  # numpy int -> int: the enum comparison of 3.17 needs it
    addr = addresses[joint_id]
    dims = {int(mujoco.mjtJoint.mjJNT_FREE): free_dim, int(mujoco.mjtJoint.mjJNT_BALL): ball_dim,
            int(mujoco.mjtJoint.mjJNT_HINGE): 1, int(mujoco.mjtJoint.mjJNT_SLIDE): 1}
    if joint_type not in dims:
        raise ValueError(f"joint {name!r} has unknown MuJoCo joint type {joint_type}")
    ndim = dims[joint_type]
    return addr if ndim == 1 else (addr, addr + ndim)


def _get_joint_qpos_addr(self, name):
    return _joint_addr(self, name, self.jnt_qposadr, 7, 4)


def _get_joint_qvel_addr(self, name):
    return _joint_addr(self, name, self.jnt_dofadr, 6, 3)


def _controller_update(self, force=False):
    """robosuite 1.5.2's Controller.update with the mass matrix from MuJoCo 3.17's mj_fullM(m, d, dst)."""
    import mujoco

    if self.new_update or force:
        if not (self.lite_physics and not force):
            self.sim.forward()
        if self.ref_name is not None:
            self.update_reference_data()
        self.joint_pos = np.array(self.sim.data.qpos[self.qpos_index])
        self.joint_vel = np.array(self.sim.data.qvel[self.qvel_index])
        nv = self.sim.model.nv
        mass_matrix = np.ndarray(shape=(nv, nv), dtype=np.float64, order="C")
        mujoco.mj_fullM(self.sim.model._model, self.sim.data._data, mass_matrix)
        self.mass_matrix = mass_matrix[self.qvel_index, :][:, self.qvel_index]
        self.new_update = False


def apply_mends() -> None:
    """Patch robosuite's two MuJoCo-3.17 breakages in place (idempotent; originals kept in _ORIGINAL)."""
    from robosuite.controllers.parts import controller
    from robosuite.utils import binding_utils

    if _ORIGINAL:
        return
    _ORIGINAL["get_joint_qpos_addr"] = binding_utils.MjModel.get_joint_qpos_addr
    _ORIGINAL["get_joint_qvel_addr"] = binding_utils.MjModel.get_joint_qvel_addr
    _ORIGINAL["Controller.update"] = controller.Controller.update
    binding_utils.MjModel.get_joint_qpos_addr = _get_joint_qpos_addr
    binding_utils.MjModel.get_joint_qvel_addr = _get_joint_qvel_addr
    controller.Controller.update = _controller_update


def import_robosuite():
    """robosuite 1.5.2 with the mends applied; ImportError naming the install command without it."""
    global _robosuite
    if _robosuite is not None:
        return _robosuite
    try:
        import robosuite
    except ImportError as err:
        raise ImportError(f"RoboMimic tasks need robosuite {ROBOSUITE_VERSION} ({err}): {INSTALL_HINT}") from None
    if robosuite.__version__ != ROBOSUITE_VERSION:
        raise ImportError(f"RoboMimic tasks are mended and tested for robosuite {ROBOSUITE_VERSION}; found "
                          f"{robosuite.__version__}: {INSTALL_HINT}")
    import logging

    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)  # its per-env INFO/WARNING lines
    apply_mends()
    _robosuite = robosuite
    return robosuite


# ---------------------------------------------------------------------------------- controllers
def is_part_controller_config(cfg: Mapping) -> bool:
    """True for a robosuite <= 1.4 controller config: one part controller (has 'type', no 'body_parts')."""
    return isinstance(cfg, Mapping) and "body_parts" not in cfg and "type" in cfg and cfg["type"] not in (
        "BASIC", "HYBRID_MOBILE_BASE", "WHOLE_BODY_IK", "WHOLE_BODY_MINK_IK")


def part_controller_config(old: Mapping) -> dict:
    """An old part-controller dict in robosuite 1.5's names (see the module docstring)."""
    new = copy.deepcopy(dict(old))
    for before, after in (("damping", "damping_ratio"), ("damping_limits", "damping_ratio_limits")):
        if before in new:
            new.setdefault(after, new.pop(before))
    if "control_delta" in new:
        new.setdefault("input_type", "delta" if new.pop("control_delta") else "absolute")
    new.setdefault("input_ref_frame", "world")
    return new


def composite_controller_config(cfg: Mapping | None, arms: Sequence[str] = ("right",)) -> dict | None:
    """robosuite 1.5 composite controller config of a dataset's `controller_configs` (None: robosuite's
    default for the robot). An old part config becomes {"type": "BASIC", "body_parts": {arm: part +
    {"gripper": {"type": "GRIP"}}}}; a composite one is returned unchanged (a copy)."""
    if cfg is None:
        return None
    if not isinstance(cfg, Mapping):
        raise ValueError(f"env_args controller_configs must be a dict; got {type(cfg).__name__}")
    if not is_part_controller_config(cfg):
        return copy.deepcopy(dict(cfg))
    part = part_controller_config(cfg)
    part.setdefault("gripper", {"type": "GRIP"})
    return {"type": "BASIC", "body_parts": {arm: copy.deepcopy(part) for arm in arms}}


# ------------------------------------------------------------------------------------- env build
def parse_env_args(env_args: Any, where: str = "the dataset") -> dict:
    """The dataset's env_args attribute (a JSON string or a dict) -> dict, with a clear error when it is
    missing or unusable. A RoboMimic file without it cannot say which env, robots or controller it was
    recorded with, so no env can be built for it."""
    if isinstance(env_args, (bytes, str)):
        try:
            env_args = json.loads(env_args)
        except json.JSONDecodeError as err:
            raise ValueError(f"{where}: env_args is not valid JSON ({err})") from None
    if not env_args:
        raise ValueError(f"{where} has no env_args (the data group's 'env_args' attribute RoboMimic writes): the "
                         "env name, robots and controller it was recorded with are unknown, so no RoboMimic env "
                         "can be built; use a dataset converted by RoboMimic or written by `secd demos`")
    if not isinstance(env_args, Mapping):
        raise ValueError(f"{where}: env_args must be a JSON object; got {type(env_args).__name__}")
    if not env_args.get("env_name"):
        raise ValueError(f"{where}: env_args has no 'env_name'; it holds {sorted(env_args)}")
    kwargs = env_args.get("env_kwargs", {})
    if not isinstance(kwargs, Mapping):
        raise ValueError(f"{where}: env_args['env_kwargs'] must be a JSON object; got {type(kwargs).__name__}")
    return json.loads(json.dumps(env_args))  # a plain copy: lists, not tuples (robosuite checks for lists)


def registered_env_names() -> tuple[str, ...]:
    from robosuite.environments.base import REGISTERED_ENVS

    return tuple(sorted(REGISTERED_ENVS))


def env_constructor_kwargs(env_args: Mapping) -> tuple[str, dict]:
    """(env name, keyword arguments for robosuite.make) of parsed env_args: the dataset's env_kwargs with
    FORCED_KWARGS set, RUNNER_KWARGS removed, and the controller config mapped to robosuite 1.5 (one
    per robot: every robot of an old file ran the same part controller)."""
    import_robosuite()
    from robosuite.environments.base import REGISTERED_ENVS

    name = env_args["env_name"]
    if name not in REGISTERED_ENVS:
        raise ValueError(f"env_args env_name {name!r} is not a robosuite {ROBOSUITE_VERSION} env; registered: "
                         f"{', '.join(registered_env_names())}")
    kwargs = {k: v for k, v in copy.deepcopy(dict(env_args.get("env_kwargs", {}))).items() if k not in RUNNER_KWARGS}
    kwargs.update(FORCED_KWARGS)
    robots = kwargs.get("robots", "Panda")
    robots = [robots] if isinstance(robots, str) else list(robots)
    kwargs["robots"] = robots
    if "controller_configs" in kwargs:
        from robosuite.robots import REGISTERED_ROBOTS

        ccfg = kwargs["controller_configs"]
        per_robot = ccfg if isinstance(ccfg, list) else [ccfg] * len(robots)
        kwargs["controller_configs"] = [composite_controller_config(c, REGISTERED_ROBOTS[r].arms if r in REGISTERED_ROBOTS
                                                                    else ("right",)) for c, r in zip(per_robot, robots)]
        if len(robots) == 1:
            kwargs["controller_configs"] = kwargs["controller_configs"][0]
    accepted = inspect.signature(REGISTERED_ENVS[name].__init__).parameters
    if not any(p.kind == p.VAR_KEYWORD for p in accepted.values()):
        unknown = sorted(set(kwargs) - set(accepted))
        if unknown:
            raise ValueError(f"env_args env_kwargs {unknown} are not arguments of robosuite {ROBOSUITE_VERSION}'s "
                             f"{name}")
    return name, kwargs


def make_env(env_args: Mapping, seed: int | None = None):
    """The robosuite env of parsed `env_args` (see env_constructor_kwargs)."""
    robosuite = import_robosuite()
    name, kwargs = env_constructor_kwargs(env_args)
    return robosuite.make(name, seed=seed, **kwargs)


def reset(env, seed: int) -> dict:
    """Reset to the start state of episode seed `seed`: the env's generator (object placement, robot
    initialisation noise) is reseeded in place, since robosuite's samplers hold a reference to it."""
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
    return env.reset()


def flat_state(env) -> np.ndarray:
    """[S] MuJoCo's flat state (time, qpos, qvel): what RoboMimic stores as `states`."""
    return np.asarray(env.sim.get_state().flatten(), np.float64)


def restore_state(env, state: np.ndarray) -> dict:
    """Set the sim to a flat `state` (RoboMimic's reset_to) and return the observation there, leaving the
    env as a reset at that state would: a replay from a demo's first state then steps like the recording.

    Two things beyond the MuJoCo state: the controllers are rebuilt at the restored joints, as
    robosuite's Robot.reset builds them (otherwise their goal and reference poses are those of the last
    reset, and the first delta action moves the arm centimetres off the recording); and the observables'
    clocks and cache are cleared before the forced update (each forced update advances their sampling
    clock by one physics step, so a second one after the reset's samples every later observation one
    substep off, and the cache holds values of the previous model)."""
    env.sim.set_state_from_flattened(np.asarray(state, np.float64))
    env.sim.forward()
    for robot in env.robots:
        robot._load_controller()
        robot.composite_controller.update_state()
        robot.composite_controller.reset()
    env._obs_cache = {}
    for observable in env._observables.values():
        observable.reset()
    return env._get_observations(force_update=True)


def obs_sizes(raw_obs: Mapping[str, Any], obs_keys: Sequence[str], where: str) -> dict[str, int]:
    """{key: size} of the policy's keys in a robosuite observation; a missing key is an error naming
    the keys the env has (with RoboMimic's name for 'object-state')."""
    have = {k: v for k, v in raw_obs.items() if np.ndim(v) <= 1}
    names = sorted({next((a for a, b in OBS_ALIASES.items() if b == k), k) for k in have})
    missing = [k for k in obs_keys if OBS_ALIASES.get(k, k) not in have]
    if missing:
        raise ValueError(f"{where} does not observe {missing}; its low-dim observation keys: {names}")
    return {k: int(np.size(have[OBS_ALIASES.get(k, k)])) for k in obs_keys}


def flat_obs(raw_obs: Mapping[str, Any], obs_keys: Sequence[str]) -> np.ndarray:
    """[Do] float32: the policy's observation keys of a robosuite observation, concatenated in order."""
    return np.concatenate([np.asarray(raw_obs[OBS_ALIASES.get(k, k)], np.float32).reshape(-1) for k in obs_keys])


def dataset_obs(raw_obs: Mapping[str, Any], obs_keys: Sequence[str]) -> dict[str, np.ndarray]:
    """{RoboMimic key: [size]} of a robosuite observation (what a dataset's obs/<key> stores per step)."""
    return {k: np.asarray(raw_obs[OBS_ALIASES.get(k, k)], np.float32).reshape(-1) for k in obs_keys}
