"""envs.robomimic: the robosuite mends, env_args -> env, bad input, the worker pool, scripted datasets,
and a tiny train -> closed-loop evaluation -> `secd eval` through the one trainer (slow tier).

Skipped when robosuite is not installed (pyproject.toml's robomimic extra and .ci/run say how)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import types

import h5py
import numpy as np
import pytest

pytest.importorskip("robosuite")

import mujoco  # noqa: E402

from envs import robomimic  # noqa: E402
from envs.robomimic import runner, suite  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# env_args exactly as the RoboMimic v0.1 PH low-dim files carry them (robosuite 1.2's part controller)
OLD_PH_ENV_ARGS = {
    "env_name": "Lift", "type": 1,
    "env_kwargs": {
        "has_renderer": False, "has_offscreen_renderer": False, "ignore_done": True, "use_object_obs": True,
        "use_camera_obs": False, "control_freq": 20, "robots": ["Panda"], "camera_depths": False,
        "camera_heights": 84, "camera_widths": 84, "reward_shaping": False,
        "controller_configs": {
            "type": "OSC_POSE", "input_max": 1, "input_min": -1, "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
            "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5], "kp": 150, "damping": 1,
            "impedance_mode": "fixed", "kp_limits": [0, 300], "damping_limits": [0, 10], "position_limits": None,
            "orientation_limits": None, "uncouple_pos_ori": True, "control_delta": True, "interpolation": None,
            "ramp_ratio": 0.2}}}
LIFT_OBS = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}

HINGE_AND_FREE = """<mujoco><worldbody>
  <body name="arm"><joint name="hinge" type="hinge"/><geom size="0.1" mass="1"/>
    <body name="tip" pos="0 0 0.3"><joint name="slide" type="slide"/><geom size="0.05" mass="0.5"/></body></body>
  <body name="box" pos="1 0 0"><freejoint name="free"/><geom type="box" size="0.1 0.1 0.1" mass="2"/></body>
</worldbody></mujoco>"""


def write_old_layout(path, env_args=OLD_PH_ENV_ARGS, obs=LIFT_OBS, steps=5):
    """A RoboMimic-layout file with one demo: data/demo_0/{obs/<key>, actions, rewards, dones, states}."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if env_args is not None:
            data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["total"] = steps
        d = data.create_group("demo_0")
        d.attrs["num_samples"] = steps
        for k, n in obs.items():
            d.create_dataset(f"obs/{k}", data=np.zeros((steps, n)))
        d.create_dataset("actions", data=np.zeros((steps, 7)))
        d.create_dataset("states", data=np.zeros((steps, 32)))
        d.create_dataset("rewards", data=np.zeros(steps))
        d.create_dataset("dones", data=np.zeros(steps))
    return str(path)


def lift_task(path):
    from secd_jax import config

    cfg = config.apply_overrides(config.preset("robomimic_lift"), [f"task.demos={path}"])
    return robomimic.resolve_task(cfg.task)


