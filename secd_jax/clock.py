"""The monotone execution clock (SECD Eq. 3-4) and its analytic Jacobian (Eq. 16).

A clock is parameterised by H-1 logits v. With alpha = 1 - (H-1) eps and pi = softmax(v):

    w_h   = eps + alpha * pi_h              h = 0..H-2          (increments, each >= eps)
    phi_0 = 0,  phi_h = sum_{j<h} w_j       h = 0..H-1          (nodes; phi_{H-1} = 1 exactly)

so phi is strictly increasing from 0 to 1 and is shared by every action coordinate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from secd_jax._validate import check_finite, check_float, check_ndim


def validate_clock_args(logits, eps: float) -> tuple[int, float]:
    """Check `logits [..., H-1]` and `eps`; return (H, eps). Raises ValueError naming the argument."""
    check_ndim("logits", logits, 1, "[..., H-1]")
    n_inc = jnp.shape(logits)[-1]
    if n_inc < 1:
        raise ValueError(f"logits must have H-1 >= 1 entries on its last axis (H >= 2); got H = {n_inc + 1}")
    horizon = n_inc + 1
    eps = check_float("eps", eps, low=0.0, high=1.0 / (horizon - 1), high_inclusive=False)
    check_finite("logits", logits)
    return horizon, eps


def alpha(horizon: int, eps: float) -> float:
    """alpha = 1 - (H-1) eps: the mass the softmax shares out above the floor eps (Eq. 3)."""
    return 1.0 - (horizon - 1) * eps


def clock_increments(logits: jax.Array, eps: float) -> jax.Array:
    """Increments w `[..., H-1]` from logits `[..., H-1]` (Eq. 3); every w_h >= eps, sum = 1."""
    validate_clock_args(logits, eps)
    return increments_unchecked(logits, eps)


def increments_unchecked(logits: jax.Array, eps: float) -> jax.Array:
    """Eq. 3 without argument checks (inside jit): w = eps + (1 - (H-1) eps) softmax(v), `[..., H-1]`.

    The ONE place the clock map is written: training (policies/secd.py), the decoder's forward and
    reference, and `secd-gradcheck` all call it, so the gradient check tests what training runs.
    """
    horizon = logits.shape[-1] + 1
    return eps + alpha(horizon, eps) * jax.nn.softmax(logits, axis=-1)


def nodes_from_increments(w: jax.Array) -> jax.Array:
    """phi `[..., H]` from increments `[..., H-1]`: phi_0 = 0, cumulative sums, phi_{H-1} = 1 exactly.

    The last node is set to 1 rather than summed so that float round-off never moves the chunk's
    endpoint; its derivative is zero either way (Eq. 16 with sum_i pi_i = 1).
    """
    inner = jnp.cumsum(w[..., :-1], axis=-1)
    zero = jnp.zeros(w.shape[:-1] + (1,), w.dtype)
    one = jnp.ones(w.shape[:-1] + (1,), w.dtype)
    return jnp.concatenate([zero, inner, one], axis=-1)


def clock_nodes(logits: jax.Array, eps: float) -> jax.Array:
    """Clock nodes phi `[..., H]` from logits `[..., H-1]` (Eq. 4)."""
    horizon, eps = validate_clock_args(logits, eps)
    return nodes_from_increments(increments_unchecked(logits, eps))


def uniform_nodes(horizon: int, dtype=jnp.float32) -> jax.Array:
    """The uniform clock phi_h = h/(H-1), `[H]` (variant B; also zero logits)."""
    if horizon < 2:
        raise ValueError(f"horizon must be >= 2; got {horizon}")
    return jnp.arange(horizon, dtype=dtype) / (horizon - 1)


def clock_jacobian(logits: jax.Array, eps: float) -> jax.Array:
    """d phi_h / d v_j `[..., H, H-1]`, Eq. 16 written out (no autodiff).

        d phi_h / d v_j = alpha * pi_j * (1{j < h} - sum_{i<h} pi_i)
    """
    horizon, eps = validate_clock_args(logits, eps)
    pi = jax.nn.softmax(logits, axis=-1)  # [..., H-1]
    zero = jnp.zeros(pi.shape[:-1] + (1,), pi.dtype)
    # P_h = sum_{i<h} pi_i for h = 0..H-1; P_{H-1} = 1 exactly (the last node is the constant 1).
    prefix = jnp.concatenate([zero, jnp.cumsum(pi[..., :-1], axis=-1), jnp.ones_like(zero)], axis=-1)
    h = jnp.arange(horizon)[:, None]
    j = jnp.arange(horizon - 1)[None, :]
    indicator = (j < h).astype(pi.dtype)  # [H, H-1]
    return alpha(horizon, eps) * pi[..., None, :] * (indicator - prefix[..., :, None])
