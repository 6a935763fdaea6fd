"""Demo generation -> RoboMimic-layout HDF5 -> read back; interrupted/truncated files are detected."""

from __future__ import annotations

import json
import os
import shutil

import h5py
import numpy as np
import pytest

import envs
from envs import demos
from secd_jax.data.episodes import IncompleteDemoFileError, read_robomimic_hdf5

_GENERATE = demos.generate  # the real one: stub_generation replaces the module attribute

pytestmark = [pytest.mark.mjx, pytest.mark.slow]


@pytest.fixture(scope="module")
def cup_place_demos(tmp_path_factory):
    env = envs.make("cup_place")
    # batch 32 / chunk 40: the same compiled rollout as the env and expert tests
    eps, stats = demos.generate(env, 3, batch=32, seed=7, chunk=40, max_batches=1, progress=False)
    path = tmp_path_factory.mktemp("demos") / "cup_place.hdf5"
    demos.write_demos(path, eps, demos.env_args(env))
    return env, eps, stats, path


def test_generate_and_round_trip(cup_place_demos):
    env, eps, stats, path = cup_place_demos
    assert len(eps) == 3 and stats["success_rate"] >= 0.9
    assert not [p for p in os.listdir(path.parent) if ".tmp-" in p]
    f = read_robomimic_hdf5(path)
    meta = f["env_args"]
    assert meta["env_name"] == "cup_place" and meta["obs_keys"] == list(env.obs_keys)
    assert meta["env_kwargs"]["episode_length"] == env.config.episode_length
    assert len(f["demos"]) == 3
    for ep, back in zip(eps, f["demos"]):
        assert set(back["obs"]) == set(env.obs_keys)
        for k in env.obs_keys:
            np.testing.assert_array_equal(back["obs"][k], ep["obs"][k])
        for k in ("actions", "states", "rewards", "dones"):
            np.testing.assert_array_equal(back[k], ep[k])
        T = len(back["actions"])
        assert back["actions"].shape == (T, 10)
        assert back["rewards"][-1] == 1.0 and back["dones"][-1] == 1 and back["dones"][:-1].sum() == 0
        # the flat policy vector is the concatenation of the stored fields in obs_keys order
        assert env.concat_obs(back["obs"]).shape == (T, env.observation_size)
    with h5py.File(path, "r") as h:
        assert bool(h["data"].attrs["complete"])
        assert int(h["data"].attrs["total"]) == sum(len(e["actions"]) for e in eps)
        assert int(h["data/demo_0"].attrs["num_samples"]) == len(eps[0]["actions"])
        json.loads(h["data"].attrs["env_args"])
    # chosen keys only
    sub = read_robomimic_hdf5(path, obs_keys=("tcp_pos", "goal_pos"))
    assert set(sub["demos"][0]["obs"]) == {"tcp_pos", "goal_pos"}


def test_truncated_and_incomplete_files_are_detected(cup_place_demos, tmp_path):
    _, eps, _, path = cup_place_demos
    cut = tmp_path / "cut.hdf5"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(IncompleteDemoFileError, match="truncated"):
        read_robomimic_hdf5(cut)
    # a writer killed before its last line: complete stays False
    unfinished = tmp_path / "unfinished.hdf5"
    shutil.copy(path, unfinished)
    with h5py.File(unfinished, "a") as h:
        h["data"].attrs["complete"] = False
    with pytest.raises(IncompleteDemoFileError, match="did not finish"):
        read_robomimic_hdf5(unfinished)
    # inconsistent sample counts
    bad = tmp_path / "bad.hdf5"
    shutil.copy(path, bad)
    with h5py.File(bad, "a") as h:
        h["data/demo_0"].attrs["num_samples"] = 1
    with pytest.raises(IncompleteDemoFileError, match="num_samples"):
        read_robomimic_hdf5(bad)
    # a write that fails midway leaves neither the target nor a temp file behind
    target = tmp_path / "never.hdf5"
    broken = [dict(eps[0]), {"obs": {}, "actions": None, "states": None, "rewards": None, "dones": None}]
    with pytest.raises(Exception):
        demos.write_demos(target, broken, {"env_name": "cup_place"})
    assert not target.exists() and not list(tmp_path.glob("never.hdf5.tmp-*"))


def test_cli_arguments_are_validated():
    with pytest.raises(ValueError, match="key=value"):
        demos._parse_overrides(["belt_speed"])
    assert demos._parse_overrides(["belt_speed=0.2", "n_cups=2"]) == {"belt_speed": 0.2, "n_cups": 2}
    with pytest.raises(SystemExit):
        demos.main(["--task", "nope", "--out", "x.hdf5"])


