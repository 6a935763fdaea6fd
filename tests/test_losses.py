import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import alignment, clock, curve, decoder, drifting, losses


def _batch(key, b=3, k=4, h=16, l=16, da=2):
    k1, k2, k3 = jax.random.split(key, 3)
    coeffs = jax.random.normal(k1, (b, k, l, da))
    logits = jax.random.normal(k2, (b, k, h - 1))
    expert = jnp.cumsum(jax.random.normal(k3, (b, h, da)) * 0.1, axis=1)
    return coeffs, logits, expert


def test_clock_loss_interior_only_and_h2():
    phi = jnp.array([[0.0, 0.2, 0.9, 1.0]])
    target = jnp.array([[0.0, 0.3, 0.5, 1.0]])
    np.testing.assert_allclose(losses.clock_loss(phi, target), (0.01 + 0.16) / 2, rtol=1e-6)
    assert float(losses.clock_loss(jnp.array([[0.0, 1.0]]), jnp.array([[0.0, 1.0]]))) == 0.0


def test_objective_terms_match_hand_composition():
    coeffs, logits, expert = _batch(jax.random.PRNGKey(0))
    eps = eta = 1e-4
    actions = decoder.decode(coeffs, logits, eps)
    phi = clock.clock_nodes(logits, eps)
    loss, m = losses.secd_objective(actions, expert, coeffs=coeffs, phi=phi, lambda_clock=0.7, lambda_curve=1.3)
    b, k, h, da = actions.shape
    drift, _ = drifting.drifting_loss(actions.reshape(b, k, -1), expert.reshape(b, 1, -1))
    phi_star = alignment.progress_targets(expert, eps, eta)
    l_clock = np.mean([(phi[i, j, 1:-1] - phi_star[i, 1:-1]) ** 2 for i in range(b) for j in range(k)])
    q_star = alignment.curve_targets(expert, phi_star, h)
    q = curve.evaluate(coeffs, curve.uniform_samples(h))
    l_curve = np.mean([(q[i, j] - q_star[i]) ** 2 for i in range(b) for j in range(k)])
    np.testing.assert_allclose(m["drift_loss"], drift, rtol=1e-6)
    np.testing.assert_allclose(m["clock_loss"], l_clock, rtol=1e-5)
    np.testing.assert_allclose(m["curve_loss"], l_curve, rtol=1e-5)
    np.testing.assert_allclose(loss, drift + 0.7 * l_clock + 1.3 * l_curve, rtol=1e-5)


def test_uniform_clock_curve_loss_is_action_mse():
    coeffs, _, expert = _batch(jax.random.PRNGKey(1))
    actions = decoder.decode_uniform(coeffs, 16)
    _, m = losses.secd_objective(actions, expert, coeffs=coeffs, phi=None, uniform_clock=True, lambda_clock=0.0)
    np.testing.assert_allclose(m["curve_loss"], jnp.mean((actions - expert[:, None]) ** 2), rtol=1e-5)
    assert float(m["clock_loss"]) == 0.0


def test_targets_carry_no_gradient():
    coeffs, logits, expert = _batch(jax.random.PRNGKey(2))

    def f(e):
        actions = decoder.decode(coeffs, logits, 1e-4)
        return losses.secd_objective(actions, e, coeffs=coeffs, phi=clock.clock_nodes(logits, 1e-4))[0]

    np.testing.assert_array_equal(jax.grad(f)(expert), 0.0)


def test_gradients_reach_coeffs_and_logits_and_jit_matches():
    coeffs, logits, expert = _batch(jax.random.PRNGKey(3))

    def f(c, v):
        actions = decoder.decode(c, v, 1e-4)
        return losses.secd_objective(actions, expert, coeffs=c, phi=clock.clock_nodes(v, 1e-4))[0]

    gc, gv = jax.grad(f, argnums=(0, 1))(coeffs, logits)
    assert float(jnp.abs(gc).sum()) > 0 and float(jnp.abs(gv).sum()) > 0
    gcj, gvj = jax.jit(jax.grad(f, argnums=(0, 1)))(coeffs, logits)
    np.testing.assert_allclose(gcj, gc, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(gvj, gv, rtol=1e-4, atol=1e-6)


def test_bad_expert_shape_and_missing_coeffs():
    coeffs, logits, expert = _batch(jax.random.PRNGKey(4))
    actions = decoder.decode(coeffs, logits, 1e-4)
    with pytest.raises(ValueError, match="expert must have shape"):
        losses.secd_objective(actions, expert[:, :8])
    with pytest.raises(ValueError, match="coeffs"):
        losses.secd_objective(actions, expert, coeffs=None, lambda_curve=1.0)
