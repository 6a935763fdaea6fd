"""The composable progress pieces: due iterations, the divergence guard, eval history and best.npz
selection, and the metrics rows they write. Tiny fake states; no training."""

from __future__ import annotations

import json
import types

import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import progress


def _state(skipped):
    return types.SimpleNamespace(skipped=jnp.asarray(skipped))


def test_compose_passes_step_and_last_flag_to_every_piece_in_order():
    calls = []
    cb = progress.compose(100, 300, lambda *a: calls.append(("a",) + a[:2] + a[4:]), lambda *a: calls.append(("b",) + a[:2] + a[4:]))
    for it in (1, 2, 3):
        cb(it, None, {})
    assert calls == [("a", 1, 100, False), ("b", 1, 100, False), ("a", 2, 200, False), ("b", 2, 200, False),
                     ("a", 3, 300, True), ("b", 3, 300, True)]


def test_divergence_guard_warns_then_raises_past_the_fraction():
    logged = []
    guard = progress.DivergenceGuard(0.5, every=1, log=logged.append)
    guard(1, 100, _state([0, 0]), {}, False)
    assert logged == []
    guard(2, 200, _state([0, 40]), {}, False)
    assert "skipped" in logged[-1]
    with pytest.raises(progress.TrainingDiverged, match="max_skipped_fraction"):
        guard(3, 300, _state([0, 151]), {}, False)


def test_evaluator_and_checkpointer_keep_history_and_pick_best_by_the_seed_mean(tmp_path, monkeypatch):
    rates = iter([(0.2, 0.4), (0.6, 0.0), (0.5, 0.5)])  # seed means 0.3, 0.3, 0.5

    def evaluate_seeds(state):
        return [{"success_rate": r, "success_ci95": [r - 0.1, r + 0.1], "episodes": 10} for r in next(rates)]

    saved = []
    monkeypatch.setattr(progress.checkpoint, "save", lambda run_dir, step, tree, **kw: saved.append((step, kw["is_best"])))
    log = progress.MetricsLog(tmp_path / "metrics.jsonl", every=1, append=False)
    ev = progress.Evaluator(evaluate_seeds, 2, every=2, metrics_log=log, log=lambda m: None)
    ck = progress.Checkpointer(tmp_path, every=1, keep_last=3, config={}, normalizers={}, evaluator=ev)
    cb = progress.compose(10, 60, log, ev, ck)
    for it in range(1, 7):
        cb(it, _state([0, 0]), {"loss": np.array([1.0, 2.0])})
    log.close()
    assert [[h["step"] for h in hs] for hs in ev.history] == [[20, 40, 60], [20, 40, 60]]
    # checkpoints every iteration; best only where an evaluation raised the seed-mean (0.3 first, 0.5 at 60)
    assert saved == [(10, False), (20, True), (30, False), (40, False), (50, False), (60, True)]
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in rows].count("train") == 6 and [r["step"] for r in rows if r["kind"] == "eval"] == [20, 40, 60]
    assert rows[0]["loss"] == [1.0, 2.0] and rows[0]["skipped_updates"] == [0, 0]


def test_a_resumed_checkpointer_only_beats_the_restored_best(tmp_path, monkeypatch):
    saved = []
    monkeypatch.setattr(progress.checkpoint, "save", lambda run_dir, step, tree, **kw: saved.append(kw["is_best"]))
    log = progress.MetricsLog(tmp_path / "m.jsonl", every=1, append=True)
    history = [[{"success_rate": 0.8, "step": 10}]]
    ev = progress.Evaluator(lambda st: [{"success_rate": 0.7, "success_ci95": [0.6, 0.8]}], 1, every=1,
                            metrics_log=log, log=lambda m: None, history=history)
    ck = progress.Checkpointer(tmp_path, every=1, keep_last=1, config={}, normalizers={}, evaluator=ev)
    progress.compose(10, 100, ev, ck)(2, _state([0]), {})
    log.close()
    assert saved == [False] and len(ev.history[0]) == 2


def test_an_evaluation_that_misses_a_seed_is_refused(tmp_path):
    log = progress.MetricsLog(tmp_path / "m.jsonl", every=1, append=False)
    ev = progress.Evaluator(lambda st: [{"success_rate": 0.5, "success_ci95": [0.4, 0.6]}], 2, every=1,
                            metrics_log=log, log=lambda m: None)
    with pytest.raises(ValueError, match="1 seed summaries for 2 trained seeds"):
        ev(1, 10, _state([0, 0]), {}, False)
    log.close()


