"""Rotations: round trips, degenerate 6D input, angles near 0 and pi, gradients, MuJoCo agreement."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from secd_jax import rotations as rot


def _random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _assert_rotation(r, atol):
    r = np.asarray(r)
    assert np.all(np.isfinite(r))
    eye = np.broadcast_to(np.eye(3), r.shape)
    np.testing.assert_allclose(np.swapaxes(r, -1, -2) @ r, eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(r.astype(np.float64)), 1.0, atol=atol)


# One compiled program per function, shared by every test (retraced once per dtype).
_q2m = jax.jit(rot.quat_to_matrix)
_m2q = jax.jit(rot.matrix_to_quat)
_6d2m = jax.jit(rot.rot6d_to_matrix)
_m2aa = jax.jit(rot.matrix_to_axis_angle)
_aa2m = jax.jit(rot.axis_angle_to_matrix)


@jax.jit
def _round_trips(q):
    r = rot.quat_to_matrix(q)
    d6 = rot.matrix_to_rot6d(r)
    aa = rot.matrix_to_axis_angle(r)
    return {
        "r": r,
        "d6": d6,
        "from_6d": rot.rot6d_to_matrix(d6),
        "q_back": rot.matrix_to_quat(r),
        "aa": aa,
        "from_aa": rot.axis_angle_to_matrix(aa),
        "q_to_aa": rot.quat_to_axis_angle(q),
        "aa_to_q": rot.axis_angle_to_quat(aa),
    }


def test_round_trips_on_random_rotations():
    q = jnp.asarray(_random_quats(64), jnp.float32).reshape(8, 8, 4)  # leading batch dims
    out = _round_trips(q)
    r = out["r"]
    assert r.shape == (8, 8, 3, 3) and out["d6"].shape == (8, 8, 6)
    _assert_rotation(r, 1e-5)
    np.testing.assert_array_equal(out["d6"][..., :3], r[..., :, 0])
    np.testing.assert_array_equal(out["d6"][..., 3:], r[..., :, 1])
    np.testing.assert_allclose(out["from_6d"], r, atol=1e-5)
    np.testing.assert_allclose(_q2m(out["q_back"]), r, atol=1e-5)
    np.testing.assert_allclose(out["from_aa"], r, atol=1e-5)
    canon = np.where(np.asarray(q)[..., :1] < 0, -np.asarray(q), np.asarray(q))
    np.testing.assert_allclose(out["q_back"], canon, atol=1e-5)
    assert np.all(np.linalg.norm(out["aa"], axis=-1) <= np.pi + 1e-5)
    np.testing.assert_allclose(out["q_to_aa"], out["aa"], atol=1e-5)
    np.testing.assert_allclose(out["aa_to_q"], canon, atol=1e-5)
    # jit == no jit
    np.testing.assert_allclose(rot.rot6d_to_matrix(out["d6"]), out["from_6d"], atol=1e-6)


def test_rot6d_is_gram_schmidt_on_columns():
    a1, a2 = np.array([2.0, 0.0, 0.0]), np.array([1.0, 3.0, 0.0])
    r = np.asarray(_6d2m(np.concatenate([a1, a2]).astype(np.float32)))
    np.testing.assert_allclose(r, np.eye(3), atol=1e-6)  # x normalised, y = a2 minus its x part, z = x cross y


_DEGENERATE_6D = {
    "zeros": [0, 0, 0, 0, 0, 0],
    "first_zero": [0, 0, 0, 0.3, -1, 2],
    "second_zero": [1, 2, 3, 0, 0, 0],
    "parallel": [1, 2, 3, 2, 4, 6],
    "anti_parallel": [1, 2, 3, -0.5, -1, -1.5],
    "near_parallel": [1, 2, 3, 1 + 1e-7, 2, 3],
    "near_parallel_4": [0, 0, 1, 1e-4, 0, 1],  # below the sqrt(eps) threshold in float32: fallback
    "near_parallel_3": [0, 0, 1, 1e-3, 0, 1],  # just above it: the re-projection keeps b1 . b2 ~ eps
    "near_parallel_oblique": [1, 2, 3, 1 + 3e-3, 2, 3],
    "tiny": [1e-12, 0, 0, 0, 1e-12, 0],
    "small": [1e-6, 2e-6, 0, 0, 0, 3e-6],
    "huge": [1e20, 0, 0, 1e20, 1e20, 0],
    "axis_aligned_parallel": [0, 0, 5, 0, 0, -1],
}


def test_rot6d_degenerate_inputs_give_rotations_and_finite_grads():
    x = jnp.asarray(list(_DEGENERATE_6D.values()), jnp.float32)
    _assert_rotation(_6d2m(x), 2e-6)
    w = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3)), jnp.float32)
    grads = jax.jit(jax.vmap(jax.grad(lambda d: jnp.sum(rot.rot6d_to_matrix(d) * w))))(x)
    assert np.all(np.isfinite(np.asarray(grads))), dict(zip(_DEGENERATE_6D, np.asarray(grads)))


def test_rot6d_degenerate_inputs_float64(x64):
    x = jnp.asarray(list(_DEGENERATE_6D.values()), jnp.float64)
    r = _6d2m(x)
    assert r.dtype == jnp.float64
    _assert_rotation(r, 1e-12)
    # valid (non-degenerate) columns are kept: the first column follows a1 whenever a1 is non-zero
    for name in ("second_zero", "parallel", "anti_parallel", "near_parallel"):
        a1 = np.asarray(_DEGENERATE_6D[name][:3], np.float64)
        np.testing.assert_allclose(np.asarray(r[list(_DEGENERATE_6D).index(name)])[:, 0], a1 / np.linalg.norm(a1), atol=1e-12)


_ANGLES = np.array([0.0, 1e-12, 1e-7, 1e-3, 0.02, 1.0, np.pi - 1e-3, np.pi - 1e-8, np.pi])


def test_axis_angle_near_zero_and_near_pi(x64):
    axis = np.array([0.36, -0.48, 0.8])
    aa = axis * _ANGLES[:, None]
    r = np.asarray(_aa2m(aa))
    _assert_rotation(r, 1e-12)
    for i, angle in enumerate(_ANGLES):
        ref = np.zeros(4)
        mujoco.mju_axisAngle2Quat(ref, axis, angle)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, ref)
        np.testing.assert_allclose(r[i], mat.reshape(3, 3), atol=1e-12)
    back = np.asarray(_m2aa(r))
    np.testing.assert_allclose(np.asarray(_aa2m(back)), r, atol=1e-12)
    below_pi = _ANGLES < np.pi - 1e-6  # at exactly pi, +axis and -axis are the same rotation
    np.testing.assert_allclose(back[below_pi], aa[below_pi], atol=1e-10)


def _batched_grad(f, x):
    """Per-row gradient of a fixed random projection of f (traced inside the caller's jit)."""
    out_shape = jax.eval_shape(f, x[0]).shape
    w = jnp.asarray(np.random.default_rng(1).normal(size=out_shape), x.dtype)
    return jax.vmap(jax.grad(lambda v: jnp.sum(f(v) * w)))(x)


_SINGULAR_FNS = (
    rot.axis_angle_to_matrix,
    rot.axis_angle_to_quat,
    rot.matrix_to_quat,
    rot.matrix_to_axis_angle,
    rot.quat_to_matrix,
    rot.quat_to_axis_angle,
)


@jax.jit
def _singular_grads(aa, mats, quats):
    inputs = (aa, aa, mats, mats, quats, quats)
    return {f.__name__: _batched_grad(f, x) for f, x in zip(_SINGULAR_FNS, inputs)}


def test_gradients_finite_at_singular_points():
    aa = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi], [1e-9, 0.0, 0.0], [0.0, 1e-3, 0.0]])
    mats = jnp.asarray([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])], jnp.float32)
    quats = jnp.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0, 0, 0]])
    for name, g in _singular_grads(aa, mats, quats).items():
        assert np.all(np.isfinite(np.asarray(g))), (name, g)
    np.testing.assert_allclose(_q2m(jnp.zeros(4)), np.eye(3))  # zero quaternion -> identity


