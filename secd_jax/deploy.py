"""A stateful controller for a robot or a simulator at 20 Hz, kept outside the pure policy.

    ctrl = ChunkedController(policy, params, obs_norm, action_norm, key)
    ctrl.reset()                         # new episode: empty history and queue
    action = ctrl.act(obs)               # one command per control tick, in the robot's units
                                         # (the first obs of an episode fills the whole history)

It keeps the n_obs_steps observation history, calls the policy when its queue of actions is empty
(ONE network evaluation per chunk), and executes `n_execute` (8) of the `horizon` (16) commands,
starting at plan index n_obs_steps - 1 (the chunk's step aligned with the newest observation, as in
Diffusion Policy). `last_clock` holds the predicted clock phi `[H]` of the current chunk for
inspection (None for families without a clock). The closed-loop evaluator (`secd_jax.evaluate`) does the same inside one compiled scan.
Commands come in the policy's action representation: with `task.action_repr='setpoint'` (the default)
the position part is the absolute TCP set-point to command; for the simulated envs, turn it into their
increment with `envs.gripper.delta_action(state.info["setpoint"], action, env.config.action_scale)`, as
the evaluator does.
"""

from __future__ import annotations

import collections
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax import flat
from secd_jax._validate import check_finite, check_int
from secd_jax.evaluate import policy_planner  # the evaluator's planner: one home for obs -> chunk
from secd_jax.policies.base import Policy


class ChunkedController:
    def __init__(
        self,
        policy: Policy,
        params: Any,
        obs_norm: Any,
        action_norm: Any,
        key: jax.Array,
        *,
        n_execute: int = 8,
        start_index: int | None = None,
    ):
        self.policy = policy
        self.obs_norm = obs_norm
        self.action_norm = action_norm
        self.n_execute = check_int("n_execute", n_execute, min_value=1, max_value=policy.horizon)
        self.start_index = policy.n_obs_steps - 1 if start_index is None else check_int("start_index", start_index, min_value=0)
        if self.start_index + self.n_execute > policy.horizon:
            raise ValueError(
                f"start_index + n_execute must be <= horizon {policy.horizon}; got {self.start_index} + {self.n_execute}"
            )
        self._key = key
        self._history: collections.deque = collections.deque(maxlen=policy.n_obs_steps)
        self._queue: collections.deque = collections.deque()
        self.last_clock: np.ndarray | None = None
        self.last_chunk: np.ndarray | None = None
        self.num_policy_calls = 0

        planner = policy_planner(policy, obs_norm, action_norm)
        # The batch-1 fast path (benchmarks/results/policy_flat_gpu_h100.json): the weights travel as one
        # buffer per dtype, unflattened inside the program, so a call passes a few arguments instead of
        # every parameter leaf (the host's share of a call on an H100: 0.085 ms against 0.22). A call
        # waited for, as here, is bound by its round trip more than by that share; what it saves here
        # for certain is the second dispatch: the key is split inside the same program.
        self._layout = flat.layout_of(params)
        self.params = params  # the property below flattens it

        def plan(flat_params, history, key):
            key, sub = jax.random.split(key)
            chunk, phi = planner(self._layout.unflatten(flat_params), history, None, sub)
            return chunk, phi, key

        self._plan = jax.jit(plan)

    @property
    def params(self) -> Any:
        """The policy's parameters (a tree); assigning new ones of the same structure takes effect at
        the next chunk."""
        return self._layout.unflatten(self._flat_params)

    @params.setter
    def params(self, params: Any) -> None:
        self._flat_params = self._layout.flatten(params)  # a tree of another structure or shape raises

    def reset(self) -> None:
        """Start an episode: history and action queue are emptied (the next obs is repeated)."""
        self._history.clear()
        self._queue.clear()

    def _check(self, obs):
        obs = np.asarray(obs, np.float32)
        dim = self.policy.obs_spec[0][1][0]
        if obs.shape != (dim,):
            raise ValueError(f"obs must have shape [{dim}]; got {list(obs.shape)}")
        check_finite("obs", obs)
        return obs

    def act(self, obs: Any) -> np.ndarray:
        """Push the newest observation and return the next command `[Da]` (unnormalised)."""
        obs = self._check(obs)
        if not self._history:  # first frame of an episode: repeat it over the whole history
            self._history.extend([obs] * self.policy.n_obs_steps)
        else:
            self._history.append(obs)
        if not self._queue:
            chunk, phi, self._key = self._plan(self._flat_params, jnp.asarray(np.stack(self._history)), self._key)
            self.last_chunk = np.asarray(chunk)
            self.last_clock = None if phi is None else np.asarray(phi)  # families without a clock: None
            self.num_policy_calls += 1
            self._queue.extend(self.last_chunk[self.start_index : self.start_index + self.n_execute])
        return self._queue.popleft()
