"""The trainer's progress callback, built from small pieces (brax's progress-function shape).

`train.fit` calls `callback(iteration, state, metrics)` after every host iteration (`steps_per_iter`
optimiser steps). `compose` builds that callback from pieces, each `piece(iteration, step, state,
metrics, last) -> None`, called in order:

    MetricsLog       metrics.jsonl rows (train + eval) and TensorBoard scalars per seed
    DivergenceGuard  warns when updates were skipped as non-finite; raises TrainingDiverged past a fraction
    Evaluator        closed-loop evaluation of all seeds (one program) every `every` iterations; keeps the history
    Checkpointer     checkpoints every `every` iterations; best.npz by the seed-mean success
    StopOnSignal     after SIGINT / SIGTERM: a checkpoint at the iteration that just ended, then Interrupted

A piece is due at `iteration % every == 0` and always at the last iteration. The state carries a
leading seed axis: `state.skipped` [S], per-seed metrics [S].
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import signal
import sys
import threading
import time
from typing import Any, Callable, Sequence

import jax
import numpy as np

from secd_jax import checkpoint, tensorboard


Piece = Callable[[int, int, Any, dict, bool], None]


class TrainingDiverged(RuntimeError):
    """Most optimiser updates of a seed were non-finite and skipped (`run.max_skipped_fraction`)."""


class Interrupted(KeyboardInterrupt):
    """Training stopped on a signal (`StopOnSignal`) at `step`: checkpointed there by the writing process
    (`run.resume=true` continues), or, with finished=True, after the run's last step and its results."""

    def __init__(self, step: int, signal_name: str, *, checkpointed: bool = True, finished: bool = False):
        what = ("finished, results written" if finished else
                "checkpointed; run.resume=true continues" if checkpointed else "the writing process checkpoints")
        super().__init__(f"stopped on {signal_name} at step {step}, {what}")
        self.step, self.signal_name, self.finished = step, signal_name, finished


def compose(steps_per_iter: int, total_steps: int, *pieces: Piece) -> Callable[[int, Any, dict], None]:
    """The `train.fit` callback that runs `pieces` in order with the step count and the last-call flag."""

    def callback(iteration: int, state, metrics: dict) -> None:
        step = iteration * steps_per_iter
        last = step >= total_steps
        for piece in pieces:
            piece(iteration, step, state, metrics, last)

    return callback


def _due(iteration: int, every: int, last: bool) -> bool:
    return iteration % every == 0 or last


def _skipped(state) -> np.ndarray:
    return np.asarray(jax.device_get(state.skipped))


class MetricsLog:
    """metrics.jsonl (one JSON row per logged iteration and per evaluation) plus, when `board_dirs` is
    given, one TensorBoard writer per seed. A fresh run truncates the file; a resume appends after the
    rows the caller kept (`append=True`)."""

    def __init__(self, path: pathlib.Path, *, every: int, append: bool, board_dirs: Sequence[pathlib.Path] = ()):
        self.every = every
        self._file = open(path, "a" if append else "w")
        self._boards = [tensorboard.SummaryWriter(d) for d in board_dirs]

    def write(self, row: dict) -> None:
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def __call__(self, iteration: int, step: int, state, metrics: dict, last: bool) -> None:
        if not _due(iteration, self.every, last):
            return
        row = {"kind": "train", "step": step, **{k: np.asarray(v).tolist() for k, v in metrics.items()}}
        row["skipped_updates"] = _skipped(state).tolist()
        self.write(row)
        for s, board in enumerate(self._boards):
            board.scalars(step, {f"train/{k}": np.asarray(v)[s] for k, v in metrics.items() if np.ndim(v) == 1})

    def evaluation(self, step: int, per_seed: list[dict]) -> None:
        """One eval row (all seeds) and each seed's scalar eval metrics on its board."""
        for board, r in zip(self._boards, per_seed):
            scalars = {f"eval/{k}": v for k, v in r.items() if isinstance(v, (int, float))}
            if "obs_range" in r:
                scalars["eval/obs_worst_max_abs"] = r["obs_range"]["worst_max_abs"]
                scalars["eval/obs_episodes_outside"] = r["obs_range"]["episodes_outside_any"]
            scalars["eval/success_ci95_low"], scalars["eval/success_ci95_high"] = r["success_ci95"]
            board.scalars(step, scalars)
        self.write({"kind": "eval", "step": step, "per_seed": per_seed})

    def close(self) -> None:
        self._file.close()
        for board in self._boards:
            board.close()


