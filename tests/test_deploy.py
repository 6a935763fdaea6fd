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
