"""EMA decay values of BASELINES.md and the update rule against a hand-written loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import ema


@pytest.mark.parametrize(
    "n, expected",
    [(0, 0.0), (1, 0.0), (2, 0.405396), (3, 0.561309), (10, 0.822172), (100, 0.968377), (1000, 0.994377), (10000, 0.999000)],
)
def test_decay_values_of_the_spec(n, expected):
    assert float(ema.decay_value(n)) == pytest.approx(expected, abs=2e-6)


def test_decay_is_jittable_and_capped():
    ns = jnp.array([0, 2, 10_000, 10**8])
    got = np.asarray(jax.jit(ema.decay_value)(ns))
    np.testing.assert_allclose(got, [0.0, 0.405396, 0.999, 0.9999], atol=2e-6)


def _hand_decay(n, power=0.75, max_decay=0.9999):
    step = max(0, n - 1)
    return 0.0 if step == 0 else min(1 - (1 + step) ** (-power), max_decay)


def test_update_matches_hand_loop(x64):
    rng = np.random.default_rng(0)
    seq = [{"w": rng.normal(size=(3, 2)), "b": rng.normal(size=(2,))} for _ in range(30)]
    state = ema.init(jax.tree.map(jnp.asarray, seq[0]))
    step = jax.jit(ema.update)
    ref = {k: v.copy() for k, v in seq[0].items()}
    for n, p in enumerate(seq):
        d = _hand_decay(n)
        ref = {k: d * ref[k] + (1 - d) * p[k] for k in ref}
        state = step(state, jax.tree.map(jnp.asarray, p))
    assert int(state.count) == len(seq)
    for k in ref:
        np.testing.assert_allclose(np.asarray(state.params[k]), ref[k], rtol=1e-12)


def test_first_updates_copy_params_and_init_copies():
    p0 = {"w": jnp.zeros(3)}
    state = ema.init(p0)
    assert state.params["w"] is not p0["w"]
    state = ema.update(state, {"w": jnp.ones(3)})  # decay 0: the EMA becomes the parameters
    np.testing.assert_array_equal(np.asarray(state.params["w"]), 1.0)
    state = ema.update(state, {"w": 2 * jnp.ones(3)})  # n = 1: still decay 0
    np.testing.assert_array_equal(np.asarray(state.params["w"]), 2.0)


def test_update_after_step_and_validation():
    cfg = ema.EmaConfig(update_after_step=5)
    assert float(ema.decay_value(6, cfg)) == 0.0 and float(ema.decay_value(7, cfg)) == pytest.approx(0.405396, abs=2e-6)
    for kwargs, field in [({"power": 0.0}, "power"), ({"max_decay": 1.0}, "max_decay"), ({"min_decay": 0.99999}, "min_decay")]:
        with pytest.raises(ValueError, match=f"EmaConfig.{field}"):
            ema.EmaConfig(**kwargs)
    with pytest.raises(ValueError, match="params must have the same tree structure"):
        ema.update(ema.init({"a": jnp.ones(1)}), {"b": jnp.ones(1)})
