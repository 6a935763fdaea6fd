"""Mode coverage of the drifting-trained SECD variants on the toy tasks: one positive (P = 1) against
neighbour positives (SECDConfig.positives='neighbors', issue #13 items 2-3).

    python -m experiments.toy_modes --task three_modes --out experiments/results/diagnostics/toy_three_modes_1000steps_cpu.json

Each setting trains `seeds` seeds in one program (`train.make_seeded_iteration`, vmap over seeds) and
draws ONE latent per held-out observation, as at deployment. Per seed it reports each mode's fraction
(a chunk counts for the mode whose expert chunk at that observation is nearest, `toy.nearest_mode`),
the error |fraction - weight| per mode, the median RMSE to the nearest mode and the share of chunks
within `tolerance` of one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import platform
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax import toy, train
from secd_jax.policies import NetworkConfig, SECDConfig, secd

# task: (trainer sampler, held-out sampler, all-modes chunks of the held-out draw, mode weights)
TASKS = {
    "bimodal": (toy.sampler, toy.sample, lambda d: toy.bimodal_chunks(d["p"]), (0.5, 0.5)),
    "three_modes": (toy.three_mode_sampler, toy.sample_three_modes, lambda d: toy.three_mode_chunks(d["p"]),
                    toy.THREE_MODE_WEIGHTS),
}
NET = NetworkConfig(down_dims=(32,), embed_dim=16, n_groups=8)  # the toy tests' one-level U-Net
OBS = {"state": (2,)}


@dataclasses.dataclass(frozen=True)
class Setting:
    """One training setting (policy switches on top of `base_policy`, trainer sizes)."""

    name: str
    policy: dict
    steps: int = 1000  # at 300, two of four seeds of D had not yet left a one-mode state (diagnostics/toy_bimodal_coverage_search_cpu.json)
    batch_size: int = 32
    lr: float = 3e-3
    seeds: int = 4


def base_policy(variant: str, **overrides) -> SECDConfig:
    return SECDConfig(variant=variant, num_candidates=8, network=NET, **overrides)


def train_seeds(policy_cfg: SECDConfig, task: str, setting: Setting, key=jax.random.PRNGKey(0)):
    """(policy, EMA params with a leading seed axis) after `setting.steps` steps on `task`."""
    policy = secd.make(policy_cfg, OBS, 2)
    cfg = train.TrainConfig(steps=setting.steps, batch_size=setting.batch_size, steps_per_iter=setting.steps,
                            lr=setting.lr, warmup=20, weight_decay=0.0, seeds=setting.seeds)
    state = train.init_states(policy, cfg, key)
    state, _ = train.make_seeded_iteration(policy, cfg, TASKS[task][0](setting.batch_size))(state, None)
    skipped = np.asarray(state.skipped)
    if skipped.any():
        raise RuntimeError(f"{int(skipped.sum())} non-finite updates in {policy_cfg}")
    return policy, state.ema.params


def mode_report(policy, params, task: str, *, num_test: int = 512, tolerance: float = 0.15, key=jax.random.PRNGKey(123)):
    """Per seed: fractions, |fraction - weight| per mode, max error, median RMSE, share within tolerance."""
    _, draw, all_chunks, weights = TASKS[task]
    held_out = draw(key, num_test)
    chunks = all_chunks(held_out)  # [N, M, H, 2]
    sample = jax.jit(jax.vmap(lambda p: policy.sample_fn(p, held_out["obs"], jax.random.PRNGKey(9))))
    actions = sample(params)  # [S, N, H, 2]
    mode, rmse = jax.vmap(lambda a: toy.nearest_mode(a, chunks))(actions)
    out = []
    for s in range(actions.shape[0]):
        frac = np.bincount(np.asarray(mode[s]), minlength=len(weights)) / num_test
        err = np.abs(frac - np.asarray(weights))
        r = np.asarray(rmse[s])
        out.append({"fractions": frac.round(4).tolist(), "fraction_errors": err.round(4).tolist(),
                    "max_fraction_error": round(float(err.max()), 4), "median_rmse": round(float(np.median(r)), 4),
                    "within_tolerance": round(float(np.mean(r <= tolerance)), 4)})
    return out


def compare(task: str, settings, variants=("D", "A"), **report_kw):
    """{variant: {setting name: {'config', 'seeds': [per-seed report], 'mean_max_fraction_error', 'wall_s'}}}."""
    results = {}
    for variant in variants:
        for setting in settings:
            t0 = time.time()
            policy, params = train_seeds(base_policy(variant, **setting.policy), task, setting)
            per_seed = mode_report(policy, params, task, **report_kw)
            row = {"policy": setting.policy, "steps": setting.steps, "batch_size": setting.batch_size,
                   "lr": setting.lr, "seeds": per_seed,
                   "mean_max_fraction_error": round(float(np.mean([r["max_fraction_error"] for r in per_seed])), 4),
                   "mean_within_tolerance": round(float(np.mean([r["within_tolerance"] for r in per_seed])), 4),
                   "wall_s": round(time.time() - t0, 1)}
            results.setdefault(variant, {})[setting.name] = row
            print(f"{task} {variant} {setting.name}: max |frac - w| per seed "
                  f"{[r['max_fraction_error'] for r in per_seed]}, within tol {[r['within_tolerance'] for r in per_seed]}, "
                  f"{row['wall_s']} s", flush=True)
    return results


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# The estimator settings under which neighbour positives covered the bimodal toy's modes (measured:
# with the default floor 1e-3, temperatures (0.02, 0.05, 0.2) and a zero curve head, P = 8 or 32 still
# gave one mode, or their mean): no affinity floor, wider kernel temperatures, a non-zero curve head.
ESTIMATOR = {"affinity_floor": 0.0, "temperatures": (0.2, 0.5, 1.0), "curve_head_init": "default"}
NEIGHBORS = dict(ESTIMATOR, positives="neighbors", num_positives=16, positive_temperature=1.0)
DEFAULT_SETTINGS = (
    Setting("paired_P1", dict(ESTIMATOR)),
    Setting("neighbors_obs_P16", dict(NEIGHBORS)),
    Setting("neighbors_embedding_P16", dict(NEIGHBORS, positive_space="embedding")),
)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", choices=sorted(TASKS), default="three_modes")
    ap.add_argument("--variants", default="D,A")
    ap.add_argument("--steps", type=int, default=None, help="override every setting's steps")
    ap.add_argument("--seeds", type=int, default=None, help="override every setting's seeds")
    ap.add_argument("--affinity-floor", type=float, default=None, help="set policy.affinity_floor in every setting")
    ap.add_argument("--device", default="2-core CPU", help="the machine's name in the results file")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    settings = []
    for s in DEFAULT_SETTINGS:
        pol = dict(s.policy) if args.affinity_floor is None else dict(s.policy, affinity_floor=args.affinity_floor)
        settings.append(dataclasses.replace(s, policy=pol, steps=args.steps or s.steps, seeds=args.seeds or s.seeds))
    t0 = time.time()
    results = compare(args.task, settings, tuple(args.variants.split(",")))
    doc = {"task": args.task, "mode_weights": list(TASKS[args.task][3]), "device": args.device,
           "platform": platform.platform(), "jax": jax.__version__, "commit": _commit(),
           "network": dataclasses.asdict(NET), "num_candidates": 8, "held_out_observations": 512, "tolerance": 0.15,
           "metric": "per seed: fraction of one-latent samples nearest each mode, |fraction - weight|",
           "results": results, "wall_s": round(time.time() - t0, 1)}
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.out}")
    return doc


if __name__ == "__main__":
    main()
