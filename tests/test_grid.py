"""experiments.grid: spec parsing and validation (fast), evaluation-only env settings (builds envs), and
a tiny 2-cell grid end to end (slow): a teacher (DP) and its student (OneDP) on the quickstart's
narrowed Cup Place, 2 seeds, 4 steps. It runs one cell (--max-cells 1), is killed inside the second
cell after its first checkpoint, resumes it, skips every finished cell, and its report's numbers equal
the cells' results.json and eval files. The seeds' evaluation (one vmapped program) gives each seed the
successes and lengths of `secd eval` of that seed alone (observation extremes to float rounding)."""

from __future__ import annotations

import csv
import json
import os
import pathlib
import signal

import numpy as np
import pytest

from experiments import grid

BASE = ["task.num_demos=4", "policy.network.down_dims=[8,16]", "policy.network.embed_dim=8",
        "policy.network.n_groups=4", "eval.episode_length=16", "train.steps=4", "train.steps_per_iter=2",
        "train.batch_size=4", "eval.num_episodes=2", "run.eval_every=1", "run.checkpoint_every=1", "run.videos=0",
        "run.progress=false", "run.tensorboard=false"]


def _spec(**changes):
    d = {"name": "tiny", "base": BASE, "seeds": 2, "axes": {"method": ["onedp-s", "dp-ddim16"]},
         "eval": {"delay1": ["eval.inference_delay=1", "eval.episode_length=null", "task.env.episode_length=12"]},
         "out_dir": "/tmp/unused"}
    d.update(changes)
    return d


# ------------------------------------------------------------------------------------------ spec


def test_cells_ids_teachers_first_and_the_student_reads_its_teachers_best_checkpoint():
    spec = grid.GridSpec.from_dict(_spec(axes={"task": {"narrow": []}, "method": ["onedp-s", "dp-ddim16", "cp"],
                                               "train.lr": [1e-3, 3e-3]}))
    cells = {c.id: c for c in spec.cells()}
    assert list(cells)[:2] == ["narrow__onedp-s__0.001", "narrow__onedp-s__0.003"]
    student = cells["narrow__onedp-s__0.003"]
    assert student.teacher == "narrow__dp-ddim16__0.003" and student.task == "narrow" and student.method == "onedp-s"
    assert "teacher_checkpoint=/tmp/unused/narrow__dp-ddim16__0.003/best.npz" in student.overrides
    # cp's teacher family (edm) is not on the method axis: an implicit teacher-only cell
    edm = cells["narrow__edm__0.001"]
    assert edm.teacher_only and cells["narrow__cp__0.001"].teacher == edm.id
    order = [c.id for c in grid.run_order(spec.cells())]
    for c in cells.values():
        if c.teacher:
            assert order.index(c.teacher) < order.index(c.id)
    cfg = grid.cell_config(spec, student)
    assert cfg.policy_name == "onedp" and cfg.train.seeds == 2 and cfg.train.lr == 3e-3 and cfg.run.resume
    assert cfg.run.out_dir == "/tmp/unused/narrow__onedp-s__0.003"
    # every cell of the same demonstration settings shares one generated file under out_dir/demos
    assert len({grid.cell_config(spec, c).task.demos for c in cells.values()}) == 1
    assert grid.cell_config(spec, cells["narrow__cp__0.001"]).task.demos.startswith("/tmp/unused/demos/cup_place-")


def test_the_presets_own_family_keeps_its_preset_settings():
    spec = grid.GridSpec.from_dict(_spec(axes={"method": ["secd-D", "secd-B"]}, eval={}))
    cfgs = {c.method: grid.cell_config(spec, c) for c in spec.cells()}
    assert cfgs["secd-B"].policy.variant == "B" and cfgs["secd-B"].policy.num_candidates == 8  # quickstart's K


def test_a_cell_gets_its_presets_recipe_for_its_method_as_the_cli_does():
    """`--preset cup_place --policy dp` trains DP's 25000 steps (config.PRESET_METHOD_RECIPES); a grid
    cell of the same preset and method must build the same config, and the spec's own steps still win."""
    from secd_jax import config as config_lib

    spec = grid.GridSpec.from_dict({"name": "r", "preset": "cup_place", "axes": {"method": ["secd-D", "dp-ddim16"]},
                                    "out_dir": "/tmp/unused", "base": ["task.demos=/tmp/unused.hdf5"]})
    cfgs = {c.method: grid.cell_config(spec, c) for c in spec.cells()}
    assert cfgs["dp-ddim16"].train.steps == config_lib.from_preset("cup_place", ["policy_name=dp"]).train.steps == 25000
    assert cfgs["secd-D"].train.steps == 8000 and cfgs["secd-D"].policy.curve_head_init == "default"
    spec = grid.GridSpec.from_dict({"name": "r", "preset": "cup_place", "axes": {"method": ["dp-ddim16"]},
                                    "out_dir": "/tmp/unused", "base": ["task.demos=/tmp/unused.hdf5", "train.steps=40"]})
    assert grid.cell_config(spec, spec.cells()[0]).train.steps == 40


