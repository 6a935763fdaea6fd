"""The piecewise-linear action curve (SECD Eq. 2).

Knots s_l = l/(L-1), l = 0..L-1, with coefficient rows C_l. Q(s) = sum_l b_l(s) C_l with "hat" basis
functions b_l, i.e. linear interpolation between consecutive knot rows. At a knot the right segment is
used (the last segment at s = 1), which fixes the one-sided tangent Q'(s) there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from secd_jax._validate import check_finite, check_ndim, is_traced


def validate_curve_args(coeffs, s) -> int:
    """Check `coeffs [..., L, Da]` and `s [..., M]`; return L."""
    check_ndim("coeffs", coeffs, 2, "[..., L, Da]")
    check_ndim("s", s, 1, "[..., M]")
    num_knots = jnp.shape(coeffs)[-2]
    if num_knots < 2:
        raise ValueError(f"coeffs must have L >= 2 knots on axis -2; got L = {num_knots}")
    try:
        jnp.broadcast_shapes(jnp.shape(coeffs)[:-2], jnp.shape(s)[:-1])
    except ValueError:
        raise ValueError(
            f"coeffs [..., L, Da] and s [..., M] must have broadcastable leading dims; got "
            f"{list(jnp.shape(coeffs))} and {list(jnp.shape(s))}"
        ) from None
    check_finite("coeffs", coeffs)
    check_finite("s", s)
    if not is_traced(s):
        s_np = jnp.asarray(s)
        if s_np.size and (float(s_np.min()) < 0.0 or float(s_np.max()) > 1.0):
            raise ValueError(f"s must lie in [0, 1]; got range [{float(s_np.min()):g}, {float(s_np.max()):g}]")
    return num_knots


def segment(s: jax.Array, num_knots: int) -> tuple[jax.Array, jax.Array]:
    """Segment index l `[..., M]` (int32, in 0..L-2) and local coordinate t in [0, 1] for each s."""
    scaled = s * (num_knots - 1)
    # A node meant to sit on a knot (e.g. the uniform clock with L = H) lands a few ulps off it in
    # float arithmetic; snap it so Q(knot) == C_l exactly. The snap is straight-through: it moves the
    # value only, so derivatives with respect to s are unchanged.
    nearest = jnp.round(scaled)
    tol = 8.0 * jnp.finfo(scaled.dtype).eps * (num_knots - 1)
    scaled = jnp.where(jnp.abs(scaled - nearest) <= tol, scaled + jax.lax.stop_gradient(nearest - scaled), scaled)
    # floor picks the right segment at an interior knot; the clip puts s = 1 on the last segment.
    idx = jnp.clip(jnp.floor(scaled), 0, num_knots - 2).astype(jnp.int32)
    return idx, scaled - idx.astype(s.dtype)


def _broadcast(coeffs, s):
    lead = jnp.broadcast_shapes(coeffs.shape[:-2], s.shape[:-1])
    return jnp.broadcast_to(coeffs, lead + coeffs.shape[-2:]), jnp.broadcast_to(s, lead + s.shape[-1:])


def gather_rows(coeffs: jax.Array, idx: jax.Array) -> jax.Array:
    """coeffs `[..., L, Da]`, idx `[..., M]` -> rows `[..., M, Da]`."""
    return jnp.take_along_axis(coeffs, idx[..., None], axis=-2)


def evaluate_unchecked(coeffs: jax.Array, s: jax.Array) -> jax.Array:
    """`evaluate` without argument validation (for use inside other validated functions)."""
    coeffs, s = _broadcast(coeffs, s)
    idx, t = segment(s, coeffs.shape[-2])
    left = gather_rows(coeffs, idx)
    right = gather_rows(coeffs, idx + 1)
    t = t[..., None].astype(coeffs.dtype)
    # (1-t) l + t r (not l + t (r - l)) is exact at both ends of a segment, so Q(s = 1) == C_{L-1}.
    return (1.0 - t) * left + t * right


def tangent_unchecked(coeffs: jax.Array, s: jax.Array) -> jax.Array:
    coeffs, s = _broadcast(coeffs, s)
    num_knots = coeffs.shape[-2]
    idx, _ = segment(s, num_knots)
    return (gather_rows(coeffs, idx + 1) - gather_rows(coeffs, idx)) * (num_knots - 1)


def evaluate(coeffs: jax.Array, s: jax.Array) -> jax.Array:
    """Q(s): coeffs `[..., L, Da]`, s `[..., M]` in [0, 1] -> `[..., M, Da]` (Eq. 2)."""
    validate_curve_args(coeffs, s)
    return evaluate_unchecked(jnp.asarray(coeffs), jnp.asarray(s))


def tangent(coeffs: jax.Array, s: jax.Array) -> jax.Array:
    """Q'(s) = (C_{l+1} - C_l)(L-1) on segment l: `[..., M, Da]`."""
    validate_curve_args(coeffs, s)
    return tangent_unchecked(jnp.asarray(coeffs), jnp.asarray(s))


def basis(s: jax.Array, num_knots: int) -> jax.Array:
    """Hat-basis matrix b_l(s) `[..., M, L]` (rows sum to 1); Q(s) = basis @ C."""
    idx, t = segment(s, num_knots)
    left = jax.nn.one_hot(idx, num_knots, dtype=s.dtype)
    right = jax.nn.one_hot(idx + 1, num_knots, dtype=s.dtype)
    return (1.0 - t)[..., None] * left + t[..., None] * right


def uniform_samples(num_samples: int, dtype=jnp.float32) -> jax.Array:
    """Fixed progress samples s_j = j/(J-1), j = 0..J-1 (the curve loss reads Q at these)."""
    if num_samples < 2:
        raise ValueError(f"num_samples must be >= 2; got {num_samples}")
    return jnp.arange(num_samples, dtype=dtype) / (num_samples - 1)
