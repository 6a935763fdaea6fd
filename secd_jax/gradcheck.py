"""`secd-gradcheck`: check SECD's analytic derivatives on this machine, in float64.

For several (H, L, Da, eps) it prints the maximum relative error of
  - the clock Jacobian, Eq. 16 written out, against `jax.jacfwd` and against central finite
    differences of an independent (un-pinned) implementation of Eq. 3-4;
  - the decoder's hand-written VJP (Eq. 13-16) against autodiff of the plain decoder and against
    central finite differences along random directions,
at random points whose clock nodes stay away from the curve's knots (where Q is not differentiable).
Exit status 1 if any error exceeds the tolerance, so it can gate a deployment.
"""

from __future__ import annotations

import argparse
import math
import json
import sys

import jax


import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from secd_jax import clock, decoder  # noqa: E402

DEFAULT_CASES = [(3, 3, 1, 1e-4), (4, 6, 2, 1e-3), (16, 16, 10, 1e-4), (16, 8, 10, 1e-2), (16, 32, 7, 1e-4), (33, 16, 3, 1e-4)]


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _plain_nodes(v, eps):
    """phi by plain autodiff-able sums of training's own increments (no custom VJP, no Eq. 16)."""
    w = clock.increments_unchecked(v, eps)
    return jnp.concatenate([jnp.zeros(1, v.dtype), jnp.cumsum(w)])


def check_case(h: int, l: int, da: int, eps: float, seed: int = 0, fd_step: float = 1e-6) -> dict:
    key = jax.random.PRNGKey(seed)
    for trial in range(100):
        kc, kv, kg = jax.random.split(jax.random.fold_in(key, trial), 3)
        logits = jax.random.normal(kv, (h - 1,), jnp.float64)
        phi = np.asarray(clock.clock_nodes(logits, eps))[1:-1] * (l - 1)
        if np.all(np.abs(phi - np.round(phi)) > 1e-3):
            break
    coeffs = jax.random.normal(kc, (l, da), jnp.float64)
    g = jax.random.normal(kg, (h, da), jnp.float64)

    jac = clock.clock_jacobian(logits, eps)
    jac_auto = jax.jacfwd(lambda v: clock.clock_nodes(v, eps))(logits)
    shifts = 1e-5 * jnp.eye(h - 1)
    plain = jax.vmap(lambda v: _plain_nodes(v, eps))
    jac_fd = ((plain(logits + shifts) - plain(logits - shifts)) / 2e-5).T

    _, vjp = jax.vjp(lambda c, v: decoder.decode(c, v, eps), coeffs, logits)
    _, vjp_ref = jax.vjp(lambda c, v: decoder.decode_reference(c, v, eps), coeffs, logits)
    gc, gv = vjp(g)
    rc, rv = vjp_ref(g)
    f = lambda c, v: jnp.sum(decoder.decode(c, v, eps) * g)
    fd_err = 0.0
    for d in range(4):
        dc = jax.random.normal(jax.random.fold_in(kg, 10 + d), coeffs.shape, jnp.float64)
        dv = jax.random.normal(jax.random.fold_in(kg, 20 + d), logits.shape, jnp.float64)
        fd = (f(coeffs + fd_step * dc, logits + fd_step * dv) - f(coeffs - fd_step * dc, logits - fd_step * dv)) / (2 * fd_step)
        an = jnp.sum(gc * dc) + jnp.sum(gv * dv)
        fd_err = max(fd_err, float(abs(fd - an) / max(abs(float(an)), 1e-12)))
    return {
        "H": h,
        "L": l,
        "Da": da,
        "eps": eps,
        "clock_eq16_vs_autodiff": _rel(jac, jac_auto),
        "clock_eq16_vs_fd": _rel(jac, jac_fd),
        "decoder_vjp_vs_autodiff": max(_rel(gc, rc), _rel(gv, rv)),
        "decoder_vjp_vs_fd": fd_err,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tol", type=float, default=1e-6, help="fail above this relative error (FD columns)")
    parser.add_argument("--json", metavar="PATH", help="also write the table as JSON")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.tol) and args.tol > 0):
        parser.error(f"--tol must be a finite number > 0; got {args.tol}")
    jax.config.update("jax_enable_x64", True)  # a float64 check: switched on by the command, not at import
    rows = [check_case(h, l, da, eps, seed=args.seed) for h, l, da, eps in DEFAULT_CASES]
    cols = ["clock_eq16_vs_autodiff", "clock_eq16_vs_fd", "decoder_vjp_vs_autodiff", "decoder_vjp_vs_fd"]
    print(f"SECD gradient check (float64, jax {jax.__version__}, {jax.devices()[0].platform}); max relative errors")
    print(f"{'H':>3} {'L':>3} {'Da':>3} {'eps':>7} | " + " | ".join(f"{c:>23}" for c in cols))
    worst = 0.0
    for r in rows:
        print(f"{r['H']:>3} {r['L']:>3} {r['Da']:>3} {r['eps']:>7.0e} | " + " | ".join(f"{r[c]:>23.2e}" for c in cols))
        worst = max(worst, *(r[c] for c in cols))
    ok = worst <= args.tol
    print(f"worst error {worst:.2e} -> {'PASS' if ok else 'FAIL'} (tolerance {args.tol:g})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "worst": worst, "tolerance": args.tol, "jax": jax.__version__}, fh, indent=1)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
