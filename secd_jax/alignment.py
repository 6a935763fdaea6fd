"""Demonstration alignment targets (SECD Eq. 7-8), computed from normalised expert chunks.

Progress target: r_h = ||a*_{h+1} - a*_h||_2, w*_h = eps + alpha (r_h + eta) / sum_j (r_j + eta),
phi* = cumulative sum with phi*_0 = 0 (and phi*_{H-1} = 1 exactly). Where the expert moves fast the clock
advances fast. Curve target: the polyline through (phi*_h, a*_h), read at s_j = j/(J-1).
Targets are data: they carry no gradient (callers should treat them as constants).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from secd_jax import clock as clock_lib
from secd_jax import curve as curve_lib
from secd_jax._validate import check_finite, check_float, check_hparam, check_int, check_ndim

_TINY = 1e-12


def _safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm that is exactly 0 (with zero gradient, not NaN) at x = 0."""
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _validate_actions(actions, eps):
    check_ndim("actions", actions, 2, "[..., H, Da]")
    horizon = jnp.shape(actions)[-2]
    if horizon < 2:
        raise ValueError(f"actions must have H >= 2 steps on axis -2; got H = {horizon}")
    eps = check_float("eps", eps, low=0.0, high=1.0 / (horizon - 1), high_inclusive=False)
    check_finite("actions", actions)
    return horizon, eps


def progress_targets(actions: jax.Array, eps: float, eta: float) -> jax.Array:
    """phi* `[..., H]` from a normalised expert chunk `[..., H, Da]` (Eq. 7-8)."""
    horizon, eps = _validate_actions(actions, eps)
    eta = check_hparam("eta", eta, low=0.0)  # traced when a sweep maps it
    actions = jnp.asarray(actions)
    speed = _safe_norm(jnp.diff(actions, axis=-2), axis=-1)  # r_h [..., H-1]
    mass = speed + eta
    total = jnp.sum(mass, axis=-1, keepdims=True)
    # A constant chunk with eta = 0 has zero total motion: fall back to the uniform share 1/(H-1).
    share = jnp.where(total > 0, mass / jnp.where(total > 0, total, 1.0), 1.0 / (horizon - 1))
    w_star = eps + clock_lib.alpha(horizon, eps) * share
    return clock_lib.nodes_from_increments(w_star)


def curve_targets(actions: jax.Array, phi_star: jax.Array, num_samples: int) -> jax.Array:
    """Q*(s_j) `[..., J, Da]`: the polyline through (phi*_h, a*_h) read at s_j = j/(J-1)."""
    horizon, _ = _validate_actions(actions, 0.0)
    num_samples = check_int("num_samples", num_samples, min_value=2)
    if jnp.shape(phi_star)[-1:] != (horizon,):
        raise ValueError(f"phi_star must have shape [..., {horizon}] to match actions; got {list(jnp.shape(phi_star))}")
    check_finite("phi_star", phi_star)
    actions = jnp.asarray(actions)
    phi_star = jnp.asarray(phi_star, actions.dtype)
    lead = jnp.broadcast_shapes(actions.shape[:-2], phi_star.shape[:-1])
    actions = jnp.broadcast_to(actions, lead + actions.shape[-2:])
    phi_star = jnp.broadcast_to(phi_star, lead + phi_star.shape[-1:])
    s = curve_lib.uniform_samples(num_samples, actions.dtype)  # [J]
    # Segment of each s_j: the last h with phi*_h <= s_j (phi* is increasing), clipped to 0..H-2.
    below = (phi_star[..., None, :] <= s[:, None]).astype(jnp.int32)  # [..., J, H]
    idx = jnp.clip(jnp.sum(below, axis=-1) - 1, 0, horizon - 2)  # [..., J]
    left_phi = jnp.take_along_axis(phi_star, idx, axis=-1)
    right_phi = jnp.take_along_axis(phi_star, idx + 1, axis=-1)
    t = (s - left_phi) / jnp.maximum(right_phi - left_phi, _TINY)
    left = curve_lib.gather_rows(actions, idx)
    right = curve_lib.gather_rows(actions, idx + 1)
    return left + jnp.clip(t, 0.0, 1.0)[..., None] * (right - left)


def target_decode(actions: jax.Array, phi_star: jax.Array, num_knots: int, num_samples: int) -> jax.Array:
    """What the alignment losses' own optimum decodes to: `[..., H, Da]`.

    The clock loss is zero at phi = phi*; the curve loss is smallest at the knots C `[L, Da]` that fit
    Q*(s_j) (`curve_targets`, J samples) best in least squares on the hat basis (exactly Q*(s_j) when
    L = J, whose knots and samples coincide). This returns Q_C(phi*_h). Where it differs from the
    expert chunk `actions`, the alignment terms pull the decoded actions away from what the drifting
    term pulls them to: the polyline through (phi*_h, a*_h) has its corners at phi*, the curve's at
    s_l = l/(L-1), and corners that fall between knots are cut. With a uniform clock and L = J = H
    (variant B) it is exact.
    """
    num_knots = check_int("num_knots", num_knots, min_value=2)
    q_star = curve_targets(actions, phi_star, num_samples)  # [..., J, Da]
    if num_knots == num_samples:
        knots = q_star
    else:
        basis = curve_lib.basis(curve_lib.uniform_samples(num_samples, q_star.dtype), num_knots)  # [J, L]
        knots = jnp.einsum("lj,...jd->...ld", jnp.linalg.pinv(basis), q_star)
    return curve_lib.evaluate_unchecked(knots, jnp.asarray(phi_star, q_star.dtype))
