"""`secd` command line: train, eval, demos, render.

    secd train                                   # the quickstart preset: narrowed Cup Place, ~10 min on 2 CPU cores
    secd train --preset cup_place --policy.variant=B --train.seeds=3 --run.out_dir=runs/b
    secd train --run.out_dir=runs/x --run.resume=true          # continue where it stopped
    secd train --policy dp --run.out_dir=runs/dp                # a baseline, same trainer and evaluator
    secd train --policy onedp --teacher.checkpoint=runs/dp/best.npz --run.out_dir=runs/onedp
    secd eval --checkpoint runs/quickstart/best.npz --eval.num_episodes=1000 --eval.inference_delay=2
    secd eval --checkpoint runs/conveyor/best.npz --task.env.belt_speed=0.35   # env settings that keep the shapes
    secd demos --task conveyor_cup --episodes 200 --out data/conveyor.hdf5
    secd demos --task robomimic/lift --episodes 200 --out data/lift.hdf5   # robosuite, scripted (lift, can, square, transport)
    secd train --preset robomimic_lift task.demos=data/lift.hdf5             # or a RoboMimic PH low-dim file
    secd render --demos data/conveyor.hdf5 --episode 0 --out ep0.mp4
    secd diagnose --checkpoint runs/quickstart/best.npz [--episodes 200] [--out DIR] [--demos PATH]
    secd grid run|status|report SPEC          # experiments/grid.py: a grid of runs, resumable, and its tables
Overrides are dotted config paths (see secd_jax.config); `--x=y` and `x=y` are both accepted.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys


ALIASES = {"policy": "policy_name", "teacher.checkpoint": "teacher_checkpoint"}


def _split_overrides(items: list[str]) -> list[str]:
    out = []
    items = list(items)
    # `--policy onedp` (a separate value) is accepted for the method switch
    for i, item in enumerate(items[:-1]):
        if item in ("--policy", "policy") and "=" not in items[i + 1]:
            items[i : i + 2] = [f"policy={items[i + 1]}"]
            break
    for item in items:
        item = item[2:] if item.startswith("--") else item
        key = item.split("=", 1)[0]
        if key in ALIASES:
            item = ALIASES[key] + item[len(key):]
        if "=" not in item:
            raise SystemExit(f"secd: override {item!r} must look like section.field=value")
        out.append(item)
    return out


def _default_gl() -> None:
    """MUJOCO_GL=egl unless chosen or no libEGL exists (`envs.render.default_gl`), before mujoco loads."""
    from envs import render

    render.default_gl()


def cmd_train(argv: list[str]) -> int:
    _default_gl()
    from secd_jax import config as config_lib, experiment

    p = argparse.ArgumentParser(prog="secd train", description="Train and evaluate a policy (see secd_jax.experiment).")
    p.add_argument("--preset", default="quickstart", help="quickstart (default), cup_place, conveyor_cup, robomimic_lift|can|square|transport (with task.demos=PATH.hdf5)")
    args, rest = p.parse_known_args(argv)
    cfg = config_lib.from_preset(args.preset, _split_overrides(rest))
    if args.preset == "quickstart" and cfg.task == config_lib.preset("quickstart").task:  # said only when true
        experiment.log("quickstart: Cup Place with the cup and coaster start regions narrowed to 2 x 2 cm, a CPU-sized "
                       "SECD-D; the full task is --preset cup_place (paper size, for a GPU)")
    from secd_jax import parallel

    # several hosts: join JAX's distributed runtime before anything uses JAX's devices
    parallel.initialize(cfg.run.coordinator, cfg.run.num_processes, cfg.run.process_id)
    results = experiment.run(cfg)
    if parallel.is_main_process():
        _print_results(results, pathlib.Path(cfg.run.out_dir))
    return 0


def _values_text(values: dict) -> str:
    """A sweep member's or value's settings as printed: 'policy.lambda_clock=0.1, train.lr_scale=2'."""
    return ", ".join(f"{k}={v}" for k, v in values.items())


def _print_results(results: dict, run_dir: pathlib.Path) -> None:
    final = results["final_eval"]
    print()
    print(f"== {results['policy']} on {results['task']} ({results['nfe']} NFE, {results['parameters']:,} parameters, "
          f"{results['train_seconds']:.0f} s of training on {results['device']})")
    members = results.get("sweep", {}).get("members")  # a sweep: member m = (its values, its seed)
    for s, (ev, rep) in enumerate(zip(final, results["per_seed"])):
        lo, hi = ev["success_ci95"]
        who = f"seed {s}" if not members else (
            f"member {s} ({_values_text(members[s]['values'])}, seed {members[s]['seed']})")
        print(f"{who}: final success {ev['success_rate']:.3f} over {ev['episodes']} episodes "
              f"(95% Wilson CI [{lo:.3f}, {hi:.3f}]); best {rep['best']:.3f}; mean of last evaluations "
              f"{[v for k, v in rep.items() if k.startswith('final')][0]:.3f}")
    for i, v in enumerate(results.get("sweep", {}).get("per_value", [])):
        best = v["across_seeds"]["best"]
        print(f"{_values_text(v['values'])}: best {best['mean']:.3f} +- {best['std']:.3f} "
              f"over {len(v['members'])} seed(s); its best checkpoint: {run_dir / f'best_value_{i}.npz'}")
    media = results.get("media", {})
    # a sweep's media come per value (its first seed); a plain run's once
    for m in media.get("per_value", [media] if media else []):
        who = "" if "values" not in m else _values_text(m["values"]) + ": "
        if "clock_plot" in m:
            print(f"{who}clock plot: {m['clock_plot']}")
        for v in m.get("videos", []):
            print(f"{who}video: {v} (contact sheet {pathlib.Path(v).with_suffix('.png')})")
        if "video_error" in m:
            print(f"{who}videos skipped: {m['video_error']}")
    print(f"results: {run_dir / 'results.json'}; metrics: {run_dir / 'metrics.jsonl'}")


def cmd_eval(argv: list[str]) -> int:
    from secd_jax import checkpoint, config as config_lib, evaluate, experiment

    p = argparse.ArgumentParser(prog="secd eval", description="Closed-loop evaluation of a checkpoint's EMA policy.")
    p.add_argument("--checkpoint", required=True, help="ckpt_*.npz or best.npz of a run directory")
    p.add_argument("--seed-index", type=int, default=0, help="which trained seed to evaluate")
    p.add_argument("--json", help="write the summary here")
    args, rest = p.parse_known_args(argv)
    path = pathlib.Path(args.checkpoint)
    arrays, meta = checkpoint.load(path)
    # eval.* and the env settings that keep the observation and action shapes (checked by building the env)
    cfg = experiment.eval_config(config_lib.from_dict(meta["config"]), _split_overrides(rest))
    if not 0 <= args.seed_index < cfg.train.members:
        raise SystemExit(f"secd eval: --seed-index must lie in [0, {cfg.train.members - 1}]")
    # The run's own normalisers travel inside the checkpoint: no demonstrations file is read here.
    # Every seed through the ONE program the trainer's evaluator compiles (evaluate.over_seeds), then the
    # asked-for seed: MJX rollouts are chaotic, so a differently batched program (one seed alone) rounds
    # differently and its episode lengths drift from the run's own evaluation of the same checkpoint.
    prep, params = experiment.trained_policies(cfg, arrays, where=str(path))
    seeds_rollout = evaluate.over_seeds(evaluate.make_rollout(prep.env, prep.planner, cfg.eval))
    summary = experiment.evaluate_seeds(prep, seeds_rollout, params, evaluate.episode_keys(cfg.eval))[args.seed_index]
    summary["checkpoint"] = str(path)
    summary["step"] = meta["step"]
    print(json.dumps(summary, indent=1))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of `secd`: a bad input or a refused run prints ONE line (`secd <command>: error: ...`)
    and exits 1; `--debug` anywhere on the command line shows the traceback instead."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    try:
        return _dispatch(argv)
    except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, `timeout -s INT`: training stopped with a checkpoint
        if debug:
            raise
        name = argv[0] if argv else "secd"
        print(f"secd {name}: {exc or 'interrupted'}", file=sys.stderr)
        return 130  # the shell's code for a SIGINT stop
    except (ValueError, OSError, KeyError, RuntimeError, MemoryError) as exc:
        if debug:
            raise
        name = argv[0] if argv else "secd"
        message = str(exc) if not isinstance(exc, KeyError) else f"missing key {exc}"
        print(f"secd {name}: error: {message} (rerun with --debug for the traceback)", file=sys.stderr)
        return 1


def _dispatch(argv: list[str]) -> int:
    commands = {"train": cmd_train, "eval": cmd_eval, "demos": None, "render": None, "diagnose": None, "grid": None}
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in commands:
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    name, rest = argv[0], argv[1:]
    if name == "demos":
        from envs import demos

        return demos.main(rest)
    if name == "render":
        _default_gl()
        from envs import render

        return render.main(rest)
    if name == "grid":  # experiments/ grids: run (resumable), status, report
        _default_gl()
        from experiments import grid

        return grid.main(rest)
    if name == "diagnose":  # imported before mujoco loads, so its MUJOCO_GL=egl default takes effect
        from secd_jax import diagnose

        return diagnose.main(rest)
    return commands[name](rest)


if __name__ == "__main__":
    sys.exit(main())