@pytest.mark.parametrize("changes,match", [
    ({"axes": {"method": ["secd-D"], "lr": {"a": ["train.no_such_field=1"]}}}, r"cell 'secd-D__a'.*'train\.no_such_field'"),
    ({"base": ["policy.nope.x=1"]}, r"'policy\.nope\.x'"),
    ({"axes": {"method": ["secd-Z"]}}, r"unknown method 'secd-Z'"),
    ({"axes": {"task": {"a": []}}}, r"needs a 'method' axis"),
    ({"axes": {"method": ["secd-D"], "x": {"a": ["run.out_dir=/elsewhere"]}}}, r"'run\.out_dir' is set by the grid"),
    ({"axes": {"method": ["secd-D"], "x": {"a": ["policy=dp"]}}}, r"'policy' is set by the grid"),
    ({"axes": {"method": ["secd-D"], "x": {"a": "train.lr=1"}}}, r"axis 'x' value 'a' must be a list"),
    ({"axes": {"method": ["secd-D"], "x": ["a", "b"]}}, r"axis 'x' must be \{label: \[overrides\]\}"),
    ({"axes": {"method": ["secd-D"], "x": {"a/b": []}}}, r"label 'a/b'"),
    ({"eval": {"longer": ["train.steps=8"]}}, r"eval condition 'longer': 'train\.steps' is not evaluation-only"),
    ({"eval": {"train": ["eval.inference_delay=1"]}}, r"'train' is reserved"),
    ({"seeds": 0}, r"seeds must be an integer >= 1"),
    ({"axis": {}}, r"unknown key\(s\) \['axis'\]"),
    ({"preset": "nope"}, r"unknown preset 'nope'"),
])
def test_a_bad_spec_is_refused_naming_what_is_wrong(changes, match):
    with pytest.raises(ValueError, match=match):
        grid.GridSpec.from_dict(_spec(**changes))


def test_specs_load_from_json_and_python_files(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({k: v for k, v in _spec().items() if k != "name"}))
    (tmp_path / "b.py").write_text(f"GRID = {_spec(name='bee')!r}\n")
    assert grid.load_spec(tmp_path / "a.json").name == "a"  # the file's stem by default
    assert grid.load_spec(tmp_path / "b.py").name == "bee"
    (tmp_path / "c.py").write_text("X = 1\n")
    with pytest.raises(ValueError, match="defines no module-level dict GRID"):
        grid.load_spec(tmp_path / "c.py")
    with pytest.raises(ValueError, match="does not exist"):
        grid.load_spec(tmp_path / "missing.json")


def test_an_axis_label_chooses_each_cells_preset():
    from secd_jax import config as config_lib

    spec = grid.GridSpec.from_dict({
        "name": "per_task", "preset": "conveyor_cup", "seeds": 1, "out_dir": "/tmp/unused",
        "base": ["policy.network.down_dims=[8,16]"],
        "axes": {"task": {"cup_place": ["preset=cup_place"], "conveyor_cup": []}, "method": ["secd-D", "dp-ddim16", "cp"]}})
    cells = {c.id: c for c in spec.cells()}
    cfgs = {cid: grid.cell_config(spec, c) for cid, c in cells.items()}
    want = {"cup_place": config_lib.from_preset("cup_place"), "conveyor_cup": config_lib.from_preset("conveyor_cup")}
    for cid, cfg in cfgs.items():
        task = cells[cid].task
        assert cfg.task.name == task and cfg.task.num_demos == want[task].task.num_demos, cid
        assert not any(o.startswith("preset=") for o in cells[cid].overrides)  # chosen, not passed on as a key
    assert cells["cup_place__secd-D"].preset == "cup_place" and cells["conveyor_cup__secd-D"].preset == ""
    # the cup_place preset's own SECD recipe, and its DP recipe (PRESET_METHOD_RECIPES)
    assert cfgs["cup_place__secd-D"].policy.lambda_clock == want["cup_place"].policy.lambda_clock
    assert cfgs["cup_place__dp-ddim16"].train.steps == config_lib.from_preset("cup_place", ["policy_name=dp"]).train.steps
    assert cfgs["cup_place__secd-D"].train.steps != cfgs["conveyor_cup__secd-D"].train.steps  # 8000 / 5000
    assert cfgs["conveyor_cup__dp-ddim16"].train.steps == config_lib.from_preset("conveyor_cup", ["policy_name=dp"]).train.steps
    # the implicit edm teacher of cp is built on its task's preset too, with the diffusion recipe's steps
    teacher = cells[cells["cup_place__cp"].teacher]
    assert teacher.teacher_only and teacher.preset == "cup_place"
    assert cfgs[teacher.id].task.num_demos == want["cup_place"].task.num_demos
    t_cfg = cfgs[teacher.id]
    assert t_cfg.train.steps == config_lib.from_preset("cup_place", ["policy_name=edm"]).train.steps == 25000
    # ... and it is evaluated once, at its last iteration (no table row reads its periodic evaluations),
    # while a table cell keeps the spec's period
    assert t_cfg.run.eval_every * t_cfg.train.steps_per_iter >= t_cfg.train.steps
    assert cfgs["cup_place__dp-ddim16"].run.eval_every * cfgs["cup_place__dp-ddim16"].train.steps_per_iter == 2500


def test_a_cell_with_two_presets_and_a_preset_in_base_are_refused():
    with pytest.raises(ValueError, match="choose different presets"):
        grid.GridSpec.from_dict(_spec(axes={"task": {"a": ["preset=cup_place"]}, "demo": {"b": ["preset=conveyor_cup"]},
                                            "method": ["secd-D"]}))
    with pytest.raises(ValueError, match="belongs in the spec's 'preset'"):
        grid.GridSpec.from_dict(_spec(base=list(BASE) + ["preset=cup_place"]))
    with pytest.raises(ValueError, match="unknown preset"):
        grid.GridSpec.from_dict(_spec(axes={"task": {"a": ["preset=nope"]}, "method": ["secd-D"]}))
    with pytest.raises(ValueError, match="one 'preset=' per label"):
        grid.GridSpec.from_dict(_spec(axes={"task": {"a": ["preset=cup_place", "preset=conveyor_cup"]},
                                            "method": ["secd-D"]}))


# ------------------------------------------------------------------ cells side by side (placement)


