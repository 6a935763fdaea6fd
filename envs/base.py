"""Base API shared by every environment: the `State` pytree, the `Env` class, auto-reset and batching.

Semantics every env follows (the closed-loop evaluator and the demo writer rely on them):
- `reset(key) -> State` and `step(State, action[10]) -> State` are pure and jittable; batch them with
  `jax.vmap` (see `batch_reset`) and roll out with `lax.scan` (see `rollout_fn`).
- `State.obs` is the flat float32 policy vector [D]; `env.obs_keys` / `env.obs_sizes` name its
  consecutive slices and `env.split_obs(obs)` returns them as a dict (the HDF5 `obs/<key>` datasets).
- `State.info["success"]` (bool) is latched: once the task is solved it stays True for the episode.
  `State.reward` is 1.0 on every step where `success` holds, else 0.0 (RoboMimic's sparse reward).
- `State.done` = success | time limit (`info["step"] >= config.episode_length`, control steps) | a
  NaN in qpos/qvel (so one exploding world never poisons a batch). `info["truncated"]` marks the time
  limit. `step` keeps simulating after `done` (the evaluator freezes a finished episode's state).
- `State.metrics` is a dict of float32 scalars (per env) for logging.
- Observations and task predicates are computed from qpos/qvel only, so `reset` does not need an
  `mjx.forward` (one physics compile fewer); `State.data`'s derived fields (xpos, contacts, ...) are
  filled in by the first `step`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

ACTION_SIZE = 10  # dpos(3) in [-1, 1] (x action_scale metres), rot6d(6), gripper closure(1) in [0, 1]
IMPLS = ("jax", "warp", "auto")  # physics backends (`envs.physics.resolve_impl`)
WARP_WORLDS = 1024  # worlds the default Warp contact buffer is sized for (`GripperTaskConfig.warp_buffers`)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["data", "obs", "reward", "done", "metrics", "info"],
    meta_fields=[],
)
@dataclasses.dataclass
class State:
    """Environment state (a pytree; every leaf gets a leading batch axis under vmap).

    data: mjx.Data      physics state
    obs: [D] float32    flat observation (see the env module docstring for the fields)
    reward: [] float32  1.0 while the task is solved, else 0.0
    done: [] bool       success | time limit | NaN
    metrics: dict[str, [] float32]
    info: dict          task bookkeeping (step counter, actuator set-points, success, per-cup flags ...)
    """

    data: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict

    def replace(self, **kw) -> "State":
        return dataclasses.replace(self, **kw)


def select_state(pred: jax.Array, on_true: State, on_false: State) -> State:
    """`pred ? on_true : on_false` for every leaf of a State (pred a scalar inside vmap, or [B]).

    MJX physics data merges through `mjx.Data.where`: under MuJoCo Warp some of its fields (the contact
    buffer of all worlds together) are shared by the batch, and a plain tree-wise `where` would give
    them a batch axis that the next step rejects. `Data.where` keeps those shared fields from the data it
    is called on: here `on_true` (the stepped state), so they are the latest step's. For the JAX backend
    and for non-MJX data it is the tree-wise `where`."""
    data_t, data_f = on_true.data, on_false.data
    if hasattr(data_t, "impl") and hasattr(data_t, "where"):  # mjx.Data (not imported here: see module doc)
        data = data_t.where(~pred, data_f)  # Data.where(done, other): other where done, else self
    else:
        data = jax.tree.map(lambda a, b: jnp.where(pred, a, b), data_t, data_f)
    rest = jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true.replace(data=None), on_false.replace(data=None))
    return rest.replace(data=data)


def as_raw_key(key: jax.Array) -> jax.Array:
    """Accept typed (`jax.random.key`) or raw uint32[2] keys; return the raw form stored in State.info."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