def test_a_sweeps_diverged_members_do_not_stop_the_others():
    logged = []
    guard = progress.DivergenceGuard(0.5, every=1, log=logged.append, swept=True)
    guard(1, 100, _state([0, 60, 0, 0]), {}, False)  # member 1 (an aggressive lr_scale, say) diverged
    assert "members [1] of the sweep diverged" in logged[-1]
    with pytest.raises(progress.TrainingDiverged):
        guard(2, 200, _state([101, 120, 150, 199]), {}, False)  # every member: stop


def test_a_sweep_writes_each_values_own_best_with_that_values_members_and_config(tmp_path):
    """Members value-major: value 0 = members 0, 1; value 1 = members 2, 3. best.npz follows the mean of
    all four; best_value_<i>.npz follows value i's own mean and holds only its members."""
    from secd_jax import checkpoint

    rates = iter([(0.1, 0.1, 0.9, 0.9), (0.5, 0.5, 0.1, 0.1), (0.3, 0.3, 0.95, 0.95)])  # all: 0.5, 0.3, 0.625

    def evaluate_seeds(state):
        return [{"success_rate": r, "success_ci95": [0, 1], "episodes": 10} for r in next(rates)]

    log = progress.MetricsLog(tmp_path / "m.jsonl", every=1, append=False)
    ev = progress.Evaluator(evaluate_seeds, 4, every=1, metrics_log=log, log=lambda m: None)
    values = [{"members": [0, 1], "values": {"policy.eta": 0.01}, "config": {"v": 0}},
              {"members": [2, 3], "values": {"policy.eta": 0.3}, "config": {"v": 1}}]
    ck = progress.Checkpointer(tmp_path, every=1, keep_last=5, config={"all": True}, normalizers={"n": np.ones(2)},
                               evaluator=ev, values=values)
    cb = progress.compose(10, 30, ev, ck)
    for it in (1, 2, 3):
        # the member index in every entry, so the slice each file holds can be read back
        cb(it, {"w": jnp.arange(4.0)[:, None] * jnp.ones((4, 3)) + it, "skipped": jnp.zeros(4)}, {})
    log.close()
    best0, meta0 = checkpoint.load(tmp_path / "best_value_0.npz")
    best1, meta1 = checkpoint.load(tmp_path / "best_value_1.npz")
    assert meta0["step"] == 20 and meta0["value_mean"] == 0.5 and meta0["config"] == {"v": 0}  # value 0 best at 20
    assert meta1["step"] == 30 and meta1["value_mean"] == 0.95 and meta1["config"] == {"v": 1}  # value 1 best at 30
    np.testing.assert_array_equal(best0["state/w"][:, 0], [0 + 2, 1 + 2])  # members 0, 1 at iteration 2
    np.testing.assert_array_equal(best1["state/w"][:, 0], [2 + 3, 3 + 3])  # members 2, 3 at iteration 3
    assert meta1["sweep_values"] == {"policy.eta": 0.3} and meta1["swept_run_members"] == [2, 3]
    assert json.loads((tmp_path / "best.json").read_text())["step"] == 30  # the mean of all: 0.625 at 30
    # resumed: value 0's best (0.5) is not beaten by 0.4
    ev2 = progress.Evaluator(lambda st: [{"success_rate": 0.4, "success_ci95": [0, 1]}] * 4, 4, every=1,
                             metrics_log=progress.MetricsLog(tmp_path / "m2.jsonl", every=1, append=False),
                             log=lambda m: None, history=ev.history)
    ck2 = progress.Checkpointer(tmp_path, every=1, keep_last=5, config={}, normalizers={}, evaluator=ev2, values=values)
    assert ck2.value_best == [0.5, 0.95]
    progress.compose(10, 40, ev2, ck2)(4, {"w": jnp.zeros((4, 3)), "skipped": jnp.zeros(4)}, {})
    assert checkpoint.load(tmp_path / "best_value_0.npz")[1]["step"] == 20