def test_a_worker_sees_only_its_own_device():
    env = grid.slot_env("cuda", 1, {"CUDA_VISIBLE_DEVICES": "4,6,7", "PYTHONPATH": "/x"})
    assert env["CUDA_VISIBLE_DEVICES"] == "6" and env["SECD_GRID_SLOT"] == "1"
    assert env["PYTHONPATH"].split(":") == [str(grid._ROOT), "/x"]  # the workers import this checkout
    assert grid.slot_env("gpu", 3, {})["CUDA_VISIBLE_DEVICES"] == "3"
    with pytest.raises(ValueError, match="not among CUDA_VISIBLE_DEVICES"):
        grid.slot_env("cuda", 2, {"CUDA_VISIBLE_DEVICES": "0,1"})
    cpu = grid.slot_env("cpu", 0, {"XLA_FLAGS": "--xla_force_host_platform_device_count=8 --xla_dump_to=/d"})
    assert cpu["XLA_FLAGS"] == "--xla_dump_to=/d" and cpu["JAX_PLATFORMS"] == "cpu"
    with pytest.raises(ValueError, match="cpu or cuda"):
        grid.slot_env("tpu", 0, {})


def test_a_swept_value_label_keeps_fields_apart():
    assert grid._value_text(0.1) == "0.1"
    assert grid._value_text((0.02, 0.05, 0.2)) == "(0.02, 0.05, 0.2)"
    assert grid._value_text([0.02, 0.05]) == "(0.02, 0.05)"  # as read back from JSON


