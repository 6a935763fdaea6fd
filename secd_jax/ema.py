"""Exponential moving average of parameters with Diffusion Policy's warm-up decay (Diffusion Policy's EMAModel).

The EMA parameters are the ones evaluated and checkpointed. With counter n (0 before the first update):

    step  = max(0, n - update_after_step - 1)
    decay = 0                                            if step == 0
          = clip(1 - (1 + step / inv_gamma)^(-power), min_decay, max_decay)   otherwise
    ema   = decay ema + (1 - decay) p ;  n <- n + 1

so the first two updates copy the parameters (decay 0) and the decay then ramps towards max_decay.
This is DP's `EMAModel.get_decay` / `step` with its defaults (power 0.75, max 0.9999, inv_gamma 1,
min 0, update_after_step 0).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from secd_jax._fusion import computed_once
from secd_jax._validate import check_float, check_int

PyTree = Any


@dataclasses.dataclass(frozen=True)
class EmaConfig:
    """power > 0; 0 <= min_decay <= max_decay < 1; inv_gamma > 0; update_after_step >= 0 (integer)."""

    power: float = 0.75
    max_decay: float = 0.9999
    min_decay: float = 0.0
    inv_gamma: float = 1.0
    update_after_step: int = 0

    def __post_init__(self):
        object.__setattr__(self, "power", check_float("EmaConfig.power", self.power, low=0.0, low_inclusive=False))
        object.__setattr__(
            self, "max_decay", check_float("EmaConfig.max_decay", self.max_decay, low=0.0, high=1.0, high_inclusive=False)
        )
        object.__setattr__(
            self, "min_decay", check_float("EmaConfig.min_decay", self.min_decay, low=0.0, high=self.max_decay)
        )
        object.__setattr__(
            self, "inv_gamma", check_float("EmaConfig.inv_gamma", self.inv_gamma, low=0.0, low_inclusive=False)
        )
        object.__setattr__(
            self, "update_after_step", check_int("EmaConfig.update_after_step", self.update_after_step, min_value=0)
        )


class EmaState(NamedTuple):
    """count: int32 [] number of EMA updates done (DP's optimization_step); params: the averaged tree."""

    count: jax.Array
    params: PyTree


def init(params: PyTree) -> EmaState:
    """EMA starts as a copy of `params` (DP deep-copies the model) with count 0."""
    return EmaState(count=jnp.zeros((), jnp.int32), params=jax.tree.map(jnp.array, params))


def decay_value(n: jax.Array | int, cfg: EmaConfig = EmaConfig()) -> jax.Array:
    """Decay used by the update made when the counter is `n` (int, may be traced, any shape)."""
    n = jnp.asarray(n)
    step = jnp.maximum(0, n - cfg.update_after_step - 1).astype(jnp.result_type(float))
    value = 1.0 - (1.0 + step / cfg.inv_gamma) ** (-cfg.power)
    return jnp.where(step <= 0, 0.0, jnp.clip(value, cfg.min_decay, cfg.max_decay))


def update(ema_state: EmaState, params: PyTree, cfg: EmaConfig = EmaConfig()) -> EmaState:
    """One EMA step after an optimiser step: ema = d ema + (1 - d) params with d = decay_value(count)."""
    got, want = jax.tree.structure(params), jax.tree.structure(ema_state.params)
    if got != want:
        raise ValueError(f"params must have the same tree structure as ema_state.params; got {got} vs {want}")
    (decay,) = computed_once(decay_value(ema_state.count, cfg))  # read by every leaf: computed once
    new = jax.tree.map(
        lambda e, p: (decay.astype(e.dtype) * e + (1 - decay).astype(e.dtype) * p).astype(e.dtype),
        ema_state.params,
        params,
    )
    return EmaState(count=ema_state.count + 1, params=new)
