"""Normaliser: ranges on the fit data, constant dims, round trips, jit, save/load, validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import normalizer as nz


def _data(n=200, d=5, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)) * np.array([1.0, 10.0, 0.01, 3.0, 1.0]) + np.array([0.0, 5.0, -2.0, 100.0, 0.0])
    x[:, 4] = 7.25  # a constant dimension
    return x.astype(np.float32)


_norm = jax.jit(nz.normalize)
_unnorm = jax.jit(nz.unnormalize)


def _f32_bound(p, x):
    """Rounding bound of x * scale + offset in float32: a few ulps of the largest term (dim 2 has a large
    offset relative to its range, like a 2 m position that varies by centimetres)."""
    return 4 * np.finfo(np.float32).eps * (np.abs(p["offset"]) + np.abs(x * p["scale"]).max(axis=0) + 1)


def test_limits_maps_fit_data_to_minus_one_one_and_constant_to_zero():
    x = _data()
    p = nz.fit(x)
    assert p["mode"] == "limits" and p["scale"].shape == (5,) and p["scale"].dtype == np.float32
    y = np.asarray(_norm(p, x))
    tol = _f32_bound(p, x)[:4]
    assert np.all(np.abs(y[:, :4].min(axis=0) + 1) <= tol) and np.all(np.abs(y[:, :4].max(axis=0) - 1) <= tol)
    assert p["scale"][4] == 1.0 and p["offset"][4] == -7.25
    np.testing.assert_array_equal(y[:, 4], 0.0)
    # the formulas of BASELINES.md section 2
    lo, hi = x[:, 1].astype(np.float64).min(), x[:, 1].astype(np.float64).max()
    assert p["scale"][1] == pytest.approx(2 / (hi - lo), rel=1e-6)
    assert p["offset"][1] == pytest.approx(-1 - 2 / (hi - lo) * lo, rel=1e-6)


def test_limits_range_is_exact_in_float64(x64):
    x = _data().astype(np.float64)
    p = nz.fit(x, dtype=np.float64)
    y = np.asarray(_norm(p, x))
    assert y.dtype == np.float64
    np.testing.assert_allclose(y[:, :4].min(axis=0), -1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(y[:, :4].max(axis=0), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(y[:, 4], 0.0)


@pytest.mark.parametrize("mode", nz.MODES)
def test_round_trip_every_mode(mode):
    x = _data()
    p = nz.fit(x, mode=mode)
    back = np.asarray(_unnorm(p, _norm(p, x)))
    np.testing.assert_allclose(back, x, rtol=1e-5, atol=1e-4)
    batched = jnp.asarray(x).reshape(20, 10, 5)  # any leading dims
    eager = np.asarray(nz.normalize(p, batched)).reshape(200, 5)
    assert np.all(np.abs(eager - np.asarray(_norm(p, x))) <= _f32_bound(p, x))


def test_gaussian_global_absmax_identity_values():
    x = _data()
    g = nz.fit(x, mode="gaussian")
    y = np.asarray(nz.normalize(g, x))
    np.testing.assert_allclose(y[:, :4].mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(y[:, :4].std(axis=0), 1.0, atol=1e-4)
    np.testing.assert_array_equal(y[:, 4], 0.0)  # std below range_eps: scale 1, constant -> 0

    a = nz.fit(x, mode="global_absmax")
    max_abs = np.abs(x.astype(np.float64)).max()
    np.testing.assert_allclose(a["scale"], 1 / max_abs, rtol=1e-6)
    np.testing.assert_array_equal(a["offset"], 0.0)
    assert np.abs(np.asarray(nz.normalize(a, x))).max() == pytest.approx(1.0, abs=1e-6)

    i = nz.fit(x, mode="identity")
    np.testing.assert_array_equal(np.asarray(nz.normalize(i, x)), x)


def test_params_are_a_jittable_pytree_with_static_mode():
    p = nz.fit(_data())
    leaves = jax.tree.leaves(p)
    assert len(leaves) == 6 and all(isinstance(v, np.ndarray) for v in leaves)
    doubled = jax.tree.map(lambda v: 2 * v, p)
    assert isinstance(doubled, nz.NormParams) and doubled["mode"] == "limits"
    nested = {"obs": p, "action": nz.fit(_data(seed=1), mode="identity")}
    out = jax.jit(lambda ps, x: {k: nz.normalize(v, x) for k, v in ps.items()})(nested, _data())
    assert out["obs"].shape == (200, 5)


def test_save_load_round_trip(tmp_path):
    named = {"obs": nz.fit(_data(), mode="global_absmax"), "action": nz.fit(_data(seed=3))}
    for suffix in (".npz", ".json"):
        path = tmp_path / f"norm{suffix}"
        nz.save(path, named)
        back = nz.load(path)
        assert set(back) == {"obs", "action"}
        for name in named:
            assert back[name]["mode"] == named[name]["mode"]
            for k in ("scale", "offset", "min", "max", "mean", "std"):
                assert back[name][k].dtype == np.float32
                np.testing.assert_array_equal(back[name][k], named[name][k])
        single = tmp_path / f"one{suffix}"
        nz.save(single, named["action"])
        one = nz.load(single)
        assert isinstance(one, nz.NormParams) and one["mode"] == "limits"
        np.testing.assert_array_equal(one["scale"], named["action"]["scale"])
    with pytest.raises(ValueError, match="path must end in .npz or .json"):
        nz.save(tmp_path / "x.pkl", named)


def test_validation_names_the_argument():
    x = _data()
    bad = x.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="x must be finite"):
        nz.fit(bad)
    with pytest.raises(ValueError, match="x must hold at least one sample"):
        nz.fit(np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"x must have shape \[N, D\]"):
        nz.fit(np.zeros(5))
    with pytest.raises(ValueError, match="mode must be one of"):
        nz.fit(x, mode="minmax")
    p = nz.fit(x)
    with pytest.raises(ValueError, match=r"x must have shape \[\.\.\., 5\]"):
        nz.normalize(p, np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"x must have shape \[\.\.\., 5\]"):
        nz.unnormalize(p, np.zeros((3, 6)))
    with pytest.raises(ValueError, match="params must be a normaliser"):
        nz.normalize({"mean": 0}, x)


def test_min_range_floors_the_gain_of_nearly_constant_dims():
    """A rotation entry that jitters by 1e-3 (range just above range_eps) got a gain of ~2000 under DP's
    rule, so a 5 mrad closed-loop deviation read as -10; with min_range 0.05 the gain is 40."""
    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(-0.2, 0.2, 500), 1.0 + 1e-3 * rng.uniform(-0.5, 0.5, 500), np.full(500, -1.0)], -1)
    dp = nz.fit(x)
    assert dp["scale"][1] > 1500  # the amplification
    assert float(nz.normalize(dp, np.array([0.0, 1.005, -1.0]))[1]) > 9
    p = nz.fit(x, min_range=0.05)
    np.testing.assert_allclose(p["scale"], [2 / (x[:, 0].max() - x[:, 0].min()), 40.0, 40.0], rtol=1e-5)
    y = np.asarray(nz.normalize(p, x))
    assert np.abs(y[:, 1]).max() <= 1e-3 / 0.05 + 1e-4  # the jitter fills +-0.02, centred on its midpoint
    np.testing.assert_allclose(y[:, 2], 0.0, atol=1e-6)
    assert float(nz.normalize(p, np.array([0.0, 1.005, -1.0]))[1]) == pytest.approx(0.2, abs=0.03)
    # dims with a range above the floor keep DP's exact [-1, 1] map
    assert y[:, 0].min() == pytest.approx(-1.0, abs=1e-5) and y[:, 0].max() == pytest.approx(1.0, abs=1e-5)
    # a network error of 0.1 on the constant action dim comes back as 0.1 * 0.05 / 2 instead of 0.1
    back = np.asarray(nz.unnormalize(p, np.array([0.0, 0.0, 0.1])))
    assert back[2] == pytest.approx(-1.0 + 0.0025, abs=1e-6)
    np.testing.assert_allclose(np.asarray(nz.unnormalize(p, y)), x, atol=1e-5)


def test_min_range_is_validated():
    with pytest.raises(ValueError, match="min_range"):
        nz.fit(_data(), min_range=-1.0)
    with pytest.raises(ValueError, match="limits"):
        nz.fit(_data(), "gaussian", min_range=0.1)
