"""Decoding a curve with a clock into fixed-rate commands (SECD Eq. 5) with the analytic VJP (Eq. 13-16).

    a_hat_h = Q(phi_h),  h = 0..H-1

`decode` carries a `jax.custom_vjp` whose backward pass is the paper's derivation written by hand:

    dL/dC_l   = sum_h b_l(phi_h) g_h                         (Eq. 14)
    dL/dphi_h = < Q'(phi_h), g_h >                           (Eq. 15)
    dL/dv_j   = sum_h dL/dphi_h * alpha pi_j (1{j<h} - sum_{i<h} pi_i)   (Eq. 16)

The last sum is evaluated in O(H) with a reversed cumulative sum instead of forming the H x (H-1)
Jacobian: dL/dv_j = alpha pi_j (sum_{h>j} dphi_h - sum_h dphi_h P_h), P_h = sum_{i<h} pi_i.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from secd_jax import clock as clock_lib
from secd_jax import curve as curve_lib
from secd_jax._validate import check_int


def _check(coeffs, logits, eps):
    horizon, eps = clock_lib.validate_clock_args(logits, eps)
    curve_lib.validate_curve_args(coeffs, jnp.zeros(jnp.shape(logits)[:-1] + (horizon,)))
    return horizon, eps


def decode(coeffs: jax.Array, logits: jax.Array, eps: float) -> jax.Array:
    """Actions `[..., H, Da]` from curve coeffs `[..., L, Da]` and clock logits `[..., H-1]`.

    L and H are independent (L >= 2, H >= 2). Leading dims of coeffs and logits must broadcast.
    """
    _, eps = _check(coeffs, logits, eps)
    return _decode(jnp.asarray(coeffs), jnp.asarray(logits), eps)


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _decode(coeffs, logits, eps):
    return _decode_fwd(coeffs, logits, eps)[0]


def _decode_fwd(coeffs, logits, eps):
    pi = jax.nn.softmax(logits, axis=-1)  # kept for the backward pass (Eq. 16)
    phi = clock_lib.nodes_from_increments(clock_lib.increments_unchecked(logits, eps))
    actions = curve_lib.evaluate_unchecked(coeffs, phi)
    return actions, (coeffs, pi, phi)


def _decode_bwd(eps, residuals, g):
    coeffs, pi, phi = residuals
    num_knots = coeffs.shape[-2]
    horizon = phi.shape[-1]
    alpha = clock_lib.alpha(horizon, eps)
    coeffs_b, phi_b = curve_lib._broadcast(coeffs, phi)
    g = g.astype(coeffs.dtype)

    # Eq. 14: scatter each cotangent row onto its two knots with the hat-basis weights.
    grad_coeffs = jnp.einsum("...hl,...hd->...ld", curve_lib.basis(phi_b, num_knots).astype(g.dtype), g)
    # Leading dims broadcast in the forward pass are summed back out.
    grad_coeffs = _unbroadcast(grad_coeffs, coeffs.shape)

    # Eq. 15: the clock's cotangent through the curve's tangent. phi_0 = 0 and phi_{H-1} = 1 are
    # constants, so their cotangents are dropped (Eq. 16 gives zero rows there).
    dphi = jnp.sum(curve_lib.tangent_unchecked(coeffs_b, phi_b) * g, axis=-1)  # [..., H]
    dphi = dphi.at[..., 0].set(0.0).at[..., -1].set(0.0)

    # Eq. 16 in O(H): suffix[j] = sum_{h > j} dphi_h; weighted = sum_h dphi_h P_h.
    prefix = jnp.concatenate([jnp.zeros_like(pi[..., :1]), jnp.cumsum(pi, axis=-1)], axis=-1)  # P_h [.., H]
    suffix = jnp.flip(jnp.cumsum(jnp.flip(dphi[..., 1:], -1), axis=-1), -1)  # [..., H-1]
    weighted = jnp.sum(dphi * prefix, axis=-1, keepdims=True)
    grad_logits = alpha * pi * (suffix - weighted)
    return grad_coeffs, _unbroadcast(grad_logits.astype(pi.dtype), pi.shape)


def _unbroadcast(x, shape):
    extra = x.ndim - len(shape)
    if extra:
        x = jnp.sum(x, axis=tuple(range(extra)))
    axes = tuple(i for i, (a, b) in enumerate(zip(x.shape, shape)) if b == 1 and a != 1)
    return jnp.sum(x, axis=axes, keepdims=True) if axes else x


_decode.defvjp(_decode_fwd, _decode_bwd)


def decode_reference(coeffs: jax.Array, logits: jax.Array, eps: float) -> jax.Array:
    """The same map as `decode` with plain autodiff (no custom VJP): the tests' reference."""
    horizon, eps = _check(coeffs, logits, eps)
    phi = clock_lib.nodes_from_increments(clock_lib.increments_unchecked(logits, eps))
    return curve_lib.evaluate_unchecked(jnp.asarray(coeffs), phi)


def decode_uniform(coeffs: jax.Array, horizon: int) -> jax.Array:
    """Actions `[..., H, Da]` read at the uniform clock phi_h = h/(H-1) (variant B)."""
    horizon = check_int("horizon", horizon, min_value=2)
    curve_lib.validate_curve_args(coeffs, jnp.zeros((horizon,)))
    coeffs = jnp.asarray(coeffs)
    return curve_lib.evaluate_unchecked(coeffs, clock_lib.uniform_nodes(horizon, coeffs.dtype))
