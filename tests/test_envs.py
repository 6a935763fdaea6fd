"""Every registered env: jit reset/step, documented observation size, no NaN under random actions,
determinism, config validation. Compiled programs are shared through envs' caches (jit_reset, jit_step,
rollout_fn), so the physics is compiled once per env for this whole test session."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from conftest import BACKENDS, backend_env
from envs.experts import make_expert

pytestmark = [pytest.mark.mjx, pytest.mark.slow]

BATCH = 32  # one batch size for every batched rollout in the suite (one compiled program per env)
CHUNK = 40  # control steps per compiled rollout call
DOCUMENTED_OBS = {"conveyor_cup": 28, "cup_place": 22}


def rollout(env, keys_seed: int, n_steps: int, random_prob: float, noise: float = 1.0, expert=None):
    """Shared batched rollout of BATCH envs (reset + n_steps) -> (final states, traj [B, n_steps, ...]);
    expert: the policy (default `make_expert(env)`)."""
    run = envs.rollout_fn(env, expert or make_expert(env), CHUNK)
    root = jax.random.PRNGKey(keys_seed)
    states = envs.batch_reset(env, jax.random.split(root, BATCH))
    args = (jnp.full(BATCH, noise, jnp.float32), jnp.full(BATCH, random_prob, jnp.float32))
    parts = []
    for c in range(-(-n_steps // CHUNK)):
        states, tr = run(states, jax.random.split(jax.random.fold_in(root, c + 1), BATCH), *args)
        parts.append(jax.device_get(tr))
    traj = {k: np.concatenate([p[k] for p in parts], 1) for k in parts[0]}
    return states, traj


@pytest.mark.parametrize("impl", BACKENDS)
@pytest.mark.parametrize("name", envs.registered())
def test_api_jit_reset_step_obs_and_determinism(name, impl):
    env = backend_env(name, impl)
    assert backend_env(name, impl) is env  # shared instance -> shared compiled functions
    assert env.impl == impl and env.mjx_model.impl.value == impl
    if impl == "jax":
        assert envs.make(name) is env  # the default backend
    reset, step = envs.jit_reset(env), envs.jit_step(env)
    s0 = reset(jax.random.PRNGKey(3))
    assert s0.obs.shape == (DOCUMENTED_OBS[name],) == (env.observation_size,)
    assert s0.obs.dtype == jnp.float32
    assert sum(env.obs_sizes.values()) == DOCUMENTED_OBS[name]
    parts = env.split_obs(s0.obs)
    assert tuple(parts) == env.obs_keys
    np.testing.assert_array_equal(env.concat_obs(parts), s0.obs)
    # typed keys are accepted too
    s_typed = reset(jax.random.key(3))
    np.testing.assert_array_equal(s_typed.obs, s0.obs)
    # State is a registered pytree: a tree_map round trip keeps it a State
    assert isinstance(jax.tree.map(lambda x: x, s0), envs.State)
    a = jnp.concatenate([jnp.array([0.3, -0.2, -0.1]), jnp.array([1.0, 0, 0, 0, -1, 0]), jnp.array([0.5])])
    s1, s1b = step(s0, a), step(reset(jax.random.PRNGKey(3)), a)
    for x, y in zip(jax.tree.leaves(s1), jax.tree.leaves(s1b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert s1.obs.shape == s0.obs.shape and bool(jnp.all(jnp.isfinite(s1.obs)))
    assert int(s1.info["step"]) == 1 and not bool(s1.done)
    assert not bool(s1.info["success"]) and float(s1.reward) == 0.0
    # the action's position delta is added to the controller's set-point, which the policy observes:
    # the observed set-point moves by exactly action_scale * dpos (it used to be hidden state)
    sp0, sp1 = env.split_obs(s0.obs)["tcp_setpoint"], env.split_obs(s1.obs)["tcp_setpoint"]
    np.testing.assert_allclose(sp0, s0.info["setpoint"])
    np.testing.assert_allclose(sp1, s1.info["setpoint"])
    np.testing.assert_allclose(sp1 - sp0, env.config.action_scale * a[:3], atol=1e-6)
    # a different key gives a different episode
    assert not np.array_equal(np.asarray(reset(jax.random.PRNGKey(4)).obs), np.asarray(s0.obs))
    # NaN actions are sanitised to "hold" instead of poisoning the physics
    s_nan = step(s0, jnp.full(10, jnp.nan))
    assert bool(jnp.all(jnp.isfinite(s_nan.obs)))
    # weak-typed (jnp.full of a Python float), float64 numpy and list actions reuse the ONE compiled
    # step: jit keys its cache on weak type too, and each MJX recompile costs ~20 s on 2 cores
    step(s0, np.zeros(10, np.float64))
    step(s0, [0.0] * 10)
    assert step.compiled._cache_size() == 1


@pytest.mark.parametrize("name", envs.registered())
def test_random_actions_no_nan(name):
    env = envs.make(name)
    # 64 envs x 200 steps as two calls of the shared batch-32 program
    trajs = [rollout(env, 11 + i, 200, random_prob=1.0)[1] for i in range(2)]
    traj = {k: np.concatenate([t[k] for t in trajs], 0) for k in ("obs", "qvel")}
    obs = traj["obs"][:, :200]
    assert obs.shape == (64, 200, env.observation_size)
    assert np.isfinite(obs).all(), "NaN/inf observation under random actions"
    assert np.isfinite(traj["qvel"]).all()
    # random actions really moved the gripper around (the test would be vacuous otherwise)
    assert np.ptp(obs[..., 0:3], axis=1).max() > 0.2


def test_bad_config_values_name_the_field():
    with pytest.raises(ValueError, match="belt_speed"):
        envs.make("conveyor_cup", belt_speed=-0.1)
    with pytest.raises(ValueError, match="gap_min"):
        envs.make("conveyor_cup", gap_min=0.05)  # below one cup diameter (0.07 m)
    with pytest.raises(ValueError, match="episode_length"):
        envs.make("conveyor_cup", episode_length=0)
    with pytest.raises(ValueError, match="episode_length"):
        envs.make("cup_place", episode_length=0)
    with pytest.raises(ValueError, match="pair_prob"):
        envs.make("conveyor_cup", pair_prob=1.5)
    with pytest.raises(ValueError, match="gap_max"):
        envs.make("conveyor_cup", gap_min=0.2, gap_max=0.15)
    with pytest.raises(ValueError, match="no_such_field"):
        envs.make("cup_place", no_such_field=1)
    with pytest.raises(ValueError, match="unknown env"):
        envs.make("nope")
    # overrides that are valid give a distinct, frozen config
    cfg = envs.make_config("conveyor_cup", belt_speed=0.2, episode_length=300)
    assert cfg.belt_speed == 0.2 and cfg.episode_length == 300
    with pytest.raises(Exception):
        cfg.belt_speed = 0.1


def test_conveyor_without_cup_cup_pair_drops_only_that_pair():
    """`cup_cup_contact=False` (a speed option: the xy penalty force alone separates the cups) removes
    exactly the cylinder-cylinder cup pairs from the contact list and nothing else."""
    import mujoco

    full = envs.make("conveyor_cup").mj_model
    lean = envs.make("conveyor_cup", cup_cup_contact=False).mj_model

    def pairs(m):
        return {tuple(sorted((mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(m.pair_geom1[i])),
                              mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(m.pair_geom2[i])))))
                for i in range(m.npair)}

    dropped = pairs(full) - pairs(lean)
    assert pairs(lean) < pairs(full) and dropped
    assert all(a.startswith("cup") and b.startswith("cup") for a, b in dropped), dropped
    with pytest.raises(ValueError, match="cup_cup_contact"):
        envs.make("conveyor_cup", cup_cup_contact="no")
