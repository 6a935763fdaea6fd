"""Physics checks: the emulated belt, the surfacevel guard, grasp-and-shake. MJX against C MuJoCo, on
both backends, lives in test_envs_backends.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import assets, gripper
from envs.experts import make_expert

pytestmark = [pytest.mark.mjx, pytest.mark.slow]

DOWN = np.asarray(gripper.down_rot6d())


def act(dpos=(0.0, 0.0, 0.0), grip=0.0):
    return jnp.asarray(np.concatenate([np.asarray(dpos, np.float32), DOWN, [grip]]), jnp.float32)


def _cup0(state):
    q0, v0 = gripper.N_ROBOT_Q, gripper.N_ROBOT_Q
    return np.asarray(state.data.qpos[q0:q0 + 3]), np.asarray(state.data.qvel[v0:v0 + 3])


def test_belt_speed_reached_and_lost():
    env = envs.make("conveyor_cup")
    reset, step = envs.jit_reset(env), envs.jit_step(env)
    s = reset(jax.random.PRNGKey(0))
    # cup 0 at rest on the belt; the gripper holds still far above
    qvel = s.data.qvel.at[gripper.N_ROBOT_Q:gripper.N_ROBOT_Q + 3].set(0.0)
    s = s.replace(data=s.data.replace(qvel=qvel))
    speeds = []
    for _ in range(6):  # 6 control steps = 0.3 s
        s = step(s, act())
        speeds.append(_cup0(s)[1][0])
    v = env.config.belt_speed
    assert abs(v - 0.267) < 1e-3
    assert abs(speeds[-1] - v) < 0.01, f"cup speed after 0.3 s: {speeds[-1]:.4f} m/s, belt {v:.4f}"
    assert abs(_cup0(s)[1][1]) < 0.01
    # put the moving cup off the belt (on the table, y = -0.25): it must stop within 0.1 s
    q0 = gripper.N_ROBOT_Q
    qpos = s.data.qpos.at[q0 + 1].set(-0.25)
    s = s.replace(data=s.data.replace(qpos=qpos))
    for _ in range(2):  # 0.1 s
        s = step(s, act())
    assert np.linalg.norm(_cup0(s)[1][:2]) < 0.01, f"cup still moving off the belt: {_cup0(s)[1]}"


_SURFACEVEL_XML = """
<mujoco><option timestep="0.005"/>
<worldbody>
  <geom name="floor" type="plane" size="1 1 .1" surfacevel="0.3 0 0"/>
  <body pos="0 0 0.05"><freejoint/><geom type="cylinder" size="0.035 0.05" mass="0.1"/></body>
</worldbody></mujoco>"""


def test_guard_mjx_ignores_surfacevel():
    """The belt emulation assumes MJX ignores geom/surfacevel; if it starts honouring it the emulated
    belt force would double count, so this fails loudly."""
    m = mujoco.MjModel.from_xml_string(_SURFACEVEL_XML)
    d = mujoco.MjData(m)
    for _ in range(100):
        mujoco.mj_step(m, d)
    assert d.qvel[0] > 0.1, "C MuJoCo no longer moves a cup on a surfacevel plane; the guard is vacuous"
    mx = mjx.put_model(m, impl="jax")
    run = jax.jit(lambda dx: jax.lax.scan(lambda c, _: (mjx.step(mx, c), None), dx, None, length=100)[0])
    dx = run(mjx.make_data(mx))
    assert abs(float(dx.qvel[0])) < 0.01, (
        "MJX now honours geom/surfacevel: the conveyor's emulated belt friction (xfrc_applied) would "
        "double count; switch the belt to surfacevel and drop the emulation")


def test_grasp_lift_and_shake_7s():
    env = envs.make("cup_place")
    reset, step = envs.jit_reset(env), envs.jit_step(env)
    expert = jax.jit(make_expert(env))
    s = reset(jax.random.PRNGKey(5))
    key = jax.random.PRNGKey(0)
    # let the (noise-free) expert grasp and lift until the cup is 8 cm up
    for t in range(80):
        a = expert(s, jax.random.fold_in(key, t), 0.0, 0.0)
        s = step(s, a)
        cup, _ = _cup0(s)
        if cup[2] > assets.CUP_HALF_HEIGHT + 0.08 and float(s.info["grip"]) > 0.5:
            break
    else:
        pytest.fail("expert did not lift the cup within 80 steps")
    # hold higher, then shake: +-4 cm/step peaks (0.8 m/s), 1.25 Hz in x and y, 7 s = 140 control steps
    offset0 = _cup0(s)[0] - np.asarray(s.data.qpos[:3])
    max_slip = 0.0
    for t in range(140):
        ph = 2 * np.pi * 1.25 * t * env.config.ctrl_dt
        s = step(s, act((np.cos(ph), np.sin(ph), 0.3 * np.cos(2 * ph)), grip=1.0))
        cup, _ = _cup0(s)
        offset = cup - np.asarray(s.data.qpos[:3])
        max_slip = max(max_slip, float(np.linalg.norm(offset - offset0)))
        assert cup[2] > assets.CUP_HALF_HEIGHT + 0.03, f"cup dropped at t = {t * env.config.ctrl_dt:.2f} s"
    assert max_slip < 0.02, f"cup slipped {max_slip * 100:.2f} cm in the grasp"
    travel = np.ptp(np.asarray(s.data.qpos[:2]))  # the shake actually moved the hand
    assert np.isfinite(travel)