def test_the_per_device_parent_starts_no_jax_backend():
    # The parent of the GPU workers must not start JAX: on a GPU that reserves 75% of the card before the
    # first worker starts, and the workers run out of memory. A module-level jnp constant (envs.gripper's
    # R0 was one) starts a backend at import; loading every committed spec and reading its cells' state
    # is all the parent does before it launches the workers.
    import subprocess
    import sys

    code = (
        "import pathlib\n"
        "from experiments import grid\n"
        "for path in sorted(pathlib.Path('experiments/specs').iterdir()):\n"
        "    spec = grid.load_spec(path)\n"
        "    for cell in grid._selection(spec, [], None)[1]:\n"
        "        grid.cell_state(spec, cell)\n"
        "from jax._src import xla_bridge\n"
        "print('backends', sorted(xla_bridge._backends))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=grid._ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "backends []", out.stdout[-500:]


def test_workers_that_share_a_card_split_its_memory():
    # six slots round two cards (4, 6): three cells per card, each may take 0.3 of it
    envs = [grid.slot_env("cuda", s, {"CUDA_VISIBLE_DEVICES": "4,6"}, per_card=3, cards=2) for s in range(6)]
    assert [e["CUDA_VISIBLE_DEVICES"] for e in envs] == ["4", "6", "4", "6", "4", "6"]
    assert {e["XLA_PYTHON_CLIENT_MEM_FRACTION"] for e in envs} == {"0.300"}
    assert "XLA_PYTHON_CLIENT_MEM_FRACTION" not in grid.slot_env("cuda", 0, {})  # alone: JAX's default
    # a fraction the user set is kept
    assert grid.slot_env("cuda", 1, {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.2"},
                         per_card=2)["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.2"
    with pytest.raises(ValueError, match=r"card 2\) is not among"):
        grid.slot_env("cuda", 2, {"CUDA_VISIBLE_DEVICES": "0,1"}, per_card=2)


_FAKE_WORKER = """
import json, os, sys, time
t0 = time.time(); time.sleep(float(sys.argv[2]))
json.dump({"cell": sys.argv[1], "start": t0, "end": time.time(), "slot": os.environ["SECD_GRID_SLOT"],
           "cuda": os.environ.get("CUDA_VISIBLE_DEVICES"), "mem": os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION"),
           "cache": os.environ.get("JAX_COMPILATION_CACHE_DIR")},
          open(sys.argv[3], "w"))
sys.exit(int(sys.argv[4]))
"""


def _fake_launcher(tmp_path, fail=()):
    """Real child processes that record when they ran and what device they saw, instead of training."""
    import subprocess
    import sys

    def launch(cell, env, log_path):
        rc = 3 if cell.method in fail else 0
        return subprocess.Popen([sys.executable, "-c", _FAKE_WORKER, cell.id, "0.5", str(tmp_path / f"{cell.id}.rec"),
                                 str(rc)], env=env, stdout=open(log_path, "ab"), stderr=subprocess.STDOUT)
    return launch


def _records(tmp_path):
    return {r["cell"]: r for r in (json.loads(p.read_text()) for p in tmp_path.glob("*.rec"))}


def test_per_device_runs_independent_cells_side_by_side_and_a_student_after_its_teacher(tmp_path, monkeypatch):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    path = tmp_path / "g.json"
    path.write_text(json.dumps(_spec(axes={"method": ["onedp-s", "dp-ddim16", "secd-D"]}, out_dir=str(tmp_path / "g"))))
    spec = grid.load_spec(path)
    ids = {c.method: c.id for c in spec.cells()}
    finished, failed = grid.run_per_device(path, devices=("cuda", 2), launch=_fake_launcher(tmp_path), poll_s=0.05)
    rec = _records(tmp_path)
    assert failed == {} and sorted(finished) == sorted(ids.values()) and set(rec) == set(ids.values())
    teacher, student, other = rec[ids["dp-ddim16"]], rec[ids["onedp-s"]], rec[ids["secd-D"]]
    # the teacher and the independent cell ran at the same time, on different cards
    assert teacher["start"] < other["end"] and other["start"] < teacher["end"]
    assert {teacher["cuda"], other["cuda"]} == {"0", "1"}
    assert student["start"] >= teacher["end"]  # it reads the teacher's best.npz
    # one persistent compilation cache for all workers: a resumed cell does not compile again
    assert {r["cache"] for r in rec.values()} == {str((tmp_path / "g" / ".xla_cache").resolve())}
    assert (tmp_path / "g" / "logs" / f"{ids['onedp-s']}.log").exists()


def test_per_device_keeps_going_past_a_failed_cell_and_skips_its_students(tmp_path, capsys):
    path = tmp_path / "g.json"
    path.write_text(json.dumps(_spec(axes={"method": ["onedp-s", "dp-ddim16", "secd-D"]}, out_dir=str(tmp_path / "g"))))
    ids = {c.method: c.id for c in grid.load_spec(path).cells()}
    finished, failed = grid.run_per_device(path, devices=("cpu", 1), workers=1, poll_s=0.05,
                                           launch=_fake_launcher(tmp_path, fail=("dp-ddim16",)))
    assert finished == [ids["secd-D"]] and set(_records(tmp_path)) == {ids["dp-ddim16"], ids["secd-D"]}
    assert failed[ids["dp-ddim16"]].startswith("exit status 3") and "teacher" in failed[ids["onedp-s"]]
    assert f"{ids['dp-ddim16']} FAILED" in capsys.readouterr().out
    with pytest.raises(ValueError, match="exceeds this machine's 1 cuda device"):
        grid.run_per_device(path, devices=("cuda", 1), workers=2, launch=_fake_launcher(tmp_path))
    with pytest.raises(ValueError, match="--cells-per-device must be an integer >= 1"):
        grid.run_per_device(path, devices=("cuda", 1), cells_per_device=0, launch=_fake_launcher(tmp_path))


def test_cells_per_device_runs_cells_side_by_side_on_one_card(tmp_path):
    path = tmp_path / "g.json"
    path.write_text(json.dumps(_spec(axes={"method": ["secd-A", "secd-D"]}, out_dir=str(tmp_path / "g"))))
    finished, failed = grid.run_per_device(path, devices=("cuda", 1), cells_per_device=2,
                                           launch=_fake_launcher(tmp_path), poll_s=0.05)
    rec = list(_records(tmp_path).values())
    assert failed == {} and len(finished) == 2 and {r["cuda"] for r in rec} == {"0"}
    assert rec[0]["start"] < rec[1]["end"] and rec[1]["start"] < rec[0]["end"]  # at the same time
    assert {r["mem"] for r in rec} == {"0.450"}


def test_fewer_workers_than_cards_times_cells_spread_over_the_cards_first(tmp_path):
    # 2 cards, up to 2 cells each, but 2 workers: one per card, each free to take 0.9 of it
    path = tmp_path / "g.json"
    path.write_text(json.dumps(_spec(axes={"method": ["secd-A", "secd-D"]}, out_dir=str(tmp_path / "g"))))
    finished, failed = grid.run_per_device(path, devices=("cuda", 2), cells_per_device=2, workers=2,
                                           launch=_fake_launcher(tmp_path), poll_s=0.05)
    rec = list(_records(tmp_path).values())
    assert failed == {} and sorted(r["cuda"] for r in rec) == ["0", "1"]
    assert {r["mem"] for r in rec} == {None}  # alone on its card: JAX's own default
    with pytest.raises(ValueError, match="--workers must be an integer >= 1"):
        grid.run_per_device(path, devices=("cpu", 1), workers=0, launch=_fake_launcher(tmp_path))


def test_shard_placement_trains_every_cell_over_all_devices(tmp_path):
    import pathlib

    spec = grid.GridSpec.from_dict(_spec(axes={"method": ["secd-D", "mp1"]}, eval={}, out_dir=str(tmp_path)))
    seen = []

    def runner(cfg):
        seen.append(cfg.train.devices)
        pathlib.Path(cfg.run.out_dir).mkdir(parents=True)

    assert len(grid.run(spec, runner=runner, placement="shard")) == 2 and seen == ["auto", "auto"]
    with pytest.raises(ValueError, match="per-device"):
        grid.run(spec, runner=runner, placement="per-device")


# ------------------------------------------------------------------ evaluation-only env settings


@pytest.mark.mjx
def test_eval_config_accepts_env_settings_that_keep_the_shapes_and_refuses_the_others():
    from secd_jax import config as config_lib, experiment

    cfg = config_lib.preset("conveyor_cup")
    new = experiment.eval_config(cfg, ["task.env.belt_speed=0.35", "task.env.gap_min=0.08", "eval.inference_delay=2"])
    assert dict(new.task.env) == {"belt_speed": 0.35, "gap_min": 0.08} and new.eval.inference_delay == 2
    assert new.train == cfg.train and new.policy == cfg.policy
    with pytest.raises(ValueError, match=r"\['task\.env\.n_cups=3'\] change what the policy observes.*'cup_pos': 6"):
        experiment.eval_config(cfg, ["task.env.n_cups=3"])
    with pytest.raises(ValueError, match=r"only eval\.\* and task\.env\.\* settings .*\['train\.steps=3'\]"):
        experiment.eval_config(cfg, ["train.steps=3"])


# ------------------------------------------------------------------------------ the tiny grid


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory):
    root = tmp_path_factory.mktemp("grid")
    path = root / "tiny.json"
    path.write_text(json.dumps(_spec(out_dir=str(root / "runs"))))
    return path


@pytest.mark.slow
@pytest.mark.mjx
@pytest.mark.usefixtures("unoptimized_xla")  # plumbing: compile-bound, numbers compared among themselves
def test_tiny_grid_runs_is_interrupted_resumes_skips_and_reports_its_cells_numbers(tiny_grid, monkeypatch, capsys):
    from secd_jax import cli, experiment, progress

    spec = grid.load_spec(tiny_grid)
    student, teacher = (next(c for c in spec.cells() if c.method == m) for m in ("onedp-s", "dp-ddim16"))
    ran = []

    def recording_run(cfg):
        ran.append(cfg.run.out_dir)
        return real_run(cfg)

    real_run = experiment.run
    monkeypatch.setattr(experiment, "run", recording_run)

    # 1. one cell: the teacher goes first although the method axis lists the student first
    assert cli.main(["grid", "run", str(tiny_grid), "--max-cells", "1"]) == 0
    assert ran == [teacher.run_dir]
    assert grid.cell_state(spec, teacher)["state"] == "done" and grid.cell_state(spec, student)["state"] == "pending"

    # 2. a real SIGINT inside the student's first iteration (step 2 of 4), as `timeout -s INT` sends it:
    # the iteration ends, is checkpointed, and the run stops (experiment.run's StopOnSignal)
    original = progress.Checkpointer.__call__

    def interrupted_in_first_iteration(self, iteration, step, state, metrics, last):
        if step == 2:
            os.kill(os.getpid(), signal.SIGINT)
        original(self, iteration, step, state, metrics, last)

    monkeypatch.setattr(progress.Checkpointer, "__call__", interrupted_in_first_iteration)
    with pytest.raises(progress.Interrupted, match="at step 2"):
        grid.run(spec)
    monkeypatch.setattr(progress.Checkpointer, "__call__", original)
    st = grid.cell_state(spec, student)
    assert st["state"] == "partial" and st["step"] == 2 and ran == [teacher.run_dir, student.run_dir]
    # the killed cell left no results.json, but names its demonstrations (experiments.results reads it)
    data = json.loads((pathlib.Path(student.run_dir) / "data.json").read_text())
    assert not (pathlib.Path(student.run_dir) / "results.json").exists()
    assert data["episodes"] == data["train_episodes"] + data["val_episodes"] > 0 and data["frames"] > 0

    # 3. resumed: the teacher is skipped, the student continues from step 2 to 4
    capsys.readouterr()
    assert grid.run(spec) == [student.id]
    out = capsys.readouterr().out
    assert f"{teacher.id}: done (4 steps), skipped" in out and "resuming from step 2" in out
    assert "resumed from ckpt_00000002" in out
    assert all(grid.cell_state(spec, c)["state"] == "done" for c in spec.cells())
    cfg = json.loads((spec_dir(student) / "config.json").read_text())
    assert cfg["teacher_checkpoint"] == f"{teacher.run_dir}/best.npz"

    # 4. nothing left: every cell skipped
    assert grid.run(spec) == [] and len(ran) == 3
    assert cli.main(["grid", "status", str(tiny_grid)]) == 0
    assert "2 done" in capsys.readouterr().out

    # 5. the report's numbers are the cells' own
    results_path = tiny_grid.parent / "results" / "tiny.json"
    assert cli.main(["grid", "report", str(tiny_grid), "--results", str(results_path), "--device", "test CPU"]) == 0
    doc = json.loads(results_path.read_text())
    assert doc["name"] == "tiny" and doc["device"] == "test CPU" and doc["commit"]
    cells = {(c["grid"]["cell"], c["grid"]["condition"]): c for c in doc["cells"]}
    assert set(cells) == {(c.id, k) for c in (student, teacher) for k in ("train", "delay1")}
    csv_rows = {(r["cell"], r["condition"]): r for r in csv.DictReader(open(spec_dir(teacher).parent / "report" / "tiny.csv"))}
    md = (spec_dir(teacher).parent / "report" / "tiny.md").read_text()
    assert md.startswith("### grid tiny (test CPU)")  # the table's title names the --device given, like the file
    for c in (student, teacher):
        res = json.loads((spec_dir(c) / "results.json").read_text())
        train = cells[(c.id, "train")]
        assert train["method"] == c.method and train["seeds"] == 2 and train["steps"] == 4 == res["steps"]
        assert train["nfe"] == res["nfe"] and train["episodes"] == res["final_eval"][0]["episodes"]
        assert [p["best"] for p in train["per_seed"]] == [p["best"] for p in res["per_seed"]]
        assert [p["final_five_mean"] for p in train["per_seed"]] == [p["final2_mean"] for p in res["per_seed"]]
        assert train["best_mean"] == res["across_seeds"]["best"]["mean"]
        assert train["best_std"] == res["across_seeds"]["best"]["std"]
        k = sum(round(p["best"] * train["episodes"]) for p in res["per_seed"])
        assert train["pooled_best"] == k / (2 * train["episodes"])
        assert [p["curve"][-1][1] for p in train["per_seed"]] == [e["success_rate"] for e in res["final_eval"]]
        ev = json.loads((spec_dir(c) / "eval_delay1.json").read_text())
        cond = cells[(c.id, "delay1")]
        assert ev["overrides"] == ["eval.inference_delay=1", "eval.episode_length=null", "task.env.episode_length=12"]
        assert cond["eval"]["inference_delay"] == 1 and dict(cond["eval"]["env"])["episode_length"] == 12
        assert [p["best"] for p in cond["per_seed"]] == [r["success_rate"] for r in ev["per_seed"]]
        assert cond["episodes"] == ev["per_seed"][0]["episodes"] == 2
        assert ev["per_seed"][0]["mean_length"] <= 12  # the condition's env setting took effect (training: 16)
        for cond_name, cell in (("train", train), ("delay1", cond)):
            row = csv_rows[(c.id, cond_name)]
            assert float(row["best_mean"]) == pytest.approx(cell["best_mean"], rel=1e-5)
            assert float(row["pooled_ci95_low"]) == pytest.approx(cell["pooled_best_ci95"][0], rel=1e-5)
            assert f"| {c.id} | " in md
    for name in ("tiny_success.png", "tiny_curves.png"):
        assert (spec_dir(teacher).parent / "report" / name).stat().st_size > 0

    # 6. the seeds evaluated together during training equal `secd eval` of each seed alone
    rows = [json.loads(x) for x in (spec_dir(student) / "metrics.jsonl").read_text().splitlines()]
    last_eval = [r for r in rows if r["kind"] == "eval"][-1]
    assert last_eval["step"] == 4
    for s in range(2):
        out = spec_dir(student) / f"alone_{s}.json"
        assert cli.main(["eval", f"--checkpoint={spec_dir(student) / 'ckpt_00000004.npz'}", f"--seed-index={s}",
                         f"--json={out}"]) == 0
        alone, together = json.loads(out.read_text()), last_eval["per_seed"][s]
        for key in ("episodes", "successes", "success_rate", "mean_length", "policy_calls_mean"):
            assert alone[key] == together[key], (s, key)
        # the closed-loop observation extremes agree to float rounding: MJX's batched physics under the
        # extra vmap may round differently (measured: 1e-6 relative), success and lengths are identical
        assert alone["obs_range"]["worst"] == together["obs_range"]["worst"]
        assert alone["obs_range"]["max_abs"] == pytest.approx(together["obs_range"]["max_abs"], rel=1e-4)


def spec_dir(cell):
    import pathlib

    return pathlib.Path(cell.run_dir)


def test_a_swept_cell_reports_one_row_per_value_over_its_own_members(tmp_path):
    """A cell whose overrides carry train.sweep trains its values side by side in one program; the
    report splits it into one row per value combination (training and conditions alike)."""
    spec = grid.GridSpec.from_dict(_spec(axes={"method": ["secd-D"]}, seeds=2, out_dir=str(tmp_path / "g"),
                                         base=BASE + ['train.sweep={"policy.lambda_clock": [0.01, 1.0]}']))
    (cell,) = spec.cells()
    cfg = grid.cell_config(spec, cell)
    assert cfg.train.members == 4
    run = pathlib.Path(cell.run_dir)
    run.mkdir(parents=True)
    from secd_jax import config as config_lib

    (run / "config.json").write_text(json.dumps(config_lib.to_dict(cfg)))
    rates = [0.1, 0.3, 0.8, 1.0]  # members (0.01, s0), (0.01, s1), (1.0, s0), (1.0, s1)
    per = [{"episodes": 10, "successes": round(r * 10), "success_rate": r, "success_ci95": [r - .1, r]} for r in rates]
    (run / "metrics.jsonl").write_text(json.dumps({"kind": "eval", "step": 4, "per_seed": per}) + "\n")
    (run / "results.json").write_text(json.dumps({"task": "cup_place", "steps": 4, "nfe": 1}))
    (run / "best.json").write_text(json.dumps({"step": 4}))
    cond = spec.conditions(cell)[0]
    grid.condition_path(cell, cond).write_text(json.dumps({
        "overrides": list(cond.overrides), "step": 4, "per_seed": per[::-1], "env": {},
        "eval": {"n_execute": 8, "inference_delay": 1, "episode_length": None, "seed": 0}}))
    cells = grid.report_cells(spec)
    rows = {(c["grid"]["cell"], c["grid"]["condition"]): c for c in cells}
    assert set(rows) == {("secd-D[lambda_clock=0.01]", "train"), ("secd-D[lambda_clock=1.0]", "train"),
                         ("secd-D[lambda_clock=0.01]", "delay1"), ("secd-D[lambda_clock=1.0]", "delay1")}
    low, high = rows[("secd-D[lambda_clock=0.01]", "train")], rows[("secd-D[lambda_clock=1.0]", "train")]
    assert low["best_mean"] == pytest.approx(0.2) and high["best_mean"] == pytest.approx(0.9)
    assert low["pooled_best"] == pytest.approx(0.2) and high["seeds"] == 2
    assert high["grid"]["sweep_values"] == {"policy.lambda_clock": 1.0} and high["grid"]["cell_id"] == "secd-D"
    assert rows[("secd-D[lambda_clock=1.0]", "delay1")]["best_mean"] == pytest.approx(0.2)  # members 2, 3 reversed


def test_a_base_sweep_is_checked_against_every_cell_when_the_spec_loads():
    """A policy.* sweep that a cell's method cannot trace fails at load, naming the cell, not when that
    cell's turn comes; an implicit teacher never inherits the base's sweep; a sweep on a teacher cell
    whose student distils from it is refused."""
    lam = 'train.sweep={"policy.lambda_clock": [0.01, 1.0]}'
    with pytest.raises(ValueError, match=r"cell 'dp-ddim16'.*train.sweep.*traces only"):
        grid.GridSpec.from_dict(_spec(axes={"method": ["secd-D", "dp-ddim16"]}, base=BASE + [lam]))
    lr = 'train.sweep={"train.lr_scale": [0.5, 2.0]}'
    spec = grid.GridSpec.from_dict(_spec(axes={"method": ["onedp-s"]}, base=BASE + [lr]))
    cells = {c.id: c for c in spec.cells()}
    student = cells["onedp-s"]
    teacher = cells[student.teacher]
    assert teacher.teacher_only and grid.cell_config(spec, teacher).train.sweep == ()
    assert grid.cell_config(spec, student).train.members == 4
    with pytest.raises(ValueError, match="distils from cell 'dp-ddim16', which is a sweep"):
        grid.GridSpec.from_dict(_spec(axes={"method": ["onedp-s", "dp-ddim16"]}, base=BASE + [lr]))


def test_a_swept_cells_conditions_evaluate_each_value_at_its_own_best(tmp_path):
    """best.npz of a sweep is the best mean over all values; a condition evaluates value i from its own
    best_value_<i>.npz (its step, its members), stacked back in member order, and the report says so."""
    from secd_jax import checkpoint, config as config_lib

    spec = grid.GridSpec.from_dict(_spec(axes={"method": ["secd-D"]}, seeds=2, out_dir=str(tmp_path / "g"),
                                         base=BASE + ['train.sweep={"policy.lambda_clock": [0.01, 1.0]}']))
    (cell,) = spec.cells()
    run = pathlib.Path(cell.run_dir)
    norm = {"obs": {"x": np.ones(1)}}
    checkpoint.write(run / "best.npz", 4, {"state": {"w": np.arange(4.0)[:, None]}, "normalizers": norm},
                     config=config_lib.to_dict(grid.cell_config(spec, cell)))
    arrays, meta, steps, files = grid.condition_checkpoint(cell)
    assert files == ["best.npz"] and steps == [4] * 4  # no per-value bests (an older run): the shared one
    for i in (0, 1):
        checkpoint.write(run / f"best_value_{i}.npz", 2 + i, {"state": {"w": np.full((2, 1), 10.0 * (i + 1))},
                                                              "normalizers": norm}, config={})
    arrays, meta, steps, files = grid.condition_checkpoint(cell)
    assert arrays["state/w"][:, 0].tolist() == [10, 10, 20, 20] and meta["step"] == 4
    assert steps == [2, 2, 3, 3] and files == ["best_value_0.npz", "best_value_1.npz"]
    assert arrays["normalizers/obs/x"].tolist() == [1.0]
    # the report: each value's rows at its own step and file
    (run / "metrics.jsonl").write_text(json.dumps({"kind": "eval", "step": 4, "per_seed": [
        {"episodes": 10, "successes": 5, "success_rate": 0.5, "success_ci95": [0.2, 0.8]}] * 4}) + "\n")
    (run / "results.json").write_text(json.dumps({"task": "cup_place", "steps": 4, "nfe": 1}))
    (run / "config.json").write_text(json.dumps(config_lib.to_dict(grid.cell_config(spec, cell))))
    cond = spec.conditions(cell)[0]
    per = [{"episodes": 10, "successes": 5, "success_rate": 0.5, "success_ci95": [0.2, 0.8]}] * 4
    grid.condition_path(cell, cond).write_text(json.dumps({
        "overrides": list(cond.overrides), "step": 4, "per_seed": per, "env": {}, "checkpoints": files,
        "steps_per_member": steps, "eval": {"n_execute": 8, "inference_delay": 1, "episode_length": None, "seed": 0}}))
    assert grid._condition_done(cell, cond)
    rows = {(c["grid"]["cell"], c["grid"]["condition"]): c for c in grid.report_cells(spec)}
    high = rows[("secd-D[lambda_clock=1.0]", "delay1")]
    assert high["steps"] == 3 and [s["best_step"] for s in high["per_seed"]] == [3, 3]
    assert high["grid"]["checkpoint"] == "best_value_1.npz"
    assert rows[("secd-D[lambda_clock=0.01]", "delay1")]["grid"]["checkpoint"] == "best_value_0.npz"
    # a value's best moved on (a resumed cell): the condition is stale
    checkpoint.write(run / "best_value_1.npz", 5, {"state": {"w": np.zeros((2, 1))}, "normalizers": norm}, config={})
    assert not grid._condition_done(cell, cond)


@pytest.mark.parametrize("keep, left", [("all", ["ckpt_00000002", "ckpt_00000004"]), ("last", ["ckpt_00000004"]),
                                        ("best", [])])
def test_a_finished_cell_keeps_the_checkpoints_asked_for_and_always_its_best(tmp_path, keep, left):
    """On the H100, a sim_table1 call's third set of cells filled the 64 GB disk with checkpoints of
    cells that had finished (3 GB per 3-seed checkpoint, keep_last of them each, plus a best.npz copy),
    and the call's results were lost with the machine. A finished cell now keeps what
    --keep-checkpoints asks; its best.npz (read by its conditions and students) always stays."""
    from secd_jax import checkpoint

    spec = grid.GridSpec.from_dict(_spec(axes={"method": ["secd-D"]}, eval={}, out_dir=str(tmp_path)))
    cell = spec.cells()[0]

    def runner(cfg):  # a finished run: two checkpoints, the first its best, and results.json
        for step, best in ((2, True), (4, False)):
            checkpoint.save(cfg.run.out_dir, step, {"w": np.full(1000, float(step))}, config={}, keep_last=3, is_best=best)
        (pathlib.Path(cfg.run.out_dir) / "results.json").write_text(json.dumps({"steps": cfg.train.steps}))

    assert grid.run(spec, runner=runner, keep_checkpoints=keep) == [cell.id]
    run_dir = pathlib.Path(cell.run_dir)
    assert sorted(p.stem for p in run_dir.glob("ckpt_*.npz")) == left
    np.testing.assert_array_equal(checkpoint.load(run_dir / "best.npz")[0]["w"], np.full(1000, 2.0))
    assert grid.cell_state(spec, cell)["state"] == "done" and (run_dir / "ckpt_00000002.json").exists()
    if keep != "best":  # the newest checkpoint stays, so a longer run of the cell could resume from it
        assert checkpoint.latest(run_dir).stem == "ckpt_00000004"
    # what pruning the rest frees: ckpt 4's bytes; ckpt 2 is best.npz's hard link and frees nothing
    unique = (run_dir / "ckpt_00000004.npz").stat().st_size if left else 0
    assert grid.prune_checkpoints(cell, "best") == unique and (unique > 8000 or not left)
    assert not (run_dir / "last.json").exists()
    with pytest.raises(ValueError, match="--keep-checkpoints must be one of"):
        grid.run(spec, runner=runner, keep_checkpoints="none")


def test_a_run_directory_without_its_checkpoint_is_broken_not_a_crash_of_status(tmp_path, capsys):
    """A cell directory brought back from a GPU machine without its .npz (the checkpoints stay there)
    made `secd grid status` die with a traceback. It is now 'broken', with the way out, and neither run
    path trains over it."""
    path = tmp_path / "g.json"
    path.write_text(json.dumps(_spec(axes={"method": ["onedp-s", "dp-ddim16", "secd-D"]}, eval={}, out_dir=str(tmp_path / "g"))))
    spec = grid.load_spec(path)
    ids = {c.method: c for c in spec.cells()}
    teacher = pathlib.Path(ids["dp-ddim16"].run_dir)
    teacher.mkdir(parents=True)
    (teacher / "last.json").write_text(json.dumps({"checkpoint": "ckpt_00000002", "step": 2}))
    (teacher / "ckpt_00000002.json").write_text("{}")
    st = grid.cell_state(spec, ids["dp-ddim16"])
    assert st["state"] == "broken" and f"remove {teacher}" in st["problem"]
    assert cli_status(path) and "1 broken" in capsys.readouterr().out
    with pytest.raises(ValueError, match="holds no readable checkpoint"):
        grid.run(spec, runner=lambda cfg: pytest.fail("trained over a broken cell"))
    finished, failed = grid.run_per_device(path, devices=("cpu", 1), workers=1, poll_s=0.05,
                                           launch=_fake_launcher(tmp_path))
    assert finished == [ids["secd-D"].id] and "no readable checkpoint" in failed[ids["dp-ddim16"].id]
    assert "teacher" in failed[ids["onedp-s"].id]  # its student waits for a teacher that cannot finish


def cli_status(path) -> bool:
    from secd_jax import cli

    return cli.main(["grid", "status", str(path)]) == 0


def test_the_report_plots_the_clock_of_the_cells_that_have_one(tmp_path):
    prof = {"median": [0.0, 0.6, 1.0], "q10": [0.0, 0.5, 1.0], "q90": [0.0, 0.7, 1.0], "chunks": 40}
    clocked = {"task": "conveyor_cup", "method": "secd-D", "grid": {"cell": "conveyor_cup__secd-D", "condition": "train"},
               "per_seed": [{"best": 0.9, "best_clock_profile": prof}] * 2}
    plain = {"task": "conveyor_cup", "method": "dp-ddim16", "grid": {"cell": "conveyor_cup__dp", "condition": "train"},
             "per_seed": [{"best": 0.6}]}
    assert grid.clock_plot([plain], tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()
    out = grid.clock_plot([plain, clocked], tmp_path / "clock.png")
    assert out == str(tmp_path / "clock.png") and (tmp_path / "clock.png").stat().st_size > 1000


_TRAPPING_WORKER = """
import json, signal, sys, time
done = []
signal.signal(signal.SIGTERM, lambda *a: done.append(time.time()))
t0 = time.time()
while not done and time.time() - t0 < 30:
    time.sleep(0.02)
time.sleep(0.5)  # its checkpoint
json.dump({"cell": sys.argv[1], "stopped": bool(done)}, open(sys.argv[2], "w"))
sys.exit(1)
"""


def test_a_sigterm_to_the_grid_parent_stops_its_workers_and_waits_for_them(tmp_path):
    """The parent used to die on SIGTERM (a plain `timeout`, `kill`) and orphan its workers; now it
    passes the stop on and waits for each worker's checkpoint, once, within one grace period."""
    import signal
    import subprocess
    import sys
    import threading

    path = tmp_path / "g.json"
    path.write_text(json.dumps(_spec(axes={"method": ["secd-D", "mp1"]}, eval={}, out_dir=str(tmp_path / "g"))))

    def launch(cell, env, log_path):
        return subprocess.Popen([sys.executable, "-c", _TRAPPING_WORKER, cell.id, str(tmp_path / f"{cell.id}.rec")],
                                env=env, stdout=open(log_path, "ab"), stderr=subprocess.STDOUT)

    timer = threading.Timer(1.5, lambda: os.kill(os.getpid(), signal.SIGTERM))
    timer.start()
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        grid.run_per_device(path, devices=("cpu", 1), workers=2, launch=launch, poll_s=0.05)
    timer.join()
    recs = [json.loads(p.read_text()) for p in tmp_path.glob("*.rec")]
    assert len(recs) == 2 and all(r["stopped"] for r in recs)  # both got the stop and finished their write
    assert signal.getsignal(signal.SIGTERM) is before and signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_cell_stopped_in_its_last_iteration_is_recorded_as_trained(tmp_path):
    """A stop during a cell's last iteration lets it finish and write results.json; the grid then stops
    (it used to go on to the conditions and the next cell). The cell keeps its grid record, and the next
    run only evaluates its conditions."""
    from secd_jax import progress

    spec = grid.GridSpec.from_dict(_spec(axes={"method": ["secd-D", "mp1"]}, eval={}, out_dir=str(tmp_path)))
    first, second = spec.cells()
    ran = []

    def runner(cfg):
        ran.append(cfg.run.out_dir)
        pathlib.Path(cfg.run.out_dir).mkdir(parents=True, exist_ok=True)
        (pathlib.Path(cfg.run.out_dir) / "results.json").write_text(json.dumps({"steps": cfg.train.steps}))
        raise progress.Interrupted(cfg.train.steps, "SIGINT", finished=True)

    with pytest.raises(progress.Interrupted, match="finished, results written"):
        grid.run(spec, runner=runner)
    assert ran == [first.run_dir] and (pathlib.Path(first.run_dir) / "grid.json").exists()
    assert grid.cell_state(spec, first)["state"] == "done" and grid.cell_state(spec, second)["state"] == "pending"
