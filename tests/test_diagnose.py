"""secd diagnose: failure phases on hand-built trajectories, learning curves, contact sheets, state
restoration, demo replay, data consistency, open-loop error, expert parity and the entry point.

The MJX tests share one module fixture: 4 expert demonstrations of Cup Place (batch 4, seed 0) in a
temporary HDF5 file, and a tiny SECD-D policy (down_dims (8, 16)) prepared on them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import assets, demos
from secd_jax import checkpoint, config as config_lib, data as data_lib, diagnose, experiment, normalizer, train
from secd_jax.data.episodes import read_robomimic_hdf5
from secd_jax.evaluate import EvalConfig
from secd_jax.stats import wilson_interval
from secd_jax.policies.base import NetworkConfig
from secd_jax.policies.secd import SECDConfig

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY = SECDConfig(variant="D", num_candidates=2, network=NetworkConfig(down_dims=(8, 16), embed_dim=8, n_groups=4))
GOAL = np.array([0.15, 0.0])
REST = assets.CUP_HALF_HEIGHT
OPEN, CLOSED = assets.FINGER_OPEN, 0.045  # 0.045: fingers resting on the cup (held by cup_released's rule)
TIPPED = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # 90 degrees about x: R_zz = 0


# ------------------------------------------------------------------------- hand-built trajectories
def _row(tcp, fingers, cup, quat=(1.0, 0.0, 0.0, 0.0), cup_vel=(0.0, 0.0, 0.0), goal=GOAL):
    """One Cup Place state row: qpos [15] (tcp 3, hinges 3, fingers 2, cup 7), qvel [14], mocap [3]."""
    qpos = np.concatenate([tcp, np.zeros(3), [fingers, fingers], cup, quat])
    qvel = np.zeros(14)
    qvel[8:11] = cup_vel
    return np.concatenate([qpos, qvel, [goal[0], goal[1], 0.0]]).astype(np.float32)


def _trajectories():
    """(states [E, 6, 32], length [E], success [E], expected phase per episode)."""
    start = np.array([-0.08, 0.0, REST])
    high = lambda xy: np.array([xy[0], xy[1], REST + 0.07])  # noqa: E731
    low = lambda xy: np.array([xy[0], xy[1], REST])  # noqa: E731
    up = lambda p: p + np.array([0.0, 0.0, 0.15])  # noqa: E731
    at_goal, off = GOAL, GOAL + np.array([0.05, 0.0])
    mid = np.array([0.0, 0.0])
    held = lambda c: _row(c, CLOSED, c)  # noqa: E731  (TCP at the cup centre, fingers on it)
    lift = [held(start), held(high(start[:2]))]
    eps = []
    # never lifted: the cup stays where it was
    eps.append(([_row(up(start), OPEN, start)] * 6, 6, False, "never_grasped"))
    # the full task; the episode ends (length 5) when the last row repeats the final state
    place = lift + [held(high(at_goal)), held(low(at_goal)), _row(low(at_goal), OPEN, low(at_goal))]
    eps.append((place + [place[-1]], 5, True, "success"))
    # the same placement, still held at the end: within the radius but no success
    eps.append((lift + [held(high(at_goal)), held(low(at_goal)), held(low(at_goal)), held(low(at_goal))], 6, False,
                "timed_out_near_goal"))
    # set down 5 cm from the coaster and let go there
    eps.append((lift + [held(high(off)), held(low(off)), _row(low(off), OPEN, low(off)),
                        _row(up(low(off)), OPEN, low(off))], 6, False, "released_off_coaster"))
    # lifted, then on its side at the end
    side = np.array([0.0, 0.0, assets.CUP_RADIUS])
    eps.append((lift + [held(high(mid)), _row(high(mid), OPEN, high(mid)), _row(high(mid), OPEN, side, TIPPED),
                        _row(high(mid), OPEN, side, TIPPED)], 6, False, "tipped"))
    # slipped out of closed fingers: the TCP rises while the cup falls back to the table
    eps.append((lift + [held(high(mid)), _row(up(high(mid)), CLOSED, low(mid) + [0, 0, 0.02], cup_vel=(0, 0, -1)),
                        _row(up(high(mid)), CLOSED, low(mid)), _row(up(high(mid)), CLOSED, low(mid))], 6, False,
                "dropped"))
    # fingers opened with the cup still 7 cm up
    eps.append((lift + [held(high(mid)), _row(high(mid), OPEN, high(mid)), _row(high(mid), OPEN, low(mid)),
                        _row(high(mid), OPEN, low(mid))], 6, False, "dropped"))
    # carried, still in the gripper at the time limit
    eps.append((lift + [held(high(mid))] * 4, 6, False, "held_at_timeout"))
    # knocked over, never lifted
    eps.append(([_row(up(start), OPEN, start)] * 3 + [_row(up(start), OPEN, side, TIPPED)] * 3, 6, False,
                "never_grasped"))
    # never lifted within its length (3); the rows after it (a lifted cup) must be ignored
    eps.append(([_row(up(start), OPEN, start)] * 3 + [held(high(start[:2]))] * 3, 3, False, "never_grasped"))
    # set down 3 cm off and let go, then knocked over (the failure a policy's imprecise placement leads to)
    off3 = GOAL + np.array([0.0, 0.03])
    eps.append((lift + [held(low(off3)), _row(low(off3), OPEN, low(off3)), _row(low(off3), CLOSED, side, TIPPED),
                        _row(low(off3), CLOSED, side, TIPPED)], 6, False, "tipped"))
    states = np.stack([np.stack(e[0]) for e in eps])
    return states, np.array([e[1] for e in eps]), np.array([e[2] for e in eps]), [e[3] for e in eps]


def test_failure_phases_classifies_hand_built_episodes():
    env = envs.make("cup_place")
    states, length, success, expected = _trajectories()
    out = diagnose.failure_phases(env, {"states": states, "length": length, "success": success})
    json.dumps(out)
    got = [e["phase"] for e in out["per_episode"]]
    assert got == expected
    # every episode in exactly one category, failures only in failure categories
    assert sum(out["counts"].values()) == len(expected)
    assert out["counts"]["success"] == int(success.sum())
    assert sum(v for k, v in out["counts"].items() if k != "success") == int((~success).sum())
    assert set(out["counts"]) == set(diagnose.PHASES)
    knocked = out["per_episode"][8]
    assert knocked["tipped_at_end"] and knocked["phase"] == "never_grasped"
    # final distances from the final row within each episode's length
    final = states[np.arange(len(length)), length - 1]
    d = np.linalg.norm(final[:, 8:10] - GOAL, axis=-1)
    np.testing.assert_allclose([e["final_distance"] for e in out["per_episode"]], d, atol=1e-6)
    assert out["final_distance"]["all"]["mean"] == pytest.approx(d.mean(), abs=1e-6)
    assert out["final_distance"]["failed"]["max"] == pytest.approx(d[~success].max(), abs=1e-6)
    released = out["per_episode"][3]
    assert released["release_step"] == 4 and released["release_height"] == pytest.approx(0.0, abs=1e-6)
    # where a tipped cup was first let go, and when it tipped
    dropped_high, knocked_off = out["per_episode"][4], out["per_episode"][10]
    assert (dropped_high["first_release_step"], dropped_high["tip_step"]) == (3, 4)
    assert dropped_high["first_release_height"] == pytest.approx(0.07, abs=1e-6) and not dropped_high["tipped_while_held"]
    assert (knocked_off["first_release_step"], knocked_off["tip_step"]) == (3, 4)
    assert knocked_off["first_release_distance"] == pytest.approx(0.03, abs=1e-6)
    assert out["per_episode"][1]["tip_step"] is None and out["per_episode"][0]["first_release_step"] is None
    th = out["tipped_how"]
    assert (th["tipped"], th["after_first_set_down"], th["while_held"], th["other"]) == (2, 1, 0, 1)
    assert th["first_set_down_distance"]["median"] == pytest.approx(0.03, abs=1e-6)
    assert th["first_set_down_distance"]["within_radius"] == 0.0


def test_failure_phases_of_other_envs_are_counts_only():
    env = envs.make("conveyor_cup")
    out = diagnose.failure_phases(env, {"success": np.array([True, False, False]), "length": np.array([3, 9, 9])})
    assert out["classified"] is False and out["counts"] == {"success": 1, "failure": 2}
    assert "cup_place only" in out["note"]


def test_failure_phases_needs_recorded_states():
    with pytest.raises(ValueError, match="record_qpos"):
        diagnose.failure_phases(envs.make("cup_place"), {"success": np.array([False]), "length": np.array([3])})


def test_a_demo_file_without_states_trains_and_its_state_checks_are_skipped_with_the_reason(tmp_path):
    """`secd demos --no-states` files (about half the size) hold no `states` datasets: the training
    dataset loads from obs and actions alone. Replay is reported as skipped with the reason (it raised),
    data consistency runs the checks that need no states (orders, sizes, env config, the dataset) and
    names the ones it could not run (it crashed in np.concatenate on None), and rendering names the
    flag."""
    from envs import render
    from secd_jax.data import load_dataset

    env = envs.make("cup_place")
    T = 6
    eps = [{"obs": {k: np.full((T, n), 0.01 * i, np.float32) for k, n in env.obs_sizes.items()},
            "actions": np.zeros((T, env.action_size), np.float32), "states": None,
            "rewards": np.zeros(T, np.float32), "dones": np.eye(T)[-1]} for i in range(3)]
    path = tmp_path / "no_states.hdf5"
    demos.write_demos(str(path), eps, demos.env_args(env))
    import h5py
    with h5py.File(path, "r") as h:
        assert "states" not in h["data/demo_0"] and "actions" in h["data/demo_0"]
    store = load_dataset(str(path), obs_keys=env.obs_keys)
    assert store.num_episodes == 3
    rp = diagnose.replay_demos(env, path, episodes=2)
    assert "no simulator states" in rp["skipped"] and "--no-states" in rp["skipped"]
    assert set(diagnose.skipped_sections({"replay_demos": rp})) == {"replay_demos"}
    # data consistency still runs the checks that need no states, and names the ones it could not run
    dc = diagnose.data_consistency(env, path, env.obs_keys, episodes=2)
    assert dc["ok"] and dc["state_checks"] is False and dc["dataset_max_abs_error"] is None
    assert any("no simulator states" in w and "not run" in w for w in dc["warnings"])
    assert all(v is None for v in dc["field_max_abs_error"].values())
    other = demos.env_args(env)
    other["obs_keys"] = list(reversed(env.obs_keys))
    path2 = tmp_path / "no_states_other_order.hdf5"
    demos.write_demos(str(path2), eps, other)
    bad = diagnose.data_consistency(env, path2, env.obs_keys, episodes=2)
    assert not bad["ok"] and any("obs_keys" in m for m in bad["mismatches"])
    with pytest.raises(ValueError, match="no simulator states.*--no-states"):
        render.render_demo(str(path), 0)


# --------------------------------------------------------------------------------- learning curves
def test_placement_margin_measures_the_demos_placements_against_the_radius(tmp_path):
    """Three hand-built demos whose cups come to rest 3, 6 and 12 mm from the goal (success on row 2)."""
    env = envs.make("cup_place")
    eps = []
    for off in (0.003, 0.006, 0.012):
        cup = np.array([[0.10, 0.0, 0.05], [0.02, 0.0, 0.03], [off, 0.0, 0.03], [off, 0.0, 0.03]], np.float32)
        goal = np.zeros((4, 2), np.float32)
        eps.append({"obs": {"cup_pos": cup, "goal_pos": goal}, "actions": np.zeros((4, 10), np.float32),
                    "states": np.zeros((4, 3), np.float32), "rewards": np.array([0, 1, 1, 1], np.float32),
                    "dones": np.array([0, 0, 0, 1], np.float32)})
    path = tmp_path / "demos.hdf5"
    demos.write_demos(str(path), eps, {"env_name": "cup_place"})
    out = diagnose.placement_margin(env, path)
    r = env.config.success_radius
    assert out["episodes"] == 3 and out["success_radius"] == r
    np.testing.assert_allclose([out["at_success"]["max"], out["at_end"]["p50"]], [0.012, 0.006], atol=1e-6)
    assert out["at_end"]["above_half_radius"] == pytest.approx(1 / 3)  # 12 mm > r/2 = 10 mm
    assert out["margin"] == pytest.approx(r - 0.012, abs=1e-6)
    assert diagnose.placement_margin(envs.make("conveyor_cup"), path)["classified"] is False


def _mode_store(bimodal: bool, episodes: int = 40, T: int = 20):
    """Episodes on one observation line x in [0, 1]; the chunk is +x (each episode) or, with `bimodal`,
    -x for every other episode: two ways of acting from the same observations."""
    from secd_jax.data.episodes import EpisodeStore

    rng = np.random.default_rng(0)
    x = np.concatenate([np.linspace(0, 1, T) + 0.01 * rng.standard_normal(T) for _ in range(episodes)])
    sign = np.repeat(np.where(bimodal & (np.arange(episodes) % 2 == 1), -1.0, 1.0), T)
    actions = np.stack([sign * (0.5 + x), 0.001 * rng.standard_normal(len(x))], -1).astype(np.float32)
    return EpisodeStore(obs={"x": x[:, None].astype(np.float32)}, actions=actions,
                        episode_ends=np.arange(1, episodes + 1) * T)


def test_demo_multimodality_tells_two_modes_from_one():
    one = diagnose.demo_multimodality(_mode_store(False), horizon=4, neighbours=7, anchors=200)
    two = diagnose.demo_multimodality(_mode_store(True), horizon=4, neighbours=7, anchors=200)
    assert one["split_fraction"] < 0.05 and two["split_fraction"] > 0.6  # a minority of < 3 of 9 is not a split
    assert two["spread"]["p50"] > 5 * one["spread"]["p50"]
    assert one["anchors"] == 200 and one["episodes"] == 40 and one["obs_distance_mean"] < 0.2


def test_positive_neighbours_ranks_dataset_neighbours_above_batch_neighbours_above_random_frames():
    """Observations spread in 6-D and an action that is a smooth function of them: the nearest frames of
    the whole store act most like the anchor, the nearest of a small batch less, random frames least."""
    from secd_jax.data.episodes import EpisodeStore

    rng = np.random.default_rng(0)
    x = rng.uniform(size=(2000, 6)).astype(np.float32)
    actions = np.stack([x.sum(-1), x[:, 0] - x[:, 1]], -1).astype(np.float32)
    store = EpisodeStore(obs={"x": x}, actions=actions, episode_ends=np.arange(1, 41) * 50)
    out = diagnose.positive_neighbours(store, batch_size=20, num_positives=3, horizon=1, anchors=300)
    d, b, r = (out[k]["chunk_rms_difference_median"] for k in ("dataset", "batch", "random"))
    assert d < 0.6 * b and b < 0.8 * r, out
    assert out["dataset"]["obs_distance_median"] < out["batch"]["obs_distance_median"] < out["random"]["obs_distance_median"]
    assert out["anchors"] == 300 and out["num_positives"] == 3
    # the trainer's space: the run's normaliser over a 2-frame history, first frames clamped to themselves
    from secd_jax import normalizer

    norm = normalizer.fit(store.state_obs(), "limits")
    f = diagnose.policy_obs_features(store, norm, 2)
    x_n = np.asarray(normalizer.normalize(norm, store.state_obs()))
    assert f.shape == (2000, 12)
    np.testing.assert_allclose(f[51], np.concatenate([x_n[50], x_n[51]]), rtol=1e-6)
    np.testing.assert_allclose(f[50], np.concatenate([x_n[50], x_n[50]]), rtol=1e-6)  # an episode's first frame
    on_f = diagnose.positive_neighbours(store, batch_size=20, num_positives=3, horizon=1, anchors=300, features=f)
    assert on_f["dataset"]["chunk_rms_difference_median"] < on_f["batch"]["chunk_rms_difference_median"]
    assert on_f["dataset"]["obs_distance_median"] != out["dataset"]["obs_distance_median"]  # measured in f
    with pytest.raises(ValueError, match="features must have shape"):
        diagnose.positive_neighbours(store, features=f[:10])
    with pytest.raises(ValueError, match="num_positives"):
        diagnose.positive_neighbours(store, num_positives=1)
    with pytest.raises(ValueError, match="batch_size"):
        diagnose.positive_neighbours(store, batch_size=3000)


def _grasp_store(episodes: int = 12, T: int = 40):
    """10-D set-point actions of gripper envs: the TCP set-point moves at constant speed (a different
    speed per episode), the rotation is fixed, and the gripper command flips 0 -> 1 mid-episode (a grasp)."""
    from secd_jax.data.episodes import EpisodeStore

    acts = []
    for e in range(episodes):
        t = np.arange(T, dtype=np.float32)[:, None]
        pos = (0.002 + 0.0005 * e) * t * np.array([[1.0, -0.5, 0.2]], np.float32)
        rot = np.tile(np.array([[1, 0, 0, 0, 1, 0]], np.float32), (T, 1))
        grip = (t >= T // 2 + e % 5).astype(np.float32)
        acts.append(np.concatenate([pos, rot, grip], -1))
    actions = np.concatenate(acts)
    return EpisodeStore(obs={"x": np.zeros((len(actions), 1), np.float32)}, actions=actions,
                        episode_ends=np.arange(1, episodes + 1) * T)


def test_alignment_targets_measure_the_corners_the_clock_and_curve_optimum_cuts():
    """SECD-D's alignment optimum decodes off the chunks where the gripper flip takes most of the clock
    (and less so with twice the knots); variant B's uniform clock at L = J = H decodes them exactly."""
    from secd_jax import normalizer
    from secd_jax.policies import SECDConfig

    store = _grasp_store()
    norm = normalizer.fit(store.actions, min_range=0.05)
    d = diagnose.alignment_targets(store, norm, SECDConfig(variant="D"), windows=400)
    json.dumps(d)
    assert d["windows"] == 400 and 0.2 < d["jump_fraction"] < 0.8
    assert d["largest_clock_step"]["jump_p50"] > 0.3 > d["largest_clock_step"]["other_p50"]
    run, doubled = d["run"]["error"]["dpos"]["jump"], d["doubled"]["error"]["dpos"]["jump"]
    assert d["run"]["num_knots"] == 16 and d["doubled"]["num_knots"] == 32
    assert run["p90"] > 1e-4 and doubled["p90"] < 0.75 * run["p90"], (run, doubled)
    assert d["run"]["error"]["rot6d"]["jump"]["max"] < 1e-6  # a constant dimension is decoded exactly
    b = diagnose.alignment_targets(store, norm, SECDConfig(variant="B"), windows=400)
    assert b["uniform_clock"] and b["jump_fraction"] == 0.0 and b["run"]["error"]["dpos"]["jump"] is None
    assert b["run"]["error"]["all"]["other"]["max"] < 1e-5


