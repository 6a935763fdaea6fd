"""The main job end to end through the CLI: the quickstart's settings, shrunk to fit CI, on Cup Place.

`secd train` generates expert demonstrations, trains SECD-D (the quickstart's network, K = 8), evaluates
in closed loop and writes the run directory; `secd eval` re-evaluates a checkpoint; a resume with a
different task is refused without touching anything.

Shrunk for a 2-core CPU: 32 demonstrations, 800 steps of batch 32 at lr 3e-3 with K = 4 candidates,
32 evaluation episodes, on the quickstart's narrowed task (cup and coaster regions 2 x 2 cm). At this
size the success count is too noisy for a guard (1/32 and 7/32 were both measured with builds that
learn), so the test checks what a learning pipeline does and a broken one (no learning, wrong
normaliser, misaligned windows) does not: the cup is picked up in most episodes and carried towards
the coaster. Measured on the 2-core dev machine at step 800, with demos at the expert's full noise
(before the quickstart took demo_noise 0.3, which this test inherits): 21/32 episodes lifted the cup,
the lifted cups ended a median 6 cm from the coaster's centre (start: 24 cm); an untrained policy
lifts none.
"""

import json
import os

import numpy as np
import pytest

from secd_jax import checkpoint, cli, tensorboard

pytestmark = [pytest.mark.mjx, pytest.mark.slow, pytest.mark.learning]

SHRUNK = [
    "--task.num_demos=32",
    "--task.env.cup_region=(-0.09,-0.07,-0.01,0.01)",
    "--task.env.coaster_region=(0.15,0.17,-0.01,0.01)",
    "--train.steps=800",
    "--train.steps_per_iter=100",
    "--train.lr=3e-3",
    "--policy.num_candidates=4",
    "--eval.num_episodes=32",
    "--run.eval_every=8",
    "--run.checkpoint_every=4",
    "--run.videos=0",
    "--run.progress=false",
]
MIN_LIFTED = 12  # of 32 (measured 21)
MAX_CARRY_DISTANCE = 0.15  # m, median final cup-coaster distance of the lifted cups (measured 0.06; start 0.24)


def _final_phases(run_dir):
    """Failure phases (secd_jax.diagnose) of the final checkpoint on the run's own evaluation episodes."""
    import jax

    from secd_jax import config as config_lib, diagnose, evaluate, experiment

    arrays, meta = checkpoint.load(run_dir / "ckpt_00000800.npz")
    cfg = config_lib.from_dict(meta["config"])
    prep, params = experiment.trained_policy(cfg, arrays, where="test")
    res = evaluate.make_rollout(prep.env, prep.planner, cfg.eval, record_qpos=True)(params, evaluate.episode_keys(cfg.eval))
    res = jax.device_get(res)
    out = diagnose.failure_phases(prep.env, res)
    q = res["states"][..., : prep.env.mj_model.nq]
    lifted = q[..., 10].max(axis=1) > 0.07  # cup centre 2 cm above its resting height
    goal = res["states"][:, 0, -3:-1]  # the coaster's mocap xy
    dist = np.linalg.norm(q[:, -1, 8:10] - goal, axis=-1)
    out["lifted_final_distance_median"] = float(np.median(dist[lifted])) if lifted.any() else float("inf")
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("quickstart")
    assert cli.main(["train", f"--run.out_dir={out}", *SHRUNK]) == 0
    return out


def test_shrunk_quickstart_learns_cup_place(run_dir):
    results = json.loads((run_dir / "results.json").read_text())
    final = results["final_eval"][0]
    assert results["task"] == "cup_place" and results["policy"] == "secd-D" and results["steps"] == 800
    assert results["skipped_updates"] == [0]
    assert final["episodes"] == 32
    phases = _final_phases(run_dir)
    assert phases["counts"]["success"] == final["successes"]
    lifted = 32 - phases["counts"]["never_grasped"]
    assert lifted >= MIN_LIFTED, f"{lifted}/32 episodes lifted the cup after 800 steps: {phases['counts']}"
    assert phases["lifted_final_distance_median"] < MAX_CARRY_DISTANCE, phases
    lo, hi = final["success_ci95"]
    assert lo <= final["success_rate"] <= hi
    assert final["policy_calls_mean"] == pytest.approx(np.ceil(final["mean_length"] / 8), abs=1.0)


