"""Every method through `secd train` and `secd eval` (tiny networks, 2 steps: plumbing, not learning).

Each family trains, evaluates in closed loop, and is re-evaluated from its checkpoint by `secd eval`
with the demonstrations file moved away: the run's own normalisers come from the checkpoint, and the
re-evaluation reproduces the run's final evaluation exactly. CP and OneDP are distilled from the
checkpoints of their teachers' runs (EDM and DP) made here.
"""

import json
import pathlib
import shutil

import pytest

from secd_jax import cli

pytestmark = [pytest.mark.mjx, pytest.mark.slow, pytest.mark.usefixtures("unoptimized_xla")]

FAMILIES = {
    "secd-A": ["--policy.variant=A"],
    "secd-B": ["--policy.variant=B"],
    "secd-C": ["--policy.variant=C"],
    "secd-D": ["--policy.variant=D", "--policy.num_candidates=2"],
    "dp-ddim16": ["--policy", "dp"],
    "flow9": ["--policy", "flow"],
    "mp1": ["--policy", "mp1"],
    "idp": ["--policy", "idp"],
    "mip": ["--policy", "mip"],
    "edm": ["--policy", "edm", "--policy.num_inference_steps=2"],  # the name is the policy's own
}
DISTILLED = {"cp1": ("edm", ["--policy", "cp"]), "onedp-s": ("dp-ddim16", ["--policy", "onedp"])}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, tiny_cup_place_demos, tiny_run_args):
    root = tmp_path_factory.mktemp("families")
    demos = root / "demos.hdf5"
    shutil.copyfile(tiny_cup_place_demos, demos)
    return root, demos, tiny_run_args


def _train(workdir, name, extra):
    root, demos, tiny = workdir
    out = root / name
    if not (out / "results.json").exists():
        assert cli.main(["train", f"--run.out_dir={out}", f"--task.demos={demos}", *tiny, *extra]) == 0
    return out


def _eval_without_demos(workdir, run, capsys):
    root, demos, _ = workdir
    moved = root / "moved_away.hdf5"
    demos.rename(moved)
    try:
        capsys.readouterr()
        assert cli.main(["eval", f"--checkpoint={run / 'best.npz'}", f"--json={run / 'reeval.json'}"]) == 0
    finally:
        moved.rename(demos)
    return json.loads((run / "reeval.json").read_text())


def _check(run, summary, policy_name):
    results = json.loads((run / "results.json").read_text())
    assert results["policy"] == policy_name and results["steps"] == 2
    assert json.loads((run / "data.json").read_text()) == json.loads(json.dumps(results["data"]))
    final = results["final_eval"][0]
    for k in ("episodes", "successes", "mean_length", "policy_calls_mean"):
        assert summary[k] == final[k], (k, summary[k], final[k])
    assert "obs_range" in summary and summary["obs_range"]["worst"]
    return results


@pytest.mark.parametrize("name", list(FAMILIES))
def test_family_trains_evaluates_and_reevaluates_without_its_demos(name, workdir, capsys):
    run = _train(workdir, name, FAMILIES[name])
    _check(run, _eval_without_demos(workdir, run, capsys), name)


@pytest.mark.parametrize("name", list(DISTILLED))
def test_distilled_family_trains_from_its_teachers_checkpoint(name, workdir, capsys):
    teacher, extra = DISTILLED[name]
    teacher_run = _train(workdir, teacher, FAMILIES[teacher])
    run = _train(workdir, name, [*extra, f"--teacher.checkpoint={teacher_run / 'best.npz'}"])
    _check(run, _eval_without_demos(workdir, run, capsys), name)
    if name == "onedp-s":  # the method's own optimiser, not the shared default
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["train"]["lr"] == 2e-5 and cfg["train"]["betas"] == [0.0, 0.999]


def test_a_student_whose_teacher_settings_differ_from_the_teacher_run_is_refused(workdir, capsys):
    root, demos, tiny = workdir
    teacher_run = _train(workdir, "dp-ddim16", FAMILIES["dp-ddim16"])
    args = ["train", f"--run.out_dir={root / 'mismatch'}", f"--task.demos={demos}", *tiny,
            "--policy", "onedp", "--policy.network.embed_dim=16", f"--teacher.checkpoint={teacher_run / 'best.npz'}"]
    capsys.readouterr()
    assert cli.main(args) == 1  # one line on stderr, no traceback
    err = capsys.readouterr().err
    assert "secd train: error:" in err and "differs from policy.teacher in ['network.embed_dim']" in err
    with pytest.raises(ValueError, match=r"differs from policy.teacher in \['network.embed_dim'\]"):
        cli.main([*args, "--debug"])


@pytest.mark.parametrize("name,extra", [("secd-D", FAMILIES["secd-D"]), ("dp-ddim16", FAMILIES["dp-ddim16"])])
def test_setpoint_actions_train_evaluate_and_reevaluate(name, extra, workdir, capsys):
    run = _train(workdir, f"{name}-setpoint", [*extra, "--task.action_repr=setpoint"])
    results = _check(run, _eval_without_demos(workdir, run, capsys), name)
    assert json.loads((run / "config.json").read_text())["task"]["action_repr"] == "setpoint"
    # the action normaliser was fitted on set-points in metres: its z range lies inside the workspace
    # (above the table, 0.03 m floor), where dpos increments would span negative values too
    norm = json.loads((run / "normalizers.json").read_text())["action"]
    assert 0.03 <= norm["min"][2] < norm["max"][2] <= 0.35, (norm["min"][:3], norm["max"][:3])
    assert results["final_eval"][0]["episodes"] == 2


