"""Host-side statistics: Wilson intervals (golden values), one evaluation's summary, per-run and
across-seed reports."""

import math

import numpy as np
import pytest

from secd_jax import stats


@pytest.mark.parametrize(
    "k, n, lo, hi",
    [(0, 10, 0.0, 0.27753), (5, 10, 0.23659, 0.76341), (10, 10, 0.72247, 1.0), (81, 100, 0.72220, 0.87485)],
)
def test_wilson_interval_known_values(k, n, lo, hi):
    got = stats.wilson_interval(k, n)
    np.testing.assert_allclose(got, (lo, hi), atol=1e-4)


def test_wilson_bad_input():
    with pytest.raises(ValueError):
        stats.wilson_interval(3, 0)
    with pytest.raises(ValueError):
        stats.wilson_interval(11, 10)


def test_summaries_and_reports():
    res = {
        "success": np.array([1, 0, 1, 1], bool),
        "length": np.array([10, 40, 12, 20]),
        "policy_calls": np.array([2, 5, 2, 3]),
        "active": np.array([[1, 0], [1, 1], [1, 1], [1, 0]], bool),
        "delivered": np.array([[1, 0], [1, 0], [1, 1], [1, 0]], bool),
        "is_pair": np.array([0, 1, 1, 0], bool),
    }
    s = stats.summarize(res)
    assert s["success_rate"] == 0.75 and s["pair_success_rate"] == 0.5 and s["single_success_rate"] == 1.0
    assert s["pair_second_cup_delivered_rate"] == 0.5
    assert s["cups_delivered_rate"] == 5 / 6
    # per-cup success with intervals: 5 of the 6 active cups; pair-level success = both cups of a pair retrieved
    assert s["cups_active"] == 6 and s["cups_delivered"] == 5
    assert s["cups_delivered_ci95"] == list(stats.wilson_interval(5, 6))
    assert s["pair_episodes"] == 2 and s["pair_successes"] == 1
    assert s["pair_success_ci95"] == list(stats.wilson_interval(1, 2))
    assert s["pair_cups_active"] == 4 and s["pair_cups_delivered"] == 3 and s["pair_cups_delivered_rate"] == 0.75
    assert s["pair_cup_delivered_rate"] == [1.0, 0.5]
    assert s["pair_cup_delivered_ci95"] == [list(stats.wilson_interval(2, 2)), list(stats.wilson_interval(1, 2))]
    assert s["single_cups_delivered_rate"] == 1.0 and s["single_cups_active"] == 2
    rep = stats.training_report([{"success_rate": r} for r in (0.1, 0.5, 0.4, 0.6, 0.7, 0.2, 0.3)])
    assert rep["best"] == 0.7 and math.isclose(rep["final5_mean"], (0.4 + 0.6 + 0.7 + 0.2 + 0.3) / 5)
    across = stats.seeds_report([{"best": 0.5, "final5_mean": 0.4}, {"best": 0.7, "final5_mean": 0.6}])
    assert math.isclose(across["best"]["mean"], 0.6) and across["best"]["std"] > 0


def test_clock_profile_reads_only_the_chunks_that_ran_and_measures_the_distance_from_uniform():
    """phi [E, C, H] holds a clock for every chunk slot of the scan, also after an episode ended; those
    slots (here 9.0, and a NaN) must not enter the profile."""
    h = 5
    uniform = np.arange(h) / (h - 1)
    fast = np.sqrt(uniform)  # an execution that front-loads the chunk: phi(0.25) = 0.5
    phi = np.full((2, 3, h), 9.0)
    phi[0, :2] = fast  # episode 0 planned 2 chunks
    phi[1, 0] = uniform  # episode 1 planned 1
    phi[1, 1, 0] = np.nan
    phi[0, 2, 0] = np.nan  # a live chunk (episode 0 planned 3 below) whose clock is not finite is left out
    prof = stats.clock_profile(phi, np.array([2, 1]))
    assert prof["chunks"] == 3
    assert stats.clock_profile(phi, np.array([3, 1]))["chunks"] == 3
    np.testing.assert_allclose(prof["median"], np.round(fast, 4), atol=1e-4)  # 2 of the 3 chunks
    np.testing.assert_allclose(prof["mean"], np.round((2 * fast + uniform) / 3, 4), atol=1e-4)
    assert prof["q10"][1] < prof["median"][1] and prof["q90"][1] == pytest.approx(fast[1], abs=1e-4)
    assert prof["max_from_uniform"] == pytest.approx(np.abs(fast - uniform).max(), abs=1e-4)
    assert stats.clock_profile(phi, np.array([0, 0])) is None
    # summarize records it for a method with a clock and not otherwise
    res = {"success": np.array([True, False]), "length": np.array([10, 5]), "policy_calls": np.array([2, 1])}
    assert "clock_profile" not in stats.summarize(res)
    assert stats.summarize(dict(res, phi=phi))["clock_profile"] == prof
