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


def _carry_offset_and_placement(env, traj):
    """Per episode: the cup's xy offset from the TCP (m) at its last lifted step, and its xy distance
    from the coaster at the first success step."""
    from envs import assets

    sl = env.obs_slices()
    obs, success = np.asarray(traj["obs"]), np.asarray(traj["success"])
    off, placed = [], []
    for e in range(obs.shape[0]):
        tcp, cup, goal = obs[e, :, sl["tcp_pos"]], obs[e, :, sl["cup_pos"]], obs[e, :, sl["goal_pos"]]
        t = np.flatnonzero(cup[:, 2] > assets.CUP_HALF_HEIGHT + 0.02)[-1]
        off.append(cup[t, :2] - tcp[t, :2])
        ts = int(np.flatnonzero(success[e])[0]) if success[e].any() else -1
        placed.append(np.linalg.norm(cup[ts, :2] - goal[ts]))
    return np.array(off), np.array(placed)


def test_grasp_offset_grasps_off_centre_and_still_places_on_the_coaster():
    """make_expert(env, grasp_offset): each episode grasps the cup off its axis along x by up to the offset
    and aims the cup, not the TCP, at the coaster. Measured on the policy it is for: a learned SECD-D's
    grasp sat 0.6 +- 0.8 cm off the axis and its set-down missed by that much, while the clean expert's
    grasp offset is 0.04 cm, so the demonstrations never showed the compensation. Same seeds, offset 0
    against 1.5 cm: the offsets spread (std >= 0.5 cm, both signs) and the placement stays within
    0.75 cm, every episode a success."""
    from envs.experts import make_expert

    env = envs.make("cup_place")
    out = {}
    for go in (0.0, 0.015):
        _, traj = rollout(env, 2024, env.config.episode_length, random_prob=0.0, noise=0.3,
                          expert=make_expert(env, go))
        assert np.asarray(traj["success"]).any(1).all(), f"grasp_offset {go}: not every episode succeeded"
        out[go] = _carry_offset_and_placement(env, traj)
    off0, placed0 = out[0.0]
    off, placed = out[0.015]
    assert np.abs(off0[:, 0]).max() < 0.003, off0[:, 0]
    assert off[:, 0].std() > 0.005 and off[:, 0].min() < -0.005 and off[:, 0].max() > 0.005, off[:, 0]
    assert np.abs(off[:, 1]).max() < 0.003  # the fingers close along y: centred there
    assert placed.max() < 0.0075 and placed0.max() < 0.0075, (placed.max(), placed0.max())


def test_grasp_offset_is_validated_and_zero_is_the_plain_expert():
    from envs.experts import MAX_GRASP_OFFSET, make_expert

    env = envs.make("cup_place")
    for bad in (-0.001, MAX_GRASP_OFFSET + 0.001):
        with pytest.raises(ValueError, match="grasp_offset"):
            make_expert(env, bad)
    assert make_expert(env) is make_expert(env, 0.0)
