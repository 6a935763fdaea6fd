"""The floating parallel gripper shared by both tasks: action -> actuator set-points, TCP kinematics.

qpos layout (both scenes): [tcp_x, tcp_y, tcp_z, yaw, pitch, roll, finger_l, finger_r, cups (7 each)].
The three hinges are nested yaw (z), pitch (y), roll (x) about the TCP, and the hand body is turned by
pi about x, so the TCP rotation is R = Rz(yaw) Ry(pitch) Rx(roll) R0 with R0 = diag(1, -1, -1): at
zero angles the approach axis (hand z, third column of R) points down and the fingers close along
world y. Computing R analytically from qpos avoids needing `mjx.forward` for observations.

Action [10]: dpos [3] in [-1, 1] times `action_scale` metres added to the stored TCP set-point (then
clipped to the workspace box); rot6d [6] = first two columns of the target TCP rotation (Gram-Schmidt,
safe on degenerate input) mapped to hinge set-points; gripper [1] closure in [0, 1] (0 open, 1 closed).
Actuator set-points are interpolated linearly over the physics substeps of one control step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import assets
from secd_jax.rotations import matrix_to_rot6d, rot6d_to_matrix

N_ROBOT_Q = 8  # 3 slides + 3 hinges + 2 fingers
R0 = np.diag(np.array([1.0, -1.0, -1.0], np.float32))  # numpy: a jnp constant would start a JAX backend at import
R0.flags.writeable = False
SETPOINT_OBS_KEY = "tcp_setpoint"  # the observation field holding the stored TCP set-point (both tasks)
PITCH_ROLL_LIMIT = 1.2  # rad; keeps the ZYX extraction away from its singularity at |pitch| = pi/2


def _rz(a):
    c, s = jnp.cos(a), jnp.sin(a)
    z, o = jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def _ry(a):
    c, s = jnp.cos(a), jnp.sin(a)
    z, o = jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


def _rx(a):
    c, s = jnp.cos(a), jnp.sin(a)
    z, o = jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def tcp_matrix(angles: jax.Array) -> jax.Array:
    """Hinge angles [3] (yaw, pitch, roll) -> TCP rotation [3, 3] in the world frame."""
    return _rz(angles[0]) @ _ry(angles[1]) @ _rx(angles[2]) @ R0


def _wrap(a):
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def matrix_to_angles(rot: jax.Array, prev: jax.Array) -> jax.Array:
    """TCP rotation [3, 3] -> hinge set-points [3], yaw/roll unwrapped to the nearest of `prev`."""
    m = rot @ R0  # R0 is its own inverse
    pitch = jnp.arcsin(jnp.clip(-m[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(m[1, 0], m[0, 0])
    roll = jnp.arctan2(m[2, 1], m[2, 2])
    yaw = prev[0] + _wrap(yaw - prev[0])
    roll = prev[2] + _wrap(roll - prev[2])
    lim = PITCH_ROLL_LIMIT
    return jnp.stack([yaw, jnp.clip(pitch, -lim, lim), jnp.clip(roll, -lim, lim)])


def finger_setpoint(closure: jax.Array) -> jax.Array:
    """Gripper closure in [0, 1] -> finger slide set-point (closed lies beyond contact: force-limited grip)."""
    g = jnp.clip(closure, 0.0, 1.0)
    return assets.FINGER_OPEN * (1.0 - g) + assets.FINGER_CLOSED_TARGET * g


def home_ctrl(tcp: jax.Array) -> jax.Array:
    """Actuator set-points [7] holding the TCP at `tcp`, pointing down, fingers open."""
    return jnp.concatenate([tcp, jnp.zeros(3), jnp.array([assets.FINGER_OPEN])])


def sanitize_action(action: jax.Array) -> jax.Array:
    """NaN/inf -> 0 (hold), dpos and gripper clipped to their ranges; rot6d left to Gram-Schmidt."""
    a = jnp.nan_to_num(jnp.asarray(action, jnp.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return jnp.concatenate([jnp.clip(a[:3], -1.0, 1.0), a[3:9], jnp.clip(a[9:10], 0.0, 1.0)])


def action_to_ctrl(prev_ctrl: jax.Array, setpoint: jax.Array, action: jax.Array, scale: float,
                   ws_lo: jax.Array, ws_hi: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(previous ctrl [7], TCP set-point [3], action [10]) -> (target ctrl [7], new TCP set-point [3])."""
    a = sanitize_action(action)
    sp = jnp.clip(setpoint + scale * a[:3], ws_lo, ws_hi)
    angles = matrix_to_angles(rot6d_to_matrix(a[3:9]), prev_ctrl[3:6])
    return jnp.concatenate([sp, angles, finger_setpoint(a[9])[None]]), sp