def _eval_row(step, rates, n=20):
    return {"kind": "eval", "step": step, "per_seed": [
        {"success_rate": r, "success_ci95": list(wilson_interval(round(r * n), n)), "episodes": n} for r in rates]}


def test_learning_curves_from_metrics_file(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"kind": "train", "step": 10, "loss": [1.0, 2.0]}, _eval_row(10, [0.1, 0.2]), _eval_row(20, [0.3, 0.4]),
            _eval_row(20, [0.5, 0.6]),  # the same step logged again after a resume: the last row counts
            _eval_row(30, [0.7, 0.8])]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    png = tmp_path / "out" / "curves.png"
    out = diagnose.learning_curves([run, tmp_path / "missing"], png)
    json.dumps(out)
    assert out["png"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    curves = out["runs"][0]
    assert curves["evaluations"] == 3 and len(curves["seeds"]) == 2
    s1 = curves["seeds"][1]
    assert s1["step"] == [10, 20, 30] and s1["success_rate"] == [0.2, 0.6, 0.8]
    assert s1["ci95_low"][1] == pytest.approx(wilson_interval(12, 20)[0])
    assert "no metrics.jsonl" in out["runs"][1]["error"]
    assert "train_metric" not in s1 and out["train_metric"] is None
    # nothing to plot: no PNG
    empty = diagnose.learning_curves([tmp_path / "missing"], tmp_path / "none.png")
    assert empty["png"] is None and not (tmp_path / "none.png").exists()


def test_learning_curves_with_a_training_metric_panel(tmp_path):
    """train_metric='drift_scale' adds each seed's training-row values (one per seed per row) on the same
    steps; a run that logged no such metric gets an empty series, not an error."""
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"kind": "train", "step": 10, "drift_scale": [0.2, 0.3], "loss": [1.0, 1.0]}, _eval_row(10, [0.1, 0.2]),
            {"kind": "train", "step": 20, "drift_scale": [0.4, 0.6], "loss": [1.0, 1.0]}, _eval_row(20, [0.3, 0.4])]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    other = tmp_path / "other"
    other.mkdir()
    (other / "metrics.jsonl").write_text(json.dumps(_eval_row(10, [0.5])) + "\n")
    png = tmp_path / "curves.png"
    out = diagnose.learning_curves([run, other], png, train_metric="drift_scale")
    json.dumps(out)
    assert out["train_metric"] == "drift_scale" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    seeds = out["runs"][0]["seeds"]
    assert seeds[0]["train_metric"] == {"step": [10, 20], "value": [0.2, 0.4]}
    assert seeds[1]["train_metric"] == {"step": [10, 20], "value": [0.3, 0.6]}
    assert out["runs"][1]["seeds"][0]["train_metric"] == {"step": [], "value": []}


