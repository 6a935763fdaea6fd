"""One closed-loop evaluator: policy and environment in one `jit(vmap(scan))`.

Per episode (all episodes batched with vmap, one compiled program):
    state = env.reset(key); the observation history is the first frame repeated
    repeat ceil(T / n_execute) times:                    # outer scan: exactly ONE planner call
        chunk, phi = planner(params, history, state, key)
        execute chunk[start + d : start + d + n_execute]  # inner scan: n_execute env steps
An episode ends on success or at the time limit T (its state is frozen from then on). `start` is the
plan index of the newest observation (n_obs_steps - 1, Diffusion Policy's convention).

Inference delay d (control steps, optional): the chunk executed from step t was computed from the
observation history that ended at step t - d, so its first d commands are already in the past and are
skipped. This models a policy whose computation takes d control periods; it needs
start + d + n_execute <= H.

A planner is `planner(params, history [n_obs, Do] raw obs, env_state, key) -> (chunk [H, Da] raw
actions, phi [H] or None)`: phi is the predicted execution clock of methods that have one (SECD C/D),
None for every other family. `policy_planner` wraps a trained policy with its normalisers.
`expert_planner` wraps a closed-loop scripted expert: it has a `step_fn(state, key) -> action` that the
rollout calls at EVERY control step instead of reading a chunk, so the expert runs through the same
evaluator (same episodes, lengths, termination and n_execute cadence) as the policies it is compared
with. A planner may also carry `to_env_action(state, action) -> env action`, applied to every executed
command (a policy that plans absolute set-points, `TaskConfig.action_repr='setpoint'`, is turned back
into the env's increments from the set-point each command is applied to).

Besides success, every rollout records per episode the element-wise min and max of the raw
observations it saw (`obs_min` / `obs_max` [E, Do]), so callers can compare the closed-loop range of
each normalised input with the training range (`stats.obs_range_report`). The host-side
statistics of a rollout's results (success with Wilson intervals, reports) live in `secd_jax.stats`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp

from envs.base import select_state
from secd_jax import _validate as V
from secd_jax import latency, normalizer
from secd_jax.policies.base import Policy

EPISODE_INFO_KEYS = ("active", "delivered", "failed", "is_pair")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """num_episodes: parallel episodes; n_execute: commands executed per chunk (8);
    inference_delay: d control steps (0); episode_length: None = the env's; seed: episode seeds are
    fold_in(PRNGKey(seed), i), so episode i is the same in every evaluation (fixed test seeds).
    latency_ms: None = use inference_delay as given; else the delay is ceil(latency_ms / the env's
    control period) steps (`latency.resolve`). latency_model: None, or a device name of
    `latency.MODELS` ('paper_robot', 'h100_batch1'): the delay from the policy's own latency there.
    At most one of the three is set (inference_delay counts as set when it is not 0).
    workers: CPU worker processes of an env simulated on the host (RoboMimic over robosuite,
    `envs.robomimic.runner`); None = every core. MJX envs ignore it."""

    num_episodes: int = 100
    n_execute: int = 8
    inference_delay: int = 0
    episode_length: int | None = None
    seed: int = 100_000
    latency_ms: float | None = None
    latency_model: str | None = None
    workers: int | None = None

    def __post_init__(self):
        V.check_int("EvalConfig.num_episodes", self.num_episodes, min_value=1)
        V.check_int("EvalConfig.n_execute", self.n_execute, min_value=1)
        V.check_int("EvalConfig.inference_delay", self.inference_delay, min_value=0)
        if self.episode_length is not None:
            V.check_int("EvalConfig.episode_length", self.episode_length, min_value=1)
        V.check_int("EvalConfig.seed", self.seed, min_value=0)
        if self.workers is not None:
            V.check_int("EvalConfig.workers", self.workers, min_value=1)
        if self.latency_ms is not None:
            object.__setattr__(self, "latency_ms", latency.check_latency_ms("EvalConfig.latency_ms", self.latency_ms))
        if self.latency_model is not None and self.latency_model not in latency.MODELS:
            raise ValueError(f"EvalConfig.latency_model: unknown latency model {self.latency_model!r}; models: "
                             f"{', '.join(latency.MODELS)}")
        given = [n for n, v in (("inference_delay", self.inference_delay or None), ("latency_ms", self.latency_ms),
                                ("latency_model", self.latency_model)) if v is not None]
        if len(given) > 1:
            raise ValueError(f"EvalConfig: {' and '.join('eval.' + n for n in given)} both set the inference delay; "
                             "set one")


Planner = Callable[[Any, jax.Array, Any, jax.Array], tuple[jax.Array, jax.Array]]


def policy_planner(policy: Policy, obs_norm: Mapping, action_norm: Mapping) -> Planner:
    """A trained policy as a planner: normalise the history, ONE sample, unnormalise the chunk."""

    def plan(params, history, _state, key):
        obs = normalizer.normalize(obs_norm, history)[None]
        if policy.has_clock:
            actions, phi = policy.sample_fn(params, obs, key, return_clock=True)
            phi = phi[0]
        else:  # families without an execution clock return actions only
            actions, phi = policy.sample_fn(params, obs, key), None
        return normalizer.unnormalize(action_norm, actions[0]), phi

    plan.horizon = policy.horizon
    plan.n_obs_steps = policy.n_obs_steps
    plan.method, plan.nfe = latency.method_name(policy.name), policy.nfe  # for eval.latency_model
    return plan


def expert_planner(expert: Callable[[Any, jax.Array], jax.Array], n_obs_steps: int = 2) -> Planner:
    """A closed-loop scripted expert `expert(state, key) -> action [Da]` as a planner.

    The rollout calls `plan.step_fn` at every control step (the expert re-plans from the true state each
    step, as it did when the demonstrations were recorded), so any `n_execute` works; the chunk call
    itself is never made.
    """

    def plan(_params, _history, _state, _key):
        raise TypeError("expert_planner is stepped through step_fn by make_rollout")

    plan.horizon = None  # no chunk: any n_execute / inference_delay
    plan.n_obs_steps = n_obs_steps
    plan.step_fn = expert
    return plan


def host_simulated(env) -> bool:
    """True for an env simulated on the host that brings its own `make_rollout` (RoboMimic over
    robosuite), False for an MJX env: the switch every caller of the evaluator reads."""
    return getattr(env, "make_rollout", None) is not None


def make_rollout(
    env, planner: Planner, cfg: EvalConfig, *, record_qpos: bool = False, info_keys: tuple[str, ...] = EPISODE_INFO_KEYS,
    record_frames: tuple[int, int, str] | None = None, label_fn: Callable | None = None,
) -> Callable:
    """rollout(params, keys [E, 2]) -> per-episode results (jitted, vmapped over episodes).

    Results: success [E] bool, length [E] int32 (control steps until done), policy_calls [E] int32,
    obs_min / obs_max [E, Do] (raw finite observations seen while the episode was live), diverged [E]
    bool (the episode ended on a non-finite observation: the simulation blew up), phi [E, n_chunks, H]
    (planners with a clock only), and the env's final `info` entries named in info_keys that it has
    (conveyor: active / delivered / failed [E, N], is_pair [E]); with record_qpos, states [E, T, S]
    (qpos, qvel, mocap_pos after each step: what `envs.render.render_states` replays).
    label_fn(state) -> env action [Da] (MJX rollouts only; e.g. the scripted expert at noise 0): adds
    actions [E, T, Da], the env actions the policy executed, and labels [E, T, Da], label_fn's action in
    the same state before each step, so a diagnostic can say where a policy departs from the expert in
    the states the POLICY visits (`secd_jax.diagnose.expert_agreement`).
    The returned function's `.delay` is `latency.resolve`'s record: the inference delay in control steps
    it runs with and, when eval.latency_ms / eval.latency_model set it, the latency it came from (a
    latency model reads the planner's `method` and `nfe`, which `policy_planner` sets).

    An env that carries its own `make_rollout` is simulated on the host, not in MJX (`host_simulated`;
    RoboMimic tasks: `envs.robomimic.runner`, robosuite in CPU worker processes, the policy batched on
    the device): the call goes there, with the same episodes, results and `.delay`. Such an env renders
    while it steps: record_frames (width, height, camera) adds frames, per episode [T, H, W, 3] uint8
    (its model changes every episode, so it records no replayable states). An MJX rollout records
    states (record_qpos) that `envs.render.render_states` replays afterwards, and refuses record_frames.
    """
    if host_simulated(env):
        if label_fn is not None:
            raise ValueError(f"{getattr(env, 'name', env)} is simulated on the host: label_fn needs an MJX rollout")
        kwargs = {} if record_frames is None else {"record_frames": tuple(record_frames)}
        return env.make_rollout(planner, cfg, record_qpos=record_qpos, info_keys=info_keys, **kwargs)
    if record_frames is not None:
        raise ValueError(f"{getattr(env, 'name', env)}: an MJX rollout does not render; record its states "
                         "(record_qpos=True) and replay them with envs.render.render_states")
    horizon, n_obs = planner.horizon, planner.n_obs_steps
    step_fn = getattr(planner, "step_fn", None)
    to_env_action = getattr(planner, "to_env_action", None)  # (state, action) -> the env's action
    start = n_obs - 1 if step_fn is None else 0
    # eval.latency_ms / eval.latency_model -> control steps at the env's control rate (or the delay as given)
    resolved = latency.resolve(cfg, env, getattr(planner, "method", None), getattr(planner, "nfe", None))
    n_exec, delay = cfg.n_execute, resolved["inference_delay"]
    if step_fn is None and start + delay + n_exec > horizon:
        raise ValueError(
            f"plan index {start} + {latency.describe(resolved)} + n_execute {n_exec} must be <= the chunk horizon {horizon}"
        )
    length = cfg.episode_length or env.config.episode_length
    n_chunks = math.ceil(length / n_exec)
    n_hist = n_obs + delay

    def episode(params, key):
        k_reset, k_run = jax.random.split(key)
        state = env.reset(k_reset)
        hist = jnp.broadcast_to(state.obs, (n_hist,) + state.obs.shape)
        steps = jnp.zeros((), jnp.int32)

        def chunk_body(carry, k):
            state, hist, steps, calls, lo, hi = carry
            live = ~state.done & (steps < length)
            if step_fn is None:
                chunk, phi = planner(params, hist[:n_obs], state, k)
                actions = jax.lax.dynamic_slice_in_dim(chunk, start + delay, n_exec, axis=0)
            else:  # a closed-loop expert: one action per step from the current state
                actions, phi = jax.random.split(k, n_exec), None

            def step_body(c, action):
                state, hist, steps, lo, hi = c
                if step_fn is not None:
                    action = step_fn(state, action)
                if to_env_action is not None:
                    action = to_env_action(state, action)
                active = ~state.done & (steps < length)
                label = None if label_fn is None else (action, label_fn(state))  # before the step, same state
                nxt = env.step(state, action)
                state = select_state(active, nxt, state)  # Warp's batch-shared buffers stay shared
                hist = jnp.where(active, jnp.concatenate([hist[1:], nxt.obs[None]], 0), hist)
                # Finite values only: a world that blew up (the env ends the episode) would make the
                # range NaN for every dimension; `diverged` counts those episodes instead.
                seen = active & jnp.isfinite(nxt.obs)
                lo = jnp.where(seen, jnp.minimum(lo, nxt.obs), lo)
                hi = jnp.where(seen, jnp.maximum(hi, nxt.obs), hi)
                out = None
                if record_qpos:  # the renderer's state layout: qpos, qvel, mocap_pos
                    out = jnp.concatenate([state.data.qpos, state.data.qvel, env.mocap_pos(state).reshape(-1)])
                return (state, hist, steps + active.astype(jnp.int32), lo, hi), (out, label)

            (state, hist, steps, lo, hi), (qpos, label) = jax.lax.scan(step_body, (state, hist, steps, lo, hi), actions)
            return (state, hist, steps, calls + live.astype(jnp.int32), lo, hi), (phi, qpos, label)

        carry = (state, hist, steps, jnp.zeros((), jnp.int32), state.obs, state.obs)
        (state, _, steps, calls, lo, hi), (phi, qpos, label) = jax.lax.scan(chunk_body, carry,
                                                                            jax.random.split(k_run, n_chunks))
        out = {"success": state.info["success"], "length": steps, "policy_calls": calls, "obs_min": lo, "obs_max": hi,
               "diverged": ~jnp.all(jnp.isfinite(state.obs))}
        if phi is not None:
            out["phi"] = phi
        out.update({k: state.info[k] for k in info_keys if k in state.info})
        if record_qpos:
            out["states"] = qpos.reshape((n_chunks * n_exec,) + qpos.shape[2:])[:length]
        if label is not None:  # [n_chunks, n_exec, Da] -> [T, Da]; rows after the episode ended are not steps
            for name, value in zip(("actions", "labels"), label):
                out[name] = value.reshape((n_chunks * n_exec,) + value.shape[2:])[:length]
        return out

    return _with_delay(jax.jit(jax.vmap(episode, in_axes=(None, 0))), resolved)


def _with_delay(fn: Callable, resolved: dict) -> Callable:
    """fn with `.delay` = `latency.resolve`'s record of the delay it runs with (what summaries report)."""

    def rollout(*args):
        return fn(*args)

    rollout.delay = resolved
    return rollout


def over_seeds(rollout: Callable) -> Callable:
    """One compiled program for every trained seed: rollout(params, keys [E, 2]) ->
    seeds_rollout(params with a leading seed axis [S, ...], keys [E, 2]) -> results with [S, E, ...].

    Every seed plays the same episodes (the keys are shared, as in a per-seed loop over `episode_keys`),
    so seed s's slice is what `rollout(params[s], keys)` returns, while the S policies share one
    compilation and one device program instead of S sequential launches. Batched floating point may
    round differently (MJX physics under the extra vmap): the recorded observation extremes can differ
    in the last bits, while successes, lengths and policy calls are the same (tests/test_grid.py). The
    program holds S times the per-episode state of one evaluation. A host-simulated rollout (see
    make_rollout) brings its own `over_seeds`, which runs every seed's episodes through its workers.
    """
    host = getattr(rollout, "over_seeds", None)
    if host is not None:
        return _with_delay(host, getattr(rollout, "delay", None))
    return _with_delay(jax.jit(jax.vmap(rollout, in_axes=(0, None))), getattr(rollout, "delay", None))


def episode_keys(cfg: EvalConfig, count: int | None = None) -> jax.Array:
    base = jax.random.PRNGKey(cfg.seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(count or cfg.num_episodes))