@pytest.mark.parametrize("post,want", [(0, [4, 10]), (3, [7, 10]), (50, [10, 10])])
def test_episodes_keep_post_success_steps_up_to_the_time_limit(post, want):
    """Trimmed `post` steps after the first success (4th step here), never past the rollout's end; a
    failure is dropped. Pure numpy: no physics."""
    class Stub:
        def split_obs(self, obs):
            return {"x": obs}

    B, T = 3, 10
    succ = np.zeros((B, T), bool)
    succ[0, 3:] = True  # success from step 3 on
    succ[1, 9] = True   # success at the last step
    traj = {"success": succ, "qpos": np.zeros((B, T, 2)), "qvel": np.zeros((B, T, 2)), "mocap_pos": np.zeros((B, T, 3)),
            "done": succ.copy(), "obs": np.arange(B * T, dtype=np.float32).reshape(B, T, 1),
            "action": np.zeros((B, T, 10)), "reward": succ.astype(np.float32)}
    eps = list(demos._episodes_from_batch(Stub(), traj, post_success_steps=post))
    assert [len(e["actions"]) for e in eps] == want
    assert all(e["dones"][-1] == 1 and e["dones"][:-1].sum() == 0 for e in eps)  # not 1 after the success


@pytest.fixture
def stub_generation(monkeypatch):
    """`secd demos` with generation, writing and env construction stubbed: a dict filling with what
    generate was called with (its keyword arguments) and the metadata written (under 'meta')."""
    seen = {}

    def fake_generate(env, episodes, **kw):
        seen.update(kw)
        return [], {"attempts": 0, "successes": 0, "success_rate": 0.0, "seconds": 0.0}

    monkeypatch.setattr(demos, "generate", fake_generate)
    monkeypatch.setattr(demos, "write_demos", lambda path, eps, meta: seen.update(meta=meta))
    monkeypatch.setattr(demos, "env_args", lambda env: {})
    monkeypatch.setattr(envs, "make", lambda name, **kw: object())
    return seen


@pytest.mark.parametrize("argv,want", [([], None), (["--post-success", "0"], 0), (["--post-success", "4"], 4)])
def test_demos_cli_keeps_the_same_post_success_steps_as_a_run(stub_generation, tmp_path, argv, want):
    """`secd demos` once wrote demos trimmed at the success while `secd train`'s generated ones kept 10
    steps after it: a file made by the CLI trained a different policy. Both read one default now, and
    the file's metadata records what was kept. No physics: generate is stubbed."""
    from secd_jax.config import TaskConfig

    seen = stub_generation
    demos.main(["--task", "cup_place", "--out", str(tmp_path / "d.hdf5"), "--no-progress", *argv])
    expected = TaskConfig().demo_post_success if want is None else want
    assert TaskConfig().demo_post_success == demos.POST_SUCCESS_STEPS == 10
    assert seen["post_success_steps"] == expected
    assert seen["meta"]["generator"]["post_success_steps"] == expected


@pytest.mark.parametrize("argv,want", [([], None), (["--noise", "1.0"], 1.0)])
def test_demos_cli_and_every_preset_use_the_measured_expert_noise(stub_generation, tmp_path, argv, want):
    """The paper-size presets generated their demos at the expert's full noise (1.0) after the quickstart
    had measured 0.3 better, and on the full Cup Place 1.0 gave 0.39 / 0.29 against 0.75 / 0.90
    (README, Task results). One default now: `secd demos`, `generate`, TaskConfig and every MJX preset.
    No physics: generate is stubbed."""
    import inspect

    from secd_jax import config

    seen = stub_generation
    demos.main(["--task", "cup_place", "--out", str(tmp_path / "d.hdf5"), "--no-progress", *argv])
    assert demos.DEMO_NOISE == 0.3
    assert inspect.signature(_GENERATE).parameters["noise"].default == demos.DEMO_NOISE
    for name in ("quickstart", "cup_place", "conveyor_cup"):
        assert config.preset(name).task.demo_noise == demos.DEMO_NOISE, name
    expected = demos.DEMO_NOISE if want is None else want
    assert seen["noise"] == expected
    assert seen["meta"]["generator"]["noise"] == expected