# ---------------------------------------------------------------------------------- contact sheets
def test_contact_sheets_report_render_errors_and_skip_successes(tmp_path, monkeypatch):
    from envs import render

    env = envs.make("cup_place")
    states, length, success, _ = _trajectories()
    res = {"states": states, "length": length, "success": np.ones_like(success)}
    assert diagnose.contact_sheets(env, res, tmp_path)["note"] == "no failing episodes"

    calls = []

    def no_gl(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("no OpenGL context\nsecond line")

    monkeypatch.setattr(render, "render_states", no_gl)
    monkeypatch.setattr(diagnose, "_RENDER_FAILURE", [])
    out = diagnose.contact_sheets(env, dict(res, success=success), tmp_path, max_episodes=2)
    assert out["error"] == "RuntimeError: no OpenGL context" and out["sheets"] == []
    assert out["episodes"] == [0, 2]  # the first two failing episodes
    # MuJoCo aborts the process on a second context after a failed one: later calls must not try
    again = diagnose.contact_sheets(env, dict(res, success=success), tmp_path, max_episodes=2)
    assert calls == [1] and "not retried" in again["error"]


def test_contact_sheets_of_a_rollout_without_states_come_from_its_rerun(tmp_path, monkeypatch):
    """A host-simulated env (RoboMimic) records no replayable states: its failing episodes are run again
    with frames, and the re-runs' outcomes are reported beside the sheets."""
    import types

    monkeypatch.setattr(diagnose, "_RENDER_FAILURE", [])
    asked = []

    def rerun(episodes):
        asked.append(episodes)
        return [np.full((5, 12, 16, 3), 10 * e, np.uint8) for e in episodes], np.array([False, True])

    env = types.SimpleNamespace(name="robomimic/lift")  # no mj_model: nothing to render in this process
    res = {"success": np.array([True, False, False, False]), "length": np.array([3, 5, 5, 5])}
    with pytest.raises(ValueError, match="record_qpos=True"):
        diagnose.contact_sheets(env, res, tmp_path)
    out = diagnose.contact_sheets(env, res, tmp_path, max_episodes=2, episode_frames=rerun)
    assert asked == [[1, 2]] and out["episodes"] == [1, 2] and out["rerun_success"] == [False, True]
    assert [pathlib.Path(p).name for p in out["sheets"]] == ["episode_1_failure.png", "episode_2_failure.png"]
    import imageio.v2 as imageio

    assert imageio.imread(out["sheets"][1]).max() == 255 and 20 in imageio.imread(out["sheets"][1])


def test_a_failed_render_in_this_process_does_not_block_the_workers_rendering(tmp_path, monkeypatch):
    """Regression (CI, stop 36): an in-process render failure of an earlier test in the same pytest
    worker made RoboMimic's contact sheets, which the env workers render in their own processes, report
    'not retried' without asking them. The memory guards this process's contexts only."""
    import types

    monkeypatch.setattr(diagnose, "_RENDER_FAILURE", ["NoGLBackend: an earlier in-process failure"])
    env = types.SimpleNamespace(name="robomimic/lift")
    res = {"success": np.array([False, True]), "length": np.array([5, 5])}
    frames = lambda eps: ([np.zeros((2, 12, 16, 3), np.uint8) for _ in eps], np.array([False]))  # noqa: E731
    out = diagnose.contact_sheets(env, res, tmp_path, max_episodes=1, episode_frames=frames)
    assert "error" not in out and len(out["sheets"]) == 1 and out["rerun_success"] == [False]

    def worker_failure(eps):
        raise RuntimeError("a worker has no GL")

    out = diagnose.contact_sheets(env, res, tmp_path, max_episodes=1, episode_frames=worker_failure)
    assert out["error"] == "RuntimeError: a worker has no GL"
    assert diagnose._RENDER_FAILURE == ["NoGLBackend: an earlier in-process failure"]  # not this process's


def test_skipped_sections_name_their_reason():
    report = {"evaluation": {"episodes": 2}, "expert_parity": {"skipped": "an MJX harness comparison"},
              "failure_phases": {"classified": False, "note": "defined for cup_place only"},
              "placement_margin": {"classified": True}, "task": "robomimic/lift"}
    assert diagnose.skipped_sections(report) == {"expert_parity": "an MJX harness comparison",
                                                 "failure_phases": "defined for cup_place only"}


def test_contact_sheets_render_with_egl(tmp_path):
    """A real render in a fresh process: MUJOCO_GL must be set before mujoco is first imported."""
    script = (
        "import json, sys, numpy as np\n"
        "sys.path.insert(0, sys.argv[2])\n"
        "import envs\n"
        "from secd_jax import diagnose\n"
        "s = np.load(sys.argv[1] + '/states.npy')\n"
        "out = diagnose.contact_sheets(envs.make('cup_place'), {'states': s, 'length': np.array([2]),"
        " 'success': np.array([False])}, sys.argv[1], max_episodes=1)\n"
        "print(json.dumps(out))\n"
    )
    np.save(tmp_path / "states.npy", _trajectories()[0][:1, :2])  # handed over as a file: no test module is imported
    env = dict(os.environ, MUJOCO_GL="egl", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script, str(tmp_path), str(ROOT)], capture_output=True, text=True,
                          env=env, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if "error" in out:
        pytest.skip(f"no EGL on this machine: {out['error']}")
    import imageio.v2 as imageio

    assert len(out["sheets"]) == 1
    img = imageio.imread(out["sheets"][0])
    assert img.ndim == 3 and img.shape[2] == 3 and img.std() > 0


# ------------------------------------------------------------------------------ state restoration
@pytest.mark.mjx
@pytest.mark.parametrize("name", ["cup_place", "conveyor_cup"])
def test_restore_reset_state_rebuilds_the_reset_state_from_its_row(name):
    """The info a reset sets (set-point, ctrl, grip, goal, active cups) follows from its state row."""
    env = envs.make(name)
    reset = jax.jit(env.reset)
    template = reset(jax.random.PRNGKey(123))
    pairs = set()
    for i in range(12):
        s = reset(jax.random.PRNGKey(i))
        row = np.concatenate([s.data.qpos, s.data.qvel, np.asarray(env.mocap_pos(s)).reshape(-1)])
        assert diagnose.reset_convention_error(env, row) < diagnose.RESET_TOL
        r = diagnose.restore_reset_state(env, template, row)
        np.testing.assert_array_equal(r.obs, s.obs)
        for k in ("ctrl", "setpoint", "grip", "goal", "step", "success"):
            np.testing.assert_array_equal(r.info[k], s.info[k], err_msg=k)
        for k in ("qpos", "qvel", "ctrl", "mocap_pos"):
            np.testing.assert_array_equal(getattr(r.data, k), getattr(s.data, k), err_msg=k)
        if "active" in s.info:
            np.testing.assert_array_equal(r.info["active"], s.info["active"])
            assert bool(r.info["is_pair"]) == bool(s.info["is_pair"])
            pairs.add(bool(s.info["is_pair"]))
    if name == "conveyor_cup":
        assert pairs == {True, False}  # both kinds of episode were checked


# --------------------------------------------------------------------------------- demo fixture
@pytest.fixture(scope="module")
def cup_demos(tiny_cup_place_demos):
    """(env, path, episodes) of conftest's 4 Cup Place demonstrations (batch 4, seed 0)."""
    return envs.make("cup_place"), tiny_cup_place_demos, read_robomimic_hdf5(str(tiny_cup_place_demos))["demos"]


def _tiny_cfg(demos_path=None):
    return config_lib.ExperimentConfig(
        task=config_lib.TaskConfig(name="cup_place", num_demos=4, demos=None if demos_path is None else str(demos_path)),
        policy=TINY,
        train=train.TrainConfig(steps=200, batch_size=16, steps_per_iter=100, lr=3e-3, warmup=10),
        eval=EvalConfig(num_episodes=2))


@pytest.mark.mjx
@pytest.mark.slow
def test_replay_reproduces_demos_and_catches_scaled_actions(cup_demos, tmp_path):
    """Demos 0-2 replayed open loop from their first state reproduce the recording; demo 3 with its dpos
    halved must visibly diverge."""
    # Measured on the 2-core dev machine (these 4 demos, seed 0, batch 4): demos 0 and 1 replay to
    # 1.6e-6 in every field; demos 2 and 3 diverge after the grasp (steps 23 and 31) through float32
    # round-off of a different compiled program amplified by contact: up to 1.0e-4 m in positions
    # (fingers), 6.8e-5 m in cup_pos and 1.85e-2 m/s in cup_vel, and both still succeed. Replaying
    # demo 2 alone (batch 1) gives 1.9e-2 m/s from step 28: batch-size round-off, not a restoration error.
    env, path, eps = cup_demos
    bad = [dict(e) for e in eps]
    bad[3]["actions"] = np.asarray(eps[3]["actions"]).copy()
    bad[3]["actions"][:, :3] *= 0.5
    f = read_robomimic_hdf5(str(path))
    bad_path = tmp_path / "scaled.hdf5"
    demos.write_demos(str(bad_path), bad, f["env_args"])
    out = diagnose.replay_demos(env, bad_path, episodes=4)
    json.dumps(out)
    assert out["episodes"] == 4 and out["recorded_successes"] == 4
    assert "not a reset state" not in out["limitation"]
    for p in out["per_episode"][:3]:
        assert p["replay_success"], p
        assert p["first_state_reset_error"] < diagnose.RESET_TOL
        positions = max(v for k, v in p["per_field_max_abs"].items() if not k.endswith("_vel"))
        assert positions < 1e-3, p
        assert p["per_field_max_abs"]["goal_pos"] == 0.0
    scaled = out["per_episode"][3]
    assert scaled["per_field_max_abs"]["tcp_pos"] > 1e-2
    assert scaled["first_step_over_tol"] is not None and scaled["first_step_over_tol"] <= 3
    assert not out["exact_within_tol"]


@pytest.mark.mjx
def test_data_consistency_passes_on_the_file_and_catches_mismatches(cup_demos, tmp_path):
    env, path, eps = cup_demos
    store = data_lib.load_dataset(path, obs_keys=env.obs_keys)
    norms = experiment.fit_normalizers(_tiny_cfg(path), store)
    good = diagnose.data_consistency(env, path, env.obs_keys, normalizers=norms)
    json.dumps(good)
    assert good["ok"], good["mismatches"]
    assert good["orders"]["env"] == list(env.obs_keys) == good["orders"]["dataset"]
    assert max(good["field_max_abs_error"].values()) <= 1e-6 and good["dataset_max_abs_error"] == 0.0
    assert good["normalizers"]["obs"]["ok"] and good["normalizers"]["action"]["ok"]

    permuted = ("tcp_rot6d", "tcp_pos") + tuple(env.obs_keys[2:])
    bad = diagnose.data_consistency(env, path, env.obs_keys, dataset_obs_keys=permuted)
    assert not bad["ok"] and any("dataset columns" in m for m in bad["mismatches"])
    assert bad["orders"]["dataset"] == list(permuted)

    # a file whose recorded cup_pos does not match its states
    tampered = [dict(e, obs=dict(e["obs"])) for e in eps]
    tampered[1]["obs"]["cup_pos"] = np.asarray(eps[1]["obs"]["cup_pos"]) + 0.01
    t_path = tmp_path / "tampered.hdf5"
    demos.write_demos(str(t_path), tampered, demos.env_args(env))
    t = diagnose.data_consistency(env, t_path, env.obs_keys)
    assert not t["ok"] and t["field_max_abs_error"]["cup_pos"] == pytest.approx(0.01, abs=1e-6)
    assert t["field_max_abs_error"]["tcp_pos"] <= 1e-6

    # a normaliser with a zero scale (no inverse) and one of the wrong width
    broken = normalizer.NormParams(dict(norms["action"]))
    broken["scale"] = np.asarray(broken["scale"]).copy()
    broken["scale"][0] = 0.0
    narrow = normalizer.fit(store.state_obs()[:, :-1], "limits")
    n = diagnose.data_consistency(env, path, env.obs_keys, normalizers={"obs": narrow, "action": broken})
    assert not n["ok"] and not n["normalizers"]["action"]["ok"] and not n["normalizers"]["obs"]["ok"]
    assert any(f"obs normaliser is {store.state_obs().shape[1] - 1}-D" in m for m in n["mismatches"])

    # actions whose dpos disagrees with the recorded set-points (the action scale, from the file alone)
    if diagnose.SETPOINT_KEY in env.obs_keys:
        assert good["setpoint"]["update_rule_max_abs_error"] <= 1e-6
        assert good["setpoint"]["first_row_vs_tcp_max_abs"] < diagnose.RESET_TOL and not good["warnings"]
        scaled = [dict(e) for e in eps]
        scaled[2]["actions"] = np.asarray(eps[2]["actions"]).copy()
        scaled[2]["actions"][:, :3] *= 0.5
        s_path = tmp_path / "scaled.hdf5"
        demos.write_demos(str(s_path), scaled, demos.env_args(env))
        sc = diagnose.data_consistency(env, s_path, env.obs_keys)
        assert not sc["ok"] and any("action scale" in m for m in sc["mismatches"])

    # a file written before the env observed its set-point: reported, not raised
    if diagnose.SETPOINT_KEY in env.obs_keys:
        older = [dict(e, obs={k: v for k, v in e["obs"].items() if k != diagnose.SETPOINT_KEY}) for e in eps]
        o_path = tmp_path / "older.hdf5"
        demos.write_demos(str(o_path), older, demos.env_args(env))
        old = diagnose.data_consistency(env, o_path, env.obs_keys)
        assert not old["ok"] and old["orders"]["dataset"] is None
        assert any("records no obs/" in m for m in old["mismatches"])
        assert any("cannot be built" in m for m in old["mismatches"])
        assert old["field_max_abs_error"]["cup_pos"] <= 1e-6

    # demos recorded with another env setting
    other = envs.make("cup_place", success_radius=0.03)
    assert "success_radius" in diagnose.data_consistency(other, path, env.obs_keys)["env_config_differences"]


@pytest.mark.mjx
def test_open_loop_error_is_in_action_units(cup_demos, tmp_path):
    """Untrained SECD params (zero curve head) predict normalised 0, i.e. the midpoint of each action's
    range: the gripper closure (recorded 0 or 1) is then off by exactly 0.5 everywhere and the rot6d
    entries (recorded constant) by 0. Without unnormalising, the gripper error would not be 0.5."""
    env, path, _ = cup_demos
    cfg = _tiny_cfg(path)
    prep = experiment.prepare(cfg, tmp_path)
    store = experiment.load_store(cfg, prep.env, path, prep.obs_keys)  # the actions the policy learned
    tr, va = data_lib.split_store(store)
    params = prep.policy.init(jax.random.PRNGKey(0))
    out = diagnose.open_loop_error(prep, params, tr, va, num_windows=1000, key=jax.random.PRNGKey(1))
    json.dumps(out)
    for split in ("train", "val"):
        o = out[split]
        assert o["windows"] == o["windows_available"] > 0
        assert o["executed_plan_indices"] == [1, 9]
        for seg in ("executed", "chunk"):
            g = o[seg]
            assert g["gripper"]["mae"] == pytest.approx(0.5, abs=1e-6)
            assert g["gripper"]["rmse"] == pytest.approx(0.5, abs=1e-6)
            assert g["rot6d"]["rmse"] < 1e-6
            assert np.isfinite(g["dpos"]["rmse"]) and g["dpos"]["rmse"] > 0
            # the groups partition the 10 action dimensions
            ms = (3 * g["dpos"]["rmse"] ** 2 + 6 * g["rot6d"]["rmse"] ** 2 + g["gripper"]["rmse"] ** 2) / 10
            assert g["all"]["rmse"] == pytest.approx(np.sqrt(ms), rel=1e-6)
    few = diagnose.open_loop_error(prep, params, tr, None, num_windows=16, key=jax.random.PRNGKey(1))
    assert few["train"]["windows"] == 16 and few["val"] is None

    # a policy that always says "max of the range" is worse than the midpoint
    ones = dataclasses.replace(prep.policy, sample_fn=lambda p, o, k: jnp.ones((o.shape[0], 16, 10)))
    bad = diagnose.open_loop_error(dataclasses.replace(prep, policy=ones), params, tr, va, num_windows=1000,
                                   key=jax.random.PRNGKey(1))
    assert bad["train"]["executed"]["all"]["rmse"] > out["train"]["executed"]["all"]["rmse"]


@pytest.mark.mjx
@pytest.mark.slow
def test_open_loop_train_error_drops_with_training(cup_demos, tmp_path):
    """The open-loop error tracks learning: 200 steps of the quickstart's network cut the training error."""
    # The (8, 16) network of the other tests with K = 2 barely lowers this error in hundreds of steps,
    # hence the quickstart's larger network here.
    env, path, _ = cup_demos
    cfg = _tiny_cfg(path)
    cfg = dataclasses.replace(
        cfg, policy=dataclasses.replace(TINY, num_candidates=4, network=NetworkConfig(down_dims=(32, 64), embed_dim=32,
                                                                                      n_groups=8)),
        train=dataclasses.replace(cfg.train, steps=200, batch_size=32, warmup=100))
    prep = experiment.prepare(cfg, tmp_path)
    # the actions in the representation the policy learned (set-points by default): a raw load of the
    # file's increments compared them with set-point predictions and this test failed
    store = experiment.load_store(cfg, prep.env, path, prep.obs_keys)
    tr, va = data_lib.split_store(store)
    sampler = lambda d, k: data_lib.sample_batch(d, k, cfg.train.batch_size)  # noqa: E731
    state = train.fit(prep.policy, cfg.train, prep.dataset, sampler,
                      train.init_states(prep.policy, cfg.train, jax.random.PRNGKey(0)), progress=False)
    trained = jax.tree.map(lambda x: x[0], state.params)
    untrained = prep.policy.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    after = diagnose.open_loop_error(prep, trained, tr, va, num_windows=256, key=key)
    before = diagnose.open_loop_error(prep, untrained, tr, va, num_windows=256, key=key)
    assert after["train"]["executed"]["all"]["rmse"] < 0.5 * before["train"]["executed"]["all"]["rmse"]
    assert after["train"]["executed"]["gripper"]["rmse"] < before["train"]["executed"]["gripper"]["rmse"]


# ---------------------------------------------------------------------------------- expert parity
@pytest.mark.mjx
@pytest.mark.slow
def test_expert_parity_of_cup_place(cup_demos):
    env, _, _ = cup_demos
    out = diagnose.expert_parity(env, num_episodes=4, seed=0, batch=4)
    json.dumps(out)
    ev, gen = out["evaluator"], out["generator"]
    assert ev["episodes"] == 4 and ev["success_rate"] >= 0.75
    assert gen["successes"] >= 4 and gen["attempts"] >= 4 and gen["success_rate"] >= 0.75
    assert ev["success_ci95"] == pytest.approx(list(wilson_interval(ev["successes"], 4)))
    assert gen["success_ci95"] == pytest.approx(list(wilson_interval(gen["successes"], gen["attempts"])))
    assert out["agree"]
    assert ev["mean_length_success"] < env.config.episode_length


# ----------------------------------------------------------------------------------------- main
def test_main_refuses_a_missing_checkpoint(tmp_path):
    with pytest.raises(SystemExit, match="no checkpoint at"):
        diagnose.main(["--checkpoint", str(tmp_path / "best.npz")])


@pytest.mark.mjx
@pytest.mark.slow
@pytest.mark.usefixtures("unoptimized_xla")  # plumbing: compile-bound, numbers compared among themselves
def test_main_end_to_end_on_a_hand_made_checkpoint(cup_demos, tmp_path, capsys):
    env, path, _ = cup_demos
    run = tmp_path / "run"
    cfg = _tiny_cfg(None)
    prep = experiment.prepare(_tiny_cfg(path), run)
    state = train.init_states(prep.policy, cfg.train, jax.random.PRNGKey(0))
    ckpt = checkpoint.save(run, 0, {"state": state, "normalizers": prep.normalizers},
                           config=config_lib.to_dict(cfg), is_best=True)
    (run / "metrics.jsonl").write_text(json.dumps(_eval_row(0, [0.0], n=2)) + "\n")
    common = ["--episodes", "2", "--expert-episodes", "4", "--replay-episodes", "2", "--windows", "16",
              "--sheets", "1"]

    # no demonstrations file anywhere: the data diagnostics say so
    assert diagnose.main(["--checkpoint", str(run / "best.npz"), "--out", str(tmp_path / "a"), *common]) == 0
    report = json.loads((tmp_path / "a" / "diagnose.json").read_text())
    assert report["data"]["demos"] is None and "no demonstrations file" in report["data"]["note"]
    assert "open_loop_error" not in report and "replay_demos" not in report
    assert report["evaluation"]["episodes"] == 2
    assert sum(report["failure_phases"]["counts"].values()) == 2
    assert report["expert_parity"]["evaluator"]["episodes"] == 4
    assert report["expert_agreement"]["episodes"] == 2
    assert sum(p["all"]["steps"] for p in report["expert_agreement"]["phases"].values() if p["all"]) > 0
    assert report["learning_curves"]["png"]
    printed = capsys.readouterr().out
    assert "no demonstrations file available" in printed and "expert parity" in printed
    assert "policy - expert set-point" in printed

    # with --demos: every diagnostic runs; the default output folder is next to the checkpoint
    assert diagnose.main(["--checkpoint", str(ckpt), "--demos", str(path), *common]) == 0
    report = json.loads((run / "diagnose" / "diagnose.json").read_text())
    assert report["data"]["demos"] == str(path) and report["data_consistency"]["ok"]
    assert report["replay_demos"]["replay_successes"] == 2
    assert report["open_loop_error"]["train"]["windows"] == 16
    assert 0 <= report["placement_margin"]["at_end"]["max"] < env.config.success_radius  # the demos all succeed
    assert 0 <= report["demo_multimodality"]["split_fraction"] <= 1
    assert report["alignment_targets"]["run"]["num_knots"] == 16 and 0 <= report["alignment_targets"]["jump_fraction"] <= 1
    assert "positive_neighbours" not in report  # a paired-positive policy
    printed = capsys.readouterr().out
    assert "demo placements:" in printed and "demo multimodality:" in printed and "alignment targets:" in printed
    with pytest.raises(SystemExit, match="seed-index"):
        diagnose.main(["--checkpoint", str(ckpt), "--seed-index", "3"])

    # a neighbour-positive policy also gets the quality of its positives, at its own P and batch size
    cfg2 = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, positives="neighbors", num_positives=2))
    run2 = tmp_path / "run2"
    experiment.prepare(dataclasses.replace(cfg2, task=dataclasses.replace(cfg2.task, demos=str(path))), run2)
    ckpt2 = checkpoint.save(run2, 0, {"state": state, "normalizers": prep.normalizers},
                            config=config_lib.to_dict(cfg2), is_best=True)
    (run2 / "metrics.jsonl").write_text(json.dumps(_eval_row(0, [0.0], n=2)) + "\n")
    assert diagnose.main(["--checkpoint", str(ckpt2), "--demos", str(path), *common]) == 0
    pn = json.loads((run2 / "diagnose" / "diagnose.json").read_text())["positive_neighbours"]
    assert pn["num_positives"] == 2 and pn["batch_size"] == 16 and pn["space"] == "obs" and pn["trained_with"] == "batch"
    assert all(np.isfinite(pn[src]["chunk_rms_difference_median"]) for src in ("batch", "dataset", "random"))
    assert "neighbour positives (P = 2, trained from the batch)" in capsys.readouterr().out


