"""Every method through `secd train` and `secd eval` (tiny networks, 2 steps: plumbing, not learning).

Each family trains, evaluates in closed loop, and is re-evaluated from its checkpoint by `secd eval`
with the demonstrations file moved away: the run's own normalisers come from the checkpoint, and the
re-evaluation reproduces the run's final evaluation exactly. CP and OneDP are distilled from the
checkpoints of their teachers' runs (EDM and DP) made here.
"""

import json
import shutil

import pytest

from secd_jax import cli

pytestmark = [pytest.mark.mjx, pytest.mark.slow]

FAMILIES = {
    "secd-A": ["--policy.variant=A"],
    "secd-B": ["--policy.variant=B"],
    "secd-C": ["--policy.variant=C"],
    "secd-D": ["--policy.variant=D", "--policy.num_candidates=2"],
    "dp-ddim16": ["--policy", "dp"],
    "flow9": ["--policy", "flow"],
    "mp1": ["--policy", "mp1"],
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


def test_a_student_whose_teacher_settings_differ_from_the_teacher_run_is_refused(workdir):
    root, demos, tiny = workdir
    teacher_run = _train(workdir, "dp-ddim16", FAMILIES["dp-ddim16"])
    args = ["train", f"--run.out_dir={root / 'mismatch'}", f"--task.demos={demos}", *tiny,
            "--policy", "onedp", "--policy.network.embed_dim=16", f"--teacher.checkpoint={teacher_run / 'best.npz'}"]
    with pytest.raises(ValueError, match=r"differs from policy.teacher in \['network.embed_dim'\]"):
        cli.main(args)
