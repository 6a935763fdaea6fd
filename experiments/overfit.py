"""Memorisation check across a run's checkpoints: open-loop chunk error on the training windows against
demonstrations the run never trained on, beside each checkpoint's closed-loop success.

    python -m experiments.overfit --run runs/quickstart --held-out data/more_demos.hdf5 --skip 64 \
        --out experiments/results/diagnostics/quickstart_overfit_cpu.json

For every kept checkpoint (`ckpt_*.npz`) of each `--run`: `secd_jax.diagnose.open_loop_error` of its EMA
policy (seed 0) on the run's own training split and on the held-out demos, in action units over the
executed plan indices, and the closed-loop success the run logged at that step (metrics.jsonl). A
training error that keeps falling while the held-out error rises, with success following the held-out
error, is memorisation of too few demonstrations.

Held out: `--held-out PATH` (episodes from `--skip` on; `--skip` is how many of its first episodes the
run did train on, e.g. 64 when that file extends the run's own generated demos with the same generator
seed), else the run's own validation split.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform

import numpy as np


def _evals(run_dir: pathlib.Path) -> dict[int, float]:
    """{step: seed-0 closed-loop success} from the run's metrics.jsonl (diagnose's reader: the last row of a
    step counts)."""
    from secd_jax import diagnose

    path = run_dir / "metrics.jsonl"
    rows = diagnose._eval_rows(path) if path.exists() else []
    return {int(r["step"]): float(r["per_seed"][0]["success_rate"]) for r in rows}


def checkpoints(run_dir: pathlib.Path) -> list[pathlib.Path]:
    """The run's kept `ckpt_*.npz`, in step order."""
    return sorted(run_dir.glob("ckpt_*.npz"), key=lambda p: int(p.stem.split("_")[1]))


def _stores(cfg, prep, run_dir: pathlib.Path, held_out, skip: int):
    """(training split of the run's demos, held-out store): `held_out` from episode `skip` on, else the
    run's validation split."""
    from secd_jax import diagnose, experiment
    from secd_jax.data import split_store

    demos_path, _ = diagnose.find_demos(None, cfg, run_dir)
    if demos_path is None:
        raise ValueError(f"no demonstrations file for {run_dir} (task.demos or RUN/demos.hdf5)")
    train_store, val_store = split_store(experiment.load_store(cfg, prep.env, demos_path, prep.obs_keys))
    if held_out is not None:
        store = experiment.load_store(cfg, prep.env, held_out, prep.obs_keys)
        if skip >= store.num_episodes:
            raise ValueError(f"--skip {skip} leaves none of the {store.num_episodes} episodes of {held_out}")
        return train_store, store.select_episodes(np.arange(skip, store.num_episodes))
    if val_store is None:
        raise ValueError(f"{run_dir}'s split holds no validation episode: pass --held-out PATH")
    return train_store, val_store


def run_rows(run_dir, held_out=None, *, skip: int = 0, num_windows: int = 512, seed: int = 0) -> list[dict]:
    """One row per kept checkpoint of `run_dir`: step, closed-loop success, train and held-out RMSE
    (executed indices; overall and per action group) and their ratio."""
    import jax

    from secd_jax import checkpoint, config as config_lib, diagnose, experiment

    run_dir = pathlib.Path(run_dir)
    paths = checkpoints(run_dir)
    if not paths:
        raise ValueError(f"{run_dir} holds no ckpt_*.npz")
    evals = _evals(run_dir)
    rows, stores, task = [], None, None
    for path in paths:
        arrays, meta = checkpoint.load(path)
        cfg = config_lib.from_dict(meta["config"])
        prep, params = experiment.trained_policy(cfg, arrays, where=str(path))
        if stores is None:  # the demos are read once per run: its checkpoints share one task config
            stores, task = _stores(cfg, prep, run_dir, held_out, skip), cfg.task
        elif cfg.task != task:
            raise ValueError(f"{path.name} was trained on another task config than {paths[0].name}")
        train_store, held = stores
        r = diagnose.open_loop_error(prep, params, train_store, held, num_windows=num_windows,
                                     key=jax.random.PRNGKey(seed))
        ex = lambda split: {g: v["rmse"] for g, v in r[split]["executed"].items()}  # noqa: E731
        rows.append({"run": str(run_dir), "checkpoint": path.name, "step": int(meta["step"]),
                     "closed_loop_success": evals.get(int(meta["step"])),
                     "train_episodes": r["train"]["episodes"], "held_out_episodes": r["val"]["episodes"],
                     "windows": [r["train"]["windows"], r["val"]["windows"]],
                     "train_rmse": ex("train"), "held_out_rmse": ex("val"),
                     "held_over_train": r["val_over_train_rmse"]})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.overfit", description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", required=True, help="a run directory (repeatable)")
    p.add_argument("--held-out", help="demonstrations HDF5 the runs never trained on (default: each run's validation split)")
    p.add_argument("--skip", type=int, default=0, help="leading episodes of --held-out to leave out (the ones a run trained on)")
    p.add_argument("--windows", type=int, default=512, help="windows per split")
    p.add_argument("--out", help="write the rows here as JSON")
    a = p.parse_args(argv)
    if a.skip < 0:
        raise SystemExit("--skip must be >= 0")
    import jax

    from experiments import results

    rows = []
    for run in a.run:
        for row in run_rows(run, a.held_out, skip=a.skip, num_windows=a.windows):
            rows.append(row)
            s = row["closed_loop_success"]
            print(f"{row['run']} step {row['step']}: success {'-' if s is None else f'{s:.3f}'}; open-loop RMSE "
                  f"train {row['train_rmse']['all']:.4f}, held out {row['held_out_rmse']['all']:.4f} "
                  f"(x{row['held_over_train']:.2f})", flush=True)
    if a.out:
        out = {"name": pathlib.Path(a.out).stem, "device": f"{jax.devices()[0].device_kind} ({platform.machine()}), "
               f"jax {jax.__version__}", "commit": results.git_commit(pathlib.Path(__file__).parent), "held_out": a.held_out, "skip": a.skip, "rows": rows}
        pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