# ------------------------------------------------------------------------------------------ mends
def test_core_package_never_imports_robosuite():
    code = ("import sys; from secd_jax import config, experiment, evaluate, cli; import envs, envs.robomimic; "
            "config.preset('robomimic_square'); print('robosuite' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_joint_address_mend():
    suite.import_robosuite()
    from robosuite.utils import binding_utils

    model = binding_utils.MjModel(mujoco.MjModel.from_xml_string(HINGE_AND_FREE))
    with pytest.raises(AssertionError):  # robosuite 1.5.2 as released, under MuJoCo 3.17
        suite._ORIGINAL["get_joint_qpos_addr"](model, "hinge")
    with pytest.raises(AssertionError):
        suite._ORIGINAL["get_joint_qvel_addr"](model, "slide")
    assert model.get_joint_qpos_addr("hinge") == 0 and model.get_joint_qpos_addr("slide") == 1
    assert model.get_joint_qpos_addr("free") == (2, 9)
    assert model.get_joint_qvel_addr("slide") == 1 and model.get_joint_qvel_addr("free") == (2, 8)


def test_controller_mass_matrix_mend():
    suite.import_robosuite()
    from robosuite.controllers.parts import controller
    from robosuite.utils import binding_utils

    sim = binding_utils.MjSim(mujoco.MjModel.from_xml_string(HINGE_AND_FREE))
    sim.data.qpos[0] = 0.7
    sim.forward()
    part = types.SimpleNamespace(new_update=True, lite_physics=True, ref_name=None, sim=sim,
                                 qpos_index=[0, 1], qvel_index=[0, 1])
    with pytest.raises((AttributeError, TypeError)):  # d.qM is gone, mj_fullM's arguments moved
        suite._ORIGINAL["Controller.update"](part)
    assert controller.Controller.update is suite._controller_update
    controller.Controller.update(part)
    full = np.zeros((sim.model.nv, sim.model.nv))
    mujoco.mj_fullM(sim.model._model, sim.data._data, full)
    np.testing.assert_allclose(part.mass_matrix, full[:2, :2])
    assert part.mass_matrix[0, 0] > 0 and part.new_update is False


# ----------------------------------------------------------------------------- controller configs
def test_old_part_controller_maps_onto_a_basic_composite():
    new = suite.composite_controller_config(OLD_PH_ENV_ARGS["env_kwargs"]["controller_configs"])
    assert new["type"] == "BASIC" and list(new["body_parts"]) == ["right"]
    arm = new["body_parts"]["right"]
    assert arm["type"] == "OSC_POSE" and arm["kp"] == 150 and arm["gripper"] == {"type": "GRIP"}
    assert arm["damping_ratio"] == 1 and arm["damping_ratio_limits"] == [0, 10] and "damping" not in arm
    assert arm["input_type"] == "delta" and "control_delta" not in arm and arm["input_ref_frame"] == "world"
    absolute = suite.composite_controller_config(dict(OLD_PH_ENV_ARGS["env_kwargs"]["controller_configs"],
                                                      control_delta=False))
    assert absolute["body_parts"]["right"]["input_type"] == "absolute"
    composite = {"type": "BASIC", "body_parts": {"right": {"type": "OSC_POSE", "input_ref_frame": "base"}}}
    assert suite.composite_controller_config(composite) == composite


def test_old_layout_file_builds_robosuite_1_5_kwargs(tmp_path):
    task = lift_task(write_old_layout(tmp_path / "old.hdf5"))
    env = robomimic.make_env(task)
    assert env.obs_sizes == LIFT_OBS and env.action_size == 7 and env.config.episode_length == 400
    assert env.config.ctrl_dt == pytest.approx(0.05)
    name, kwargs = suite.env_constructor_kwargs(env.env_args)
    assert name == "Lift" and kwargs["robots"] == ["Panda"] and kwargs["hard_reset"] is True
    arm = kwargs["controller_configs"]["body_parts"]["right"]
    assert (arm["type"], arm["input_ref_frame"], arm["input_type"], arm["kp"]) == ("OSC_POSE", "world", "delta", 150)
    two = dict(OLD_PH_ENV_ARGS, env_name="TwoArmTransport",
               env_kwargs=dict(OLD_PH_ENV_ARGS["env_kwargs"], robots=["Panda", "Panda"], env_configuration="single-arm-opposed"))
    _, kw2 = suite.env_constructor_kwargs(two)
    assert len(kw2["controller_configs"]) == 2
    assert all(c["body_parts"]["right"]["input_ref_frame"] == "world" for c in kw2["controller_configs"])


# ------------------------------------------------------------------------------------- bad input
def test_dataset_without_env_args_is_refused(tmp_path):
    path = write_old_layout(tmp_path / "bare.hdf5", env_args=None)
    with pytest.raises(ValueError, match="has no env_args"):
        lift_task(path)


def test_unknown_env_name_is_refused(tmp_path):
    path = write_old_layout(tmp_path / "other.hdf5", env_args=dict(OLD_PH_ENV_ARGS, env_name="Liftt"))
    with pytest.raises(ValueError, match="env_name is 'Liftt' but robomimic/lift is robosuite's 'Lift'"):
        lift_task(path)
    with pytest.raises(ValueError, match="'Liftt' is not a robosuite 1.5.2 env"):
        suite.env_constructor_kwargs(dict(OLD_PH_ENV_ARGS, env_name="Liftt"))
    with pytest.raises(ValueError, match="unknown RoboMimic task 'robomimic/stack'"):
        robomimic.task_key("robomimic/stack")


def test_missing_observation_keys_are_refused(tmp_path):
    obs = {k: v for k, v in LIFT_OBS.items() if k != "robot0_eef_quat"}
    with pytest.raises(ValueError, match="has no key 'robot0_eef_quat'"):
        lift_task(write_old_layout(tmp_path / "short.hdf5", obs=obs))
    # the env side: a key the robosuite env does not observe
    raw = {"object-state": np.zeros(10), "robot0_eef_pos": np.zeros(3)}
    with pytest.raises(ValueError, match=r"does not observe \['robot0_eef_quat'\]; its low-dim observation keys: "
                                         r"\['object', 'robot0_eef_pos'\]"):
        suite.obs_sizes(raw, ("object", "robot0_eef_pos", "robot0_eef_quat"), "robosuite env 'Lift'")


def test_task_needs_demos_and_delta_actions(tmp_path):
    from secd_jax import config

    cfg = config.preset("robomimic_can")
    with pytest.raises(ValueError, match="needs a dataset: pass task.demos=PATH.hdf5"):
        robomimic.resolve_task(cfg.task)
    bad = config.apply_overrides(cfg, ["task.action_repr=setpoint", f"task.demos={tmp_path}/x.hdf5"])
    with pytest.raises(ValueError, match="action_repr must be 'delta'"):
        robomimic.resolve_task(bad.task)
    with pytest.raises(ValueError, match="task.env lacks"):
        robomimic.make_env(cfg.task)


def test_presets_follow_the_paper():
    from secd_jax import config, experiment

    for name, horizon in (("lift", 400), ("can", 400), ("square", 400), ("transport", 700)):
        cfg = config.preset(f"robomimic_{name}")
        assert cfg.task.name == f"robomimic/{name}" and cfg.task.action_repr == "delta"
        assert (cfg.policy.n_obs_steps, cfg.policy.horizon, cfg.eval.n_execute) == (2, 16, 8)
        assert (cfg.train.batch_size, cfg.train.lr, cfg.eval.num_episodes) == (100, 1e-4, 100)
        assert robomimic.TASKS[name][2] == horizon and cfg.run.videos == 0
    assert config.preset("robomimic_transport").task.obs_keys[-1] == "robot1_gripper_qpos"
    with pytest.raises(ValueError, match="RoboMimic tasks train on one device"):
        experiment.check_before_writing(config.apply_overrides(config.preset("robomimic_lift"), ["train.devices=2"]),
                                        __import__("pathlib").Path("/nonexistent"))


def test_a_run_may_ask_for_videos_of_a_robomimic_task(tmp_path):
    import dataclasses
    import pathlib

    from secd_jax import config, experiment

    cfg = config.apply_overrides(config.preset("robomimic_lift"), ["run.videos=2"])
    cfg = dataclasses.replace(cfg, task=lift_task(write_old_layout(tmp_path / "old.hdf5")))
    experiment.check_before_writing(cfg, pathlib.Path(tmp_path / "run"))  # refused before the workers rendered


def test_demos_refuse_mjx_only_options(tmp_path):
    from envs import demos

    out = str(tmp_path / "t.hdf5")
    with pytest.raises(ValueError, match="--noise, --set apply to the MJX tasks only"):
        demos.main(["--task", "robomimic/lift", "--episodes", "2", "--out", out, "--noise", "0", "--set", "a=1"])
    assert not os.path.exists(out)


def test_episode_seeds_are_the_keys_words():
    keys = np.array([[0, 1], [2, 3], [0, 1]], np.uint32)
    seeds = runner.episode_seeds(keys)
    assert seeds[0] == 1 and seeds[1] == (2 << 32 | 3) and seeds[0] == seeds[2]


class LinePool:
    """Pool.round's contract over a 1-D point (obs = [position]; an action adds its first entry; success
    at position >= 1), so the runner's scheduling is checked without robosuite: `slots` slots, every
    episode starting at 0.1 * (seed % 3). A command carrying a frame spec (width, height, camera) also
    gets frames [n, height, width, 3] filled with round(100 * position) (`asked` counts such commands)."""

    def __init__(self, slots):
        self.slots, self.logs, self.pos, self.asked = slots, {}, {}, 0

    def _frames(self, spec, positions):
        self.asked += 1
        w, h, _ = spec
        return np.stack([np.full((h, w, 3), round(100 * p), np.uint8) for p in positions])

    def round(self, commands):
        out = {}
        for slot, cmds in commands.items():
            res = []
            for c in cmds:
                if c[0] == "reset":
                    self.pos[slot] = 0.1 * (c[1] % 3)
                    r = (np.array([self.pos[slot]], np.float32), False)
                    res.append(r + ((self._frames(c[2], [self.pos[slot]]),) if len(c) > 2 else ()))
                else:
                    obs = []
                    for a in c[1]:
                        self.pos[slot] += float(a[0])
                        obs.append([self.pos[slot]])
                        if self.pos[slot] >= 1:
                            break
                    r = (np.array(obs, np.float32), self.pos[slot] >= 1, len(obs))
                    res.append(r + ((self._frames(c[2], [o[0] for o in obs]),) if len(c) > 2 else ()))
            out[slot] = res
        return out


def test_runner_schedules_episodes_over_slots_and_ends_them_on_success():
    calls = []

    def plan(hist, keys):  # [S, B, n_obs, 1] -> [S, B, H=6, 1]: seed s moves 0.125 * (s + 1) per step
        calls.append(hist.shape)
        speed = 0.125 * (np.arange(hist.shape[0]) + 1)
        return np.broadcast_to(speed[:, None, None, None], hist.shape[:2] + (6, 1)).copy()

    seeds = [0, 1, 2, 3, 4]  # start positions 0, 0.1, 0.2, 0, 0.1
    out = runner.run_episodes(LinePool(4), plan, 2, seeds, np.zeros((5, 20, 2), np.uint32), n_obs=2, delay=0,
                              n_exec=4, start=1, length=12, obs_dim=1)
    assert all(shape == (2, 2, 2, 1) for shape in calls)  # one call per chunk boundary, every slot of every seed
    # seed 0 (0.125 per step) reaches 1 from 0 in 8 steps, from 0.1 in 8, from 0.2 in 7; seed 1 always in 4
    np.testing.assert_array_equal(out["length"][0], [8, 8, 7, 8, 8])
    np.testing.assert_array_equal(out["length"][1], [4, 4, 4, 4, 4])
    assert out["success"].all()
    np.testing.assert_array_equal(out["policy_calls"], -(-out["length"] // 4))
    np.testing.assert_allclose(out["obs_min"][0, :, 0], [0, 0.1, 0.2, 0, 0.1], atol=1e-6)
    assert (out["obs_max"] >= 1 - 1e-6).all()
    short = runner.run_episodes(LinePool(2), plan, 1, [0, 1], np.zeros((2, 20, 2), np.uint32), n_obs=2, delay=0,
                                n_exec=4, start=1, length=6, obs_dim=1)
    np.testing.assert_array_equal(short["length"][0], [6, 6])  # the horizon ends an unsolved episode
    assert not short["success"].any()


def test_runner_records_one_frame_per_executed_step_only_when_asked():
    def plan(hist, keys):  # seed s moves 0.125 * (s + 1) per step
        speed = 0.125 * (np.arange(hist.shape[0]) + 1)
        return np.broadcast_to(speed[:, None, None, None], hist.shape[:2] + (6, 1)).copy()

    kw = dict(n_obs=2, delay=0, n_exec=4, start=1, length=12, obs_dim=1)
    plain_pool = LinePool(4)
    plain = runner.run_episodes(plain_pool, plan, 2, [0, 1, 2], np.zeros((3, 20, 2), np.uint32), **kw)
    assert "frames" not in plain and plain_pool.asked == 0  # no command asks for a frame: nothing is rendered
    pool = LinePool(4)
    shot = runner.run_episodes(pool, plan, 2, [0, 1, 2], np.zeros((3, 20, 2), np.uint32), frame=(5, 3, "cam"), **kw)
    for k in plain:
        np.testing.assert_array_equal(shot[k], plain[k])  # the episodes are the same with frames
    for s in range(2):
        for e, start in enumerate((0.0, 0.1, 0.2)):
            frames = shot["frames"][s][e]
            T = int(shot["length"][s, e])
            assert frames.shape == (T, 3, 5, 3) and frames.dtype == np.uint8
            # the frame after each executed step, in order (the reset frame is not one of them)
            expected = [round(100 * (start + 0.125 * (s + 1) * (t + 1))) for t in range(T)]
            np.testing.assert_array_equal(frames[:, 0, 0, 0], expected)


def test_shared_pool_serves_smaller_calls_from_the_live_pool(monkeypatch):
    made = []

    class CountingPool:
        def __init__(self, env_args, obs_keys, workers, per):
            self.workers, self.envs_per_worker, self.closed = workers, per, False
            made.append(self)

        def close(self):
            self.closed = True

    monkeypatch.setattr(runner, "Pool", CountingPool)
    monkeypatch.setattr(runner, "_POOLS", {})
    env = robomimic.RobomimicEnv("robomimic/lift", OLD_PH_ENV_ARGS, LIFT_OBS, 7, 400)
    big = runner.shared_pool(env, 2, min_slots=100)  # an evaluation: 4 envs per worker
    assert big.envs_per_worker == 4
    assert runner.shared_pool(env, 2, min_slots=2) is big  # a run's 2 videos: no second set of processes
    small = runner.shared_pool(env, 1, min_slots=1)  # another worker count is another pool
    assert small is not big and runner.shared_pool(env, 1, min_slots=8) is not small and small.closed
    assert len(made) == 3 and not big.closed


class FakeConn:
    """A worker's end of the pipe that answers each message with the next of `replies`."""

    def __init__(self, *replies):
        self.replies, self.sent = list(replies), []

    def send(self, msg):
        self.sent.append(msg)

    def recv(self):
        return self.replies.pop(0)


def test_pool_round_reads_every_workers_answer_before_raising():
    from envs import render

    def pool_of(*conns):
        pool = runner.Pool.__new__(runner.Pool)  # the parent's side only: no processes
        pool.workers, pool.envs_per_worker, pool.restarts, pool.logs = len(conns), 1, 0, {}
        pool._conns = list(conns)
        return pool

    bad, good = FakeConn(("error", "ValueError: bad command")), FakeConn(("ok", ["sizes"]), ("ok", ["obs"]))
    pool = pool_of(bad, good)
    with pytest.raises(RuntimeError, match="robomimic worker 0: ValueError: bad command"):
        pool.round({0: [("bogus",)], 1: [("sizes",)]})
    # worker 1's answer to that round was read: its next answer belongs to the next round
    assert pool.round({1: [("reset", 3)]}) == {1: ["obs"]}
    gl = pool_of(FakeConn(("gl_error", "no OpenGL context for MUJOCO_GL=osmesa: ...")), FakeConn(("ok", [None])))
    with pytest.raises(render.NoGLBackend, match="robomimic worker 0: no OpenGL context for MUJOCO_GL=osmesa"):
        gl.round({0: [("reset", 1, (8, 8, "agentview"))], 1: [("reset", 2, (8, 8, "agentview"))]})
    assert gl._conns[1].replies == []


# ---------------------------------------------------------------------------------- slow: robosuite
@pytest.fixture(scope="module")
def lift_demos(tmp_path_factory):
    """4 scripted Lift demonstrations over 2 workers (the `secd demos` path)."""
    from envs import demos

    path = tmp_path_factory.mktemp("robomimic") / "lift.hdf5"
    rc = demos.main(["--task", "robomimic/lift", "--episodes", "4", "--out", str(path), "--workers", "2",
                     "--no-progress"])
    assert rc == 0
    return str(path)


@pytest.mark.slow
def test_scripted_lift_dataset_replays_its_successes(lift_demos):
    from envs.robomimic import demos as rdemos
    from secd_jax.data import episodes

    f = episodes.read_robomimic_hdf5(lift_demos)
    gen = f["metadata"]["env_args"]["generator"]
    assert gen["success_rate"] >= 0.75 and len(f["demos"]) == 4
    assert set(LIFT_OBS) <= set(f["demos"][0]["obs"]) and f["demos"][0]["actions"].shape[1] == 7
    env = suite.make_env(suite.parse_env_args(f["metadata"]["env_args"]))
    models = rdemos.model_files(lift_demos, f["names"])
    keys = tuple(LIFT_OBS)
    for demo, model in zip(f["demos"], models):
        recorded = demo["rewards"] > 0
        replayed = rdemos.replay(env, model, demo["states"], demo["actions"])
        first = int(np.argmax(recorded))
        assert recorded.any() and replayed[first:].any()
        assert int(np.argmax(replayed)) == first  # the same first success step
        assert not replayed[:first].any()
        # the replay steps like the recording, not merely to the same outcome: restoring the first state
        # rebuilds the controllers there and restarts the observables' clocks (before: 2e-3 off at step 1)
        obs = rdemos.replay_observed(env, model, demo["states"], demo["actions"], keys)["obs"]
        rec = np.concatenate([demo["obs"][k] for k in keys], 1)
        np.testing.assert_allclose(obs[:20], rec[:20], atol=1e-4)


@pytest.mark.slow
def test_scripted_transport_hands_the_hammer_over_and_replays(tmp_path):
    """Both arms of TwoArmTransport are scripted: a generated demo succeeds (payload in the target bin,
    trash in the trash bin), has both arms' 14-dim actions and observations, and replays to the same
    first success step from its first state."""
    from envs import demos
    from envs.robomimic import demos as rdemos
    from secd_jax.data import episodes

    path = tmp_path / "transport.hdf5"
    assert demos.main(["--task", "robomimic/transport", "--episodes", "1", "--out", str(path), "--workers", "1",
                       "--no-progress"]) == 0
    f = episodes.read_robomimic_hdf5(str(path))
    demo = f["demos"][0]
    assert demo["actions"].shape[1] == 14 and demo["rewards"].any()
    assert {"robot0_eef_pos", "robot1_eef_pos", "robot1_gripper_qpos", "object"} <= set(demo["obs"])
    env_args = f["metadata"]["env_args"]
    assert env_args["env_name"] == "TwoArmTransport" and env_args["env_kwargs"]["env_configuration"] == "opposed"
    env = suite.make_env(suite.parse_env_args(env_args))
    replayed = rdemos.replay(env, rdemos.model_files(str(path), f["names"])[0], demo["states"], demo["actions"])
    first = int(np.argmax(demo["rewards"] > 0))
    assert int(np.argmax(replayed)) == first and replayed[first]


@pytest.mark.slow
def test_pool_survives_a_killed_worker():
    env = robomimic.RobomimicEnv("robomimic/lift", OLD_PH_ENV_ARGS, LIFT_OBS, 7, 400)
    pool = runner.Pool(env.env_args, env.obs_keys, workers=1, envs_per_worker=2)
    try:
        acts = [np.tile([[0.5, 0, 0, 0, 0, 0, -1]], (3, 1)), np.tile([[0, 0, -0.5, 0, 0, 0, 1]], (3, 1))]
        [(obs0, _)] = pool.round({0: [("reset", 7)]})[0]
        pool.logs[0] = (7, [])
        [(o1, _, n1)] = pool.round({0: [("step", acts[0])]})[0]
        pool.logs[0][1].append(acts[0])
        os.kill(pool.pid(0), signal.SIGKILL)
        [(o2, _, n2)] = pool.round({0: [("step", acts[1])]})[0]
        assert pool.restarts == 1 and n1 == n2 == 3
        # the same episode in this process, without a crash
        e = suite.make_env(env.env_args)
        ref0 = suite.flat_obs(suite.reset(e, 7), env.obs_keys)
        for a in np.concatenate(acts):
            raw, *_ = e.step(a)
        np.testing.assert_array_equal(obs0, ref0)
        np.testing.assert_allclose(o2[-1], suite.flat_obs(raw, env.obs_keys), atol=1e-6)
        # the old-layout controller drove the gripper in world +x, then down
        assert o1[-1][10] > obs0[10] + 0.01 and o2[-1][12] < o1[-1][12] - 0.01
    finally:
        pool.close()


@pytest.mark.slow
def test_tiny_lift_training_evaluates_in_closed_loop_and_secd_eval_agrees(lift_demos, tmp_path):
    from secd_jax import cli, config, experiment

    out = tmp_path / "run"
    cfg = config.apply_overrides(config.preset("robomimic_lift"), [
        f"task.demos={lift_demos}", f"run.out_dir={out}", "train.steps=20", "train.steps_per_iter=10",
        "train.batch_size=8", "train.warmup=2", "run.eval_every=2", "run.checkpoint_every=2", "run.progress=false",
        "run.tensorboard=false", "eval.num_episodes=3", "eval.episode_length=24", "eval.workers=2",
        "policy.network.down_dims=[16,32]", "policy.network.embed_dim=16", "policy.network.n_groups=4",
        "policy.num_candidates=4"])
    results = experiment.run(cfg)
    ev = results["final_eval"][0]
    assert ev["episodes"] == 3 and 0 <= ev["success_rate"] <= 1 and len(ev["success_ci95"]) == 2
    assert ev["policy_calls_mean"] == pytest.approx(ev["mean_length"] / 8, abs=1) and ev["mean_length"] <= 24
    assert "best" in results["per_seed"][0] and "final1_mean" in results["per_seed"][0]
    saved = json.loads((out / "config.json").read_text())
    assert dict(saved["task"]["env"])["horizon"] == 400  # the env description travels with the run
    summary = out / "eval.json"
    os.rename(lift_demos, lift_demos + ".moved")  # secd eval must not read the demonstrations
    try:
        assert cli.main(["eval", "--checkpoint", str(out / "best.npz"), "--json", str(summary)]) == 0
    finally:
        os.rename(lift_demos + ".moved", lift_demos)
    again = json.loads(summary.read_text())
    evals = experiment_history(out)
    assert again["episodes"] == 3 and again["step"] in evals
    assert again["successes"] == evals[again["step"]]["successes"]  # the run's own evaluation of that checkpoint
    assert again["mean_length"] == evals[again["step"]]["mean_length"]


def experiment_history(run_dir):
    """{step: seed 0's evaluation} of a run's metrics.jsonl."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["per_seed"][0] for r in rows if r.get("kind") == "eval"}


@pytest.fixture(scope="module")
def lift_checkpoint(lift_demos, tmp_path_factory):
    """A tiny untrained SECD policy's checkpoint on the scripted Lift demos (episodes of 10 steps, 1 worker)."""
    import jax

    from secd_jax import checkpoint, config, experiment, train

    run = tmp_path_factory.mktemp("lift_run")
    cfg = experiment.resolve_task(config.apply_overrides(config.preset("robomimic_lift"), [
        f"task.demos={lift_demos}", f"run.out_dir={run}", "eval.num_episodes=2", "eval.episode_length=10",
        "eval.workers=1", "policy.network.down_dims=[8,16]", "policy.network.embed_dim=8",
        "policy.network.n_groups=4", "policy.num_candidates=2", "run.progress=false", "run.tensorboard=false"]))
    prep = experiment.prepare(cfg, run)
    state = train.init_states(prep.policy, cfg.train, jax.random.PRNGKey(0))
    path = checkpoint.save(run, 0, {"state": state, "normalizers": prep.normalizers}, config=config.to_dict(cfg),
                           is_best=True)
    return cfg, path


@pytest.mark.slow
def test_robomimic_videos_are_rendered_in_the_workers(lift_checkpoint, gl_backend, tmp_path):
    import dataclasses

    import imageio.v3 as iio

    from secd_jax import checkpoint, config, evaluate, experiment, media

    if gl_backend != "egl":  # the workers render through EGL (envs.render.default_gl)
        pytest.skip("no headless EGL here: install libegl1 + libgl1-mesa-dri")
    cfg, path = lift_checkpoint
    cfg = config.apply_overrides(cfg, ["run.videos=2"])
    prep, params = experiment.trained_policy(cfg, checkpoint.load(path)[0])
    out = media.episode_media(cfg, prep.env, prep.planner, params, tmp_path)
    assert "video_error" not in out, out["video_error"]
    vcfg = dataclasses.replace(cfg.eval, num_episodes=2)
    keys = evaluate.episode_keys(vcfg)
    plain = evaluate.make_rollout(prep.env, prep.planner, vcfg)(params, keys)
    names = [f"episode_{i}_{'success' if plain['success'][i] else 'failure'}.mp4" for i in range(2)]
    assert [os.path.basename(v) for v in out["videos"]] == names  # the MJX runs' names, the same episodes
    for i, v in enumerate(out["videos"]):
        frames = iio.imread(v)  # one frame per executed control step, at the MJX videos' size
        assert frames.shape == (int(plain["length"][i]), 240, 320, 3) and frames.std() > 0
        assert iio.imread(v.replace(".mp4", ".png")).ndim == 3  # its contact sheet
    # rendering reads the simulation and never steps it: the episodes are the same with frames
    shot = evaluate.make_rollout(prep.env, prep.planner, vcfg, record_frames=(32, 24, "agentview"))(params, keys)
    for k in plain:
        np.testing.assert_array_equal(shot[k], plain[k])
    assert [f.shape for f in shot["frames"]] == [(int(n), 24, 32, 3) for n in plain["length"]]


@pytest.mark.slow
def test_secd_diagnose_on_a_robomimic_checkpoint(lift_checkpoint, gl_backend, tmp_path, capsys):
    import math

    from secd_jax import diagnose

    cfg, path = lift_checkpoint
    out = tmp_path / "diag"
    sheets = 1 if gl_backend == "egl" else 0  # contact sheets need a GL context in the workers
    assert diagnose.main(["--checkpoint", str(path), "--out", str(out), "--episodes", "2", "--replay-episodes", "2",
                          "--windows", "16", "--sheets", str(sheets)]) == 0
    report = json.loads((out / "diagnose.json").read_text())
    finite = lambda x: isinstance(x, (int, float)) and math.isfinite(x)  # noqa: E731
    ev = report["evaluation"]  # closed loop in the workers, with the observation range monitor
    assert ev["episodes"] == 2 and finite(ev["success_rate"]) and ev["mean_length"] <= 10
    assert finite(ev["obs_range"]["worst_max_abs"]) and set(ev["obs_range"]["max_abs"]) >= {"object[0]",
                                                                                              "robot0_gripper_qpos[1]"}
    ol = report["open_loop_error"]
    assert ol["train"]["windows"] == 16 and finite(ol["train"]["executed"]["all"]["rmse"])
    assert finite(ol["val"]["executed"]["all"]["rmse"])  # held-out windows of the run's own split
    dc = report["data_consistency"]  # robosuite's obs of each recorded state, in the policy's field order
    assert dc["ok"], dc["mismatches"]
    assert dc["orders"]["policy"] == dc["orders"]["dataset"] == list(LIFT_OBS)
    assert dc["normalizers"]["obs"]["ok"] and dc["normalizers"]["action"]["ok"]
    assert all(finite(v) and v < dc["state_obs_tol"] for v in dc["field_max_abs_error"].values())
    rp = report["replay_demos"]  # recorded actions from each demo's first state, in its own model
    assert rp["episodes"] == 2 and rp["replay_successes"] == rp["recorded_successes"] == 2
    assert all(p["first_step_over_tol"] is None or p["first_step_over_tol"] >= 20 for p in rp["per_episode"])
    cs = report.get("contact_sheets", {})  # the failing episode run again with the workers rendering
    if sheets:
        assert len(cs["sheets"]) == 1 and os.path.exists(cs["sheets"][0]) and len(cs["rerun_success"]) == 1
    assert "MJX" in report["expert_parity"]["skipped"]  # the MJX-only parts say why they did not run
    assert report["skipped"]["expert_parity"] == report["expert_parity"]["skipped"]
    assert "cup_place" in report["skipped"]["failure_phases"] and "cup_place" in report["skipped"]["placement_margin"]
    assert sum(report["failure_phases"]["counts"].values()) == 2
    assert "expert parity: skipped" in capsys.readouterr().out