@pytest.fixture(scope="module")
def perturbed_demos(tmp_path_factory):
    env = envs.make("cup_place")
    eps, stats = demos.generate(env, 2, batch=32, seed=7, chunk=40, max_batches=2, progress=False, perturb=0.07)
    path = tmp_path_factory.mktemp("dart") / "cup_place_dart.hdf5"
    demos.write_demos(path, eps, demos.env_args(env))
    return env, eps, stats, path


def test_perturbed_demos_record_the_expert_label_and_what_was_executed(perturbed_demos):
    """DART data: the env steps with label + a perturbation of the TCP command only, held PERTURB_HOLD
    steps; the file keeps both, and an unperturbed file has no executed_actions."""
    env, eps, stats, path = perturbed_demos
    assert len(eps) == 2 and stats["success_rate"] > 0.5
    for ep in eps:
        label, executed = ep["actions"], ep["executed_actions"]
        assert executed.shape == label.shape
        np.testing.assert_array_equal(executed[:, 3:], label[:, 3:])  # rotation and gripper untouched
        diff = executed[:, :3] - label[:, :3]
        assert np.abs(diff).max() > 0.01
        free = (np.abs(executed[:, :3]) < 1.0).all(-1)  # no clipping: diff is the perturbation itself
        t = np.arange(len(label))
        for b in np.unique(t // demos.PERTURB_HOLD):
            rows = diff[(t // demos.PERTURB_HOLD == b) & free]
            if len(rows) > 1:
                np.testing.assert_allclose(rows, np.broadcast_to(rows[0], rows.shape), atol=1e-6)
        # consecutive blocks draw afresh
        assert not np.allclose(diff[0], diff[demos.PERTURB_HOLD])
    back = read_robomimic_hdf5(path, extras=("states", "rewards", "dones", "executed_actions"))
    for ep, b in zip(eps, back["demos"]):
        np.testing.assert_array_equal(b["executed_actions"], ep["executed_actions"])
        np.testing.assert_array_equal(b["actions"], ep["actions"])


def test_a_perturbed_file_replays_with_its_executed_actions(perturbed_demos, cup_place_demos, tmp_path):
    """The replay and set-point diagnostics step with what the env was stepped with. The same file with
    its executed_actions removed (labels only) replays differently: the check can tell."""
    from secd_jax import diagnose

    env, eps, _, path = perturbed_demos
    rep = diagnose.replay_demos(env, path, episodes=2)
    assert rep["replay_successes"] == rep["recorded_successes"] == 2
    cons = diagnose.data_consistency(env, path, env.obs_keys, episodes=2)
    assert cons["ok"], cons["mismatches"]
    assert cons["setpoint"]["update_rule_max_abs_error"] < 1e-6

    labels_only = tmp_path / "labels_only.hdf5"
    shutil.copy(path, labels_only)
    with h5py.File(labels_only, "a") as h:
        for name in h["data"]:
            del h[f"data/{name}/executed_actions"]
    cons_l = diagnose.data_consistency(env, labels_only, env.obs_keys, episodes=2)
    assert cons_l["setpoint"]["update_rule_max_abs_error"] > 1e-3
    rep_l = diagnose.replay_demos(env, labels_only, episodes=2)
    assert rep_l["max_abs_obs_error_without_velocities"] > 10 * rep["max_abs_obs_error_without_velocities"]
    # an unperturbed file records no executed_actions
    assert all(e["executed_actions"] is None for e in cup_place_demos[1])
    with h5py.File(cup_place_demos[3], "r") as h:
        assert "executed_actions" not in h["data/demo_0"]


def test_demos_cli_passes_perturb_and_records_it(stub_generation, tmp_path):
    """--perturb reaches generate and the file's generator metadata; robosuite tasks refuse it. No
    physics: generate is stubbed."""
    seen = stub_generation
    demos.main(["--task", "cup_place", "--out", str(tmp_path / "d.hdf5"), "--no-progress", "--perturb", "0.05"])
    assert seen["perturb"] == 0.05 and seen["meta"]["generator"]["perturb"] == 0.05
    with pytest.raises(ValueError, match="--perturb"):
        demos.main(["--task", "robomimic/lift", "--out", str(tmp_path / "r.hdf5"), "--perturb", "0.05"])


def test_demos_cli_no_states_drops_the_states_and_records_it(stub_generation, tmp_path, monkeypatch):
    """--no-states writes the episodes without their simulator states and says so in the generator
    metadata; by default the states are written. No physics: generate and the writer are stubbed."""
    seen = stub_generation
    ep = {"obs": {}, "actions": np.zeros((2, 10)), "states": np.zeros((2, 5)), "rewards": np.zeros(2), "dones": np.ones(2)}
    monkeypatch.setattr(demos, "generate", lambda env, n, **kw: ([ep], {"attempts": 1, "successes": 1}))
    monkeypatch.setattr(demos, "write_demos", lambda path, eps, meta: seen.update(meta=meta, eps=eps))
    demos.main(["--task", "cup_place", "--out", str(tmp_path / "a.hdf5"), "--no-progress", "--episodes", "1"])
    assert seen["meta"]["generator"]["states"] is True and seen["eps"][0]["states"] is ep["states"]
    demos.main(["--task", "cup_place", "--out", str(tmp_path / "b.hdf5"), "--no-progress", "--episodes", "1", "--no-states"])
    assert seen["meta"]["generator"]["states"] is False and seen["eps"][0]["states"] is None
    assert ep["states"] is not None  # the generated episodes themselves are left alone


def test_demos_cli_passes_grasp_offset_and_records_it(stub_generation, tmp_path):
    """--grasp-offset reaches generate and the file's generator metadata (0 by default); out-of-range
    values and robosuite tasks are refused. No physics: generate is stubbed."""
    seen = stub_generation
    demos.main(["--task", "cup_place", "--out", str(tmp_path / "a.hdf5"), "--no-progress"])
    assert seen["grasp_offset"] == 0.0 and seen["meta"]["generator"]["grasp_offset"] == 0.0
    demos.main(["--task", "cup_place", "--out", str(tmp_path / "d.hdf5"), "--no-progress", "--grasp-offset", "0.015"])
    assert seen["grasp_offset"] == 0.015 and seen["meta"]["generator"]["grasp_offset"] == 0.015
    assert seen["grasp_labels"] == "centred" == seen["meta"]["generator"]["grasp_labels"]
    demos.main(["--task", "cup_place", "--out", str(tmp_path / "e.hdf5"), "--no-progress", "--grasp-offset", "0.015",
                "--grasp-labels", "executed"])
    assert seen["grasp_labels"] == "executed"
    with pytest.raises(ValueError, match="--grasp-offset"):
        demos.main(["--task", "robomimic/lift", "--out", str(tmp_path / "r.hdf5"), "--grasp-offset", "0.01"])


def test_generate_and_task_config_refuse_a_grasp_offset_out_of_range():
    from secd_jax.config import TaskConfig

    with pytest.raises(ValueError, match="grasp_offset"):
        demos.generate(envs.make("cup_place"), 1, grasp_offset=0.05)
    with pytest.raises(ValueError, match="demo_grasp_offset"):
        TaskConfig(demo_grasp_offset=-0.01)
    with pytest.raises(ValueError, match="demo_grasp_labels"):
        TaskConfig(demo_grasp_labels="centre")
    assert TaskConfig().demo_grasp_offset == 0.0


def test_centred_grasp_labels_are_dart_for_the_grasp_and_agree_once_the_cup_is_held():
    """grasp_offset with grasp_labels='centred': the env is stepped by the off-axis expert, the file's
    labels are the on-axis expert's actions in the same states (its executed_actions keep what ran).
    They differ on the approach (towards the axis vs the offset point) and agree (to rounding) while the cup
    is carried, where both experts aim the cup; 'executed' keeps no executed_actions."""
    from envs import assets

    env = envs.make("cup_place")
    eps, stats = demos.generate(env, 4, batch=32, seed=7, chunk=40, max_batches=1, progress=False,
                                grasp_offset=0.015, grasp_labels="centred")
    assert stats["success_rate"] > 0.9
    sl = env.obs_slices()
    approach_diff = []
    for ep in eps:
        label, executed = ep["actions"], ep["executed_actions"]
        assert executed is not None and executed.shape == label.shape
        lifted = ep["obs"]["cup_pos"][:, 2] > assets.CUP_HALF_HEIGHT + 0.02
        np.testing.assert_allclose(executed[lifted], label[lifted], atol=1e-5)  # same program up to fusion rounding
        first = int(np.flatnonzero(lifted)[0])
        approach_diff.append(np.abs(executed[:first, :3] - label[:first, :3]).max())
    assert max(approach_diff) > 0.05, approach_diff
    eps_x, _ = demos.generate(env, 1, batch=32, seed=7, chunk=40, max_batches=1, progress=False,
                              grasp_offset=0.015, grasp_labels="executed")
    assert eps_x[0]["executed_actions"] is None
    with pytest.raises(ValueError, match="grasp_labels"):
        demos.generate(env, 1, grasp_offset=0.01, grasp_labels="centre")