def test_env_config_fields_a_demo_file_predates_count_only_when_not_default():
    """A demo file written before a config field existed (`impl`, `naconmax`, ... came with the Warp
    backend) was made with the field's default: before, diagnose reported every such field as a config
    mismatch."""
    import types

    from envs.cup_place import CupPlaceConfig

    cfg = CupPlaceConfig()
    old_file = {k: v for k, v in json.loads(json.dumps(dataclasses.asdict(cfg))).items()
                if k not in ("impl", "naconmax", "njmax")}
    env = types.SimpleNamespace(config=cfg)
    assert diagnose._env_meta(env, {"env_kwargs": old_file}) == []
    warp_env = types.SimpleNamespace(config=dataclasses.replace(cfg, impl="warp"))
    assert diagnose._env_meta(warp_env, {"env_kwargs": old_file}) == ["impl"]
    assert diagnose._env_meta(env, {"env_kwargs": {**old_file, "episode_length": 7}}) == ["episode_length"]


def test_set_down_splits_the_cup_error_into_the_tcp_error_and_the_grasp_offset():
    """Hand-built set-downs: the cup held d_i off the TCP along x, the TCP put down either at the goal
    (ignoring the offset: the cup lands d_i off, slope 0) or at goal - d_i (compensating: the cup lands
    on the goal, slope -1). The decomposition that found the full Cup Place's set-down bias."""
    env = envs.make("cup_place")
    offsets = [-0.015, -0.008, 0.0, 0.006, 0.012, 0.021]
    for compensate, slope in ((False, 0.0), (True, -1.0)):
        rows, lengths = [], []
        for d in offsets:
            shift = np.array([d, 0.0])
            tcp_xy = GOAL - shift if compensate else GOAL
            start = np.array([-0.08, 0.0, REST])
            hi = np.array([*(tcp_xy + shift), REST + 0.07])
            lo = np.array([*(tcp_xy + shift), REST])
            ep = [_row(start, CLOSED, start), _row(np.array([*tcp_xy, REST + 0.07]), CLOSED, hi),
                  _row(np.array([*tcp_xy, REST]), CLOSED, lo), _row(np.array([*tcp_xy, REST]), OPEN, lo),
                  _row(np.array([*tcp_xy, REST + 0.1]), OPEN, lo)]
            rows.append(np.stack(ep)); lengths.append(5)
        success = np.array([compensate or abs(d) < 0.02 for d in offsets])
        out = diagnose.failure_phases(env, {"states": np.stack(rows), "length": np.array(lengths), "success": success})
        sd = out["set_down"]
        json.dumps(out)
        assert sd["set_downs"] == len(offsets)
        assert sd["compensation"][0] == pytest.approx(slope, abs=1e-4) and sd["compensation"][1] is None
        assert sd["grasp_offset"]["median"] == pytest.approx(np.median(np.abs(offsets)), abs=1e-6)
        if compensate:
            assert sd["cup_distance"]["median"] == pytest.approx(0.0, abs=1e-6)
            assert sd["tcp_distance"]["median"] == pytest.approx(np.median(np.abs(offsets)), abs=1e-6)
            assert sd["beyond_radius"] == 0
        else:
            assert sd["tcp_distance"]["median"] == pytest.approx(0.0, abs=1e-6)
            assert sd["beyond_radius"] == 1  # the 2.1 cm one
        ep0 = out["per_episode"][0]
        np.testing.assert_allclose(ep0["grasp_offset"], [offsets[0], 0.0], atol=1e-6)


