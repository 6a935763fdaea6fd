"""experiments/overfit.py: per-checkpoint open-loop error on training vs held-out demos, beside the
closed-loop success the run logged."""

from __future__ import annotations

import dataclasses
import json

import jax
import pytest

from experiments import overfit
from secd_jax import checkpoint, config as config_lib, experiment, train
from secd_jax.evaluate import EvalConfig
from secd_jax.policies.base import NetworkConfig
from secd_jax.policies.secd import SECDConfig

TINY = SECDConfig(variant="D", num_candidates=2, network=NetworkConfig(down_dims=(8, 16), embed_dim=8, n_groups=4))


def _run(tmp_path, demos_path):
    """A run directory with two kept checkpoints of untrained params (steps 0 and 100) and eval rows."""
    cfg = config_lib.ExperimentConfig(
        task=config_lib.TaskConfig(name="cup_place", num_demos=4, demos=str(demos_path)), policy=TINY,
        train=train.TrainConfig(steps=200, batch_size=16, steps_per_iter=100, lr=3e-3, warmup=10),
        eval=EvalConfig(num_episodes=2))
    run = tmp_path / "run"
    prep = experiment.prepare(cfg, run)
    state = train.init_states(prep.policy, cfg.train, jax.random.PRNGKey(0))
    for step in (0, 100):
        checkpoint.save(run, step, {"state": state, "normalizers": prep.normalizers}, config=config_lib.to_dict(cfg))
    rows = [{"kind": "eval", "step": 0, "per_seed": [{"success_rate": 0.25}]},
            {"kind": "eval", "step": 100, "per_seed": [{"success_rate": 0.0}]},
            {"kind": "eval", "step": 100, "per_seed": [{"success_rate": 0.5}]}]  # a resumed step: the last counts
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return run


@pytest.mark.mjx
@pytest.mark.usefixtures("unoptimized_xla")
def test_rows_per_checkpoint_with_success_and_held_out_split(tiny_cup_place_demos, tmp_path):
    run = _run(tmp_path, tiny_cup_place_demos)
    rows = overfit.run_rows(run, num_windows=64)
    assert [r["step"] for r in rows] == [0, 100]
    assert [r["closed_loop_success"] for r in rows] == [0.25, 0.5]
    for r in rows:
        # untrained SECD (zero curve head) predicts each action's midpoint: the 0/1 gripper is off by 0.5
        # on every split, so the held-out rows are in action units and the ratio is defined
        assert r["train_rmse"]["gripper"] == pytest.approx(0.5, abs=1e-6)
        assert r["held_out_rmse"]["gripper"] == pytest.approx(0.5, abs=1e-6)
        assert r["train_episodes"] + r["held_out_episodes"] == 4  # the run's own validation split
        assert r["held_over_train"] == pytest.approx(r["held_out_rmse"]["all"] / r["train_rmse"]["all"])

    # an explicit held-out file, its first 3 episodes skipped
    rows = overfit.run_rows(run, tiny_cup_place_demos, skip=3, num_windows=64)
    assert all(r["held_out_episodes"] == 1 for r in rows)
    with pytest.raises(ValueError, match="leaves none"):
        overfit.run_rows(run, tiny_cup_place_demos, skip=4)

    # a checkpoint trained on other demos than the run's first: refused, not read with the first's data
    arrays, meta = checkpoint.load(run / "ckpt_00000100.npz")
    other = config_lib.from_dict(meta["config"])
    other = dataclasses.replace(other, task=dataclasses.replace(other.task, num_demos=3))
    prep = experiment.prepare(other, run)
    state = train.init_states(prep.policy, other.train, jax.random.PRNGKey(0))
    checkpoint.save(run, 200, {"state": state, "normalizers": prep.normalizers}, config=config_lib.to_dict(other))
    with pytest.raises(ValueError, match="another task config"):
        overfit.run_rows(run, num_windows=16)
    (run / "ckpt_00000200.npz").unlink()

    out = tmp_path / "o.json"
    assert overfit.main(["--run", str(run), "--windows", "32", "--out", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert [r["step"] for r in saved["rows"]] == [0, 100] and saved["device"]


def test_a_run_without_checkpoints_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no ckpt_"):
        overfit.run_rows(tmp_path)
    with pytest.raises(SystemExit):
        overfit.main(["--run", str(tmp_path), "--skip", "-1"])