def test_agrees_with_mujoco(x64):
    qs = _random_quats(20, seed=3)
    ours = np.asarray(_q2m(qs))
    ours_q = np.asarray(_m2q(ours))
    prods = np.asarray(jax.jit(rot.quat_mul)(qs, qs[::-1]))
    for i, q in enumerate(qs):
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        np.testing.assert_allclose(ours[i], mat.reshape(3, 3), atol=1e-14)
        back = np.zeros(4)
        mujoco.mju_mat2Quat(back, mat)
        np.testing.assert_allclose(np.abs(np.dot(ours_q[i], back)), 1.0, atol=1e-12)  # same up to sign
        prod = np.zeros(4)
        mujoco.mju_mulQuat(prod, q, qs[::-1][i])
        np.testing.assert_allclose(prods[i], prod, atol=1e-14)
    # unnormalised input is normalised first
    np.testing.assert_allclose(np.asarray(_q2m(3.0 * qs)), ours, atol=1e-14)


_euler = jax.jit(lambda e, seq: (rot.euler_to_quat(e, seq), rot.euler_to_matrix(e, seq)), static_argnums=1)


@pytest.mark.parametrize("seq", ["xyz", "XYZ", "zyx", "xYz"])
def test_euler_matches_mujoco(x64, seq):
    angles = np.random.default_rng(4).uniform(-np.pi, np.pi, size=(6, 3))
    ours, mats = map(np.asarray, _euler(angles, seq))
    for i, e in enumerate(angles):
        ref = np.zeros(4)
        mujoco.mju_euler2Quat(ref, e, seq)
        np.testing.assert_allclose(np.abs(np.dot(ours[i], ref)), 1.0, atol=1e-12)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, ref)
        np.testing.assert_allclose(mats[i], mat.reshape(3, 3), atol=1e-12)


def test_quat_mul_conj_and_validation():
    q = jnp.asarray(_random_quats(5, seed=5), jnp.float32)
    ident, composed = jax.jit(lambda q: (rot.quat_mul(q, rot.quat_conj(q)), rot.quat_to_matrix(rot.quat_mul(q, q[::-1]))))(q)
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (5, 1)), atol=1e-6)
    # the product composes rotations: R(a b) = R(a) R(b)
    np.testing.assert_allclose(composed, _q2m(q) @ _q2m(q[::-1]), atol=1e-5)
    with pytest.raises(ValueError, match=r"rot6d must have shape \[\.\.\., 6\]"):
        rot.rot6d_to_matrix(jnp.zeros((2, 9)))
    with pytest.raises(ValueError, match=r"matrix must have shape \[\.\.\., 3, 3\]"):
        rot.matrix_to_quat(jnp.zeros((3, 4)))
    with pytest.raises(ValueError, match="seq must be 3 characters"):
        rot.euler_to_quat(jnp.zeros(3), "xyw")
