import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import clock, curve, decoder


def _random_point(key, lead, num_knots, horizon, da, dtype=jnp.float64):
    kc, kv = jax.random.split(key)
    coeffs = jax.random.normal(kc, lead + (num_knots, da), dtype)
    logits = jax.random.normal(kv, lead + (horizon - 1,), dtype)
    return coeffs, logits


def _away_from_knots(logits, eps, num_knots, margin=1e-3):
    phi = np.asarray(clock.clock_nodes(logits, eps))[..., 1:-1] * (num_knots - 1)
    return np.all(np.abs(phi - np.round(phi)) > margin)


def _scalar_loss(fn, coeffs, logits, weights, eps):
    return jnp.sum(fn(coeffs, logits, eps) * weights)


@pytest.mark.parametrize("num_knots, horizon, da", [(16, 16, 10), (5, 16, 3), (24, 8, 2), (2, 3, 1)])
def test_custom_vjp_matches_autodiff_and_finite_differences(num_knots, horizon, da, x64):
    eps = 1e-4
    key = jax.random.PRNGKey(num_knots * 100 + horizon)
    for trial in range(20):  # find a random point whose clock nodes are away from the knots
        coeffs, logits = _random_point(jax.random.fold_in(key, trial), (2,), num_knots, horizon, da)
        if _away_from_knots(logits, eps, num_knots):
            break
    weights = jax.random.normal(jax.random.fold_in(key, 999), (2, horizon, da), jnp.float64)
    g_custom = jax.grad(_scalar_loss, argnums=(1, 2))(decoder.decode, coeffs, logits, weights, eps)
    g_ref = jax.grad(_scalar_loss, argnums=(1, 2))(decoder.decode_reference, coeffs, logits, weights, eps)
    for a, b in zip(g_custom, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)

    # Central differences along random directions (forward is piecewise smooth; steps stay in-segment).
    step = 1e-6
    f = jax.jit(lambda c, v: _scalar_loss(decoder.decode, c, v, weights, eps))
    for d in range(3):
        dc, dv = _random_point(jax.random.fold_in(key, 500 + d), (2,), num_knots, horizon, da)
        fd = (f(coeffs + step * dc, logits + step * dv) - f(coeffs - step * dc, logits - step * dv)) / (2 * step)
        analytic = jnp.sum(g_custom[0] * dc) + jnp.sum(g_custom[1] * dv)
        np.testing.assert_allclose(fd, analytic, rtol=1e-7, atol=1e-9)


def test_logit_gradient_is_eq16_contracted(x64):
    """dL/dv = J^T (dL/dphi) with J = Eq. 16 literally and dL/dphi_h = <Q'(phi_h), g_h>."""
    eps = 1e-4
    coeffs, logits = _random_point(jax.random.PRNGKey(7), (), 16, 16, 4)
    g = jax.random.normal(jax.random.PRNGKey(8), (16, 4), jnp.float64)
    _, vjp = jax.vjp(lambda c, v: decoder.decode(c, v, eps), coeffs, logits)
    _, dv = vjp(g)
    phi = clock.clock_nodes(logits, eps)
    dphi = jnp.sum(curve.tangent(coeffs, phi) * g, -1)
    expected = clock.clock_jacobian(logits, eps).T @ dphi
    np.testing.assert_allclose(dv, expected, rtol=1e-10, atol=1e-13)
    dc_expected = curve.basis(phi, 16).T @ g
    np.testing.assert_allclose(vjp(g)[0], dc_expected, rtol=1e-12)


def test_uniform_clock_with_l_equals_h_returns_coeffs():
    coeffs = jax.random.normal(jax.random.PRNGKey(0), (4, 16, 10))
    np.testing.assert_array_equal(decoder.decode_uniform(coeffs, 16), coeffs)
    # zero logits are the uniform clock up to eps round-off in phi
    np.testing.assert_allclose(decoder.decode(coeffs, jnp.zeros((4, 15)), 1e-4), coeffs, atol=1e-5)


