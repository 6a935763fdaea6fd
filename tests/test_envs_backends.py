"""The physics backends (envs/physics.py, `impl` = 'jax' | 'warp' | 'auto'): input checks, the Warp
scenes (true cylinder floor contacts, the surfacevel belt), conformance with C MuJoCo on short rollouts
from a contact-light and a contact-heavy state, and the scripted experts under each backend.

Conformance: the env's own (float32) step and C MuJoCo (float64) on the same MjModel, from the same
qpos/qvel/ctrl, under the same actuator set-point ramps and (conveyor) the same xfrc_applied forces, for
N_STEPS control steps (N_STEPS * 10 physics steps); the max abs deviation of the positions (TCP,
fingers, cup centres: `position_indices`) must stay under the tolerance stated per case. Warp tests skip without warp-lang (conftest.requires_warp).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import BACKENDS, backend_env, requires_warp

import envs
from envs import assets, gripper, physics
from envs.experts import make_expert

DOWN = np.asarray(gripper.down_rot6d())
N_STEPS = 10  # control steps compared with C MuJoCo (0.5 s, 100 physics steps)
# qpos max abs deviation from C MuJoCo over N_STEPS (m, rad). Contact-light: the gripper moves in free
# space next to resting cups. Contact-heavy: a cup is held in the fingers (6 pad/palm pairs, soft
# contacts, float32 vs float64) while the hand moves.
TOL = {"light": 2e-3, "heavy": 5e-3}
EXPERT_EPISODES = 4  # warp expert batch (at least 3 of 4 must succeed; the JAX experts: 32 seeds, test_envs_experts.py)


def act(dpos=(0.0, 0.0, 0.0), grip=0.0):
    return jnp.asarray(np.concatenate([np.asarray(dpos, np.float32), DOWN, [grip]]), jnp.float32)


# ------------------------------------------------------------------------------------ input checks
def test_unknown_impl_and_bad_buffers_name_the_field():
    for name in envs.registered():
        with pytest.raises(ValueError, match="impl must be one of jax, warp, auto"):
            envs.make(name, impl="cuda")
        with pytest.raises(ValueError, match="naconmax"):
            envs.make(name, naconmax=0)
        with pytest.raises(ValueError, match="njmax"):
            envs.make(name, njmax=-3)


def test_surfacevel_belt_needs_warp_and_no_emulation():
    with pytest.raises(ValueError, match="belt_surfacevel=True needs impl='warp'"):
        envs.make("conveyor_cup", belt_surfacevel=True, belt_emulation=False)
    with pytest.raises(ValueError, match="belt_surfacevel=True needs belt_emulation=False"):
        envs.make("conveyor_cup", impl="warp", belt_surfacevel=True)
    with pytest.raises(ValueError, match="belt_emulation must be a bool"):
        envs.make("conveyor_cup", belt_emulation="yes")


@pytest.mark.parametrize("name", envs.registered())
def test_warp_without_warp_lang_says_what_to_install(monkeypatch, name):
    monkeypatch.setattr(physics, "warp_available", lambda: False)
    with pytest.raises(ImportError, match=r"pip install 'secd-jax\[warp\]'"):
        envs.make(name, impl="warp")


def test_auto_is_jax_on_a_cpu_and_warp_on_a_gpu(monkeypatch):
    assert jax.default_backend() == "cpu"
    assert physics.resolve_impl("auto") == "jax"
    assert envs.make("cup_place", impl="auto").impl == "jax"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(physics, "warp_available", lambda: True)
    assert physics.resolve_impl("auto") == "warp"
    monkeypatch.setattr(physics, "warp_available", lambda: False)
    with pytest.raises(ImportError, match="secd-jax"):
        physics.resolve_impl("auto")


@pytest.mark.parametrize("impl", BACKENDS)
def test_cli_override_builds_the_backend(impl):
    from secd_jax import config as C
    from secd_jax import experiment

    cfg = C.apply_overrides(C.preset("quickstart"), [f"task.env.impl={impl}", "task.env.naconmax=4096"])
    env = experiment.make_env(cfg)
    assert env.config.impl == impl == env.impl and env.config.naconmax == 4096
    assert env.mjx_model.impl.value == impl


@requires_warp
def test_warp_scenes_collide_true_cylinders_and_the_belt():
    """Under warp the floor touches the cup cylinder (not the base box) and the surfacevel belt is a
    collidable box; the JAX scenes are unchanged (their pair lists name the base box, no belt pair)."""

    def pairs(m):
        return {tuple(sorted((mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(m.pair_geom1[i])),
                              mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(m.pair_geom2[i])))))
                for i in range(m.npair)}

    jax_cp, warp_cp = envs.make("cup_place").mj_model, envs.make("cup_place", impl="warp").mj_model
    assert ("cup0_base", "floor") in pairs(jax_cp) and ("cup0", "floor") not in pairs(jax_cp)
    assert ("cup0", "floor") in pairs(warp_cp) and ("cup0_base", "floor") not in pairs(warp_cp)
    belt = backend_env("conveyor_cup", "warp")
    m = belt.mj_model
    assert {("belt", "cup0"), ("belt", "cup1"), ("cup0", "floor")} <= pairs(m)
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "belt")
    np.testing.assert_allclose(m.geom_surfacevel[g], [belt.config.belt_speed, 0, 0] + [0] * (m.geom_surfacevel.shape[1] - 3))
    assert ("belt", "cup0") not in pairs(envs.make("conveyor_cup").mj_model)


# ------------------------------------------------------------------------------- C MuJoCo reference
def _c_data(env, state):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.data.qpos)
    d.qvel[:] = np.asarray(state.data.qvel)
    d.ctrl[:] = np.asarray(state.data.ctrl)
    d.mocap_pos[:] = np.asarray(state.data.mocap_pos)
    return d


def _c_substep_forces(env, d):
    """The env's per-substep xfrc_applied (conveyor: emulated belt friction and cup-cup penalty)."""
    if hasattr(env, "_cup_forces"):
        f = env._cup_forces(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32))
        d.xfrc_applied[:] = np.asarray(f)


