"""envs.gripper's action representations: the set-point targets a delta action commands, and back."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import gripper

SCALE = 0.04
LO, HI = (-0.35, -0.3, 0.03), (0.4, 0.3, 0.35)


def _random(n, seed=0):
    rng = np.random.default_rng(seed)
    sp = rng.uniform(np.array(LO) - 0.02, np.array(HI) + 0.02, (n, 3)).astype(np.float32)  # some at the walls
    a = rng.normal(0.0, 1.0, (n, 10)).astype(np.float32)  # dpos beyond [-1, 1] too: the env clips it
    return sp, a


def test_setpoint_actions_are_the_envs_own_setpoint_update():
    sp, a = _random(256)
    got = gripper.setpoint_actions(sp, a, SCALE, LO, HI)
    assert isinstance(got, np.ndarray) and got.shape == a.shape and got.dtype == np.float32
    ctrl = jnp.zeros((256, 7))
    want = jax.vmap(lambda c, s, x: gripper.action_to_ctrl(c, s, x, SCALE, jnp.array(LO), jnp.array(HI))[1])(ctrl, sp, a)
    np.testing.assert_allclose(got[:, :3], np.asarray(want), atol=1e-7)
    np.testing.assert_array_equal(got[:, 3:], a[:, 3:])  # rotation and gripper untouched


def test_delta_action_then_env_update_reaches_the_target():
    """Executing a set-point target from the set-point it was recorded at gives back the recorded set-point
    (the round trip the evaluator relies on), including dpos that the env saturated and workspace walls."""
    sp, a = _random(256, seed=1)
    target = gripper.setpoint_actions(sp, a, SCALE, LO, HI)
    delta = jax.vmap(lambda s, t: gripper.delta_action(s, t, SCALE))(jnp.asarray(sp), jnp.asarray(target))
    assert np.abs(np.asarray(delta[:, :3])).max() <= 1.0 + 1e-5  # a recorded target is one step away
    ctrl = jnp.zeros((256, 7))
    new_sp = jax.vmap(lambda c, s, x: gripper.action_to_ctrl(c, s, x, SCALE, jnp.array(LO), jnp.array(HI))[1])(ctrl, sp, delta)
    np.testing.assert_allclose(np.asarray(new_sp), target[:, :3], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(delta[:, 3:]), a[:, 3:])


def test_far_target_saturates_at_the_speed_limit():
    sp = jnp.zeros(3)
    far = jnp.concatenate([jnp.array([1.0, -1.0, 0.02]), jnp.zeros(7)])
    d = gripper.delta_action(sp, far, SCALE)
    np.testing.assert_allclose(np.asarray(gripper.sanitize_action(d)[:3]), [1.0, -1.0, 0.5], atol=1e-6)
