"""envs.lapack_guard: batched CPU Cholesky / triangular solves no longer deadlock on jaxlib < 0.11.1, and
give bit-identical results."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import lapack_guard

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Two independent batched Cholesky factorisations (and solves) in one program. On jaxlib 0.10.2 with a
# 2-thread pool this hangs for good in the first or second call: each potrf call blocks a pool worker
# while waiting for chunks it scheduled on the same pool. `GUARD=1` installs the guard first.
REPRODUCER = textwrap.dedent("""
    import os, sys
    import jax, jax.numpy as jnp
    if os.environ.get("GUARD") == "1":
        from envs import lapack_guard
        assert lapack_guard.install() == lapack_guard.needed()
    B, n = 512, 20
    def f(a):
        outs = []
        for i in range(2):
            m = a[i] @ jnp.swapaxes(a[i], -1, -2) + n * jnp.eye(n)
            c = jax.scipy.linalg.cho_factor(m)
            outs.append(jax.scipy.linalg.cho_solve(c, jnp.ones(m.shape[:-1] + (1,))))
        return jnp.stack(outs)
    a = jax.random.normal(jax.random.PRNGKey(0), (2, B, n, n))
    g = jax.jit(f)
    for it in range(50):
        g(a + it).block_until_ready()
    print("done")
""")


def test_version_gate():
    assert lapack_guard.needed("0.10.2") and lapack_guard.needed("0.11.0") and lapack_guard.needed("0.9.2")
    assert not lapack_guard.needed("0.11.1") and not lapack_guard.needed("0.11.2")
    assert not lapack_guard.needed("0.12.0") and not lapack_guard.needed("1.0.0")
    assert not lapack_guard.needed("0.11.1.dev20261201")


def test_costs_and_slice_sizes_follow_jaxlibs_estimate():
    # lapack_kernels.cc: potrf n^3/3; trsm rows*cols*(rows if left else cols); inline below 200 000.
    assert lapack_guard.cholesky_cost((7, 20, 20)) == 2666
    assert lapack_guard.cholesky_cost((14, 14)) == 914
    assert lapack_guard.triangular_solve_cost((20, 20), (20, 3), left_side=True) == 20 * 3 * 20
    assert lapack_guard.triangular_solve_cost((3, 3), (20, 3), left_side=False) == 20 * 3 * 3
    assert lapack_guard.slice_size(2666) == 75 and 75 * 2666 < 200_000 <= 76 * 2666
    assert lapack_guard.slice_size(10**9) == 1


def test_physics_module_installs_the_guard():
    import envs.physics  # noqa: F401

    assert lapack_guard._installed == lapack_guard.needed()


@pytest.mark.skipif(not lapack_guard.needed(), reason="this jaxlib runs LAPACK batches inline")
def test_sliced_lowering_is_bit_identical_and_slices():
    lapack_guard.install()
    n, batch = 20, 2 * 75 + 11  # three slices: 75, 75, 11
    a = jax.random.normal(jax.random.PRNGKey(1), (batch, n, n))
    m = a @ jnp.swapaxes(a, -1, -2) + n * jnp.eye(n)
    rhs = jax.random.normal(jax.random.PRNGKey(2), (batch, n, 3))

    def solve(m, rhs):
        c = jax.scipy.linalg.cho_factor(m)
        return c[0], jax.scipy.linalg.cho_solve(c, rhs)

    hlo = jax.jit(solve).lower(m, rhs).as_text()
    assert hlo.count("lapack_spotrf_ffi") == 3
    factor, x = jax.jit(solve)(m, rhs)
    # Reference: the same LAPACK kernels on slices small enough to run inline with or without the guard.
    ref = [jax.jit(solve)(m[i:i + 10], rhs[i:i + 10]) for i in range(0, batch, 10)]
    np.testing.assert_array_equal(np.asarray(factor), np.concatenate([np.asarray(r[0]) for r in ref]))
    np.testing.assert_array_equal(np.asarray(x), np.concatenate([np.asarray(r[1]) for r in ref]))
    # Leading batch dims other than one are flattened and restored.
    f2, x2 = jax.jit(solve)(m[:160].reshape(8, 20, n, n), rhs[:160].reshape(8, 20, n, 3))
    np.testing.assert_array_equal(np.asarray(f2).reshape(160, n, n), np.asarray(factor)[:160])
    # A failed factorisation is still NaN, slice by slice (jax's `info != 0` handling is kept).
    bad = m.at[100].set(-jnp.eye(n))
    out = np.asarray(jax.jit(jax.lax.linalg.cholesky)(bad))
    assert np.isnan(out[100][np.tril_indices(n)]).all() and np.isfinite(np.delete(out, 100, 0)).all()


def test_two_concurrent_batched_choleskys_finish():
    """Failed before the guard: on the 2-core CPU machine this program never returned."""
    env = dict(os.environ, GUARD="1", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
               JAX_PLATFORMS="cpu")
    try:
        p = subprocess.run([sys.executable, "-c", REPRODUCER], env=env, capture_output=True, text=True,
                           timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("two batched Cholesky factorisations in one program deadlocked with the guard on")
    assert p.returncode == 0 and "done" in p.stdout, p.stderr[-2000:]