def position_indices(env) -> np.ndarray:
    """qpos entries that are positions in metres: TCP xyz, the two finger slides, each cup's centre."""
    n_cups = (env.mj_model.nq - gripper.N_ROBOT_Q) // 7
    cups = [gripper.N_ROBOT_Q + 7 * i + k for i in range(n_cups) for k in range(3)]
    return np.array([0, 1, 2, 6, 7] + cups)


def track_c_mujoco(env, state, actions):
    """Step the env and C MuJoCo side by side; returns (final state, max |position diff| per control
    step, the qpos index of the largest)."""
    step, n = envs.jit_step(env), env.config.n_substeps
    d, errs, idx = _c_data(env, state), [], position_indices(env)
    for a in actions:
        prev = np.asarray(state.info["ctrl"])
        state = step(state, a)
        target = np.asarray(state.info["ctrl"])
        for i in range(n):
            d.ctrl[:] = prev + (target - prev) * (i + 1) / n
            _c_substep_forces(env, d)
            mujoco.mj_step(env.mj_model, d)
        errs.append(np.abs(np.asarray(state.data.qpos) - d.qpos)[idx])
    errs = np.array(errs)
    return state, errs.max(1), int(idx[np.argmax(errs.max(0))])


def grasped_state(env, seed: int):
    """Run the noise-free expert until it holds the first cup 3 cm up (the contact-heavy start)."""
    step, expert = envs.jit_step(env), jax.jit(make_expert(env))
    s = envs.jit_reset(env)(jax.random.PRNGKey(seed))
    for t in range(120):
        s = step(s, expert(s, jax.random.PRNGKey(t), 0.0, 0.0))
        cup_z = float(s.data.qpos[gripper.N_ROBOT_Q + 2])
        if cup_z > assets.CUP_HALF_HEIGHT + 0.03 and float(s.info["grip"]) > 0.5:
            return s
    pytest.fail(f"{env.name}: the expert did not lift the cup within 120 steps")


