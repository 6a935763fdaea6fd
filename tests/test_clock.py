import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import clock


def _logits(h, seed, batch=(3,)):
    return jax.random.normal(jax.random.PRNGKey(seed), batch + (h - 1,)) * 2.0


@pytest.mark.parametrize("h", [2, 3, 4, 16, 33])
def test_nodes_are_a_monotone_clock(h):
    eps = 1e-3 if h < 33 else 1e-4
    v = _logits(h, h)
    phi = np.asarray(clock.clock_nodes(v, eps))
    w = np.asarray(clock.clock_increments(v, eps))
    assert phi.shape == (3, h) and w.shape == (3, h - 1)
    assert np.all(phi[:, 0] == 0.0) and np.all(phi[:, -1] == 1.0)
    assert np.all(np.diff(phi, axis=-1) > 0)
    assert np.all(w >= eps * (1 - 1e-6))
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-6)


def test_zero_logits_give_uniform_clock():
    phi = clock.clock_nodes(jnp.zeros((15,)), 1e-4)
    np.testing.assert_allclose(phi, clock.uniform_nodes(16), atol=1e-7)


def _nodes_plain(v, eps):
    # Eq. 4 summed all the way (no pinned endpoint), as an independent reference.
    h = v.shape[-1] + 1
    w = eps + (1 - (h - 1) * eps) * jax.nn.softmax(v)
    return jnp.concatenate([jnp.zeros(1, v.dtype), jnp.cumsum(w)])


@pytest.mark.parametrize("h", [3, 4, 16, 33])
def test_eq16_matches_autodiff_and_finite_differences(h, x64):
    eps = 1e-4
    v = jax.random.normal(jax.random.PRNGKey(h), (h - 1,), jnp.float64)
    analytic = np.asarray(clock.clock_jacobian(v, eps))
    auto = np.asarray(jax.jacfwd(lambda u: clock.clock_nodes(u, eps))(v))
    step = 1e-5
    shifts = step * jnp.eye(h - 1, dtype=v.dtype)
    plain = jax.vmap(lambda u: _nodes_plain(u, eps))
    fd = np.asarray((plain(v + shifts) - plain(v - shifts)) / (2 * step)).T  # [H, H-1]
    scale = np.abs(analytic).max()
    assert np.abs(analytic - auto).max() / scale < 1e-8
    assert np.abs(analytic - fd).max() / scale < 1e-8
    assert analytic.shape == (h, h - 1)
    # Rows of the pinned endpoints are exactly zero.
    assert np.all(analytic[0] == 0) and np.abs(analytic[-1]).max() < 1e-15


def test_jacobian_batched_and_jit(x64):
    v = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 7), jnp.float64)
    jac = clock.clock_jacobian(v, 1e-4)
    assert jac.shape == (2, 5, 8, 7)
    np.testing.assert_allclose(jax.jit(clock.clock_jacobian, static_argnums=1)(v, 1e-4), jac, rtol=1e-12, atol=1e-15)
    one = jax.jacfwd(lambda u: clock.clock_nodes(u, 1e-4))(v[1, 3])
    np.testing.assert_allclose(jac[1, 3], one, atol=1e-14)


def test_jit_equals_no_jit():
    v = _logits(16, 1, (4,))
    f = jax.jit(clock.clock_nodes, static_argnums=1)
    np.testing.assert_array_equal(f(v, 1e-4), clock.clock_nodes(v, 1e-4))


@pytest.mark.parametrize(
    "logits, eps, match",
    [
        (np.zeros((15,)), 1.0 / 15, r"eps must lie in \[0, 0.0666667\)"),
        (np.zeros((15,)), 0.5, "eps"),
        (np.zeros((15,)), -1e-3, "eps"),
        (np.zeros((0,)), 1e-4, "H >= 2"),
        (np.zeros(()), 1e-4, "logits must have at least 1 dims"),
        (np.array([0.0, np.nan, 0.0]), 1e-4, "logits must be finite"),
        (np.zeros((3,)), float("nan"), "eps must be finite"),
    ],
)
def test_bad_input(logits, eps, match):
    with pytest.raises(ValueError, match=match):
        clock.clock_nodes(logits, eps)
    with pytest.raises(ValueError, match=match):
        clock.clock_jacobian(logits, eps)