def test_setpoint_store_holds_the_next_recorded_setpoint(tiny_cup_place_demos):
    """load_store's 'setpoint' actions are the set-points the env stored after each recorded step, i.e.
    the demo's own next tcp_setpoint observation, and only the policy's obs fields are kept."""
    import numpy as np

    from secd_jax import config as config_lib, data as data_lib, experiment

    cfg = config_lib.apply_overrides(config_lib.preset("quickstart"), ["task.action_repr=setpoint"])
    env = experiment.make_env(cfg)
    keys = ("tcp_pos", "cup_pos", "goal_pos")
    store = experiment.load_store(cfg, env, tiny_cup_place_demos, keys)
    assert store.obs_keys == keys
    raw = data_lib.load_dataset(tiny_cup_place_demos, obs_keys=("tcp_setpoint",))
    sp = raw.obs["tcp_setpoint"]
    start = 0
    for end in store.episode_ends:
        np.testing.assert_allclose(store.actions[start:end - 1, :3], sp[start + 1:end], atol=1e-6)
        np.testing.assert_array_equal(store.actions[start:end, 3:], raw.actions[start:end, 3:])
        start = end
    delta = config_lib.apply_overrides(cfg, ["task.action_repr=delta"])
    np.testing.assert_array_equal(experiment.load_store(delta, env, tiny_cup_place_demos, keys).actions, raw.actions)


def test_secd_with_training_set_neighbour_positives_trains_and_reevaluates(workdir, capsys):
    """neighbor_source='dataset': the trainer builds the index once and the loss reads it (the kernel's
    mean weight is logged); evaluation needs neither the index nor the demos."""
    run = _train(workdir, "secd-D-dataset-neighbours",
                 ["--policy.variant=D", "--policy.num_candidates=2", "--policy.positives=neighbors",
                  "--policy.num_positives=3", "--policy.neighbor_source=dataset"])
    assert "neighbour index: the 2 nearest windows of other demos" in capsys.readouterr().out
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    weights = [r["positive_weight_mean"][0] for r in rows if r["kind"] == "train"]
    assert weights and all(0.0 < w <= 1.0 for w in weights)
    _check(run, _eval_without_demos(workdir, run, capsys), "secd-D")


def test_secd_sweep_trains_its_values_in_one_run_and_reports_them_by_value(workdir, capsys):
    """train.sweep: 2 lambda_clock values x 2 seeds = 4 models in one program; results group them by
    value, the checkpoint holds all four, and `secd eval --seed-index` re-evaluates any member."""
    run = _train(workdir, "secd-D-sweep", [*FAMILIES["secd-D"], "--train.seeds=2", "--run.videos=1",
                                          '--train.sweep={"policy.lambda_clock": [0.0, 2.0]}'])
    results = json.loads((run / "results.json").read_text())
    # media for each value's first seed, in value_<i>/ (the clock plot at least; videos where GL renders)
    per_value = results["media"]["per_value"]
    assert [m["values"] for m in per_value] == [{"policy.lambda_clock": 0.0}, {"policy.lambda_clock": 2.0}]
    for i, m in enumerate(per_value):
        assert m["clock_plot"] == str(run / f"value_{i}" / "clock.png") and pathlib.Path(m["clock_plot"]).exists()
    assert not (run / "clock.png").exists()
    printed = capsys.readouterr().out
    assert f"policy.lambda_clock=2.0: clock plot: {run / 'value_1' / 'clock.png'}" in printed
    sw = results["sweep"]
    assert sw["axes"] == {"policy.lambda_clock": [0.0, 2.0]} and sw["seeds"] == 2
    assert [m["seed"] for m in sw["members"]] == [0, 1, 0, 1]
    assert [v["values"] for v in sw["per_value"]] == [{"policy.lambda_clock": 0.0}, {"policy.lambda_clock": 2.0}]
    assert [v["members"] for v in sw["per_value"]] == [[0, 1], [2, 3]]
    assert len(results["per_seed"]) == len(results["final_eval"]) == 4
    assert sw["per_value"][1]["across_seeds"]["best"]["per_seed"] == [results["per_seed"][m]["best"] for m in (2, 3)]
    capsys.readouterr()
    assert cli.main(["eval", f"--checkpoint={run / 'best.npz'}", "--seed-index=3", f"--json={run / 'm3.json'}"]) == 0
    assert json.loads((run / "m3.json").read_text())["episodes"] == results["final_eval"][3]["episodes"]
    # each value's own best: an unswept 2-seed checkpoint of that value, evaluated like any run's best.npz
    meta = json.loads((run / "best_value_1.json").read_text())
    assert meta["sweep_values"] == {"policy.lambda_clock": 2.0} and meta["swept_run_members"] == [2, 3]
    assert meta["config"]["policy"]["lambda_clock"] == 2.0 and meta["config"]["train"]["seeds"] == 2
    assert meta["config"]["train"]["sweep"] == []
    assert cli.main(["eval", f"--checkpoint={run / 'best_value_1.npz'}", "--seed-index=1",
                     f"--json={run / 'v1.json'}"]) == 0
    # a field the method cannot trace is refused before anything trains
    root, demos, tiny = workdir
    capsys.readouterr()
    assert cli.main(["train", f"--run.out_dir={root / 'bad-sweep'}", f"--task.demos={demos}", *tiny,
                     '--train.sweep={"policy.num_knots": [8, 16]}']) == 1
    assert "traces only" in capsys.readouterr().err
    assert not (root / "bad-sweep" / "results.json").exists()