@dataclasses.dataclass
class DivergenceGuard:
    """Stops a run whose seeds skip more than `max_fraction` of their updates as non-finite (their
    checkpoints then end at the last healthy one); warns, every `every` iterations, while any are. In a
    sweep (`swept`) it stops only when every member has, and warns naming the diverged members."""

    max_fraction: float
    every: int
    log: Callable[[str], None]
    swept: bool = False  # a sweep: stop only when every member has diverged

    def __call__(self, iteration: int, step: int, state, metrics: dict, last: bool) -> None:
        skipped = _skipped(state)
        over = skipped / max(step, 1) > self.max_fraction
        if self.swept and over.any() and not over.all():
            # a sweep's diverged members (an aggressive lr_scale, say) keep their last finite state: the
            # others, other values, train on; the run stops only when every member has diverged
            if _due(iteration, self.every, last):
                self.log(f"warning: step {step}: members {np.flatnonzero(over).tolist()} of the sweep diverged "
                         f"({skipped[over].tolist()} updates skipped as non-finite); the other members train on")
            return
        if np.any(over):
            raise TrainingDiverged(
                f"training diverged: {skipped.tolist()} of {step} updates per seed were skipped as non-finite "
                f"(more than run.max_skipped_fraction {self.max_fraction:g}); lower train.lr or set "
                f"train.clip_norm. Checkpoints stop at the last one before this step.")
        if skipped.any() and _due(iteration, self.every, last):
            self.log(f"warning: step {step}: {skipped.tolist()} updates per seed skipped as non-finite so far")


class Evaluator:
    """Closed-loop evaluation of every seed. `evaluate_seeds(state) -> [summary per seed]` (each a
    `stats.summarize` dict, optionally with 'obs_range'), all seeds at once: the trainer passes one
    compiled program over the seed axis (`evaluate.over_seeds`), not a loop. `history[s]` collects
    seed s's summaries with their step, and `evaluated` says whether the current iteration evaluated
    (the checkpointer reads both)."""

    def __init__(self, evaluate_seeds: Callable[[Any], list[dict]], seeds: int, *, every: int, metrics_log: MetricsLog,
                 log: Callable[[str], None], history: list[list[dict]] | None = None):
        self.evaluate_seeds, self.seeds, self.every = evaluate_seeds, seeds, every
        self.metrics_log, self.log = metrics_log, log
        self.history: list[list[dict]] = history if history is not None else [[] for _ in range(seeds)]
        self.evaluated = False

    def __call__(self, iteration: int, step: int, state, metrics: dict, last: bool) -> None:
        self.evaluated = _due(iteration, self.every, last)
        if not self.evaluated:
            return
        results = list(self.evaluate_seeds(state))
        if len(results) != self.seeds:
            raise ValueError(f"the evaluation returned {len(results)} seed summaries for {self.seeds} trained seeds")
        for s, r in enumerate(results):
            self.history[s].append(dict(r, step=step))
        self.metrics_log.evaluation(step, results)
        rates = [r["success_rate"] for r in results]
        ood = results[0].get("obs_range", {})
        self.log(f"step {step}: success {np.mean(rates):.3f} per seed {rates} "
                 f"(95% CI seed 0: [{results[0]['success_ci95'][0]:.2f}, {results[0]['success_ci95'][1]:.2f}])"
                 + (f"; inputs: {ood['episodes_outside_any']:.0%} of episodes left the training range, furthest "
                    f"{ood['worst']} at |{ood['worst_max_abs']:.1f}|" if ood else "")
                 + (f"; {[r['diverged_episodes'] for r in results]} episodes per seed ended on a non-finite "
                    "observation (the simulation blew up)" if any(r.get("diverged_episodes") for r in results) else ""))


