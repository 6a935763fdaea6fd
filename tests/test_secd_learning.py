"""SECD learns the toy task's observation-dependent speed profile through its clock (variant D).

The toy expert traverses a path with progress u(tau) = tau^gamma(p): the alignment targets phi* follow
that warp, so after training the predicted clock's deviation from uniform (phi_h - h/(H-1)) must
correlate with the true warp (u_h - h/(H-1)) on held-out observations. Measured on a 2-core CPU:
correlation 0.74 after the 600 steps below (63 s alone), 0.67 after 500, 0.81 after 800 and
0.90-0.95 after 1500-3000 steps; the threshold is 0.6.

Mode coverage (each of the two paths >= 25% of samples) is NOT asserted: with the drifting loss on
this task the samples collapsed to one mode in every setting we tried (K = 8 and 16, widths 16 and 32,
zero and default curve-head init, up to 3000 steps; variant A too), while DP, flow matching, CP and
OneDP-S cover both modes on the same task (tests/test_baselines_toy.py). See the networks issue's note.
"""

import jax
import numpy as np
import pytest

from secd_jax import toy, train
from secd_jax.policies import NetworkConfig, SECDConfig, secd

pytestmark = [pytest.mark.slow, pytest.mark.learning]


def test_variant_d_clock_tracks_the_speed_profile():
    net = NetworkConfig(down_dims=(16, 32), embed_dim=16, n_groups=8)
    policy = secd.make(SECDConfig(variant="D", num_candidates=8, network=net), {"state": (2,)}, 2)
    cfg = train.TrainConfig(steps=600, batch_size=32, steps_per_iter=300, lr=3e-3, warmup=50)
    state = train.init_states(policy, cfg, jax.random.PRNGKey(0))
    state = train.fit(policy, cfg, None, toy.sampler(32), state, progress=False)
    assert int(state.skipped[0]) == 0
    params = jax.tree.map(lambda x: x[0], state.ema.params)
    held_out = toy.sample(jax.random.PRNGKey(99), 512)
    _, phi = policy.sample(params, held_out["obs"], jax.random.PRNGKey(5), return_clock=True)
    tau = np.arange(16) / 15
    pred = (np.asarray(phi) - tau)[:, 1:-1].ravel()
    true = (np.asarray(held_out["progress"]) - tau)[:, 1:-1].ravel()
    corr = float(np.corrcoef(pred, true)[0, 1])
    print(f"held-out clock correlation {corr:.3f}")
    assert corr > 0.6, f"predicted clock does not follow the expert's speed profile (corr {corr:.3f})"
    # the clock stays a valid monotone clock
    assert np.all(np.diff(np.asarray(phi), axis=-1) > 0)
