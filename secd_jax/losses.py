"""SECD's training objective (Eq. 9-12): drifting on decoded actions plus clock and curve alignment.

    L = L_drift + lambda_phi * L_clock + lambda_Q * L_curve

L_clock and L_curve are averaged over the batch AND the K generated candidates; their targets come
from the paired expert chunk (`secd_jax.alignment`) and are shared by the K candidates of a group.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from secd_jax import alignment, clock, curve, drifting


def clock_loss(phi: jax.Array, phi_star: jax.Array) -> jax.Array:
    """Eq. 10: mean over interior nodes h = 1..H-2 of (phi_h - phi*_h)^2, then over all leading dims.

    phi `[..., H]` (e.g. `[B, K, H]`) and phi_star broadcastable to it (e.g. `[B, 1, H]`). The endpoints
    are fixed at 0 and 1, so H = 2 has no interior node and the loss is 0.
    """
    phi_star = jax.lax.stop_gradient(phi_star)
    if phi.shape[-1] <= 2:
        return jnp.zeros((), phi.dtype)
    return jnp.mean((phi[..., 1:-1] - phi_star[..., 1:-1]) ** 2)


def curve_loss(curve_samples: jax.Array, curve_star: jax.Array) -> jax.Array:
    """Eq. 11: 1/(J Da) sum_j ||Q(s_j) - Q*(s_j)||^2, averaged over leading dims. `[..., J, Da]`."""
    return jnp.mean((curve_samples - jax.lax.stop_gradient(curve_star)) ** 2)


def total_loss(drift_term: jax.Array, clock_term: jax.Array, curve_term: jax.Array, lambda_clock: float, lambda_curve: float):
    """Eq. 12."""
    return drift_term + lambda_clock * clock_term + lambda_curve * curve_term


def secd_objective(
    actions: jax.Array,
    expert: jax.Array,
    *,
    coeffs: jax.Array | None = None,
    phi: jax.Array | None = None,
    eps: float = 1e-4,
    eta: float = 1e-4,
    lambda_clock: float = 1.0,
    lambda_curve: float = 1.0,
    num_curve_samples: int | None = None,
    temperatures=drifting.DEFAULT_TEMPERATURES,
    per_timestep: bool = False,
    uniform_clock: bool = False,
    axis_name: str | None = None,
    affinity_floor: float = drifting.AFFINITY_FLOOR,
):
    """The full objective for one batch.

    Args:
      actions: decoded normalised actions `[B, K, H, Da]` (differentiable).
      expert: the paired normalised expert chunks `[B, H, Da]` (the drifting positives).
      coeffs: curve knots `[B, K, L, Da]`, needed when lambda_curve > 0.
      phi: predicted clock `[B, K, H]`, needed when lambda_clock > 0 (None for a fixed clock).
      num_curve_samples: J (defaults to H).
      uniform_clock: the decoder uses the fixed clock h/(H-1) (variant B); the curve target is then
        read on the uniform progress phi* = h/(H-1), so at L = J = H the curve loss is the action MSE.

    Returns:
      (loss, metrics) with the three terms and the drifting diagnostics.
    """
    b, k, h, da = actions.shape
    if expert.shape != (b, h, da):
        raise ValueError(f"expert must have shape [B, H, Da] = [{b}, {h}, {da}]; got {list(expert.shape)}")
    expert = jax.lax.stop_gradient(expert)
    if per_timestep:
        l_drift, info = drifting.drifting_loss(
            actions, expert[:, None], temperatures=temperatures, per_timestep=True, axis_name=axis_name,
            affinity_floor=affinity_floor,
        )
    else:
        l_drift, info = drifting.drifting_loss(
            actions.reshape(b, k, h * da), expert.reshape(b, 1, h * da), temperatures=temperatures, axis_name=axis_name,
            affinity_floor=affinity_floor,
        )
    metrics = {
        "drift_loss": l_drift,
        "drift_scale": info["scale"],
        "drift_sigma": info["sigma"],
        "drift_lambda_sq": info["lambda_sq"],
    }
    zero = jnp.zeros((), jnp.float32)
    l_clock, l_curve = zero, zero
    need_targets = (lambda_clock > 0 and phi is not None) or lambda_curve > 0
    if need_targets:
        if uniform_clock:
            phi_star = jnp.broadcast_to(clock.uniform_nodes(h, expert.dtype), (b, h))
        else:
            phi_star = jax.lax.stop_gradient(alignment.progress_targets(expert, eps, eta))  # [B, H]
    if lambda_clock > 0 and phi is not None:
        l_clock = clock_loss(phi, phi_star[:, None, :])
    if lambda_curve > 0:
        if coeffs is None:
            raise ValueError("coeffs [B, K, L, Da] are needed when lambda_curve > 0")
        j = h if num_curve_samples is None else num_curve_samples
        q_star = alignment.curve_targets(expert, phi_star, j)  # [B, J, Da]
        q = curve.evaluate_unchecked(coeffs, curve.uniform_samples(j, coeffs.dtype))  # [B, K, J, Da]
        l_curve = curve_loss(q, q_star[:, None])
    loss = total_loss(l_drift, l_clock, l_curve, lambda_clock, lambda_curve)
    metrics.update(clock_loss=l_clock, curve_loss=l_curve, loss=loss)
    return loss, metrics
