"""Conveyor Cup: pick cups off a moving belt and drop them into a basket beside it.

Scene (world frame, metres, z up, origin on the table): the belt strip |y| <= 0.1 runs along +x at
`belt_speed` (16 m/min = 0.2667 m/s by default); the basket (inner 0.18 x 0.18, rim 6 cm) is centred at
(0.15, 0.27). Cups: cylinders r 3.5 cm, half-height 5 cm, 0.1 kg. `n_cups` cup slots always exist (static
shapes); the first cup is always active; with probability `pair_prob` the episode is a "closely spaced
pair" and the further slots follow upstream at centre-to-centre gaps drawn from [gap_min, gap_max];
otherwise they are parked off stage (x < -0.8, y = -0.5) and inactive.

The belt is emulated (MJX-JAX 3.17 has no moving planes and ignores `geom/surfacevel`): the cup-floor
contact is frictionless (condim 1) and every substep applies, through `xfrc_applied` at the cup's
centre of mass, the regularised moving-surface friction
    F_xy = clip_norm(m (v_surface - v_cup_xy) / tau, mu m g),  tau = 0.02 s, mu = 0.6,
while the cup's lowest point touches the floor; v_surface = (belt_speed, 0) on the strip, 0 elsewhere
(the table friction). Cups are kept apart by a penalty force in xy on the centre distance and, by
default, also by an MJX cylinder-cylinder contact pair; `cup_cup_contact=False` drops the pair (MJX
evaluates every listed pair every substep; benchmarks/results/envs_gpu_h100.json gives its cost).
`belt_emulation=False` builds the plain model (cup floor friction condim 3, no belt force); under warp
it is the base of the `surfacevel` belt (tests/test_envs_backends.py compares both backends with C
MuJoCo).

Backend (`impl`, see envs/physics.py): under 'warp' the cups touch the floor with their true cylinders
(not the inscribed base box), and `belt_surfacevel=True` (warp only; with belt_emulation=False) replaces
the emulation by a real belt: a collidable box, top BELT_TOP (2 mm) above the table plane, whose geom
`surfacevel` moves the cups at belt_speed through ordinary contact friction (mu 1); cups then start on
the belt at z = half-height + BELT_TOP. The xy cup-cup penalty force is applied under every backend.

Observation (flat float32, world frame), in this order:
  tcp_pos    [3]       TCP position (m)
  tcp_rot6d  [6]       TCP rotation, first two columns of R (approach axis = third column)
  fingers    [2]       left/right finger slide positions (m); 0 closed, 0.065 fully open
  cup_pos    [3 * N]   cup centres (m), slot order; inactive cups sit at their parking spots
  cup_vel    [3 * N]   cup linear velocities (m/s)
  goal_pos   [2]       basket centre xy (m)
  tcp_setpoint [3]     the position controller's stored TCP set-point (m), which the action's position
                       delta is added to (see envs/cup_place.py: without it the action is not a
                       function of the observation)
D = 16 + 6 N (28 for the default N = 2).

Delivery (latched per cup in info["delivered"]): an active cup inside the basket footprint
(|dx|, |dy| < 0.09 - r), resting below the rim (centre z < half-height + 1.5 cm) and released (fingers
opened clear of it, or the TCP > 9 cm away). success (latched) = every active cup delivered. Failure
flags (latched, info["failed"], not terminating): a cup passed x > x_fail without being delivered, or
tipped over (R_zz < 0.5) outside the basket.

info: step [] int32 control steps taken; ctrl [7] actuator set-points; setpoint [3] TCP set-point;
grip [] last gripper closure command; active/delivered/failed [N] bool; is_pair [] bool;
success/truncated [] bool; goal [2]; rng [2] uint32 per-episode key (the scripted expert draws its
per-episode randomisation from it).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import assets, gripper, physics
from envs.base import Env, GripperTaskConfig, State, as_raw_key, nan_guard
from secd_jax import _validate as V

BELT_TAU = 0.02  # s, regularisation of the emulated surface friction (cups reach belt speed in ~50 ms)
BELT_MU = 0.6
CUP_K, CUP_C = 400.0, 4.0  # cup-cup penalty stiffness (N/m) and damping (N s/m)
# Warp buffer bounds per cup and for the robot (limits, finger equality): about twice what the expert
# episodes of tests/test_envs_backends.py reach (two cups: 10 contacts, 49 constraint rows at most).
WARP_CONTACTS_PER_CUP = 10
WARP_ROWS_PER_CUP = 40
WARP_ROWS_ROBOT = 8
TOUCH_EPS = 0.002  # a cup whose lowest point is below this height touches the floor


@dataclasses.dataclass(frozen=True)
class ConveyorCupConfig(GripperTaskConfig):
    belt_speed: float = 16.0 / 60.0  # m/s (16 m/min)
    pair_prob: float = 0.5  # probability that the further cup slots follow as a closely spaced group
    gap_min: float = 0.11  # m, centre-to-centre gap between consecutive cups of a pair
    gap_max: float = 0.22
    n_cups: int = 2  # cup slots (static)
    episode_length: int = 240  # control steps (12 s at 20 Hz)
    ctrl_dt: float = 0.05  # s, 20 Hz control
    sim_dt: float = 0.005  # s, physics timestep (ctrl_dt / sim_dt substeps)
    action_scale: float = 0.04  # m per unit of dpos per control step
    spawn_x: float = -0.42  # m, first cup's initial x (upstream), jittered by +-spawn_jitter
    spawn_jitter: float = 0.04
    x_fail: float = 0.85  # m, a cup past this x is lost (end of the reachable workspace)
    belt_emulation: bool = True
    cup_cup_contact: bool = True  # False: no MJX cup-cup contact pair, only the xy penalty force (faster)
    belt_surfacevel: bool = False  # warp only: a collidable belt moved by geom surfacevel (no emulation)
    impl: str = "jax"  # physics backend: 'jax' | 'warp' | 'auto' (warp on a GPU, jax on a CPU)
    naconmax: int | None = None  # warp: contact buffer of all worlds together (None: WARP_WORLDS worlds)
    njmax: int | None = None  # warp: constraint rows per world (None: the scene's bound)
    workspace_lo: tuple = (-0.55, -0.25, 0.03)  # TCP set-point box (m)
    workspace_hi: tuple = (0.9, 0.45, 0.35)
    gripper_home: tuple = (-0.05, 0.15, 0.2)

    def __post_init__(self):
        V.check_float("belt_speed", self.belt_speed, low=0.0, high=0.6)
        V.check_float("pair_prob", self.pair_prob, low=0.0, high=1.0)
        V.check_float("gap_min", self.gap_min, low=2 * assets.CUP_RADIUS, high=1.0)
        V.check_float("gap_max", self.gap_max, low=self.gap_min, high=1.0)
        V.check_int("n_cups", self.n_cups, min_value=1, max_value=3)
        self.check_gripper_task()
        V.check_float("spawn_x", self.spawn_x, low=-0.8, high=0.0)
        V.check_float("spawn_jitter", self.spawn_jitter, low=0.0, high=0.2)
        V.check_float("x_fail", self.x_fail, low=0.2, high=assets.BELT_X[1])
        for name in ("cup_cup_contact", "belt_emulation", "belt_surfacevel"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool; got {getattr(self, name)!r}")
        if self.belt_surfacevel and self.belt_emulation:
            raise ValueError("belt_surfacevel=True needs belt_emulation=False: both would drive the cups "
                             "(the surfacevel belt's friction and the emulated belt force)")
        if self.belt_surfacevel and self.impl == "jax":
            raise ValueError("belt_surfacevel=True needs impl='warp' (or 'auto' on a GPU): MJX's JAX backend "
                             "ignores geom surfacevel and cannot collide the cylinder cups with the belt box")
        self.check_backend()


def default_config() -> ConveyorCupConfig:
    return ConveyorCupConfig()


class ConveyorCup(Env):
    name = "conveyor_cup"

    def __init__(self, config: ConveyorCupConfig | None = None):
        self.config = cfg = config or default_config()
        self.impl = physics.resolve_impl(cfg.impl)
        if cfg.belt_surfacevel and self.impl != "warp":
            raise ValueError(f"belt_surfacevel=True needs the warp backend; impl={cfg.impl!r} resolved to "
                             f"{self.impl!r} (MJX's JAX backend ignores geom surfacevel)")
        warp = self.impl == "warp"
        xml = assets.conveyor_xml(cfg.n_cups, floor_condim=1 if cfg.belt_emulation else 3,
                                  cup_cup_pair=cfg.cup_cup_contact, true_cylinders=warp,
                                  belt_surfacevel=cfg.belt_speed if cfg.belt_surfacevel else None)
        self.mj_model = mujoco.MjModel.from_xml_string(xml)
        self.mj_model.opt.timestep = cfg.sim_dt
        self.mjx_model = physics.put_model(self.mj_model, self.impl)
        n = cfg.n_cups
        self.naconmax, self.njmax = cfg.warp_buffers(WARP_CONTACTS_PER_CUP * n, WARP_ROWS_PER_CUP * n + WARP_ROWS_ROBOT)
        # height of an active (on-belt) cup's centre at reset: the surfacevel belt is BELT_TOP above the plane
        self.spawn_z = assets.CUP_HALF_HEIGHT + (assets.BELT_TOP if cfg.belt_surfacevel else 0.0)
        self.cup_body = np.array([mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, f"cup{i}") for i in range(n)])
        self.obs_sizes = {"tcp_pos": 3, "tcp_rot6d": 6, "fingers": 2, "cup_pos": 3 * n, "cup_vel": 3 * n, "goal_pos": 2,
                          "tcp_setpoint": 3}
        self.goal = jnp.array(assets.BASKET_CENTER, jnp.float32)

    # ---------------------------------------------------------------- reset
    def reset(self, key: jax.Array) -> State:
        cfg, n = self.config, self.config.n_cups
        key = as_raw_key(key)
        k_pair, k_x, k_gap, k_y, k_yaw, k_home, k_ep = jax.random.split(key, 7)
        is_pair = jax.random.bernoulli(k_pair, cfg.pair_prob) if n > 1 else jnp.array(False)
        x0 = cfg.spawn_x + jax.random.uniform(k_x, (), minval=-cfg.spawn_jitter, maxval=cfg.spawn_jitter)
        gaps = jax.random.uniform(k_gap, (n,), minval=cfg.gap_min, maxval=cfg.gap_max).at[0].set(0.0)
        xs = x0 - jnp.cumsum(gaps)
        ys = jax.random.uniform(k_y, (n,), minval=-0.02, maxval=0.02)
        yaws = jax.random.uniform(k_yaw, (n,), minval=-jnp.pi, maxval=jnp.pi)
        active = (jnp.arange(n) == 0) | is_pair
        park = jnp.stack([-0.9 - 0.15 * jnp.arange(n), jnp.full(n, -0.5)], -1)
        xy = jnp.where(active[:, None], jnp.stack([xs, ys], -1), park)
        if self.config.belt_surfacevel:  # active cups stand on the raised belt, parked ones on the table
            h = jnp.where(active, self.spawn_z, assets.CUP_HALF_HEIGHT)[:, None]
        else:
            h = jnp.full((n, 1), assets.CUP_HALF_HEIGHT)
        cups = jax.vmap(lambda p, z, y: gripper.cup_qpos(jnp.concatenate([p, z]), y))(xy, h, yaws)
        home = jnp.array(cfg.gripper_home) + jax.random.uniform(k_home, (3,), minval=-0.03, maxval=0.03)
        qpos = jnp.concatenate([home, jnp.zeros(3), jnp.full(2, assets.FINGER_OPEN), cups.reshape(-1)])
        # Active cups arrive already moving with the belt.
        cup_v = jnp.zeros((n, 6)).at[:, 0].set(jnp.where(active, cfg.belt_speed, 0.0))
        qvel = jnp.concatenate([jnp.zeros(gripper.N_ROBOT_Q), cup_v.reshape(-1)])
        ctrl = gripper.home_ctrl(home)
        data = physics.make_data(self.mj_model, self.mjx_model, self.impl, self.naconmax, self.njmax)
        data = data.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
        info = {
            "step": jnp.zeros((), jnp.int32),
            "ctrl": ctrl,
            "setpoint": home,
            "grip": jnp.zeros(()),
            "active": active,
            "delivered": jnp.zeros(n, bool),
            "failed": jnp.zeros(n, bool),
            "is_pair": is_pair,
            "success": jnp.array(False),
            "truncated": jnp.array(False),
            "goal": self.goal,
            "rng": k_ep,
        }
        obs = self._obs(qpos, qvel, home)
        metrics = self._metrics(info)
        return State(data=data, obs=obs, reward=jnp.zeros(()), done=jnp.array(False), metrics=metrics, info=info)

    # ---------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        cfg, info = self.config, state.info
        lo, hi = jnp.array(cfg.workspace_lo), jnp.array(cfg.workspace_hi)
        target, sp = gripper.action_to_ctrl(info["ctrl"], info["setpoint"], action, cfg.action_scale, lo, hi)

        def belt_forces(data):  # every substep, from that substep's state
            return data.replace(xfrc_applied=self._cup_forces(data.qpos, data.qvel))

        data = physics.substep_ramp(self.mjx_model, state.data, info["ctrl"], target, cfg.n_substeps,
                                    before_step=belt_forces)
        qpos, qvel = data.qpos, data.qvel
        delivered, failed = self._task_flags(qpos, qvel, info)
        success = jnp.all(delivered | ~info["active"])
        step = info["step"] + 1
        truncated = step >= cfg.episode_length
        blown = nan_guard(qpos, qvel)
        info = dict(info, step=step, ctrl=target, setpoint=sp, grip=gripper.sanitize_action(action)[9],
                    delivered=delivered, failed=failed, success=success, truncated=truncated)
        return State(
            data=data,
            obs=self._obs(qpos, qvel, sp),
            reward=success.astype(jnp.float32),
            done=success | truncated | blown,
            metrics=self._metrics(info),
            info=info,
        )

    # ---------------------------------------------------------------- pieces
    def _obs(self, qpos, qvel, setpoint) -> jax.Array:
        return jnp.concatenate(list(self.obs_dict(qpos, qvel, setpoint).values())).astype(jnp.float32)

    def obs_dict(self, qpos, qvel, setpoint) -> dict[str, jax.Array]:
        n = self.config.n_cups
        cups = [gripper.cup_state(qpos, qvel, i) for i in range(n)]
        return dict(
            gripper.robot_obs(qpos),
            cup_pos=jnp.concatenate([c[0] for c in cups]),
            cup_vel=jnp.concatenate([c[2] for c in cups]),
            goal_pos=self.goal,
            tcp_setpoint=setpoint,
        )

    def in_basket(self, cup_pos: jax.Array) -> jax.Array:
        """cup_pos [..., 3] -> bool [...]: inside the basket footprint and resting below the rim."""
        inner = assets.BASKET_HALF - assets.CUP_RADIUS
        d = jnp.abs(cup_pos[..., :2] - self.goal)
        return (d[..., 0] < inner) & (d[..., 1] < inner) & (cup_pos[..., 2] < assets.CUP_HALF_HEIGHT + 0.015)

    def _task_flags(self, qpos, qvel, info):
        n, cfg = self.config.n_cups, self.config
        cups = [gripper.cup_state(qpos, qvel, i) for i in range(n)]
        pos = jnp.stack([c[0] for c in cups])
        rzz = jnp.stack([c[3] for c in cups])
        inb = self.in_basket(pos)
        released = jnp.stack([gripper.cup_released(qpos, p) for p in pos])
        delivered = info["delivered"] | (info["active"] & inb & released)
        lost = (pos[:, 0] > cfg.x_fail) | ((rzz < 0.5) & ~inb)
        failed = info["failed"] | (info["active"] & ~delivered & lost)
        return delivered, failed

    def _metrics(self, info) -> dict:
        return {
            "success": info["success"].astype(jnp.float32),
            "delivered": jnp.sum(info["delivered"]).astype(jnp.float32),
            "n_active": jnp.sum(info["active"]).astype(jnp.float32),
            "failed": jnp.sum(info["failed"]).astype(jnp.float32),
        }

    def _cup_forces(self, qpos, qvel) -> jax.Array:
        """xfrc_applied [nbody, 6]: emulated belt/table friction and cup-cup penalty, force at the COM."""
        cfg, n = self.config, self.config.n_cups
        r, hh, m, g = assets.CUP_RADIUS, assets.CUP_HALF_HEIGHT, assets.CUP_MASS, 9.81
        cups = [gripper.cup_state(qpos, qvel, i) for i in range(n)]
        pos = jnp.stack([c[0] for c in cups])
        vel = jnp.stack([c[2] for c in cups])
        rzz = jnp.stack([c[3] for c in cups])
        force = jnp.zeros((n, 2))
        if cfg.belt_emulation:
            lowest = pos[:, 2] - hh * jnp.abs(rzz) - r * jnp.sqrt(jnp.maximum(1.0 - rzz**2, 0.0))
            touch = lowest < TOUCH_EPS
            x0, x1 = assets.BELT_X
            on_belt = (jnp.abs(pos[:, 1]) < assets.BELT_HALF_WIDTH) & (pos[:, 0] > x0) & (pos[:, 0] < x1)
            v_surf = jnp.stack([jnp.where(on_belt, cfg.belt_speed, 0.0), jnp.zeros(n)], -1)
            f = m * (v_surf - vel[:, :2]) / BELT_TAU
            fn = jnp.linalg.norm(f, axis=-1, keepdims=True)
            f = f * jnp.minimum(1.0, BELT_MU * m * g / jnp.maximum(fn, 1e-9))
            force = force + jnp.where(touch[:, None], f, 0.0)
        for i in range(n):
            for j in range(i + 1, n):
                d = pos[i, :2] - pos[j, :2]
                dist = jnp.sqrt(jnp.sum(d**2) + 1e-12)
                u = d / dist
                pen = 2 * r - dist
                overlap_z = jnp.abs(pos[i, 2] - pos[j, 2]) < 2 * hh
                closing = jnp.dot(vel[i, :2] - vel[j, :2], u)
                fij = jnp.where((pen > 0) & overlap_z, jnp.maximum(CUP_K * pen - CUP_C * closing, 0.0), 0.0) * u
                force = force.at[i].add(fij).at[j].add(-fij)
        xfrc = jnp.zeros((self.mj_model.nbody, 6))
        return xfrc.at[self.cup_body, 0:2].set(force)
