"""Mode coverage on the bimodal toy task (secd_jax.toy) with neighbour positives (issue #13 item 2).

With one positive per observation (P = 1) the drifting-trained variants do not cover the toy task's
two modes: mean-seeking with the 1e-3 affinity floor, mode-seeking without it (README, notes on the
method; tests/test_drifting.py pins the field's two behaviours). With neighbour positives
(SECDConfig.positives='neighbors': the paired chunk plus the chunks of the P-1 nearest observations
of the batch, whose modes are drawn independently) variants D and A cover both: in each of 4 seeds
(trained together, vmap), each mode's fraction of one-latent samples on 512 held-out observations
lies in [0.3, 0.7] and the median RMSE to the nearer mode is <= 0.15.
Set-up: experiments/toy_modes.py (one-level U-Net of width 32, K 8, batch 32, 1000 steps, lr 3e-3),
with toy_modes.NEIGHBORS: P = 16 in observation space, T = 1, affinity_floor 0, estimator
temperatures (0.2, 0.5, 1.0) and curve_head_init 'default'. The search that found it, and the P = 1
contrast at the same settings, are in experiments/results/diagnostics/toy_bimodal_coverage_search_cpu.json:
at 300 steps two of four seeds of D had not yet left a one-mode state, and more candidates, wider
temperatures, a larger latent scale or P = 32 did not help; the paired chunk alone lands on one mode
in 3 of 4 seeds.
"""

import pytest

from experiments import toy_modes

pytestmark = [pytest.mark.slow, pytest.mark.learning]

SETTING = toy_modes.Setting("neighbors_obs_P16", toy_modes.NEIGHBORS, seeds=4, steps=1000)


def _covers(variant):
    cfg = toy_modes.base_policy(variant, **SETTING.policy)
    policy, params = toy_modes.train_seeds(cfg, "bimodal", SETTING)
    report = toy_modes.mode_report(policy, params, "bimodal")
    print(variant, report)
    for seed, r in enumerate(report):
        assert all(0.3 <= f <= 0.7 for f in r["fractions"]), (seed, r)
        assert r["median_rmse"] <= 0.15, (seed, r)


@pytest.mark.parametrize("variant", ["D", "A"])
def test_neighbour_positives_cover_both_modes_in_every_seed(variant):
    _covers(variant)
