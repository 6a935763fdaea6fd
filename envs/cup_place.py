"""Cup Place: pick up a stationary cup and set it down, upright, centred on a randomly placed coaster.

Scene (world frame, metres, z up, origin on the table): one cup (cylinder r 3.5 cm, half-height 5 cm,
0.1 kg) with ordinary table friction (condim 3, mu 1); the coaster is a visual mocap disc (r 4.5 cm)
moved per episode through `data.mocap_pos` (per-env data, no batched model). The cup is drawn in
`cup_region` and the coaster in `coaster_region` (x_lo, x_hi, y_lo, y_hi), which do not overlap.

Observation (flat float32, world frame), in this order:
  tcp_pos    [3]  TCP position (m)
  tcp_rot6d  [6]  TCP rotation, first two columns of R (approach axis = third column)
  fingers    [2]  left/right finger slide positions (m); 0 closed, 0.065 fully open
  cup_pos    [3]  cup centre (m)
  cup_vel    [3]  cup linear velocity (m/s)
  goal_pos   [2]  coaster centre xy (m)
  tcp_setpoint [3] the position controller's stored TCP set-point (m), which the action's position
                  delta is added to (a robot's commanded pose). The set-point leads the TCP by the
                  servo lag (~1-2 cm in motion), so without it the action is not a function of the
                  observation: a policy would have to guess where its deltas start from.
D = 22.

Success (checked every step, latched in info["success"]): cup centre within `success_radius` (2 cm)
of the coaster centre in xy, upright (R_zz > 0.95), resting (speed < 5 cm/s, standing on the table)
and released (fingers opened clear of it, or the TCP > 9 cm away).

Recovery starts (`recovery_start_prob`, off by default; for demonstrations): an episode may start as a
policy's off-centre set-down ends, the cup standing 2-5 cm from the coaster's centre with the open
gripper around it, so that the expert's demonstrations show the re-grasp a policy needs after such a
set-down and otherwise almost never sees. Measured on the CPU at 30%, it did not pay (README, Task
results): these starts hold the gripper at grasp height, where after a policy's release it has opened
and begun to rise.

info: step [] int32; ctrl [7]; setpoint [3]; grip []; success/truncated [] bool; goal [2]; rng [2].

Backend (`impl`, see envs/physics.py): under 'warp' the cup touches the table with its true cylinder
instead of the thin box inscribed in its base.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco

from envs import assets, gripper, physics
from envs.base import Env, GripperTaskConfig, State, as_raw_key, nan_guard
from secd_jax import _validate as V

_RECOVERY_STREAM = 0x5EC0  # fold_in tag of the recovery-start draws (independent of the reset's own split)
WARP_CONTACTS = 12  # warp buffer bounds per world, twice what the expert episodes of tests/test_envs_backends.py
WARP_ROWS = 64  # reach (6 contacts, 29 constraint rows measured at most)


@dataclasses.dataclass(frozen=True)
class CupPlaceConfig(GripperTaskConfig):
    episode_length: int = 120  # control steps (6 s at 20 Hz)
    ctrl_dt: float = 0.05
    sim_dt: float = 0.005
    action_scale: float = 0.04
    success_radius: float = 0.02  # m
    cup_region: tuple = (-0.14, -0.02, -0.12, 0.12)  # x_lo, x_hi, y_lo, y_hi
    coaster_region: tuple = (0.1, 0.22, -0.12, 0.12)
    workspace_lo: tuple = (-0.35, -0.3, 0.03)
    workspace_hi: tuple = (0.4, 0.3, 0.35)
    gripper_home: tuple = (0.04, 0.0, 0.2)
    impl: str = "jax"  # physics backend: 'jax' | 'warp' | 'auto' (warp on a GPU, jax on a CPU)
    naconmax: int | None = None  # warp: contact buffer of all worlds together (None: WARP_WORLDS worlds)
    njmax: int | None = None  # warp: constraint rows per world (None: the scene's bound)
    # Recovery starts, for demonstrations (`secd demos --set recovery_start_prob=0.3`): with this
    # probability an episode starts as a policy's off-centre set-down ends, the cup standing
    # `recovery_offset` (lo, hi; m) from the coaster's centre in a random direction and the open
    # gripper around it at grasp height, within 1 cm of its axis. The expert then re-grasps and places
    # it, which clean demonstrations almost never show. At 0.3 a policy trained on them did no better
    # (README, Task results). 0 = off (the default; the reset is then the same program and the same
    # random draws as without the option).
    recovery_start_prob: float = 0.0
    recovery_offset: tuple = (0.02, 0.05)

    def __post_init__(self):
        self.check_gripper_task()
        self.check_backend()
        V.check_float("success_radius", self.success_radius, low=0.0, low_inclusive=False, high=0.1)
        V.check_float("recovery_start_prob", self.recovery_start_prob, low=0.0, high=1.0)
        off = tuple(self.recovery_offset)
        if len(off) != 2 or not (0.0 <= off[0] <= off[1] <= 0.1):
            raise ValueError(f"recovery_offset must be (lo, hi) metres with 0 <= lo <= hi <= 0.1; got {self.recovery_offset!r}")
        for name in ("cup_region", "coaster_region"):
            r = getattr(self, name)
            if len(r) != 4 or not (r[0] <= r[1] and r[2] <= r[3]):
                raise ValueError(f"{name} must be (x_lo, x_hi, y_lo, y_hi) with lo <= hi; got {r!r}")


def default_config() -> CupPlaceConfig:
    return CupPlaceConfig()


def _uniform_in(key, region):
    lo = jnp.array([region[0], region[2]])
    hi = jnp.array([region[1], region[3]])
    return jax.random.uniform(key, (2,), minval=lo, maxval=hi)


class CupPlace(Env):
    name = "cup_place"

    def __init__(self, config: CupPlaceConfig | None = None):
        self.config = cfg = config or default_config()
        self.impl = physics.resolve_impl(cfg.impl)
        self.mj_model = mujoco.MjModel.from_xml_string(assets.cup_place_xml(true_cylinders=self.impl == "warp"))
        self.mj_model.opt.timestep = cfg.sim_dt
        self.mjx_model = physics.put_model(self.mj_model, self.impl)
        self.naconmax, self.njmax = cfg.warp_buffers(WARP_CONTACTS, WARP_ROWS)
        self.obs_sizes = {"tcp_pos": 3, "tcp_rot6d": 6, "fingers": 2, "cup_pos": 3, "cup_vel": 3, "goal_pos": 2,
                          "tcp_setpoint": 3}

    def reset(self, key: jax.Array) -> State:
        cfg = self.config
        key = as_raw_key(key)
        k_cup, k_coaster, k_yaw, k_home, k_ep = jax.random.split(key, 5)
        cup_xy = _uniform_in(k_cup, cfg.cup_region)
        goal = _uniform_in(k_coaster, cfg.coaster_region)
        cup = gripper.cup_qpos(jnp.concatenate([cup_xy, jnp.array([assets.CUP_HALF_HEIGHT])]),
                               jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi))
        home = jnp.array(cfg.gripper_home) + jax.random.uniform(k_home, (3,), minval=-0.03, maxval=0.03)
        if cfg.recovery_start_prob > 0:  # static: the default reset keeps its program and draws
            cup, home = self._recovery_start(jax.random.fold_in(key, _RECOVERY_STREAM), goal, cup, home)
        qpos = jnp.concatenate([home, jnp.zeros(3), jnp.full(2, assets.FINGER_OPEN), cup])
        qvel = jnp.zeros(self.mj_model.nv)
        ctrl = gripper.home_ctrl(home)
        mocap = jnp.concatenate([goal, jnp.zeros(1)])[None]
        data = physics.make_data(self.mj_model, self.mjx_model, self.impl, self.naconmax, self.njmax)
        data = data.replace(qpos=qpos, qvel=qvel, ctrl=ctrl, mocap_pos=mocap)
        info = {
            "step": jnp.zeros((), jnp.int32),
            "ctrl": ctrl,
            "setpoint": home,
            "grip": jnp.zeros(()),
            "success": jnp.array(False),
            "truncated": jnp.array(False),
            "goal": goal,
            "rng": k_ep,
        }
        return State(data=data, obs=self._obs(qpos, qvel, goal, home), reward=jnp.zeros(()), done=jnp.array(False),
                     metrics=self._metrics(info, qpos, goal), info=info)

    def step(self, state: State, action: jax.Array) -> State:
        cfg, info = self.config, state.info
        lo, hi = jnp.array(cfg.workspace_lo), jnp.array(cfg.workspace_hi)
        target, sp = gripper.action_to_ctrl(info["ctrl"], info["setpoint"], action, cfg.action_scale, lo, hi)
        data = physics.substep_ramp(self.mjx_model, state.data, info["ctrl"], target, cfg.n_substeps)
        qpos, qvel, goal = data.qpos, data.qvel, info["goal"]
        success = info["success"] | self.placed(qpos, qvel, goal)
        step = info["step"] + 1
        truncated = step >= cfg.episode_length
        info = dict(info, step=step, ctrl=target, setpoint=sp, grip=gripper.sanitize_action(action)[9],
                    success=success, truncated=truncated)
        return State(data=data, obs=self._obs(qpos, qvel, goal, sp), reward=success.astype(jnp.float32),
                     done=success | truncated | nan_guard(qpos, qvel), metrics=self._metrics(info, qpos, goal),
                     info=info)

    def _recovery_start(self, key, goal, cup, home):
        """(cup qpos [7], TCP start [3]): with probability recovery_start_prob, the cup standing
        recovery_offset from `goal` and the TCP at its grasp height within 1 cm of its axis."""
        cfg = self.config
        k_on, k_ang, k_r, k_tcp = jax.random.split(key, 4)
        ang = jax.random.uniform(k_ang, (), minval=-jnp.pi, maxval=jnp.pi)
        r = jax.random.uniform(k_r, (), minval=cfg.recovery_offset[0], maxval=cfg.recovery_offset[1])
        xy = goal + r * jnp.stack([jnp.cos(ang), jnp.sin(ang)])
        near_cup = cup.at[:2].set(xy)
        tcp = jnp.concatenate([xy + jax.random.uniform(k_tcp, (2,), minval=-0.01, maxval=0.01),
                               jnp.array([assets.CUP_HALF_HEIGHT])])
        on = jax.random.uniform(k_on) < cfg.recovery_start_prob
        return jnp.where(on, near_cup, cup), jnp.where(on, tcp, home)

    def placed(self, qpos, qvel, goal) -> jax.Array:
        """The success predicate of one step (before latching)."""
        pos, _, vel, rzz = gripper.cup_state(qpos, qvel, 0)
        centred = jnp.linalg.norm(pos[:2] - goal) < self.config.success_radius
        resting = (jnp.linalg.norm(vel) < 0.05) & (pos[2] < assets.CUP_HALF_HEIGHT + 0.01)
        return centred & (rzz > 0.95) & resting & gripper.cup_released(qpos, pos)

    def obs_dict(self, qpos, qvel, goal, setpoint) -> dict[str, jax.Array]:
        pos, _, vel, _ = gripper.cup_state(qpos, qvel, 0)
        return dict(gripper.robot_obs(qpos), cup_pos=pos, cup_vel=vel, goal_pos=goal, tcp_setpoint=setpoint)

    def _obs(self, qpos, qvel, goal, setpoint) -> jax.Array:
        return jnp.concatenate(list(self.obs_dict(qpos, qvel, goal, setpoint).values())).astype(jnp.float32)

    def _metrics(self, info, qpos, goal) -> dict:
        pos = qpos[gripper.N_ROBOT_Q:gripper.N_ROBOT_Q + 3]
        return {
            "success": info["success"].astype(jnp.float32),
            "goal_distance": jnp.linalg.norm(pos[:2] - goal).astype(jnp.float32),
        }
