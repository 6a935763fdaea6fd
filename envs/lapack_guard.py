"""A guard against jaxlib 0.10's deadlock in batched LAPACK calls on the CPU.

The bug. jaxlib's CPU LAPACK kernels (`lapack_kernels.cc`: potrf for `cholesky`, trsm for
`triangular_solve`, ...) split a batch whose estimated cost `batch * cost_per_matrix` reaches 200 000
FLOP into chunks, schedule the chunks on XLA's intra-op thread pool and block on a counter until they
are done (`ParallelBatchMap`). The kernel itself runs on a worker of that same pool. When as many
independent batched calls run at once as the pool has threads (two on a 2-core machine), every worker
waits for chunks that no free worker is left to run: the program stops for good, with no CPU time used
(gdb: every pool worker in `BlockingCounter::Wait <- ParallelBatchMap <- CholeskyFactorization`, the
main thread in `BlockUntilReady`). jaxlib 0.11.1 runs these loops inline in its open-source builds.

Where it bites here. MJX factorises the mass matrix and the Newton solver's Hessian with
`jax.scipy.linalg.cho_factor`; under `vmap` over worlds that is one potrf call per batch. Conveyor Cup
(nv = 20: 2666 FLOP per matrix) crosses the threshold from 76 worlds, Cup Place (nv = 14: 914 FLOP) from
219. `secd demos --task conveyor_cup` at its default batch of 256 hung on the 2-core CPU machine, and
128 worlds hung too; 64 worked. The
standalone reproducer is `tests/test_envs_lapack_guard.py::REPRODUCER`: two independent 512 x 20 x 20
Cholesky factorisations in one jitted function.

The guard. On a jaxlib older than 0.11.1, `install()` replaces the CPU lowerings of `cholesky_p` and
`triangular_solve_p` with lowerings that split the flattened batch into slices small enough that each
LAPACK call runs inline (`batch * cost < 200 000`), then concatenate the results. Every slice makes the
same LAPACK call on the same matrices, so results are bit-identical to the unguarded lowering; only the
parallel fan-out inside one call is lost (the slices of one call, and independent calls, may still run
concurrently on the pool). It changes nothing on GPUs, nor on a jaxlib that has the fix.
"""

from __future__ import annotations

import math
import re
import warnings

# jaxlib's `GetLapackBatchChunkSize`: a batch below this cost (FLOP estimate) runs inline.
MIN_WORK_PER_TASK = 200_000
# The first jaxlib whose open-source build runs the batch loop inline.
FIXED_IN = (0, 11, 1)

_installed = False


def _version(text: str) -> tuple[int, ...]:
    """'0.11.0rc1' -> (0, 11, 0): the leading digits of each of the first three parts."""
    return tuple(int(re.match(r"\d*", p).group() or 0) for p in text.split(".")[:3])


def needed(jaxlib_version: str | None = None) -> bool:
    """True when the installed (or the given) jaxlib has the blocking fan-out."""
    if jaxlib_version is None:
        import jaxlib

        jaxlib_version = jaxlib.__version__
    return _version(jaxlib_version) < FIXED_IN


def slice_size(cost_per_matrix: int) -> int:
    """Largest number of matrices one LAPACK call may take and still run inline."""
    return max(1, (MIN_WORK_PER_TASK - 1) // max(1, int(cost_per_matrix)))


def cholesky_cost(shape: tuple[int, ...], complex_dtype: bool = False) -> int:
    """jaxlib's FLOP estimate for one potrf of a [..., n, n] operand."""
    n = shape[-1]
    return (n * n * n // 3) * (3 if complex_dtype else 1)


def triangular_solve_cost(a_shape: tuple[int, ...], b_shape: tuple[int, ...], left_side: bool,
                          complex_dtype: bool = False) -> int:
    """jaxlib's FLOP estimate for one trsm: rows * cols of b times the size of the triangular factor."""
    rows, cols = b_shape[-2], b_shape[-1]
    return rows * cols * (rows if left_side else cols) * (3 if complex_dtype else 1)


def _sliced(original, cost_of):
    """A CPU lowering rule that calls `original` on batch slices whose cost stays under the threshold.

    Every operand and result has the same leading batch dims (the linalg primitives' rule); they are
    flattened to one axis, sliced, lowered with `original` on a context whose avals are the slice's,
    and concatenated back.
    """
    from jax._src.interpreters import mlir
    from jax._src.lib.mlir.dialects import hlo

    def rule(ctx, *operands, **params):
        batch = ctx.avals_in[0].shape[:-2]
        same = all(a.shape[:len(batch)] == batch and len(a.shape) >= len(batch) + 1
                   for a in (*ctx.avals_in, *ctx.avals_out))
        if not batch or not same or not all(isinstance(d, int) for d in batch):
            return original(ctx, *operands, **params)
        count = math.prod(batch)
        step = slice_size(cost_of(ctx.avals_in, params))
        if count <= step:
            return original(ctx, *operands, **params)

        def flat(aval, size):
            return aval.update(shape=(size, *aval.shape[len(batch):]))

        flat_in = [mlir.reshape(ctx, op, flat(a, count)) for op, a in zip(operands, ctx.avals_in)]
        pieces = []
        for start in range(0, count, step):
            size = min(step, count - start)
            sub_in = [flat(a, size) for a in ctx.avals_in]
            sub_out = [flat(a, size) for a in ctx.avals_out]
            sliced = [mlir.slice_op(ctx, op, a, start_indices=(start,) + (0,) * (len(a.shape) - 1),
                                    limit_indices=(start + size, *a.shape[1:]), strides=(1,) * len(a.shape))
                      for op, a in zip(flat_in, sub_in)]
            pieces.append(original(ctx.replace(avals_in=sub_in, avals_out=sub_out), *sliced, **params))
        results = []
        for i, aval in enumerate(ctx.avals_out):
            joined = hlo.concatenate([p[i] for p in pieces], mlir.i64_attr(0))
            results.append(mlir.reshape(ctx, joined, aval))
        return results

    return rule


def install() -> bool:
    """Install the sliced CPU lowerings once, if this jaxlib needs them. Returns whether they are on."""
    global _installed
    if _installed:
        return True
    if not needed():
        return False
    try:
        import numpy as np
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg
    except ImportError as err:  # pragma: no cover - a jax layout this guard does not know
        warnings.warn(f"envs.lapack_guard: cannot install ({err}); batched CPU Cholesky may deadlock "
                      "on jaxlib < 0.11.1 (see envs/lapack_guard.py)", RuntimeWarning, stacklevel=2)
        return False

    def is_complex(aval):
        return np.issubdtype(aval.dtype, np.complexfloating)

    mlir.register_lowering(
        linalg.cholesky_p,
        _sliced(linalg._cholesky_cpu_lowering, lambda avals, p: cholesky_cost(avals[0].shape, is_complex(avals[0]))),
        platform="cpu")
    mlir.register_lowering(
        linalg.triangular_solve_p,
        _sliced(linalg._triangular_solve_cpu_lower,
                lambda avals, p: triangular_solve_cost(avals[0].shape, avals[1].shape, p["left_side"],
                                                       is_complex(avals[1]))),
        platform="cpu")
    _installed = True
    return True
