"""The stateful 20 Hz controller: history with first-frame repetition, one call per 8 commands."""

import jax
import numpy as np
import pytest

from secd_jax import deploy, normalizer
from secd_jax.policies import NetworkConfig, SECDConfig, secd

POLICY = secd.make(SECDConfig(variant="D", num_candidates=2, network=NetworkConfig(down_dims=(8, 16), embed_dim=8, n_groups=4)),
                   {"state": (3,)}, 2)


@pytest.fixture(scope="module")
def controller():
    params = jax.jit(POLICY.init)(jax.random.PRNGKey(0))
    # perturb the heads so chunks are not all zero
    params["heads"] = jax.tree.map(lambda x: x + 0.1, params["heads"])
    obs_norm = normalizer.fit(np.array([[-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]], np.float32))
    act_norm = normalizer.fit(np.array([[0.0, -1.0], [10.0, 1.0]], np.float32))
    return deploy.ChunkedController(POLICY, params, obs_norm, act_norm, jax.random.PRNGKey(1))


def test_cadence_history_and_clock(controller):
    controller.reset()
    seen = []
    for t in range(20):
        a = controller.act(np.full(3, float(t), np.float32) * 0.1)
        seen.append(a)
        if t == 0:
            hist = np.stack(controller._history)
            np.testing.assert_array_equal(hist[0], hist[1])  # first frame repeated
    assert controller.num_policy_calls == 3  # steps 0, 8, 16
    assert controller.last_clock.shape == (16,) and controller.last_clock[0] == 0 and controller.last_clock[-1] == 1
    # the executed commands are the chunk's plan indices 1..8, unnormalised into the robot's units
    np.testing.assert_allclose(seen[16], controller.last_chunk[1])
    assert np.all(np.asarray(seen)[:, 0] >= -1e-3)  # action_norm maps [-1, 1] back to [0, 10]
    controller.reset()
    controller.act(np.zeros(3, np.float32))
    assert controller.num_policy_calls == 4  # reset empties the queue


def test_bad_observations(controller):
    controller.reset()
    with pytest.raises(ValueError, match=r"obs must have shape \[3\]"):
        controller.act(np.zeros(4))
    with pytest.raises(ValueError, match="obs must be finite"):
        controller.act(np.array([0.0, np.nan, 0.0]))


def test_bad_execution_window():
    with pytest.raises(ValueError, match="start_index \\+ n_execute"):
        deploy.ChunkedController(POLICY, {}, None, None, jax.random.PRNGKey(0), n_execute=16)


def test_the_fast_path_plans_what_the_evaluator_plans():
    """The controller passes its weights as flat buffers and splits its key inside the program; the
    chunk is the evaluator's planner's on the parameter tree with the same key."""
    from secd_jax.evaluate import policy_planner

    params = jax.jit(POLICY.init)(jax.random.PRNGKey(0))
    params["heads"] = jax.tree.map(lambda x: x + 0.1, params["heads"])
    obs_norm = normalizer.fit(np.array([[-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]], np.float32))
    act_norm = normalizer.fit(np.array([[0.0, -1.0], [10.0, 1.0]], np.float32))
    key = jax.random.PRNGKey(7)
    ctrl = deploy.ChunkedController(POLICY, params, obs_norm, act_norm, key)
    obs = np.array([0.3, -0.2, 0.5], np.float32)
    ctrl.act(obs)
    planner = policy_planner(POLICY, obs_norm, act_norm)
    k1, sub = jax.random.split(key)
    chunk, phi = planner(params, np.stack([obs, obs]), None, sub)
    np.testing.assert_allclose(ctrl.last_chunk, np.asarray(chunk), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ctrl.last_clock, np.asarray(phi), rtol=1e-5, atol=1e-6)
    assert len(jax.tree.leaves(ctrl._flat_params)) < 4 < len(jax.tree.leaves(params))  # a few buffers
    # the next chunk uses the next key of the same chain
    for _ in range(8):
        ctrl.act(obs)
    _, sub2 = jax.random.split(k1)
    chunk2, _ = planner(params, np.stack([obs, obs]), None, sub2)
    np.testing.assert_allclose(ctrl.last_chunk, np.asarray(chunk2), rtol=1e-5, atol=1e-6)


def test_new_params_take_effect_at_the_next_chunk(controller):
    """Two controllers of the same key: the one given other weights plans another chunk; given the
    first weights back, the same chunk as the other."""
    same = deploy.ChunkedController(POLICY, controller.params, controller.obs_norm, controller.action_norm,
                                    jax.random.PRNGKey(3))
    other = deploy.ChunkedController(POLICY, controller.params, controller.obs_norm, controller.action_norm,
                                     jax.random.PRNGKey(3))
    old = other.params
    other.params = jax.tree.map(lambda x: x * 0.5, old)
    obs = np.full(3, 0.2, np.float32)
    same.act(obs), other.act(obs)
    assert not np.allclose(same.last_chunk, other.last_chunk)
    other.params = old
    jax.tree.map(np.testing.assert_array_equal, other.params, old)
    for _ in range(8):
        same.act(obs), other.act(obs)
    np.testing.assert_allclose(same.last_chunk, other.last_chunk)
    with pytest.raises(ValueError):
        other.params = {"unet": {}}
