"""The trainer's host-side guards (the step itself is tested through the policies and experiments)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from secd_jax import train
from secd_jax.train import TrainConfig


def test_an_iteration_larger_than_the_device_is_refused_before_it_runs():
    """`train.batch_size=2000000` once compiled, ran 94 s and died in an XLA allocator error naming no
    setting; the compiled program's own memory analysis now refuses it up front."""
    cfg = TrainConfig(steps=10, batch_size=64, seeds=2)
    compiled = jax.jit(lambda x: (x @ x.T).sum()).lower(jnp.ones((256, 128))).compile()
    needed = train.check_memory(compiled, cfg, available=1 << 40)
    assert needed is not None and needed >= 256 * 128 * 4
    with pytest.raises(MemoryError, match=r"train.batch_size \(now 64\).*train.seeds \(now 2\)"):
        train.check_memory(compiled, cfg, available=needed - 1)
    assert train.device_memory_bytes() > 1 << 30