class Checkpointer:
    """Saves {'state', 'normalizers'} every `every` iterations (and at the last), keeping `keep_last`;
    a checkpoint whose iteration evaluated a new best seed-mean success is also written as best.npz.

    values: a swept run's value combinations, [{'members': [indices], 'values': {name: value}, 'config':
    the unswept config dict of that value with its seeds}] (`experiment.run`). best.npz then holds the
    best mean over ALL members, which mixes values; each combination i also gets `best_value_<i>.npz`
    when ITS seed-mean improves: that value's members only, under its own config, i.e. the best.npz
    its unswept run would have written (`secd eval`, a teacher, a grid condition read it as such)."""

    def __init__(self, run_dir: pathlib.Path, *, every: int, keep_last: int, config: dict, normalizers: dict,
                 evaluator: Evaluator, values: Sequence[dict] | None = None):
        self.run_dir, self.every, self.keep_last = run_dir, every, keep_last
        self.config, self.normalizers, self.evaluator = config, normalizers, evaluator
        self.best = max([h[-1]["success_rate"] for h in evaluator.history if h] or [-1.0])
        self.values = list(values or ())
        self.value_best = [self._resumed_value_best(i) for i in range(len(self.values))]
        self.saved_step: int | None = None

    def _resumed_value_best(self, i: int) -> float:
        meta = self.run_dir / f"best_value_{i}.json"
        try:
            return float(json.loads(meta.read_text())["value_mean"])
        except (OSError, ValueError, KeyError, TypeError):
            return -1.0

    def __call__(self, iteration: int, step: int, state, metrics: dict, last: bool) -> None:
        if _due(iteration, self.every, last):
            self.save(step, state)

    def save(self, step: int, state) -> None:
        """A checkpoint of `state` at `step` now (due or not: `StopOnSignal` calls it on a stop)."""
        self.saved_step = step
        history = self.evaluator.history
        mean_rate = float(np.mean([h[-1]["success_rate"] for h in history])) if all(history) else -1.0
        is_best = self.evaluator.evaluated and mean_rate > self.best
        if is_best:
            self.best = mean_rate
        checkpoint.save(self.run_dir, step, {"state": state, "normalizers": self.normalizers}, config=self.config,
                        metrics={"eval_history": history}, keep_last=self.keep_last, is_best=is_best)
        if not (self.values and self.evaluator.evaluated):
            return
        for i, v in enumerate(self.values):
            members = v["members"]
            rate = float(np.mean([history[m][-1]["success_rate"] for m in members]))
            if rate <= self.value_best[i]:
                continue
            self.value_best[i] = rate
            lo, hi = members[0], members[-1] + 1  # value-major: a value's members are contiguous
            mine = jax.tree.map(lambda x: x[lo:hi], state)
            checkpoint.write(self.run_dir / f"best_value_{i}.npz", step, {"state": mine, "normalizers": self.normalizers},
                             config=v["config"], metrics={"eval_history": [history[m] for m in members]},
                             value_mean=rate, sweep_values=v["values"], swept_run_members=list(members))


class StopOnSignal:
    """A graceful stop: while `with` holds it, SIGINT and SIGTERM only set `requested` (the iteration
    in flight runs to its end, with its evaluation if due); the piece then checkpoints that iteration
    (unless the Checkpointer just did) and raises `Interrupted`. A run cut off by `timeout -s INT` or
    a grid's worker stopping so loses nothing but the iteration in flight, not everything since the
    last periodic checkpoint. A stop that arrives during the last iteration is not lost: the run ends
    normally and its caller reads `requested` (`experiment.run` writes its results, then raises).

    A second signal more than `force_after_s` after the first raises KeyboardInterrupt at once (an
    impatient Ctrl-C); one sooner is the same stop arriving twice (a process group's SIGINT and then
    its parent's SIGTERM). Several processes (`agree`, e.g. `parallel.any_process`) decide together
    every iteration, so that all stop at the same step: one that went on alone would wait forever in
    the next step's collective. Outside the main thread nothing is installed; a signal the process
    ignored (SIG_IGN, e.g. under nohup) stays ignored. Without a checkpointer (not the writing process)
    it only raises. The handler writes its one line straight to stderr's descriptor: a print could
    re-enter a blocked buffered write."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, checkpointer: Checkpointer | None, *, log: Callable[[str], None], force_after_s: float = 5.0,
                 agree: Callable[[bool], bool] | None = None):
        self.checkpointer, self.log, self.force_after_s, self.agree = checkpointer, log, force_after_s, agree
        self.requested: str | None = None
        self._first = 0.0
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.requested is None:
            self.requested, self._first = name, time.monotonic()
            msg = (f"[secd {time.strftime('%H:%M:%S')}] {name}: stopping after the iteration in flight, with a "
                   f"checkpoint (again after {self.force_after_s:.0f} s to stop at once)\n")
            try:
                os.write(sys.stderr.fileno(), msg.encode())
            except (OSError, ValueError):
                pass  # no stderr: the stop itself still happens
        elif time.monotonic() - self._first > self.force_after_s:
            raise KeyboardInterrupt(f"second {name}: stopped at once, after the last checkpoint")

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                if signal.getsignal(sig) is signal.SIG_IGN:
                    continue
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: set from C code
        self._previous.clear()

    def __call__(self, iteration: int, step: int, state, metrics: dict, last: bool) -> None:
        if last:
            return  # the run ends here anyway; `requested` tells the caller
        stop = self.requested is not None
        if self.agree is not None:
            stop = self.agree(stop)
        if not stop:
            return
        name = self.requested or "a stop of another process"
        if self.checkpointer is not None:
            if self.checkpointer.saved_step != step:
                self.checkpointer.save(step, state)
            self.log(f"{name}: checkpointed step {step}; run.resume=true continues from it")
        raise Interrupted(step, name, checkpointed=self.checkpointer is not None)
