"""Bad input and faults, as a hostile user would try them: each case gets ONE clear line (or the right
behaviour), loses nothing, and names the problem. Table-driven where the cases share a shape."""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import pytest

from secd_jax import checkpoint, cli, experiment


def _files(folder: pathlib.Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def _run_cli(args, capsys) -> tuple[int, str]:
    capsys.readouterr()
    rc = cli.main(args)
    return rc, capsys.readouterr().err


# ----------------------------------------------------------------------------- command-line refusals
def _foreign_folder(tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("my notes")
    (d / "config.json").write_text('{"mine": true}')
    return d, ["train", f"--run.out_dir={d}"]


def _too_long_execution(tmp_path):
    d = tmp_path / "never_made"
    return d, ["train", f"--run.out_dir={d}", "--eval.n_execute=16"]


def _empty_demos(tmp_path):
    demos = tmp_path / "empty.hdf5"
    demos.write_bytes(b"")
    d = tmp_path / "run_empty_demos"
    return d, ["train", f"--run.out_dir={d}", f"--task.demos={demos}"]


def _text_demos(tmp_path):
    demos = tmp_path / "text.hdf5"
    demos.write_text("not hdf5 at all\n")
    d = tmp_path / "run_text_demos"
    return d, ["train", f"--run.out_dir={d}", f"--task.demos={demos}"]


def _existing_demos_out(tmp_path):
    out = tmp_path / "keep.hdf5"
    out.write_bytes(b"precious")
    return tmp_path, ["demos", "--task", "cup_place", "--episodes", "2", "--out", str(out)]


CLI_CASES = {
    # name: (setup -> (folder to watch, argv), words the one-line error must contain)
    "out_dir holds someone else's files": (_foreign_folder, ["not empty and holds no run", "run.overwrite=true"]),
    "n_execute longer than the chunk": (_too_long_execution, ["eval.n_execute 16", "horizon is 16"]),
    "empty demos file": (_empty_demos, ["empty.hdf5", "not a readable HDF5 file"]),
    "text file given as demos": (_text_demos, ["text.hdf5", "not a readable HDF5 file"]),
    "secd demos --out over an existing file": (_existing_demos_out, ["keep.hdf5 exists", "--overwrite"]),
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_refuses_in_one_line_and_touches_nothing(case, tmp_path, capsys):
    setup, words = CLI_CASES[case]
    folder, argv = setup(tmp_path)
    before = _files(folder) if folder.exists() else None
    rc, err = _run_cli(argv, capsys)
    assert rc == 1
    lines = [line for line in err.splitlines() if line.strip() and "warp" not in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"secd {argv[0]}: error:"), lines[0]
    for w in words:
        assert w in lines[0], (w, lines[0])
    if before is None:
        assert not folder.exists() or not any(folder.iterdir())  # nothing written for a refused run
    else:
        assert _files(folder) == before


def test_debug_flag_shows_the_traceback(tmp_path):
    _, argv = _too_long_execution(tmp_path)
    with pytest.raises(ValueError, match="horizon is 16"):
        cli.main([*argv, "--debug"])


@pytest.mark.parametrize("tol", ["nan", "-1", "0", "inf"])
def test_gradcheck_rejects_a_meaningless_tolerance(tol, capsys):
    from secd_jax import gradcheck

    with pytest.raises(SystemExit) as exc:
        gradcheck.main(["--tol", tol])
    assert exc.value.code == 2 and "--tol must be a finite number > 0" in capsys.readouterr().err


def test_empty_zarr_folder_names_the_problem(tmp_path):
    pytest.importorskip("zarr")
    from secd_jax.data import episodes

    folder = tmp_path / "empty.zarr"
    folder.mkdir()
    with pytest.raises(ValueError, match="not a readable zarr replay buffer"):
        episodes.from_zarr(folder, ["state"])


# ----------------------------------------------------------------------------- checkpoints
def _two_checkpoints(tmp_path) -> pathlib.Path:
    run = tmp_path / "run"
    for step in (10, 20):
        checkpoint.save(run, step, {"w": np.full(3, float(step))}, config={"c": 1}, keep_last=3)
    return run


def test_truncated_checkpoint_metadata_is_a_clear_error(tmp_path):
    run = _two_checkpoints(tmp_path)
    meta = run / "ckpt_00000020.json"
    meta.write_text(meta.read_text()[:40])
    with pytest.raises(ValueError, match="ckpt_00000020.json is not valid JSON"):
        checkpoint.load(run / "ckpt_00000020.npz")


@pytest.mark.parametrize("damage", ["empty last.json", "truncated newest npz", "truncated newest json", "newest npz deleted"])
def test_resume_falls_back_to_the_newest_readable_checkpoint(damage, tmp_path, capsys):
    run = _two_checkpoints(tmp_path)
    if damage == "empty last.json":
        (run / "last.json").write_text("")
    elif damage == "truncated newest npz":
        blob = (run / "ckpt_00000020.npz").read_bytes()
        (run / "ckpt_00000020.npz").write_bytes(blob[: len(blob) // 2])
    elif damage == "truncated newest json":
        (run / "ckpt_00000020.json").write_text("{")
    else:
        (run / "ckpt_00000020.npz").unlink()
    capsys.readouterr()
    got = checkpoint.latest(run)
    if damage == "empty last.json":  # the pointer is gone but the newest checkpoint itself is intact
        assert got.name == "ckpt_00000020.npz"
    else:
        assert got.name == "ckpt_00000010.npz"
    assert "warning:" in capsys.readouterr().err
    arrays, meta = checkpoint.load(got)
    assert meta["step"] in (10, 20)


def test_no_readable_checkpoint_at_all_is_refused(tmp_path):
    run = _two_checkpoints(tmp_path)
    for p in run.glob("ckpt_*.npz"):
        p.write_bytes(b"junk")
    with pytest.raises(ValueError, match="holds no readable checkpoint"):
        checkpoint.latest(run)


# ----------------------------------------------------------------------------- metrics after a kill
def test_metrics_logged_after_the_resumed_checkpoint_are_dropped(tmp_path):
    path = tmp_path / "metrics.jsonl"
    rows = [{"kind": "train", "step": s} for s in (100, 200, 300)] + [{"kind": "eval", "step": 300}]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"kind": "train", "st')  # cut by the kill
    assert experiment._trim_metrics(path, 200) == 3
    assert [json.loads(l)["step"] for l in path.read_text().splitlines()] == [100, 200]


# ----------------------------------------------------------------------------- divergence
@pytest.mark.mjx
@pytest.mark.slow
def test_a_diverging_run_stops_with_an_error(tmp_path, tiny_cup_place_demos, tiny_run_args, capsys):
    out = tmp_path / "diverged"
    args = [a for a in tiny_run_args if not a.startswith(("--train.steps", "--run.eval_every", "--run.checkpoint_every"))]
    rc, err = _run_cli(["train", f"--run.out_dir={out}", f"--task.demos={tiny_cup_place_demos}", *args,
                        "--train.steps=8", "--train.steps_per_iter=2", "--run.eval_every=4", "--run.checkpoint_every=1",
                        "--train.lr=1e30", "--train.warmup=0"], capsys)
    assert rc == 1 and "training diverged" in err and "train.lr" in err, err
    assert not (out / "results.json").exists()


def test_an_extreme_outlier_in_the_data_is_named():
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 0.1, (500, 4))
    assert experiment.outlier_dims(x) == []
    x[17, 2] = 1e30
    assert experiment.outlier_dims(x) == [2]
    # a genuinely wide but well-spread dimension is not an outlier
    x[:, 1] = rng.uniform(-100.0, 100.0, 500)
    assert experiment.outlier_dims(x) == [2]


# ----------------------------------------------------------------------------- memory
@pytest.mark.mjx
@pytest.mark.slow
def test_a_batch_too_large_for_the_machine_is_refused_before_training(tmp_path, tiny_cup_place_demos, tiny_run_args, capsys):
    out = tmp_path / "huge"
    args = [a for a in tiny_run_args if not a.startswith("--train.batch_size")]
    rc, err = _run_cli(["train", f"--run.out_dir={out}", f"--task.demos={tiny_cup_place_demos}", *args,
                        "--train.batch_size=50000000"], capsys)
    assert rc == 1 and "GiB" in err and "train.batch_size (now 50000000)" in err, err
    assert not list(out.glob("ckpt_*"))


def test_a_stopped_training_exits_130_with_one_line_not_a_traceback(monkeypatch, capsys):
    """`secd train` stopped by Ctrl-C / SIGTERM / `timeout -s INT` checkpoints and raises
    progress.Interrupted; the CLI used to end in its traceback."""
    from secd_jax import progress

    def stopped(argv):
        raise progress.Interrupted(1500, "SIGINT")

    monkeypatch.setattr(cli, "cmd_train", stopped)
    assert cli.main(["train"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["secd train: stopped on SIGINT at step 1500, checkpointed; run.resume=true continues"]
    with pytest.raises(progress.Interrupted):
        cli.main(["train", "--debug"])
