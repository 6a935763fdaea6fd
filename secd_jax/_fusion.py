"""Keep XLA from copying cheap scalar computations into hundreds of per-leaf fusions.

XLA fuses a cheap elementwise producer into every consumer, so a scalar such as a cosine schedule
value, Adam's bias corrections or an EMA decay is recomputed inside each of the ~100-300 per-leaf
update fusions of a training step. At run time that costs nothing, but the HLO grows several-fold and
XLA:CPU's compile time with it (the test suite's tiny U-Net step compiles markedly faster with this
and `train._all_finite`). A reduction is not duplicated, so `computed_once` routes the scalars through
one: out_i = sum_j where(i == j, x_j, 0), which is x_i exactly (also for inf and NaN).
"""

from __future__ import annotations

import jax.numpy as jnp


def computed_once(*scalars):
    """The given [] scalars (same values, one float dtype), each computed once for the whole program."""
    values = jnp.stack([jnp.asarray(x) for x in scalars])
    n = values.shape[0]
    picked = jnp.where(jnp.eye(n, dtype=bool), values[None, :], jnp.zeros((), values.dtype))
    out = jnp.sum(picked, axis=1)
    return tuple(out[i] for i in range(n))