def _stop_run(tmp_path, monkeypatch, *, signal_at: int, every: int, sig):
    """A fake 6-iteration run of 10 steps each (checkpoints every `every`) that receives `sig` while
    iteration `signal_at` is in flight; returns (saved steps, the exception, the log)."""
    import os

    saved, logged = [], []
    monkeypatch.setattr(progress.checkpoint, "save", lambda run_dir, step, tree, **kw: saved.append(step))
    log = progress.MetricsLog(tmp_path / "m.jsonl", every=1, append=False)
    ev = progress.Evaluator(lambda st: [{"success_rate": 0.5, "success_ci95": [0.4, 0.6]}], 1, every=3,
                            metrics_log=log, log=lambda m: None)
    ck = progress.Checkpointer(tmp_path, every=every, keep_last=2, config={}, normalizers={}, evaluator=ev)
    stop = progress.StopOnSignal(ck, log=logged.append)
    cb = progress.compose(10, 60, log, ev, ck, stop)
    raised = None
    with stop:
        try:
            for it in range(1, 7):
                if it == signal_at:
                    os.kill(os.getpid(), sig)  # arrives "during" the iteration: the handler only notes it
                cb(it, _state([0]), {})
        except progress.Interrupted as e:
            raised = e
    log.close()
    return saved, raised, logged


@pytest.mark.parametrize("sig_name", ["SIGINT", "SIGTERM"])
def test_a_signal_stops_after_the_iteration_in_flight_with_its_checkpoint(tmp_path, monkeypatch, capfd, sig_name):
    """Before StopOnSignal a SIGINT raised KeyboardInterrupt wherever it landed, and the run kept only
    its last periodic checkpoint (here step 0: none): a 10-minute GPU call cut by `timeout -s INT` lost
    everything since. Now the iteration in flight ends, is checkpointed, and Interrupted names its step."""
    import signal

    saved, raised, logged = _stop_run(tmp_path, monkeypatch, signal_at=2, every=100, sig=getattr(signal, sig_name))
    assert saved == [20]  # not due (every 100, not last): saved because of the stop
    assert isinstance(raised, progress.Interrupted) and isinstance(raised, KeyboardInterrupt)
    assert raised.step == 20 and raised.signal_name == sig_name
    # the handler's line goes straight to stderr's descriptor (a print there could re-enter a blocked write)
    assert f"{sig_name}: stopping after the iteration in flight" in capfd.readouterr().err
    assert logged == [f"{sig_name}: checkpointed step 20; run.resume=true continues from it"]
    # the handlers are restored on leaving
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_stop_on_a_checkpointed_iteration_does_not_write_it_twice(tmp_path, monkeypatch):
    import signal

    saved, raised, _ = _stop_run(tmp_path, monkeypatch, signal_at=3, every=3, sig=signal.SIGINT)
    assert saved == [30] and raised.step == 30


def test_the_same_stop_twice_is_one_stop_but_a_late_second_signal_stops_at_once(tmp_path, monkeypatch):
    import os
    import signal

    clock = [100.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: clock[0])
    stop = progress.StopOnSignal(None, log=lambda m: None, force_after_s=5.0)
    with stop:
        os.kill(os.getpid(), signal.SIGINT)
        clock[0] += 1.0
        os.kill(os.getpid(), signal.SIGTERM)  # a process group's SIGINT, then the grid parent's SIGTERM
        assert stop.requested == "SIGINT"
        clock[0] += 5.0
        with pytest.raises(KeyboardInterrupt, match="stopped at once"):
            os.kill(os.getpid(), signal.SIGINT)
    with pytest.raises(progress.Interrupted, match="the writing process checkpoints"):  # no checkpointer: only raises
        stop(1, 10, None, {}, False)
    stop(6, 60, None, {}, True)  # the last iteration ends the run normally; `requested` tells the caller


def test_processes_stop_together_on_one_vote_and_ignored_signals_stay_ignored(tmp_path, monkeypatch):
    """With several processes each stopped on its own signal: one that went on alone would wait forever
    in the next collective. `agree` is their vote; a process that got no signal stops with the rest."""
    import signal
    import threading

    votes = []
    stop = progress.StopOnSignal(None, log=lambda m: None, agree=lambda mine: votes.append(mine) or True)
    with pytest.raises(progress.Interrupted, match="another process"):
        stop(1, 10, None, {}, False)
    assert votes == [False]
    quiet = progress.StopOnSignal(None, log=lambda m: None, agree=lambda mine: False)
    quiet(1, 10, None, {}, False)  # nobody asked: it goes on
    # under nohup (SIG_IGN) the stop does not take the signal over; off the main thread nothing is installed
    previous = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        with progress.StopOnSignal(None, log=lambda m: None):
            assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, previous)
    seen = []

    def worker():
        with progress.StopOnSignal(None, log=lambda m: None) as s:
            seen.append(s._previous)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == [{}]
