"""Rotation representations: 6D, rotation matrices, axis-angle, quaternions (wxyz), Euler angles.

Conventions:
- Matrices R [..., 3, 3] act on column vectors (x_world = R x_body), like MuJoCo's xmat.
- 6D [..., 6] = the first two COLUMNS of R: concat(R[:, 0], R[:, 1]) (SECD's action parameterisation,
  the paper's training settings). Back to R by Gram-Schmidt.
- Quaternions [..., 4] are (w, x, y, z), Hamilton product, MuJoCo's convention; functions returning
  quaternions give the representative with w >= 0.
- Axis-angle [..., 3] = unit axis * angle, angle in [0, pi].
- Euler sequences follow MuJoCo's `eulerseq`: lowercase axes rotate with the frame (intrinsic),
  uppercase axes stay fixed (extrinsic).

Every function is batched over leading dims, jittable, and safe on degenerate input: zero or parallel
6D columns, zero quaternions, angles near 0 and pi give valid outputs with finite gradients (the
"double where" pattern keeps the untaken branch of every `where` NaN-free).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "axis_angle_to_quat",
    "quat_to_axis_angle",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_mul",
    "quat_conj",
    "euler_to_quat",
    "euler_to_matrix",
]


def _as_float(name: str, x: Any, last: tuple[int, ...]) -> jax.Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.ndim < len(last) or tuple(x.shape[x.ndim - len(last):]) != last:
        want = "[..., " + ", ".join(map(str, last)) + "]"
        raise ValueError(f"{name} must have shape {want}; got {list(x.shape)}")
    return x


def _dot(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.sum(a * b, axis=-1, keepdims=True)


def _safe_unit(v: jax.Array) -> tuple[jax.Array, jax.Array]:
    """v / |v| and a mask [..., 1], False where v is (numerically) zero; NaN-free values and gradients.

    v is first divided by its largest |component| so neither huge (1e20 in float32) nor tiny (1e-15)
    vectors overflow or underflow when squared. max|v| <= sqrt(smallest normal) (~1e-19 in float32)
    counts as zero, which keeps the 1/max|v| factor of the gradient finite.
    """
    m = jnp.max(jnp.abs(v), axis=-1, keepdims=True)
    ok = m > float(np.sqrt(np.finfo(v.dtype).tiny))
    s = v / jnp.where(ok, m, 1.0)
    n2 = _dot(s, s)
    return s / jnp.sqrt(jnp.where(ok, n2, 1.0)), ok


# ------------------------------------------------------------------------------------------- 6D


def rot6d_to_matrix(rot6d: Any) -> jax.Array:
    """rot6d [..., 6] -> R [..., 3, 3] by Gram-Schmidt on the two columns, safe on degenerate input.

    A (numerically) zero first column (max |component| < ~1e-19 in float32, ~1e-154 in float64) is
    replaced by e_x. A second column that is zero or
    within sqrt(machine eps) of parallel to the first (sin(angle) < 3.5e-4 in float32) is replaced by
    the coordinate axis least aligned with the first column. The output is always orthonormal with
    det +1, and gradients are finite everywhere (zero through a replaced column).
    """
    x = _as_float("rot6d", rot6d, (6,))
    dt = x.dtype
    a1, a2 = x[..., :3], x[..., 3:]

    b1, ok1 = _safe_unit(a1)
    b1 = jnp.where(ok1, b1, jnp.array([1.0, 0.0, 0.0], dt))

    a2n, ok2 = _safe_unit(a2)
    u = a2n - _dot(b1, a2n) * b1
    # Projecting twice ("twice is enough") removes the rounding the first projection leaves along b1
    # when a2 is nearly parallel to it, so b1 . b2 stays at machine precision.
    u = u - _dot(b1, u) * b1
    ok = ok2 & (_dot(u, u) > jnp.finfo(dt).eps)

    # Fallback: the canonical axis with the smallest |component| along b1 has |b1 . e| <= 1/sqrt(3), so
    # its projection has norm >= sqrt(2/3) and the fallback is well conditioned.
    e = jax.nn.one_hot(jnp.argmin(jnp.abs(b1), axis=-1), 3, dtype=dt)
    f = e - _dot(b1, e) * b1
    b2 = jnp.where(ok, u, f)
    b2 = b2 / jnp.sqrt(_dot(b2, b2))  # both branches have norm >= sqrt(eps): no guard needed
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def matrix_to_rot6d(matrix: Any) -> jax.Array:
    """R [..., 3, 3] -> rot6d [..., 6] = concat(R[..., :, 0], R[..., :, 1])."""
    r = _as_float("matrix", matrix, (3, 3))
    return jnp.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


# ----------------------------------------------------------------------------------- axis-angle


def _skew(v: jax.Array) -> jax.Array:
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


# Below this squared angle the Taylor series (to theta^4) is exact to machine precision in float64.
_SMALL_SQ = 1e-4


def axis_angle_to_matrix(axis_angle: Any) -> jax.Array:
    """axis_angle [..., 3] -> R [..., 3, 3] by Rodrigues: I + (sin t / t) K + ((1 - cos t) / t^2) K^2."""
    v = _as_float("axis_angle", axis_angle, (3,))
    t2 = jnp.sum(v * v, axis=-1)[..., None, None]
    small = t2 < _SMALL_SQ
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1 - t2 / 6 + t2 * t2 / 120, jnp.sin(t) / t)
    half = jnp.sin(t / 2) / (t / 2)  # (1 - cos t) / t^2 = (sin(t/2) / (t/2))^2 / 2 without cancellation
    b = jnp.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, 0.5 * half * half)
    k = _skew(v)
    return jnp.eye(3, dtype=v.dtype) + a * k + b * (k @ k)


def axis_angle_to_quat(axis_angle: Any) -> jax.Array:
    """axis_angle [..., 3] -> unit quaternion [..., 4] (w >= 0 for angles <= pi)."""
    v = _as_float("axis_angle", axis_angle, (3,))
    t2 = jnp.sum(v * v, axis=-1, keepdims=True)
    small = t2 < _SMALL_SQ
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    s = jnp.where(small, 0.5 - t2 / 48 + t2 * t2 / 3840, jnp.sin(t / 2) / t)  # sin(t/2) / t
    w = jnp.where(small, 1 - t2 / 8 + t2 * t2 / 384, jnp.cos(t / 2))
    return jnp.concatenate([w, s * v], axis=-1)


def quat_to_axis_angle(quat: Any) -> jax.Array:
    """quat [..., 4] (any norm; zero -> identity) -> axis_angle [..., 3] with angle in [0, pi]."""
    q = _canonical(_normalize_quat(_as_float("quat", quat, (4,))))
    w, v = q[..., :1], q[..., 1:]
    n2 = _dot(v, v)
    # 2 atan2(|v|, w) / |v| has no cancellation, so the series is only needed very close to |v| = 0.
    small = n2 < 1e-8
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    # angle / |v| = 2 atan2(|v|, w) / |v|; for small |v| (w ~ 1) its series 2/w - (2/3) |v|^2 / w^3.
    w_safe = jnp.where(small, w, 1.0)
    factor = jnp.where(small, 2 / w_safe - (2.0 / 3.0) * n2 / w_safe**3 + 0.4 * n2 * n2 / w_safe**5, 2 * jnp.arctan2(n, w) / n)
    return factor * v


def matrix_to_axis_angle(matrix: Any) -> jax.Array:
    """R [..., 3, 3] -> axis_angle [..., 3] (through the quaternion: accurate near 0 and near pi)."""
    return quat_to_axis_angle(matrix_to_quat(matrix))


# ---------------------------------------------------------------------------------- quaternions


def _normalize_quat(q: jax.Array) -> jax.Array:
    u, ok = _safe_unit(q)
    return jnp.where(ok, u, jnp.array([1.0, 0.0, 0.0, 0.0], q.dtype))


def _canonical(q: jax.Array) -> jax.Array:
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_matrix(quat: Any) -> jax.Array:
    """quat [..., 4] wxyz -> R [..., 3, 3]. The quaternion is normalised first (zero -> identity),
    so raw network outputs are fine; for unit input this is MuJoCo's mju_quat2Mat."""
    q = _normalize_quat(_as_float("quat", quat, (4,)))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    rows = [
        [ww + xx - yy - zz, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), ww - xx + yy - zz, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), ww - xx - yy + zz],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def matrix_to_quat(matrix: Any) -> jax.Array:
    """R [..., 3, 3] -> unit quaternion [..., 4] wxyz with w >= 0 (Shepperd's method, branch-free).

    Of the four candidate formulas the one with the largest denominator (|w|, |x|, |y| or |z| >= 1/2)
    is selected, so the result is accurate for every rotation, including angles near pi.
    """
    r = _as_float("matrix", matrix, (3, 3))
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2 for a rotation matrix. The chosen one is >= 1 (they sum to 4), so
    # clamping at 0.01 never changes it but keeps sqrt's gradient finite on the discarded branches.
    t = jnp.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1
    )
    t = jnp.maximum(t, 0.01)
    cands = jnp.stack(
        [
            jnp.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
            jnp.stack([m21 - m12, t[..., 1], m10 + m01, m02 + m20], -1),
            jnp.stack([m02 - m20, m10 + m01, t[..., 2], m12 + m21], -1),
            jnp.stack([m10 - m01, m20 + m02, m21 + m12, t[..., 3]], -1),
        ],
        axis=-2,
    ) / (2 * jnp.sqrt(t))[..., None]
    pick = jax.nn.one_hot(jnp.argmax(t, axis=-1), 4, dtype=r.dtype)
    q = jnp.sum(cands * pick[..., None], axis=-2)
    return _canonical(_normalize_quat(q))