def test_run_directory_holds_metrics_checkpoints_and_tensorboard(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r["kind"] == "train"]
    evals = [r for r in rows if r["kind"] == "eval"]
    assert [r["step"] for r in train_rows] == list(range(100, 801, 100))
    assert [r["step"] for r in evals] == [800]
    assert all(np.isfinite(r["loss"][0]) for r in train_rows)
    scalars = tensorboard.read_scalars(run_dir / "tensorboard" / "seed_0")
    assert [s for s, _ in scalars["train/loss"]] == list(range(100, 801, 100))
    np.testing.assert_allclose([v for _, v in scalars["train/loss"]], [r["loss"][0] for r in train_rows], rtol=1e-6)
    assert [s for s, _ in scalars["eval/success_rate"]] == [800]
    assert checkpoint.latest(run_dir).name == "ckpt_00000800.npz"
    for name in ("config.json", "normalizers.json", "best.npz", "results.json", "demos.hdf5"):
        assert (run_dir / name).exists(), name


def test_secd_eval_reproduces_the_final_evaluation(run_dir, tmp_path):
    """Same checkpoint, same fixed episode seeds: `secd eval` gives the run's final evaluation exactly."""
    out = tmp_path / "eval.json"
    assert cli.main(["eval", "--checkpoint", str(run_dir / "ckpt_00000800.npz"), "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    final = json.loads((run_dir / "results.json").read_text())["final_eval"][0]
    for key in ("episodes", "successes", "mean_length", "policy_calls_mean"):
        assert got[key] == final[key], key
    with pytest.raises(ValueError, match=r"only eval\.\* and task\.env\.\* settings .*train\.steps=5"):
        cli.main(["eval", "--checkpoint", str(run_dir / "best.npz"), "--train.steps=5", "--debug"])


def test_resume_with_another_task_is_refused_and_nothing_is_written(run_dir, capsys):
    before = {p.name: os.stat(p).st_mtime_ns for p in run_dir.iterdir() if p.is_file()}
    capsys.readouterr()
    # the quickstart's narrowed start regions are Cup Place fields: the conveyor run keeps the rest
    same_but_task = [a for a in SHRUNK if not a.startswith("--task.env.")]
    assert cli.main(["train", f"--run.out_dir={run_dir}", *same_but_task, "--task.name=conveyor_cup",
                     "--run.resume=true"]) == 1
    assert "config changed" in capsys.readouterr().err
    with pytest.raises(ValueError, match="already holds a run"):
        cli.main(["train", f"--run.out_dir={run_dir}", *SHRUNK, "--debug"])
    after = {p.name: os.stat(p).st_mtime_ns for p in run_dir.iterdir() if p.is_file()}
    assert after == before


def test_a_setting_added_after_a_run_was_saved_counts_as_its_default():
    """Resuming a run saved before `policy.affinity_floor` existed: the missing key is read as its
    default (no difference); a current value other than that default still blocks the resume."""
    import dataclasses

    from secd_jax import config as config_lib, experiment

    cfg = config_lib.preset("cup_place")
    saved = config_lib.to_dict(cfg)
    del saved["policy"]["affinity_floor"]
    assert experiment.resume_differences(saved, config_lib.to_dict(cfg)) == []
    changed = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, affinity_floor=0.0))
    assert experiment.resume_differences(saved, config_lib.to_dict(changed)) == ["policy.affinity_floor"]
    other_task = config_lib.to_dict(config_lib.preset("conveyor_cup"))
    assert "task.name" in experiment.resume_differences(saved, other_task)


def test_eval_config_lets_a_checkpoint_be_sampled_at_another_latent_scale_only():
    """`secd eval --policy.latent_scale=0` evaluates a trained SECD checkpoint at z = 0: an inference-only
    field (SECDConfig.INFERENCE_ONLY). Other policy fields, and the field on a family without it, stay refused."""
    from secd_jax import config as config_lib, experiment

    cfg = config_lib.preset("cup_place")
    new = experiment.eval_config(cfg, ["policy.latent_scale=1.0", "eval.num_episodes=10"])
    assert new.policy.latent_scale == 1.0 and cfg.policy.latent_scale == 0.0 and new.eval.num_episodes == 10
    assert new.train == cfg.train and new.policy.lambda_clock == cfg.policy.lambda_clock
    with pytest.raises(ValueError, match=r"inference-only policy\.latent_scale can change .*policy\.lambda_clock=1"):
        experiment.eval_config(cfg, ["policy.lambda_clock=1.0"])
    dp = config_lib.apply_overrides(cfg, ["policy_name=dp"])
    with pytest.raises(ValueError, match=r"only eval\.\* and task\.env\.\* settings can change .*latent_scale"):
        experiment.eval_config(dp, ["policy.latent_scale=0"])
