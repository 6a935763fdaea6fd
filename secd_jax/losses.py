"""SECD's training objective (Eq. 9-12): drifting on decoded actions plus clock and curve alignment.

    L = L_drift + lambda_phi * L_clock + lambda_Q * L_curve

L_clock and L_curve are averaged over the batch AND the K generated candidates; their targets come
from the paired expert chunk (`secd_jax.alignment`) and are shared by the K candidates of a group.

The drifting positives are the paired chunk (P = 1, the paper) or the paired chunk plus the chunks of
P-1 neighbouring observations, kernel-weighted (`neighbor_weights`): the nearest of the batch
(`neighbor_positives`) or of the training set's other demonstrations, from an index built once
(`indexed_positives`, `secd_jax.data.build_neighbor_index`). One positive per observation cannot show
the estimator several expert modes (docs/DRIFTING.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from secd_jax import _validate as V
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


def _positive_temperature(temperature):
    """T > 0, or a traced T (a sweep maps it: `secd_jax.sweep`)."""
    if V.is_traced(temperature):
        return temperature
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0; got {temperature}")
    return temperature


def _term_on(weight) -> bool:
    """Whether a weighted term enters the program: a concrete weight when > 0, a traced (swept) weight
    always, since its value is only known inside the program (0 then multiplies the term away)."""
    return V.is_traced(weight) or weight > 0


def neighbor_weights(distance: jax.Array, temperature: float) -> jax.Array:
    """`[B, P]` drifting weights of the paired chunk (column 0, weight 1) and of P-1 neighbours at
    observation distances `distance` `[B, P-1]` (>= 0). The kernel (the one place it is written):

        w_bj = exp(-d_bj / (T * dbar)),   dbar = mean of d over all B * (P-1) neighbour pairs of the batch

    (global, like the estimator's S), so the temperature T > 0 is unitless and means the same in any
    distance space; all-equal observations (dbar = 0) give every weight 1. No gradient flows through it.
    """
    temperature = _positive_temperature(temperature)
    dist = jax.lax.stop_gradient(jnp.asarray(distance, jnp.float32))
    ones = jnp.ones(dist.shape[:1] + (1,), jnp.float32)
    if dist.shape[1] == 0:
        return ones
    dbar = jnp.maximum(jnp.mean(dist), 1e-12)
    return jnp.concatenate([ones, jnp.exp(-dist / (temperature * dbar))], axis=1)


def neighbor_positives(features: jax.Array, chunks: jax.Array, num_positives: int, temperature: float):
    """Each observation's drifting positives: its paired chunk and the chunks of its P-1 nearest
    observations in the batch, weighted by `neighbor_weights`.

    Args:
      features: `[B, F]` each observation's point in the distance space (normalised observation or
        detached encoder embedding); no gradient flows through it.
      chunks: `[B, H, Da]` the paired normalised expert chunks.
      num_positives: P (1 <= P <= B); P = 1 gives the paired chunk alone with weight 1.
      temperature: T > 0 of the kernel (large T = equal weights, as the drifting paper's
        same-class positives), with d_bj = ||f_b - f_j||_2.

    Returns:
      (positives `[B, P, H, Da]`, weights `[B, P]`, index `[B, P]` into the batch); column 0 is the
      observation itself.
    """
    features = jax.lax.stop_gradient(jnp.asarray(features, jnp.float32))
    b = chunks.shape[0]
    if features.ndim != 2 or features.shape[0] != b:
        raise ValueError(f"features must have shape [B, F] with B = {b}; got {list(features.shape)}")
    if not 1 <= num_positives <= b:
        raise ValueError(f"num_positives must lie in [1, batch size {b}]; got {num_positives}")
    temperature = _positive_temperature(temperature)
    self_index = jnp.arange(b)[:, None]
    if num_positives == 1:
        return chunks[:, None], jnp.ones((b, 1), jnp.float32), self_index
    sq = jnp.sum(features**2, -1)[:, None] + jnp.sum(features**2, -1)[None, :] - 2.0 * features @ features.T
    # Self is column 0 by construction, never found again as a neighbour (duplicated observations
    # then still contribute their own chunks).
    sq = jnp.where(jnp.eye(b, dtype=bool), jnp.inf, sq)
    neg_sq, nbr = jax.lax.top_k(-sq, num_positives - 1)  # [B, P-1], nearest first
    dist = jnp.sqrt(jnp.maximum(-neg_sq, 0.0))
    weights = neighbor_weights(dist, temperature)
    index = jnp.concatenate([self_index, nbr], axis=1)
    return chunks[index], weights, index


def indexed_positives(chunks: jax.Array, neighbor_chunks: jax.Array, neighbor_distance: jax.Array, temperature: float):
    """Each observation's drifting positives from a training-set neighbour index: its paired chunk and
    the chunks of its P-1 nearest windows of other demonstrations, as the sampler gathers them
    (`secd_jax.data.build_neighbor_index`, batch keys 'neighbor_actions' / 'neighbor_distance'),
    weighted by `neighbor_weights`.

    chunks `[B, H, Da]`, neighbor_chunks `[B, P-1, H, Da]`, neighbor_distance `[B, P-1]`
    -> (positives `[B, P, H, Da]`, weights `[B, P]`), column 0 the paired chunk.
    """
    b, h, da = chunks.shape
    k = neighbor_chunks.shape[1] if neighbor_chunks.ndim == 4 else -1
    if neighbor_chunks.shape != (b, k, h, da):
        raise ValueError(f"neighbor_chunks must have shape [B, P-1, H, Da] = [{b}, P-1, {h}, {da}]; "
                         f"got {list(neighbor_chunks.shape)}")
    if neighbor_distance.shape != (b, k):
        raise ValueError(f"neighbor_distance must have shape [B, P-1] = [{b}, {k}]; got {list(neighbor_distance.shape)}")
    positives = jnp.concatenate([chunks[:, None], jnp.asarray(neighbor_chunks, chunks.dtype)], axis=1)
    return jax.lax.stop_gradient(positives), neighbor_weights(neighbor_distance, temperature)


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
    positives: jax.Array | None = None,
    positive_weights: jax.Array | None = None,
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
      positives: drifting positives `[B, P, H, Da]` (None = the paired chunk, P = 1); the clock and
        curve targets always come from the paired chunk `expert`.
      positive_weights: `[B, P]` the positives' weights in the estimator (None = all 1), e.g. from
        `neighbor_positives`.

    Returns:
      (loss, metrics) with the three terms and the drifting diagnostics.
    """
    b, k, h, da = actions.shape
    if expert.shape != (b, h, da):
        raise ValueError(f"expert must have shape [B, H, Da] = [{b}, {h}, {da}]; got {list(expert.shape)}")
    expert = jax.lax.stop_gradient(expert)
    y_pos = expert[:, None] if positives is None else jax.lax.stop_gradient(positives)
    p = y_pos.shape[1]
    if y_pos.shape != (b, p, h, da):
        raise ValueError(f"positives must have shape [B, P, H, Da] = [{b}, P, {h}, {da}]; got {list(y_pos.shape)}")
    weights = None if positive_weights is None else {"pos": positive_weights}
    if per_timestep:
        l_drift, info = drifting.drifting_loss(
            actions, y_pos, weights=weights, temperatures=temperatures, per_timestep=True, axis_name=axis_name,
            affinity_floor=affinity_floor,
        )
    else:
        l_drift, info = drifting.drifting_loss(
            actions.reshape(b, k, h * da), y_pos.reshape(b, p, h * da), weights=weights, temperatures=temperatures,
            axis_name=axis_name, affinity_floor=affinity_floor,
        )
    metrics = {
        "drift_loss": l_drift,
        "drift_scale": info["scale"],
        "drift_sigma": info["sigma"],
        "drift_lambda_sq": info["lambda_sq"],
    }
    zero = jnp.zeros((), jnp.float32)
    l_clock, l_curve = zero, zero
    clock_on, curve_on = _term_on(lambda_clock) and phi is not None, _term_on(lambda_curve)
    need_targets = clock_on or curve_on
    if need_targets:
        if uniform_clock:
            phi_star = jnp.broadcast_to(clock.uniform_nodes(h, expert.dtype), (b, h))
        else:
            phi_star = jax.lax.stop_gradient(alignment.progress_targets(expert, eps, eta))  # [B, H]
    if clock_on:
        l_clock = clock_loss(phi, phi_star[:, None, :])
    if curve_on:
        if coeffs is None:
            raise ValueError("coeffs [B, K, L, Da] are needed when lambda_curve > 0")
        j = h if num_curve_samples is None else num_curve_samples
        q_star = alignment.curve_targets(expert, phi_star, j)  # [B, J, Da]
        q = curve.evaluate_unchecked(coeffs, curve.uniform_samples(j, coeffs.dtype))  # [B, K, J, Da]
        l_curve = curve_loss(q, q_star[:, None])
    loss = total_loss(l_drift, l_clock, l_curve, lambda_clock, lambda_curve)
    # a swept (traced) weight of 0 computes its term to multiply it away: log 0 then, as its unswept run
    # (which skips the term) does, so a member's metrics equal that run's
    logged = lambda w, l: jnp.where(w > 0, l, zero) if V.is_traced(w) else l  # noqa: E731
    metrics.update(clock_loss=logged(lambda_clock, l_clock), curve_loss=logged(lambda_curve, l_curve), loss=loss)
    return loss, metrics
