"""envs.physics.substep_ramp, the substep loop both envs share: the set-point ramp across the substeps
of one control step and the env hook. A two-slider model, so it compiles in seconds."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import physics

pytestmark = pytest.mark.mjx

XML = """
<mujoco>
  <option timestep="0.005"><flag contact="disable"/></option>
  <worldbody>
    <body name="a"><joint name="ja" type="slide" axis="1 0 0"/><geom type="sphere" size="0.05" mass="1"/></body>
    <body name="b" pos="0 1 0">
      <joint name="jb" type="slide" axis="0 0 1"/><geom type="box" size="0.05 0.05 0.05" mass="1"/>
    </body>
  </worldbody>
  <actuator>
    <position joint="ja" kp="100"/>
    <position joint="jb" kp="100"/>
  </actuator>
</mujoco>
"""
N_SUB = 10
PREV = np.array([0.0, 0.25], np.float32)
TARGET = np.array([0.5, -0.75], np.float32)


@pytest.fixture(scope="module")
def model():
    m = mujoco.MjModel.from_xml_string(XML)
    return mjx.put_model(m, impl="jax")


def _run(mx, before_step=None):
    return jax.jit(lambda d, p, t: physics.substep_ramp(mx, d, p, t, N_SUB, before_step))(
        mjx.make_data(mx), jnp.asarray(PREV), jnp.asarray(TARGET))


@pytest.fixture(scope="module")
def recorded(model):
    """One control step with a hook that records (ctrl, time) at every substep and changes nothing."""
    seen = []

    def record(d):
        jax.debug.callback(lambda c, t: seen.append((np.asarray(c), float(t))), d.ctrl, d.time, ordered=True)
        return d

    out = jax.block_until_ready(_run(model, record))
    return out, seen


def test_setpoints_ramp_linearly_to_the_target(recorded):
    """The hook runs once per substep, in order, before mjx.step: it sees ctrl = the substep's set-point
    and time = i * dt. The set-points step by (target - prev) / n and the last one is the target."""
    out, seen = recorded
    assert len(seen) == N_SUB
    ctrl = np.stack([c for c, _ in seen])
    np.testing.assert_allclose([t for _, t in seen], np.arange(N_SUB) * 0.005, rtol=0, atol=1e-7)
    want = PREV + (TARGET - PREV) * (np.arange(1, N_SUB + 1, dtype=np.float32)[:, None] / N_SUB)
    np.testing.assert_allclose(ctrl, want, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ctrl[-1], TARGET, rtol=0, atol=1e-6)  # reached at the last substep
    np.testing.assert_allclose(np.diff(ctrl, axis=0), np.broadcast_to((TARGET - PREV) / N_SUB, (N_SUB - 1, 2)),
                               rtol=0, atol=1e-6)  # linear in between: equal increments
    assert not np.any(np.all(np.isclose(ctrl, PREV), axis=1))  # the old set-point is never re-applied
    np.testing.assert_array_equal(np.asarray(out.ctrl), ctrl[-1])  # the data leaves on the last set-point
    assert float(out.time) == pytest.approx(N_SUB * 0.005)
    assert float(out.qpos[0]) > 0.0  # the first slider follows its rising set-point


def test_hook_output_is_what_mjx_steps(model, recorded):
    """What the hook returns is stepped, on every substep (the conveyor's belt emulation writes its
    forces to xfrc_applied this way): a force on slider 0 holds it back and leaves slider 1 alone."""
    plain, _ = recorded
    pushed = _run(model, lambda d: d.replace(qfrc_applied=d.qfrc_applied.at[0].set(-50.0)))
    assert float(pushed.qpos[0]) < float(plain.qpos[0])
    np.testing.assert_allclose(np.asarray(pushed.qpos[1]), np.asarray(plain.qpos[1]), rtol=0, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(pushed.ctrl), np.asarray(plain.ctrl))
