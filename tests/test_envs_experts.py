"""Scripted experts: >= 95 % success per task on 32 seeds (the shared batch-32 rollout), closely spaced
pairs included for the conveyor."""

from __future__ import annotations

import numpy as np
import pytest

import envs
from test_envs import rollout

pytestmark = [pytest.mark.mjx, pytest.mark.slow]


@pytest.mark.parametrize("name", envs.registered())
def test_expert_success_rate(name):
    env = envs.make(name)
    states, traj = rollout(env, 2024, env.config.episode_length, random_prob=0.0, noise=1.0)
    success = np.asarray(states.info["success"])
    rate = success.mean()
    print(f"{name}: expert success {success.sum()}/{success.size} = {rate:.3f}")
    assert rate >= 0.95, f"{name}: expert success {rate:.3f} < 0.95 (failed seeds {np.where(~success)[0]})"
    # episodes end on success: the first success step is within the horizon and reward is latched
    first = traj["success"].argmax(1)
    assert (traj["reward"][np.arange(len(first)), first] == 1.0)[success].all()
    if name == "conveyor_cup":
        pair = np.asarray(states.info["is_pair"])
        assert pair.sum() >= 8, "too few closely spaced pairs drawn to test them"
        # the >= 95 % requirement is on all 32 seeds (pairs included); per pair it is a sanity floor
        print(f"conveyor pairs: {success[pair].sum()}/{pair.sum()}, singles: {success[~pair].sum()}/{(~pair).sum()}")
        assert success[pair].mean() >= 0.9, f"pair success {success[pair].mean():.3f}"
        delivered = np.asarray(states.info["delivered"])
        np.testing.assert_array_equal(delivered.sum(1)[success], np.where(pair, 2, 1)[success])