def test_reparameterisation_eq6(x64):
    """(Q, phi) and (Q o psi^-1, psi o phi) decode the same actions for a monotone psi.

    psi is piecewise linear (so Q o psi^-1 is again a piecewise-linear curve on psi's knots): with
    psi(s) = s^2 sampled on a fine grid, Q o psi^-1 is represented exactly on the union of knots.
    """
    eps = 1e-4
    coeffs, logits = _random_point(jax.random.PRNGKey(3), (), 6, 16, 3)
    phi = clock.clock_nodes(logits, eps)
    grid = jnp.linspace(0.0, 1.0, 41, dtype=jnp.float64)  # knots of the new curve, in psi's range
    # psi maps [0,1] -> [0,1] monotonically; new curve R(u) = Q(psi^-1(u)) at the grid u values.
    psi = lambda s: (jnp.exp(2.0 * s) - 1.0) / (jnp.exp(2.0) - 1.0)
    psi_inv = lambda u: 0.5 * jnp.log1p(u * (jnp.exp(2.0) - 1.0))
    new_coeffs = curve.evaluate(coeffs, psi_inv(grid))
    original = curve.evaluate(coeffs, phi)
    warped = curve.evaluate(new_coeffs, psi(phi))
    # Same actions up to the piecewise-linear resampling of R (grid spacing 1/40): compare against
    # the knot-union representation bound, and exactly on a psi that is linear (the identity case).
    np.testing.assert_allclose(warped, original, atol=5e-2)
    identity = curve.evaluate(curve.evaluate(coeffs, grid), phi)
    np.testing.assert_allclose(identity, original, atol=1e-12)
    # Exact statement with decode: a clock built to hit psi(phi) on the resampled curve.
    warped_phi = psi(phi)
    w = jnp.diff(warped_phi)
    new_logits = jnp.log((w - eps) / (1 - 15 * eps))
    np.testing.assert_allclose(clock.clock_nodes(new_logits, eps), warped_phi, atol=1e-12)
    np.testing.assert_allclose(decoder.decode(new_coeffs, new_logits, eps), warped, atol=1e-12)


def test_l_not_equal_h_and_broadcast():
    coeffs = jnp.ones((3, 1, 5, 2))
    logits = jnp.zeros((3, 4, 7))
    out = decoder.decode(coeffs, logits, 1e-4)
    assert out.shape == (3, 4, 8, 2)
    g = jax.grad(lambda c: decoder.decode(c, logits, 1e-4).sum())(coeffs)
    assert g.shape == coeffs.shape
    np.testing.assert_allclose(g.sum(), 3 * 4 * 8 * 2, rtol=1e-5)  # basis rows sum to 1


def test_jit_vmap_equal_no_jit():
    coeffs = jax.random.normal(jax.random.PRNGKey(1), (5, 16, 10))
    logits = jax.random.normal(jax.random.PRNGKey(2), (5, 15))
    eager = decoder.decode(coeffs, logits, 1e-4)
    jitted = jax.jit(decoder.decode, static_argnums=2)(coeffs, logits, 1e-4)
    mapped = jax.vmap(lambda c, v: decoder.decode(c, v, 1e-4))(coeffs, logits)
    np.testing.assert_allclose(jitted, eager, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(mapped, eager, rtol=1e-6, atol=1e-6)
    ge = jax.grad(lambda c, v: jnp.sum(decoder.decode(c, v, 1e-4) ** 2), argnums=(0, 1))(coeffs, logits)
    gj = jax.jit(jax.grad(lambda c, v: jnp.sum(decoder.decode(c, v, 1e-4) ** 2), argnums=(0, 1)))(coeffs, logits)
    for a, b in zip(ge, gj):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    "coeffs, logits, eps, match",
    [
        (np.zeros((16, 2)), np.zeros((15,)), 0.1, "eps must lie in"),
        (np.zeros((1, 2)), np.zeros((15,)), 1e-4, "L >= 2"),
        (np.zeros((16, 2)), np.zeros((0,)), 1e-4, "H >= 2"),
        (np.zeros((3, 16, 2)), np.zeros((4, 15)), 1e-4, "broadcastable"),
        (np.zeros((16, 2)), np.full((15,), np.nan), 1e-4, "logits must be finite"),
    ],
)
def test_bad_input(coeffs, logits, eps, match):
    with pytest.raises(ValueError, match=match):
        decoder.decode(coeffs, logits, eps)


def test_decode_uniform_bad_horizon():
    with pytest.raises(ValueError, match="horizon must be >= 2"):
        decoder.decode_uniform(np.zeros((4, 2)), 1)
