import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import curve


def test_knots_are_interpolated_exactly():
    c = jax.random.normal(jax.random.PRNGKey(0), (5, 3))
    s = jnp.arange(5) / 4.0
    np.testing.assert_allclose(curve.evaluate(c, s), c, atol=1e-6)


def test_midpoints_and_tangent():
    c = jnp.array([[0.0], [1.0], [3.0]])
    s = jnp.array([0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(curve.evaluate(c, s)[:, 0], [0.5, 1.0, 2.0, 3.0], atol=1e-6)
    # right segment at the interior knot s = 0.5, last segment at s = 1
    np.testing.assert_allclose(curve.tangent(c, s)[:, 0], [2.0, 4.0, 4.0, 4.0], atol=1e-6)


def test_basis_rows_sum_to_one_and_reproduce_evaluate():
    c = jax.random.normal(jax.random.PRNGKey(1), (2, 7, 4))
    s = jax.random.uniform(jax.random.PRNGKey(2), (2, 9))
    b = curve.basis(s, 7)
    np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(b @ c, curve.evaluate(c, s), atol=1e-5)


def test_tangent_is_derivative(x64):
    c = jax.random.normal(jax.random.PRNGKey(3), (6, 2), jnp.float64)
    s = jnp.array([0.13, 0.41, 0.77], jnp.float64)  # away from knots 0, .2, .4, ...
    jac = jax.vmap(jax.jacfwd(lambda si: curve.evaluate(c, si[None])[0]))(s)
    np.testing.assert_allclose(jac, curve.tangent(c, s), rtol=1e-12)


def test_broadcast_leading_dims():
    c = jnp.ones((4, 1, 5, 2))
    s = jnp.full((4, 3, 6), 0.3)
    assert curve.evaluate(c, s).shape == (4, 3, 6, 2)


@pytest.mark.parametrize(
    "coeffs, s, match",
    [
        (np.zeros((1, 3)), np.zeros((4,)), "L >= 2"),
        (np.zeros((3,)), np.zeros((4,)), "coeffs must have at least 2 dims"),
        (np.zeros((3, 5, 2)), np.zeros((4, 6)), "broadcastable"),
        (np.zeros((3, 2)), np.array([0.2, 1.5]), r"s must lie in \[0, 1\]"),
        (np.zeros((3, 2)), np.array([0.2, np.nan]), "s must be finite"),
        (np.full((3, 2), np.inf), np.array([0.2]), "coeffs must be finite"),
    ],
)
def test_bad_input(coeffs, s, match):
    with pytest.raises(ValueError, match=match):
        curve.evaluate(coeffs, s)