@pytest.mark.mjx
@pytest.mark.slow
@pytest.mark.parametrize("impl", BACKENDS)
@pytest.mark.parametrize("name", envs.registered())
def test_backend_tracks_c_mujoco(name, impl):
    env = backend_env(name, impl)
    # contact-light: from reset, the hand moves down and about beside the resting (conveyor: riding) cups,
    # closing its empty fingers (the check test_envs_physics.py had for the JAX backend, on both)
    s0 = envs.jit_reset(env)(jax.random.PRNGKey(1))
    light = [act((0.5 * np.sin(0.4 * t), 0.5 * np.cos(0.3 * t), -0.5), grip=min(1.0, t / 10)) for t in range(N_STEPS)]
    _, err_light, _ = track_c_mujoco(env, s0, light)
    # contact-heavy: a cup held in the fingers while the hand lifts it clear and swings it (up first, so
    # the held cup does not strike the conveyor's other cup: an impact is chaotic in any two simulators)
    s1 = grasped_state(env, seed=3)
    heavy = [act((0.4 * np.cos(0.5 * t), 0.4 * np.sin(0.5 * t), 0.6), grip=1.0) for t in range(N_STEPS)]
    s_end, err_heavy, worst = track_c_mujoco(env, s1, heavy)
    print(f"{name}/{impl}: max |position - C| over {N_STEPS} control steps: light {err_light.max():.2e} "
          f"heavy {err_heavy.max():.2e} (qpos[{worst}]; pair {bool(s1.info.get('is_pair', False))})")
    assert float(s_end.data.qpos[gripper.N_ROBOT_Q + 2]) > assets.CUP_HALF_HEIGHT + 0.03, "cup no longer held"
    assert err_light.max() < TOL["light"], f"contact-light deviation {err_light.max():.2e} (per step {err_light})"
    assert err_heavy.max() < TOL["heavy"], f"contact-heavy deviation {err_heavy.max():.2e} (per step {err_heavy})"
    assert not bool(physics.buffers_overflowed(s_end.data))


@pytest.mark.mjx
@pytest.mark.slow
@requires_warp
def test_surfacevel_belt_carries_a_resting_cup_at_belt_speed():
    """Warp's surfacevel belt: a cup put at rest on it reaches belt speed within 0.3 s; moved off the
    belt onto the table it stops within 0.1 s (the emulated belt's test, test_envs_physics.py)."""
    env = backend_env("conveyor_cup", "warp")
    reset, step = envs.jit_reset(env), envs.jit_step(env)
    s = reset(jax.random.PRNGKey(0))
    q0 = gripper.N_ROBOT_Q
    s = s.replace(data=s.data.replace(qvel=s.data.qvel.at[q0:q0 + 3].set(0.0)))
    for _ in range(6):
        s = step(s, act())
    v = np.asarray(s.data.qvel[q0:q0 + 3])
    assert abs(v[0] - env.config.belt_speed) < 0.01 and abs(v[1]) < 0.01, f"cup velocity on the belt {v}"
    qpos = s.data.qpos.at[q0 + 1].set(-0.25).at[q0 + 2].set(assets.CUP_HALF_HEIGHT)
    s = s.replace(data=s.data.replace(qpos=qpos))
    for _ in range(2):
        s = step(s, act())
    assert np.linalg.norm(np.asarray(s.data.qvel[q0:q0 + 2])) < 0.01, "cup still moving off the belt"


# ------------------------------------------------------------------------------------------ experts
@pytest.mark.mjx
@pytest.mark.slow
@requires_warp
@pytest.mark.parametrize("name", envs.registered())
def test_expert_success_under_warp(name):
    env = backend_env(name, "warp")
    b, chunk = EXPERT_EPISODES, 40
    run = envs.rollout_fn(env, make_expert(env), chunk)
    root = jax.random.PRNGKey(2024)
    states = envs.batch_reset(env, jax.random.split(root, b))
    args = (jnp.ones(b), jnp.zeros(b))
    for c in range(-(-env.config.episode_length // chunk)):
        states, _ = run(states, jax.random.split(jax.random.fold_in(root, c + 1), b), *args)
        assert not bool(jnp.any(jax.vmap(physics.buffers_overflowed)(states.data)))
    success = np.asarray(states.info["success"])
    print(f"{name}/warp: expert success {success.sum()}/{b}")
    assert success.sum() >= b - 1, f"{name}/warp: expert success {success.sum()}/{b}"


@pytest.mark.mjx
@pytest.mark.slow
@requires_warp
def test_the_evaluator_runs_a_warp_env():
    """The closed-loop evaluator merges finished episodes' states with `envs.select_state`: under Warp a
    tree-wise where gave the batch-shared contact buffer a batch axis and the next step failed."""
    from secd_jax import evaluate

    env = backend_env("cup_place", "warp")
    expert = make_expert(env)
    cfg = evaluate.EvalConfig(num_episodes=2)
    rollout = evaluate.make_rollout(env, evaluate.expert_planner(lambda state, key: expert(state, key, 1.0)), cfg)
    res = jax.device_get(rollout(None, evaluate.episode_keys(cfg)))
    assert res["success"].sum() >= 1, res["success"]