def test_expert_agreement_sorts_steps_into_phases_and_measures_the_set_point_disagreement():
    """Hand-built steps: two approach steps (policy 1 cm off in +x, then the expert's action), a grasp
    step (the expert closes, the policy does not), two carry steps (policy 2 cm off in -y) and a release;
    the row after the episode's length must be ignored. The phase of step t is read from row t - 1."""
    env = envs.make("cup_place")
    scale = env.config.action_scale
    cup = np.array([-0.08, 0.0, REST])
    free, held = _row(cup + [0, 0, 0.1], OPEN, cup), _row(cup, CLOSED, cup)
    states = np.stack([free, free, held, held, held, held, held])[None]  # the state after each step
    lab = np.zeros((1, 7, 10))
    lab[0, 2:5, 9] = 1.0  # the expert closes from step 2 (grasp, then carry at steps 3 and 4), opens at 5
    act = lab.copy()
    act[0, 0, 0] += 0.01 / scale  # approach: +1 cm in x
    act[0, 2, 9] = 0.0  # grasp: the policy keeps the fingers open
    act[0, 3:5, 1] -= 0.02 / scale  # carry: -2 cm in y
    act[0, 6, :3] += 1.0  # beyond the length: ignored
    res = {"actions": act, "labels": lab, "states": states, "length": np.array([6]), "success": np.array([False])}
    out = diagnose.expert_agreement(env, res)
    json.dumps(out)
    ph = out["phases"]
    assert [ph[k]["all"]["steps"] for k in ("approach", "grasp", "carry", "release")] == [2, 1, 2, 1]
    assert ph["approach"]["all"]["xy_bias_cm"] == pytest.approx([0.5, 0.0], abs=1e-6)
    assert ph["approach"]["all"]["xy_cm"]["median"] == pytest.approx(0.5, abs=1e-6)
    assert ph["grasp"]["all"]["gripper_disagreement"] == 1.0 and ph["carry"]["all"]["gripper_disagreement"] == 0.0
    assert ph["grasp"]["all"]["policy_opens_expert_closes"] == 1.0 and ph["grasp"]["all"]["policy_closes_expert_opens"] == 0.0
    assert ph["carry"]["all"]["xy_bias_cm"] == pytest.approx([0.0, -2.0], abs=1e-6)
    assert ph["carry"]["failed"] == ph["carry"]["all"]  # the one episode failed
    assert ph["release"]["all"]["xy_cm"]["p90"] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="label_fn"):
        diagnose.expert_agreement(env, {k: v for k, v in res.items() if k != "labels"})


@pytest.mark.slow
def test_expert_agreement_of_the_expert_itself_is_exact():
    """The noise-0 expert as the policy agrees with its own labels at every step of every phase; at noise 1
    it does not (its step noise and episode parameters move the set-point)."""
    from envs import experts
    from secd_jax import evaluate

    env = envs.make("cup_place")
    expert = experts.make_expert(env)
    cfg = EvalConfig(num_episodes=4)
    keys = evaluate.episode_keys(cfg)
    out = {}
    for noise in (0.0, 1.0):
        planner = evaluate.expert_planner(lambda state, key, n=noise: expert(state, key, n))
        res = jax.device_get(evaluate.make_rollout(env, planner, cfg, record_qpos=True,
                                                   label_fn=diagnose.expert_labeler(env))(None, keys))
        assert res["success"].all()
        out[noise] = diagnose.expert_agreement(env, res)["phases"]
    for name in diagnose.AGREEMENT_PHASES:
        assert out[0.0][name]["all"]["steps"] > 0, name
        assert out[0.0][name]["all"]["xy_cm"]["p90"] == 0.0 and out[0.0][name]["all"]["gripper_disagreement"] == 0.0
    assert out[1.0]["approach"]["all"]["xy_cm"]["median"] > 0.05