def setpoint_actions(setpoints, actions, scale: float, ws_lo, ws_hi):
    """Delta actions [..., 10] and the TCP set-points they were applied to [..., 3] -> the same actions
    with dpos replaced by the set-point each one commands (metres): exactly the env's own update
    `clip(setpoint + scale * clip(dpos, -1, 1), ws_lo, ws_hi)`. numpy in, numpy out (jax likewise).

    This is the "setpoint" action representation (`TaskConfig.action_repr`): a chunk of absolute
    targets carries no error forward from one command to the next, where a chunk of increments adds
    each command's error to every later set-point of the chunk.
    """
    xp = jnp if isinstance(actions, jax.Array) or isinstance(setpoints, jax.Array) else np
    dpos = xp.clip(actions[..., :3], -1.0, 1.0)
    target = xp.clip(setpoints + scale * dpos, xp.asarray(ws_lo, dtype=dpos.dtype), xp.asarray(ws_hi, dtype=dpos.dtype))
    return xp.concatenate([target.astype(actions.dtype), actions[..., 3:]], axis=-1)


def delta_action(setpoint: jax.Array, action: jax.Array, scale: float) -> jax.Array:
    """Inverse of `setpoint_actions` at execution: a "setpoint" action [10] (absolute TCP target, metres)
    and the current set-point [3] -> the env's delta action [10]. A target further than `scale` per axis
    saturates to dpos +-1 (the env clips it), so the set-point heads for it at the env's speed limit."""
    return jnp.concatenate([(action[:3] - setpoint) / scale, action[3:]])


def interpolated_ctrl(prev_ctrl: jax.Array, target: jax.Array, i: jax.Array, n: int) -> jax.Array:
    """Set-point for substep i of n: a linear ramp (a step change shakes a held cup loose). Applied by
    `envs.physics.substep_ramp`, the substep loop of every env."""
    return prev_ctrl + (target - prev_ctrl) * ((i + 1.0) / n)


def robot_obs(qpos: jax.Array) -> dict[str, jax.Array]:
    """TCP position [3], TCP rot6d [6] (world frame), finger slide positions [2] (metres, 0 = closed)."""
    return {
        "tcp_pos": qpos[0:3],
        "tcp_rot6d": matrix_to_rot6d(tcp_matrix(qpos[3:6])),
        "fingers": qpos[6:8],
    }


def down_rot6d() -> jax.Array:
    """rot6d of the home orientation (approach axis down, fingers closing along world y)."""
    return matrix_to_rot6d(R0)


def cup_state(qpos: jax.Array, qvel: jax.Array, i: int):
    """Cup i: position [3], quaternion wxyz [4], linear velocity [3] (world), R_zz (uprightness)."""
    q0, v0 = N_ROBOT_Q + 7 * i, N_ROBOT_Q + 6 * i
    pos, quat, vel = qpos[q0:q0 + 3], qpos[q0 + 3:q0 + 7], qvel[v0:v0 + 3]
    quat = quat / jnp.maximum(jnp.linalg.norm(quat), 1e-9)
    rzz = 1.0 - 2.0 * (quat[1] ** 2 + quat[2] ** 2)
    return pos, quat, vel, rzz


def cup_qpos(pos: jax.Array, yaw: jax.Array) -> jax.Array:
    """Free-joint qpos [7] of an upright cup at `pos` turned by `yaw` about z."""
    return jnp.concatenate([pos, jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])])


def cup_released(qpos: jax.Array, cup_pos: jax.Array) -> jax.Array:
    """True when the gripper does not hold the cup: fingers opened clear of it or the TCP away from it."""
    open_ = qpos[6] > assets.CUP_RADIUS + assets.FINGER_RADIUS + 0.005
    away = jnp.linalg.norm(qpos[0:3] - cup_pos) > 0.09
    return open_ | away
