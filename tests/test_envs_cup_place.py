"""Cup Place's recovery starts (`CupPlaceConfig.recovery_start_prob`): where they put the cup and the
gripper, that they leave every other episode's reset exactly as it was, and that the expert recovers."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import envs
from envs import assets, gripper

KEYS = jax.random.split(jax.random.PRNGKey(7), 256)


def _reset(**overrides):
    env = envs.make("cup_place", **overrides)
    return env, jax.device_get(jax.jit(jax.vmap(env.reset))(KEYS))


def _cup_and_tcp(state):
    q = np.asarray(state.data.qpos)
    return q[:, gripper.N_ROBOT_Q:gripper.N_ROBOT_Q + 3], q[:, 0:3]


def test_recovery_starts_stand_the_cup_off_centre_with_the_open_gripper_around_it():
    env, st = _reset(recovery_start_prob=1.0, recovery_offset=(0.02, 0.05))
    cup, tcp = _cup_and_tcp(st)
    goal = np.asarray(st.info["goal"])
    r = np.linalg.norm(cup[:, :2] - goal, axis=1)
    assert r.min() >= 0.02 - 1e-6 and r.max() <= 0.05 + 1e-6
    assert r.max() - r.min() > 0.02  # spread over the range, not one radius
    assert np.ptp(np.arctan2(*(cup[:, :2] - goal).T[::-1])) > 5.0  # every direction
    np.testing.assert_allclose(cup[:, 2], assets.CUP_HALF_HEIGHT, atol=1e-6)  # standing on the table
    assert np.abs(tcp[:, :2] - cup[:, :2]).max() <= 0.01 + 1e-6
    np.testing.assert_allclose(tcp[:, 2], assets.CUP_HALF_HEIGHT, atol=1e-6)
    np.testing.assert_allclose(np.asarray(st.info["setpoint"]), tcp, atol=1e-6)  # the servo holds it there
    q = np.asarray(st.data.qpos)
    np.testing.assert_allclose(q[:, 6:8], assets.FINGER_OPEN)  # open: not holding the cup
    assert not np.asarray(st.info["success"]).any()  # 2 cm or more off: not placed yet


def test_recovery_starts_leave_the_other_episodes_reset_unchanged():
    _, base = _reset()
    _, mixed = _reset(recovery_start_prob=0.5)
    cup_b, _ = _cup_and_tcp(base)
    cup_m, _ = _cup_and_tcp(mixed)
    moved = np.any(np.abs(cup_m - cup_b) > 1e-7, axis=1)
    assert 0.35 < moved.mean() < 0.65, moved.mean()
    for name in ("qpos", "qvel", "ctrl", "mocap_pos"):
        np.testing.assert_array_equal(np.asarray(getattr(mixed.data, name))[~moved],
                                      np.asarray(getattr(base.data, name))[~moved], err_msg=name)
    for name in ("goal", "rng", "setpoint"):
        np.testing.assert_array_equal(np.asarray(mixed.info[name])[~moved], np.asarray(base.info[name])[~moved])
    np.testing.assert_array_equal(np.asarray(mixed.info["goal"]), np.asarray(base.info["goal"]))  # same coasters
    np.testing.assert_array_equal(np.asarray(mixed.obs)[~moved], np.asarray(base.obs)[~moved])


def test_bad_recovery_settings_name_the_field():
    with pytest.raises(ValueError, match="recovery_start_prob"):
        envs.make("cup_place", recovery_start_prob=1.5)
    with pytest.raises(ValueError, match="recovery_offset"):
        envs.make("cup_place", recovery_offset=(0.05, 0.02))
    with pytest.raises(ValueError, match="recovery_offset"):
        envs.make("cup_place", recovery_offset=(0.02,))


@pytest.mark.mjx
@pytest.mark.slow
def test_the_expert_recovers_from_recovery_starts():
    from test_envs import rollout

    env = envs.make("cup_place", recovery_start_prob=1.0)
    states, _ = rollout(env, 11, env.config.episode_length, random_prob=0.0, noise=0.3)
    success = np.asarray(states.info["success"])
    assert success.mean() >= 0.95, f"expert recovered {success.sum()}/{success.size}"