class Env:
    """Base class. Subclasses set `name`, `config`, `obs_sizes` (ordered dict name -> size) and implement
    `reset` / `step`. `mj_model` is the C MuJoCo model (rendering, C reference), `mjx_model` its MJX copy."""

    name: str = ""
    config: Any = None
    obs_sizes: dict[str, int] = {}
    action_size: int = ACTION_SIZE

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return tuple(self.obs_sizes)

    @property
    def observation_size(self) -> int:
        """Size D of the flat observation, from `jax.eval_shape` of `reset` (no compile, no FLOPs)."""
        shape = jax.eval_shape(self.reset, jax.ShapeDtypeStruct((2,), jnp.uint32)).obs.shape
        return int(shape[-1])

    def obs_slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for k, n in self.obs_sizes.items():
            out[k] = slice(start, start + n)
            start += n
        return out

    def split_obs(self, obs: Any) -> dict[str, Any]:
        """Flat obs [..., D] -> {key: [..., size]} (works on jax and numpy arrays)."""
        return {k: obs[..., s] for k, s in self.obs_slices().items()}

    def concat_obs(self, obs_dict: dict[str, Any], keys: tuple[str, ...] | None = None) -> Any:
        """Inverse of `split_obs` for the chosen keys (default: all, in `obs_keys` order)."""
        keys = self.obs_keys if keys is None else keys
        xp = jnp if any(isinstance(obs_dict[k], jax.Array) for k in keys) else np
        return xp.concatenate([obs_dict[k] for k in keys], axis=-1)

    def reset(self, key: jax.Array) -> State:  # pragma: no cover - abstract
        raise TypeError(f"{type(self).__name__} must implement reset")

    def step(self, state: State, action: jax.Array) -> State:  # pragma: no cover - abstract
        raise TypeError(f"{type(self).__name__} must implement step")

    def mocap_pos(self, state: State) -> jax.Array:
        """Mocap positions [nmocap, 3] (the coaster in Cup Place); stored with qpos for rendering."""
        return state.data.mocap_pos

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config})"


class GripperTaskConfig:
    """Checks and derived values shared by every floating-gripper task config (a field-less mixin)."""

    def check_gripper_task(self) -> None:
        """episode_length, ctrl_dt / sim_dt (an integer ratio), action_scale, workspace box, home pose."""
        from secd_jax import _validate as V

        V.check_int("episode_length", self.episode_length, min_value=1)
        V.check_float("ctrl_dt", self.ctrl_dt, low=0.0, low_inclusive=False, high=1.0)
        V.check_float("sim_dt", self.sim_dt, low=0.0, low_inclusive=False, high=self.ctrl_dt)
        ratio = self.ctrl_dt / self.sim_dt
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"ctrl_dt must be an integer multiple of sim_dt; got {self.ctrl_dt} / {self.sim_dt}")
        V.check_float("action_scale", self.action_scale, low=0.0, low_inclusive=False, high=0.2)
        for name in ("workspace_lo", "workspace_hi", "gripper_home"):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"{name} must have 3 entries (x, y, z); got {getattr(self, name)!r}")

    def check_backend(self) -> None:
        """impl in IMPLS; naconmax (contacts of all worlds together) and njmax (constraint rows per world),
        the Warp buffer sizes, positive when given (None = `warp_buffers`' defaults)."""
        from secd_jax import _validate as V

        if self.impl not in IMPLS:
            raise ValueError(f"impl must be one of {', '.join(IMPLS)}; got {self.impl!r}")
        for name in ("naconmax", "njmax"):
            if getattr(self, name) is not None:
                V.check_int(name, getattr(self, name), min_value=1)

    def warp_buffers(self, contacts_per_world: int, rows_per_world: int) -> tuple[int, int]:
        """(naconmax, njmax) for MuJoCo Warp: the config's values, or by default room for WARP_WORLDS
        worlds of `contacts_per_world` contacts each and `rows_per_world` constraint rows per world (the
        env's bounds for its scene). A bigger batch needs a bigger naconmax (`physics.buffers_overflowed`
        tells when a step dropped contacts)."""
        naconmax = self.naconmax if self.naconmax is not None else contacts_per_world * WARP_WORLDS
        njmax = self.njmax if self.njmax is not None else rows_per_world
        return naconmax, njmax

    @property
    def n_substeps(self) -> int:
        return int(round(self.ctrl_dt / self.sim_dt))


