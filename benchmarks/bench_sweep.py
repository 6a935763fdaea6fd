"""A hyperparameter sweep as one compiled program against the same runs one after another (issue #15
items 3 and 4), and what N seeds in one program cost against one seed.

    python -m benchmarks.bench_sweep                      # GPU: paper-size SECD-D, 8 lambda_clock values x 4 seeds
    python -m benchmarks.bench_sweep --quick --out F.json  # CPU smoke test: tiny network, 2 x 2

Cases, each compiled first, then timed in alternating rounds within its phase (a noisy machine slows
all alike; each case's figure is its median round). Phases (the swept/sequential pair, then the seeds
cases of each implementation) run one after another and free their states in between:
  swept       ONE program: `--values` lambda_clock values x `--seeds` seeds = M members vmapped together
              (`secd_jax.sweep`), one iteration of `--steps-per-iter` steps per round.
  sequential  the same M members one after another: one 1-member program (compiled once, its
              hyperparameters traced so the value changes nothing), run M times per round. Separate
              `secd train` runs would also compile once per value: `compile_s` of the 1-member program
              gives that cost, left out of the ratio.
  seeds_N/I   `--seed-counts` (1, 2, 4, 8): N seeds of one configuration in one program (item 4), for
              each convolution implementation I of `--seed-impls` (xla, im2col): under vmap over seeds
              an XLA convolution with per-seed weights becomes ONE grouped convolution
              (feature_group_count = N, forward and both gradients), im2col a batched matrix product.
samples/s = members x batch x K candidates x steps / time; sweep_speedup = swept / sequential samples/s.
A GPU run without --out writes benchmarks/results/sweep_gpu_<chip>.json and the summary row
sweep_8x4_speedup. Run from the repository root.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--values", type=int, default=8, help="lambda_clock values swept (log-spaced 0.01-1)")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--seed-counts", default="1,2,4,8", help="N seeds of one configuration in one program")
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--steps-per-iter", type=int, default=20)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--conv-impl", default="auto", choices=["auto", "xla", "im2col"],
                   help="NetworkConfig.conv_impl of the swept and sequential cases")
    p.add_argument("--seed-impls", default="xla,im2col", help="conv_impl of the seeds_N cases, a set each")
    p.add_argument("--out", default="")
    p.add_argument("--only-seeds", action="store_true", help="the seeds_N cases only (no swept / sequential pair)")
    p.add_argument("--quick", action="store_true", help="CPU smoke test: tiny network, 2 values x 2 seeds, seeds 1,2")
    a = p.parse_args(argv)
    if a.quick:
        for k, v in {"values": 2, "seeds": 2, "seed_counts": "1,2", "batch": 8, "steps_per_iter": 2, "rounds": 2}.items():
            if getattr(a, k) == p.get_default(k):
                setattr(a, k, v)
    return a


def main(argv=None) -> int:
    a = _parse(argv)
    from benchmarks import _quick, summary

    if a.quick:
        _quick.configure()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from benchmarks.bench_parallel import _file_tag
    from benchmarks.bench_pipeline import training_setup
    from experiments.results import git_commit
    from secd_jax import sweep, train
    from secd_jax.policies import NetworkConfig

    dev = jax.devices()[0]
    cpu = dev.platform == "cpu"
    net = NetworkConfig(down_dims=(16, 32), embed_dim=16, n_groups=8, conv_impl=a.conv_impl) if a.quick else \
        NetworkConfig(compute_dtype=None if a.dtype == "float32" else a.dtype, fuse_film=True, conv_impl=a.conv_impl)
    pol, cfg, ds, sampler = training_setup(net, batch=a.batch, steps_per_iter=a.steps_per_iter)
    seed_impls = [i for i in a.seed_impls.split(",") if i]
    bad = [i for i in seed_impls if i not in ("xla", "im2col")]
    if bad:
        raise SystemExit(f"--seed-impls: {bad} (xla, im2col)")
    k = pol.cfg.num_candidates
    values = [float(v) for v in np.geomspace(0.01, 1.0, a.values)] if a.values > 1 else [1.0]
    sw = sweep.check(sweep.Sweep.parse({"policy.lambda_clock": values}), pol)
    hp, seed_index = sweep.member_hparams(sw, pol, a.seeds)
    m_all = len(seed_index)
    key = jax.random.PRNGKey(0)

    cases: dict[str, dict] = {}
    failed: dict[str, str] = {}

    def add(phase, name, members, it, make_state, args_of_round):
        t0 = time.perf_counter()
        try:
            state = make_state()
            for args in args_of_round:
                state, _ = it(state, ds, *args)
            jax.block_until_ready(state.step)
        except Exception as err:  # out of device memory at M members, say: recorded, the rest still run
            failed[name] = f"{type(err).__name__}: {str(err)[:400]}"
            print(f"{name}: failed: {failed[name]}", file=sys.stderr, flush=True)
            return
        phase[name] = {"members": members, "it": it, "state": state, "args": args_of_round,
                       "compile_plus_first_s": time.perf_counter() - t0, "rounds_s": []}
        print(f"{name}: compiled + first round {phase[name]['compile_plus_first_s']:.1f} s", file=sys.stderr, flush=True)

    def time_phase(phase):
        """Alternating timed rounds of one phase's cases; then their states are freed, so that the
        next phase has the device's memory (32 paper-size members hold ~34 GB of parameters, moments
        and EMA, and their step needs ~40 GB more: with every case alive at once it ran out on an H100)."""
        for r in range(a.rounds):
            for name, c in list(phase.items()):
                t0 = time.perf_counter()
                try:
                    for args in c["args"]:
                        c["state"], _ = c["it"](c["state"], ds, *args)
                    jax.block_until_ready(c["state"].step)
                except Exception as err:
                    failed[name] = f"{type(err).__name__} in round {r + 1}: {str(err)[:400]}"
                    print(f"{name}: failed: {failed[name]}", file=sys.stderr, flush=True)
                    del phase[name]
                    continue
                c["rounds_s"].append(time.perf_counter() - t0)
            print(f"round {r + 1}/{a.rounds}: " + ", ".join(f"{n} {c['rounds_s'][-1]:.3f} s" for n, c in phase.items()),
                  file=sys.stderr, flush=True)
        for name, c in phase.items():
            c.pop("state")
            cases[name] = c
        phase.clear()
        jax.clear_caches()

    if not a.only_seeds:
        pair: dict[str, dict] = {}
        swept_it = train.make_seeded_iteration(pol, cfg, sampler, swept=True)
        add(pair, "swept", m_all, swept_it, lambda: train.init_states(pol, cfg, key, seed_index), [(hp,)])
        one_it = train.make_seeded_iteration(pol, cfg, sampler, swept=True)
        one_hp = [({n: v[m:m + 1] for n, v in hp.items()},) for m in range(m_all)]
        add(pair, "sequential", m_all, one_it, lambda: train.init_states(pol, cfg, key, seed_index[:1]), one_hp)
        time_phase(pair)
    for impl in seed_impls:
        ipol, icfg, _, isampler = training_setup(dataclasses.replace(net, conv_impl=impl), batch=a.batch,
                                                 steps_per_iter=a.steps_per_iter)
        seeds_phase: dict[str, dict] = {}
        for n in [int(c) for c in a.seed_counts.split(",") if c]:
            add(seeds_phase, f"seeds_{n}/{impl}", n, train.make_seeded_iteration(ipol, icfg, isampler),
                lambda n=n, ipol=ipol, icfg=icfg: train.init_states(ipol, icfg, key, np.arange(n)), [()])
        time_phase(seeds_phase)

    spi = a.steps_per_iter
    out = {"benchmark": "a hyperparameter sweep as one program (secd_jax.sweep) against its runs one after another",
           "commit": git_commit(ROOT), "device": getattr(dev, "device_kind", dev.platform), "platform": dev.platform,
           "jax": jax.__version__, "network": list(net.down_dims), "dtype": None if a.quick else a.dtype,
           "conv_impl": net.resolved_conv_impl(), "seed_impls": seed_impls,
           "batch": a.batch, "num_candidates": k, "steps_per_iter": spi, "rounds": a.rounds,
           "sweep": {"axis": "policy.lambda_clock", "values": values, "seeds": a.seeds, "members": m_all},
           "quick": bool(a.quick), "cases": {}, "failed": failed}
    for name, c in cases.items():
        med = float(np.median(c["rounds_s"]))
        out["cases"][name] = {"members": c["members"], "round_s_median": med, "rounds_s": c["rounds_s"],
                              "compile_plus_first_s": c["compile_plus_first_s"],
                              "ms_per_step_all_members": med / spi * 1e3,
                              "samples_per_s": c["members"] * a.batch * k * spi / med}
    cs = out["cases"]
    out["sweep_speedup"] = (cs["swept"]["samples_per_s"] / cs["sequential"]["samples_per_s"]
                            if "swept" in cs and "sequential" in cs else None)
    out["seed_cost_vs_one_seed"] = {}  # {impl: {seeds_N: time of N seeds / time of 1 seed, same impl}}
    for impl in seed_impls:
        one = cs.get(f"seeds_1/{impl}")
        if one:
            out["seed_cost_vs_one_seed"][impl] = {n.split("/")[0]: c["round_s_median"] / one["round_s_median"]
                                                  for n, c in cs.items() if n.startswith("seeds_") and n.endswith("/" + impl)}
    text = json.dumps(out, indent=1)
    print(text)
    path = pathlib.Path(a.out) if a.out else None if (a.quick or cpu) else \
        ROOT / "benchmarks" / "results" / f"sweep_{_file_tag(dev)}.json"
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
        if not a.out and not cpu and out["sweep_speedup"] is not None:
            summary.update([{"name": "sweep_8x4_speedup" if (a.values, a.seeds) == (8, 4) else f"sweep_{a.values}x{a.seeds}_speedup",
                             "value": out["sweep_speedup"],
                             "unit": f"x (samples/s, {a.values} lambda_clock values x {a.seeds} seeds in one program / "
                                     "the same runs one after another, same run)",
                             "device": out["device"], "commit": out["commit"], "source": summary.source_of(path)}])
    return 0


if __name__ == "__main__":
    sys.exit(main())
