import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import alignment, clock


@pytest.mark.parametrize("eta", [1e-4, 0.0])
def test_constant_chunk_gives_uniform_clock(eta):
    chunk = jnp.ones((2, 16, 10)) * 0.3
    phi = alignment.progress_targets(chunk, 1e-4, eta)
    assert np.all(np.isfinite(phi))
    np.testing.assert_allclose(phi, np.broadcast_to(clock.uniform_nodes(16), (2, 16)), atol=1e-6)
    # gradients through the targets stay finite at r = 0 (the safe norm)
    g = jax.grad(lambda a: alignment.progress_targets(a, 1e-4, eta).sum())(chunk)
    assert np.all(np.isfinite(g))


def test_hand_worked_example(x64):
    # 1-D chunk, H = 4: steps 0 -> 1 -> 1 -> 3 give r = (1, 0, 2).
    a = jnp.array([[0.0], [1.0], [1.0], [3.0]])
    eps, eta = 0.01, 0.1
    alpha = 1 - 3 * eps
    mass = np.array([1.1, 0.1, 2.1])
    w = eps + alpha * mass / mass.sum()
    expected = np.concatenate([[0.0], np.cumsum(w)[:-1], [1.0]])
    np.testing.assert_allclose(alignment.progress_targets(a, eps, eta), expected, rtol=1e-12)
    # curve target at J = 4 samples s = 0, 1/3, 2/3, 1 on the polyline through (phi*_h, a_h)
    q = np.asarray(alignment.curve_targets(a, expected, 4))[:, 0]
    s = np.arange(4) / 3
    np.testing.assert_allclose(q, np.interp(s, expected, a[:, 0]), rtol=1e-12)


def test_uniform_phi_star_reproduces_chunk():
    a = jax.random.normal(jax.random.PRNGKey(0), (3, 16, 10))
    phi = jnp.broadcast_to(clock.uniform_nodes(16), (3, 16))
    np.testing.assert_allclose(alignment.curve_targets(a, phi, 16), a, atol=1e-6)


def test_curve_target_matches_numpy_interp_random(x64):
    a = jax.random.normal(jax.random.PRNGKey(1), (5, 16, 3), jnp.float64)
    phi = alignment.progress_targets(a, 1e-4, 1e-4)
    q = np.asarray(alignment.curve_targets(a, phi, 9))
    s = np.arange(9) / 8
    for b in range(5):
        for d in range(3):
            np.testing.assert_allclose(q[b, :, d], np.interp(s, np.asarray(phi[b]), np.asarray(a[b, :, d])), atol=1e-12)


def test_fast_motion_advances_the_clock():
    # all motion in the first half -> phi* reaches ~1 by the middle
    a = jnp.concatenate([jnp.linspace(0, 1, 9)[:, None], jnp.ones((7, 1))], axis=0)
    phi = np.asarray(alignment.progress_targets(a, 1e-4, 1e-4))
    assert phi[8] > 0.99 and np.all(np.diff(phi) > 0)


@pytest.mark.parametrize(
    "actions, eps, eta, match",
    [
        (np.zeros((1, 3)), 1e-4, 1e-4, "H >= 2"),
        (np.zeros((4,)), 1e-4, 1e-4, "actions must have at least 2 dims"),
        (np.zeros((4, 2)), 0.5, 1e-4, "eps must lie in"),
        (np.zeros((4, 2)), 1e-4, -1.0, "eta must lie in"),
        (np.full((4, 2), np.nan), 1e-4, 1e-4, "actions must be finite"),
    ],
)
def test_bad_input(actions, eps, eta, match):
    with pytest.raises(ValueError, match=match):
        alignment.progress_targets(actions, eps, eta)


def test_curve_targets_bad_phi_shape():
    with pytest.raises(ValueError, match="phi_star must have shape"):
        alignment.curve_targets(np.zeros((4, 2)), np.zeros((5,)), 4)
    with pytest.raises(ValueError, match="num_samples must be >= 2"):
        alignment.curve_targets(np.zeros((4, 2)), np.linspace(0, 1, 4), 1)


# ------------------------------------------------------------------ the alignment optimum's decode
def _chunk_with_a_gripper_flip(h=16, flip=8, speed=1.0):
    """A set-point moving at constant speed with a gripper command that flips -1 -> 1 at step `flip`:
    the flip takes most of the clock's progress, as at a Cup Place grasp. [H, 4]"""
    t = np.arange(h, dtype=np.float32)
    pos = speed * np.stack([0.01 * t, 0.02 * t, -0.005 * t], -1)
    grip = np.where(t >= flip, 1.0, -1.0).astype(np.float32)[:, None]
    return jnp.asarray(np.concatenate([pos, grip], -1))


def test_target_decode_is_exact_for_a_uniform_clock_and_for_constant_speed():
    a = _chunk_with_a_gripper_flip()
    uniform = clock.uniform_nodes(16)
    np.testing.assert_allclose(alignment.target_decode(a, uniform, 16, 16), a, atol=1e-6)  # variant B
    ramp = jnp.linspace(0.0, 1.0, 16)[:, None] * jnp.array([1.0, -2.0, 0.5])  # constant speed: phi* uniform
    phi = alignment.progress_targets(ramp, 1e-4, 1e-4)
    np.testing.assert_allclose(alignment.target_decode(ramp, phi, 16, 16), ramp, atol=1e-5)


def test_target_decode_cuts_the_corners_of_flip_chunks_and_more_knots_cut_less():
    """With the paper's L = J = H the optimum of the clock and curve losses decodes off the expert chunks
    where the clock spends its progress on the gripper flip; more knots and samples cut less (on
    average over where the flip falls: one chunk's error depends on where its corners meet the knots)."""
    a = jnp.stack([_chunk_with_a_gripper_flip(flip=f, speed=v) for f in range(2, 15) for v in (0.5, 1.0, 2.0)])
    phi = alignment.progress_targets(a, 1e-4, 1e-4)  # [N, H]
    assert float(jnp.min(jnp.max(jnp.diff(phi), -1))) > 0.5  # the flip takes most of the progress
    err = {n: float(jnp.mean(jnp.abs(alignment.target_decode(a, phi, n, n) - a)[..., :3])) for n in (16, 32, 64)}
    assert err[16] > 1e-4 and err[32] < 0.75 * err[16] and err[64] < 0.75 * err[32], err
    # L != J: the least-squares knots through the J samples (and each chunk decodes on its own)
    lsq = alignment.target_decode(a, phi, 16, 32)
    assert lsq.shape == a.shape and float(jnp.mean(jnp.abs(lsq - a)[..., :3])) < 2 * err[16]
    np.testing.assert_allclose(alignment.target_decode(a[3], phi[3], 16, 32), lsq[3], atol=1e-5)
