"""The conditional drifting estimator (the drifting paper's official `drift_loss`).

Generated samples x `[B, K, D]` drift towards their group's positives and away from the other
generated samples (and optional negatives). Everything but the final regression is computed under
`stop_gradient`; the loss is mean((x/sigma - sg(x/sigma + V))^2) = mean(V^2), whose gradient is
-2 V / (B K D sigma). The distance scale S and the per-temperature normalisers lambda_tau are GLOBAL
means over the batch (and over devices when `axis_name` is given inside `shard_map`/`pmap`).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import jax
import jax.numpy as jnp

from secd_jax._validate import check_finite, check_float, check_hparam, check_ndim

DEFAULT_TEMPERATURES = (0.02, 0.05, 0.2)
_DIST_FLOOR = 1e-8  # squared-distance floor inside the sqrt
_SCALE_FLOOR = 1e-3  # floor on S (and on sigma)
AFFINITY_FLOOR = 1e-3  # the official drift_loss; the drifting paper's Algorithm 2 has none (0)
_SELF_PENALTY = 100.0  # added to normalised self-distances (finite: -inf gives NaN at K = 1)
_LAMBDA_FLOOR = 1e-8


def _global_mean(x, axis_name):
    m = jnp.mean(x)
    return jax.lax.pmean(m, axis_name) if axis_name is not None else m


def _column_weights(weights, b, k, n, p):
    """Weights per target column `[B, T]`, columns ordered [generated K | negatives N | positives P]."""
    t = k + n + p
    if weights is None:
        return jnp.ones((b, t), jnp.float32)
    if isinstance(weights, Mapping):
        unknown = set(weights) - {"gen", "neg", "pos"}
        if unknown:
            raise ValueError(f"weights dict keys must be among 'gen', 'neg', 'pos'; got {sorted(unknown)}")
        parts = []
        for key, count in (("gen", k), ("neg", n), ("pos", p)):
            w = weights.get(key)
            w = jnp.ones((b, count), jnp.float32) if w is None else jnp.asarray(w, jnp.float32)
            if w.shape != (b, count):
                raise ValueError(f"weights['{key}'] must have shape [{b}, {count}]; got {list(w.shape)}")
            parts.append(w)
        return jnp.concatenate(parts, axis=1)
    w = jnp.asarray(weights, jnp.float32)
    if w.shape != (b, t):
        raise ValueError(f"weights must have shape [B, K+N+P] = [{b}, {t}]; got {list(w.shape)}")
    return w


def drift_field(x, y_pos, y_neg=None, *, weights=None, temperatures=DEFAULT_TEMPERATURES, axis_name=None,
                affinity_floor=AFFINITY_FLOOR):
    """The drift V `[B, K, D]` and diagnostics, all without gradient. Shapes as in `drifting_loss`."""
    x = jax.lax.stop_gradient(jnp.asarray(x, jnp.float32))
    y_pos = jax.lax.stop_gradient(jnp.asarray(y_pos, jnp.float32))
    b, k, d = x.shape
    p = y_pos.shape[1]
    if y_neg is None:
        y_neg = jnp.zeros((b, 0, d), jnp.float32)
    y_neg = jax.lax.stop_gradient(jnp.asarray(y_neg, jnp.float32))
    n = y_neg.shape[1]
    w = jax.lax.stop_gradient(_column_weights(weights, b, k, n, p))  # [B, T]

    targets = jnp.concatenate([x, y_neg, y_pos], axis=1)  # [B, T, D]
    sq = (
        jnp.sum(x * x, -1)[:, :, None]
        + jnp.sum(targets * targets, -1)[:, None, :]
        - 2.0 * jnp.einsum("bid,btd->bit", x, targets)
    )
    dist = jnp.sqrt(jnp.maximum(sq, _DIST_FLOOR))  # [B, K, T]

    scale = _global_mean(w[:, None, :] * dist, axis_name) / _global_mean(w, axis_name)
    sigma = jnp.maximum(scale / jnp.sqrt(float(d)), _SCALE_FLOOR)
    dn = dist / jnp.maximum(scale, _SCALE_FLOOR)
    self_mask = jnp.eye(k, k + n + p, dtype=dn.dtype)  # 1 on (i, i) for the K generated columns
    dn = dn + _SELF_PENALTY * self_mask[None]

    is_pos = (jnp.arange(k + n + p) >= k + n)[None, None, :]
    drift = jnp.zeros_like(x)
    lambda_sq = []
    for tau in temperatures:
        z = -dn / tau
        log_affinity = 0.5 * (jax.nn.log_softmax(z, axis=-1) + jax.nn.log_softmax(z, axis=-2))
        affinity = w[:, None, :] * jnp.maximum(jnp.exp(log_affinity), affinity_floor)  # [B, K, T]
        s_pos = jnp.sum(jnp.where(is_pos, affinity, 0.0), axis=-1, keepdims=True)
        s_neg = jnp.sum(jnp.where(is_pos, 0.0, affinity), axis=-1, keepdims=True)
        coef = jnp.where(is_pos, affinity * s_neg, -affinity * s_pos)  # c [B, K, T]
        v_tau = (
            jnp.einsum("bit,btd->bid", coef, targets) - jnp.sum(coef, -1, keepdims=True) * x
        ) / sigma
        lam_sq = jnp.maximum(_global_mean(v_tau**2, axis_name), _LAMBDA_FLOOR)
        lambda_sq.append(lam_sq)
        drift = drift + v_tau / jnp.sqrt(lam_sq)
    info = {"scale": scale, "sigma": sigma, "lambda_sq": jnp.stack(lambda_sq)}
    return jax.lax.stop_gradient(drift), jax.tree.map(jax.lax.stop_gradient, info)


def _validate(x, y_pos, y_neg, temperatures, per_timestep):
    layout = "[B, K, H, Da]" if per_timestep else "[B, K, D]"
    ndim = 4 if per_timestep else 3
    for name, arr in (("x", x), ("y_pos", y_pos), ("y_neg", y_neg)):
        if arr is None:
            continue
        if jnp.ndim(arr) != ndim:
            raise ValueError(f"{name} must have {ndim} dims {layout} (per_timestep={per_timestep}); got shape {list(jnp.shape(arr))}")
        check_finite(name, arr)
    bx, kx = jnp.shape(x)[:2]
    if kx < 1:
        raise ValueError("x must hold K >= 1 generated samples per group")
    for name, arr in (("y_pos", y_pos), ("y_neg", y_neg)):
        if arr is None:
            continue
        if jnp.shape(arr)[0] != bx or jnp.shape(arr)[2:] != jnp.shape(x)[2:]:
            raise ValueError(
                f"{name} must match x in batch and feature dims: x {list(jnp.shape(x))}, {name} {list(jnp.shape(arr))}"
            )
    if jnp.shape(y_pos)[1] < 1:
        raise ValueError("y_pos must hold P >= 1 positives per group")
    if not isinstance(temperatures, Sequence) or len(temperatures) == 0:
        raise ValueError(f"temperatures must be a non-empty sequence of positive numbers; got {temperatures!r}")
    for tau in temperatures:
        check_hparam("temperatures", tau, low=0.0, low_inclusive=False)


def drifting_loss(
    x: jax.Array,
    y_pos: jax.Array,
    y_neg: jax.Array | None = None,
    *,
    weights=None,
    temperatures: Sequence[float] = DEFAULT_TEMPERATURES,
    per_timestep: bool = False,
    axis_name: str | None = None,
    affinity_floor: float = AFFINITY_FLOOR,
):
    """Drifting loss and diagnostics.

    Args:
      x: generated samples `[B, K, D]` (differentiable); `[B, K, H, Da]` when `per_timestep`.
      y_pos: positives `[B, P, D]` (P = 1 for a policy: the paired expert chunk).
      y_neg: optional negatives `[B, N, D]`.
      weights: None (all 1), an array `[B, K+N+P]` in column order [generated | negatives | positives],
        or a dict with optional keys 'gen' `[B, K]`, 'neg' `[B, N]`, 'pos' `[B, P]`.
      temperatures: the kernel temperatures R.
      per_timestep: apply the estimator separately at every time step h on `[B, K, Da]` and average
        (the other variant found in public policy code); the default flattens to D = H * Da.
      axis_name: mapped axis over which the global means (scale S, lambda_tau) are taken.
      affinity_floor: lower bound on every affinity (1e-3 as the official drift_loss; 0 = the paper's Algorithm 2).
        With P = 1 and candidates tight compared with their distance to the positive, the floor gives
        all K candidates the same pull (mean-seeking); without it the nearest candidate is pulled most
        (mode-seeking). Measured on the bimodal toy task: see the README's notes on the method.

    Returns:
      (loss, info): info holds `scale` S, `sigma`, `lambda_sq` `[|R|]` (`[H, |R|]` per time step),
      `drift` V (shape of x) and `group_loss` `[B]` (mean of V^2 over K and D).
    """
    _validate(x, y_pos, y_neg, temperatures, per_timestep)
    # Traced when a sweep maps them (secd_jax.sweep); concrete values become Python floats as before.
    affinity_floor = check_hparam("affinity_floor", affinity_floor, low=0.0)
    temperatures = tuple(check_hparam("temperatures", t, low=0.0, low_inclusive=False) for t in temperatures)
    x = jnp.asarray(x)
    if per_timestep:
        def one_step(xh, yph, ynh):
            return _flat_loss(xh, yph, ynh, weights, temperatures, axis_name, affinity_floor)

        yn = None if y_neg is None else jnp.moveaxis(jnp.asarray(y_neg), 2, 0)
        in_axes = (0, 0, None if yn is None else 0)
        loss, info = jax.vmap(one_step, in_axes=in_axes)(jnp.moveaxis(x, 2, 0), jnp.moveaxis(jnp.asarray(y_pos), 2, 0), yn)
        info = dict(info)
        info["drift"] = jnp.moveaxis(info["drift"], 0, 2)
        info["group_loss"] = jnp.mean(info["group_loss"], axis=0)
        return jnp.mean(loss), info
    return _flat_loss(x, y_pos, y_neg, weights, temperatures, axis_name, affinity_floor)


def _flat_loss(x, y_pos, y_neg, weights, temperatures, axis_name, affinity_floor):
    drift, info = drift_field(x, y_pos, y_neg, weights=weights, temperatures=temperatures, axis_name=axis_name,
                              affinity_floor=affinity_floor)
    q = x.astype(jnp.float32) / info["sigma"]
    target = jax.lax.stop_gradient(q + drift)
    residual_sq = (q - target) ** 2
    # This device's mean: with `axis_name`, average loss and gradients across devices as for any
    # data-parallel loss (S and lambda_tau above are already global).
    loss = jnp.mean(residual_sq)
    info = dict(info, drift=drift, group_loss=jnp.mean(jax.lax.stop_gradient(residual_sq), axis=(1, 2)))
    return loss, info