def quat_mul(a: Any, b: Any) -> jax.Array:
    """Hamilton product a * b of wxyz quaternions [..., 4] (broadcast); rotation b then a, like mju_mulQuat."""
    a = _as_float("a", a, (4,))
    b = _as_float("b", b, (4,))
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(quat: Any) -> jax.Array:
    """(w, -x, -y, -z); the inverse rotation for a unit quaternion."""
    q = _as_float("quat", quat, (4,))
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


# ---------------------------------------------------------------------------------------- Euler


_AXIS = {"x": 0, "y": 1, "z": 2}


def euler_to_quat(euler: Any, seq: str = "xyz") -> jax.Array:
    """euler [..., 3] (radians) -> quat [..., 4], MuJoCo's eulerseq rules (mju_euler2Quat):
    for each axis in `seq`, lowercase post-multiplies (rotating frame), uppercase pre-multiplies."""
    if not isinstance(seq, str) or len(seq) != 3 or any(c.lower() not in _AXIS for c in seq):
        raise ValueError(f"seq must be 3 characters from 'xyzXYZ'; got {seq!r}")
    e = _as_float("euler", euler, (3,))
    q = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], e.dtype), e.shape[:-1] + (4,))
    for i, c in enumerate(seq):
        half = e[..., i] / 2
        axis = jax.nn.one_hot(_AXIS[c.lower()], 3, dtype=e.dtype)
        rot = jnp.concatenate([jnp.cos(half)[..., None], jnp.sin(half)[..., None] * axis], axis=-1)
        q = quat_mul(q, rot) if c.islower() else quat_mul(rot, q)
    return _canonical(q)


def euler_to_matrix(euler: Any, seq: str = "xyz") -> jax.Array:
    """euler [..., 3] -> R [..., 3, 3] (see `euler_to_quat` for the sequence convention)."""
    return quat_to_matrix(euler_to_quat(euler, seq))