def nan_guard(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """True where the world has blown up (any NaN/inf in qpos or qvel)."""
    return ~(jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel)))


def batch_reset(env: Env, keys: jax.Array) -> State:
    """keys [B, 2] -> State with batch axis B (jitted: its outputs are committed device arrays, as a
    compiled rollout's outputs are, so feeding either to the rollout hits the same compiled program)."""
    return _jit_batch_reset(env)(keys)


@functools.lru_cache(maxsize=None)
def _jit_batch_reset(env: Env) -> Callable:
    return jax.jit(jax.vmap(env.reset))


def transition_record(env: Env, state: State, action: jax.Array) -> dict:
    """What a rollout keeps per step: the observation the action was chosen from and what followed."""
    return {
        "obs": state.obs,
        "action": action,
        "qpos": state.data.qpos,
        "qvel": state.data.qvel,
        "mocap_pos": env.mocap_pos(state).reshape(-1),
    }


@functools.lru_cache(maxsize=None)
def rollout_fn(env: Env, policy: Callable, n_steps: int) -> Callable:
    """Compiled batched rollout `jit(vmap(scan(policy -> step)))` over `n_steps` control steps.

    policy(state, key, *policy_args) -> action[10], pure; or -> (executed[10], label[10]): the env steps
    with `executed` while the trajectory records `label` as the action (DART-style data, envs.demos).
    Returns run(states[B], keys[B, 2], *args[B]) -> (final states[B], traj) with traj[k] of shape
    [B, n_steps, ...]:
      obs, action, qpos, qvel, mocap_pos  (before the step),
      executed                            (only for a policy returning a pair),
      reward, done, success               (after the step).
    Cached on (env, policy, n_steps) so every caller in a process shares one compiled program;
    call it repeatedly on its own output to roll out longer horizons in chunks.
    """

    def one(state: State, key: jax.Array, *args):
        def body(s, k):
            a = policy(s, k, *args)
            executed, label = a if isinstance(a, tuple) else (a, a)
            rec = transition_record(env, s, label)
            if isinstance(a, tuple):
                rec["executed"] = executed
            s2 = env.step(s, executed)
            rec.update(reward=s2.reward, done=s2.done, success=s2.info["success"])
            return s2, rec

        return jax.lax.scan(body, state, jax.random.split(key, n_steps))

    return jax.jit(jax.vmap(one))


@functools.lru_cache(maxsize=None)
def jit_reset(env: Env) -> Callable:
    """The shared `jax.jit(env.reset)` of an env (one compiled program per process)."""
    return jax.jit(env.reset)


@functools.lru_cache(maxsize=None)
def jit_step(env: Env) -> Callable:
    """The shared `jax.jit(env.step)` of an env (one compiled program per process).

    The action is made a strongly typed float32 array before it reaches the compiled program: jit keys
    its cache on dtype AND weak type, so `jnp.full(10, 0.5)` or a float64 numpy action after a float32
    one would otherwise recompile MJX's step (about 20 s on a 2-core CPU) for the same computation.
    """
    compiled = jax.jit(env.step)

    def step(state: State, action) -> State:
        return compiled(state, _canonical_action(action))

    step.compiled = compiled  # the jitted function itself (its cache can be inspected)
    return step


def _canonical_action(action) -> jax.Array:
    """A strongly typed float32 copy of `action` (lax.convert_element_type drops the weak type)."""
    return jax.lax.convert_element_type(jnp.asarray(action), jnp.float32)
