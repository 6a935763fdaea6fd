"""Scripted experts: closed-loop, vectorised state machines over privileged state.

    expert = make_expert(env)                      # cached per env
    action = expert(state, key)                    # pure, jittable, vmappable; action [10]
    action = expert(state, key, noise, random_prob)
    expert = make_expert(env, grasp_offset=0.01)   # grasps off-centre by up to 1 cm, places compensating

Memory: none beyond the env State. The phase is re-derived every control step from the physical
state and the actuator set-points the env already carries (`info["grip"]` is the last gripper command,
`info["setpoint"]` the TCP set-point), so an expert needs no carried pytree of its own and recovers
from any perturbation (a missed or dropped cup simply sends it back to the approach phase). The
per-episode randomisation (hover/carry heights, grasp height and offset, drop offset, speed) is drawn from
`info["rng"]`, fixed at reset; the per-step `key` drives the step noise.

Phases (pick-and-place, shared by both tasks):
  approach  open gripper, at hover height over the interception point of the target cup: earliest t*
            with |c0 + v t - p| = s t (positive root), hover over c0 + v (t* + 0.1 s); lateral motion
            only once above the hover height (so it never sweeps through a cup).
  descend   when aligned (xy error < 4 cm high up, < 2 cm near the cup): down to the grasp height while
            tracking the cup with its velocity fed forward; back off upwards if alignment is lost.
  close     at the grasp height and within 1.2 cm: close; keep tracking until the fingers rest on the
            cup; if they close on nothing or alignment is lost, open and re-approach.
  carry     a cup is held: lift until its bottom clears the rim, move over the drop point, lower until
            its bottom is 2 mm above the floor, then open.
  retreat   fingers opening: hold still; then rise and go to the next target (conveyor: the undelivered
            cup furthest downstream) or hover (nothing left).
Motion: an acceleration-limited velocity profile (4.8 m/s^2, <= 0.8 m/s) towards the phase target,
with the position-servo lag v kv / kp fed forward into the set-point.

Noise (scaled by `noise`, 0 = deterministic): per-episode parameters drawn around their mid values,
Gaussian step noise on the target (1 cm) and on dpos (0.05 of the action range), and with probability
`random_prob` per step a uniformly random action replaces the expert's (1.0 = a random policy; used by
the tests and for exploration data).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from envs import assets, gripper
from envs.base import Env, State

V_MAX = 0.8  # m/s
A_MAX = 4.8  # m/s^2
LAG = assets.SLIDE_KV / assets.SLIDE_KP  # s: steady-state servo lag per unit velocity
R_GRIP = assets.CUP_RADIUS + assets.FINGER_RADIUS  # finger slide position when touching the cup
CUP_TOP = 2 * assets.CUP_HALF_HEIGHT


def _norm(x):
    return jnp.sqrt(jnp.sum(x**2, -1) + 1e-12)


def _clip_norm(x, m):
    n = _norm(x)
    return x * jnp.minimum(1.0, m / n)


_GRASP_STREAM = 0x6A5B  # fold_in tag of the grasp-offset draw (the other parameters keep their draws)


def _episode_params(state: State, noise: jax.Array, grasp_offset: float = 0.0) -> dict:
    """Per-episode randomisation, fixed by info['rng'] (mid value +- noise * half-range); grasp_dx is
    uniform in +- grasp_offset (m), independent of `noise`."""
    u = jax.random.uniform(state.info["rng"], (8,), minval=-1.0, maxval=1.0) * noise
    u_grasp = jax.random.uniform(jax.random.fold_in(state.info["rng"], _GRASP_STREAM), (), minval=-1.0, maxval=1.0)
    return {
        "grasp_dx": grasp_offset * u_grasp,
        "hover_z": 0.145 + 0.025 * u[0],
        "carry_z": 0.175 + 0.025 * u[1],
        "grasp_dz": 0.004 * u[2],
        "drop_off": 0.008 * u[3:5],
        "speed": V_MAX * (0.9 + 0.1 * u[5]),
        "approach": 0.55 + 0.05 * u[6],
    }


def intercept_point(c: jax.Array, v: jax.Array, p: jax.Array, speed: jax.Array, lead: float) -> jax.Array:
    """xy [2] where a point moving at `speed` from p meets the cup (c, v), plus `lead` seconds.

    Earliest t* >= 0 with |c + v t - p| = s t: (v.v - s^2) t^2 + 2 (c - p).v t + |c - p|^2 = 0; for
    |v| < s the leading coefficient is negative and the product of the roots <= 0, so the root taken
    is the non-negative one.
    """
    r0 = c - p
    a = jnp.minimum(jnp.dot(v, v) - speed**2, -1e-4)
    b = 2.0 * jnp.dot(r0, v)
    cc = jnp.dot(r0, r0)
    t = (-b - jnp.sqrt(jnp.maximum(b * b - 4 * a * cc, 0.0))) / (2 * a)
    return c + v * (jnp.maximum(t, 0.0) + lead)


def _move(sp, v_cur, target, v_target, vmax, dt):
    """Acceleration-limited profile of the TCP *set-point* towards a (moving) target -> next set-point [3].

    Planning on the set-point (not the measured TCP) avoids overshoot: the overdamped servo (zeta ~ 1.1)
    never passes its set-point. The measured TCP velocity stands in for the set-point's velocity (equal
    in steady motion); a moving target is led by the servo lag v kv / kp.
    """
    err = target + v_target * LAG - sp
    d = _norm(err)
    speed = jnp.minimum(jnp.minimum(vmax, jnp.sqrt(2.0 * A_MAX * d)), d / dt)
    v_des = _clip_norm(v_target + err / d * speed, vmax)
    v_cmd = v_cur + _clip_norm(v_des - v_cur, A_MAX * dt)
    # never step past the target in one control step
    step = v_cmd * dt
    step = _clip_norm(step, jnp.maximum(d, _norm(v_target) * dt))
    return sp + step


def pick_and_place(p, v_cur, q, g_prev, cup_pos, cup_vel, target_i, has_target, drop_xy, ep, dt):
    """The shared state machine -> (TCP target [3], target velocity [3], gripper closure [], speed cap []).

    p, v_cur [3]: TCP position/velocity; q: finger slide; g_prev: last gripper command;
    cup_pos, cup_vel [N, 3]; target_i: cup to pick; has_target: any cup left to pick;
    drop_xy [N, 2]: where each cup goes.
    """
    hh = assets.CUP_HALF_HEIGHT
    rel = cup_pos - p
    between = (_norm(rel[:, :2]) < 0.03) & (jnp.abs(rel[:, 2]) < 0.04)
    on_cup = (q < R_GRIP + 0.012) & (q > R_GRIP - 0.008)
    held = between & (g_prev > 0.5) & on_cup
    any_held = jnp.any(held)
    hi = jnp.argmax(held)
    zeros = jnp.zeros(3)

    # --- approach / descend / close (target cup)
    c, vc = cup_pos[target_i], cup_vel[target_i] * jnp.array([1.0, 1.0, 0.0])
    e = _norm(c[:2] - p[:2])
    # grasp point: the cup's axis, or off it along x (the fingers close along y) by the episode's
    # grasp_dx (`grasp_offset` demonstrations); the carry below aims the cup, not the TCP, either way
    grasp_xy = c[:2] + jnp.stack([ep["grasp_dx"], jnp.zeros(())])
    e_grasp = _norm(grasp_xy - p[:2])
    coarse = e_grasp < 0.04  # close enough to come down to the pre-grasp height
    fine = e_grasp < 0.015  # fingers (+-2 cm clearance along y) can pass the cup rim
    pre_z = CUP_TOP + 0.045  # fingertips 1.5 cm above the cup top
    grasp_z = c[2] + ep["grasp_dz"]
    hover_xy = intercept_point(c[:2], vc[:2], p[:2], ep["approach"], jnp.where(e > 0.1, 0.1, 0.0))
    low = p[2] < ep["hover_z"] - 0.03
    rise = jnp.concatenate([p[:2], ep["hover_z"][None]])
    hover = jnp.concatenate([hover_xy, ep["hover_z"][None]])
    follow = jnp.where(e < 0.1, 1.0, 0.0) * vc
    # the cup's current position; the velocity feed-forward in _move carries the TCP along with it
    pre = jnp.concatenate([jnp.where(p[2] > pre_z - 0.01, grasp_xy, p[:2]), jnp.array([pre_z])])
    descend = jnp.concatenate([grasp_xy, grasp_z[None]])
    at_grasp = (p[2] < grasp_z + 0.008) & (e_grasp < 0.012)
    aligned = coarse
    t_aligned = jnp.where(fine, descend, pre)

    opening = q < assets.FINGER_OPEN - 0.008
    t_open = jnp.where(aligned, t_aligned, jnp.where(low, rise, hover))
    v_open = jnp.where(aligned, vc, jnp.where(low, zeros, follow))
    g_open = jnp.where(fine & at_grasp, 1.0, 0.0)
    # fingers still opening after a release: hold still (rising now would drag the cup up)
    t_open = jnp.where(opening, p, t_open)
    v_open = jnp.where(opening, zeros, v_open)
    g_open = jnp.where(opening, 0.0, g_open)

    closing = (q > R_GRIP + 0.012) & (e_grasp < 0.025)
    t_close = jnp.where(closing, descend, rise)
    v_close = jnp.where(closing, vc, zeros)
    g_close = jnp.where(closing, 1.0, 0.0)

    # --- carry (held cup)
    ch = cup_pos[hi]
    # aim the cup (not the TCP) at the drop point: a cup held off-centre along the fingers keeps its offset
    d_xy = drop_xy[hi] + (p[:2] - ch[:2])
    clear = ch[2] - hh > assets.BASKET_RIM + 0.02
    over = _norm(d_xy - p[:2]) < 0.015
    lift = jnp.concatenate([jnp.where(clear, d_xy, p[:2]), ep["carry_z"][None]])
    lower = jnp.concatenate([d_xy, (p[2] - (ch[2] - hh - 0.002))[None]])
    t_carry = jnp.where(over, lower, lift)
    g_carry = jnp.where(over & (ch[2] - hh < 0.008), 0.0, 1.0)

    # --- idle: nothing left to pick
    t_idle = jnp.where(opening, p, rise)

    closed_cmd = g_prev > 0.5
    target = jnp.where(any_held, t_carry, jnp.where(~has_target, t_idle, jnp.where(closed_cmd, t_close, t_open)))
    v_target = jnp.where(any_held | ~has_target, zeros, jnp.where(closed_cmd, v_close, v_open))
    grip = jnp.where(any_held, g_carry, jnp.where(~has_target, 0.0, jnp.where(closed_cmd, g_close, g_open)))
    # slow down while carrying (less inertial load on the grasp)
    vmax = jnp.where(any_held, 0.8 * ep["speed"], ep["speed"])
    return target, v_target, grip, vmax, any_held


def _to_action(state: State, env: Env, target, v_target, grip, vmax, key, noise, random_prob, held):
    cfg = env.config
    qpos, qvel = state.data.qpos, state.data.qvel
    k_t, k_a, k_r, k_u = jax.random.split(key, 4)
    target = target + 0.003 * noise * jax.random.normal(k_t, (3,)) * jnp.array([1.0, 1.0, 0.3])
    sp = _move(state.info["setpoint"], qvel[:3], target, v_target, vmax, cfg.ctrl_dt)
    dpos = (sp - state.info["setpoint"]) / cfg.action_scale
    dpos = dpos + 0.03 * noise * jax.random.normal(k_a, (3,)) * jnp.where(held, 0.3, 1.0)
    expert = jnp.concatenate([jnp.clip(dpos, -1.0, 1.0), gripper.down_rot6d(), grip[None]])
    ku1, ku2, ku3 = jax.random.split(k_u, 3)
    rand = jnp.concatenate([
        jax.random.uniform(ku1, (3,), minval=-1.0, maxval=1.0),
        jax.random.normal(ku2, (6,)),
        jax.random.uniform(ku3, (1,)),
    ])
    use_random = jax.random.uniform(k_r) < random_prob
    return jnp.where(use_random, rand, expert).astype(jnp.float32)


def conveyor_expert(env: Env, state: State, key: jax.Array, noise=1.0, random_prob=0.0, grasp_offset=0.0) -> jax.Array:
    cfg, n = env.config, env.config.n_cups
    qpos, qvel, info = state.data.qpos, state.data.qvel, state.info
    cups = [gripper.cup_state(qpos, qvel, i) for i in range(n)]
    pos = jnp.stack([c[0] for c in cups])
    vel = jnp.stack([c[2] for c in cups])
    rzz = jnp.stack([c[3] for c in cups])
    ep = _episode_params(state, noise, grasp_offset)
    cand = info["active"] & ~info["delivered"] & ~env.in_basket(pos) & (pos[:, 0] < cfg.x_fail) & (rzz > 0.5)
    target_i = jnp.argmax(jnp.where(cand, pos[:, 0], -jnp.inf))
    # two cups side by side in the basket (along x), so the second drop does not land on the first
    offs = (jnp.arange(n) - (n - 1) / 2.0) * 0.08 / max(n - 1, 1)
    drop = info["goal"] + jnp.stack([offs, jnp.zeros(n)], -1) + ep["drop_off"]
    target, v_target, grip, vmax, held = pick_and_place(
        qpos[:3], qvel[:3], qpos[6], info["grip"], pos, vel, target_i, jnp.any(cand), drop, ep, cfg.ctrl_dt)
    return _to_action(state, env, target, v_target, grip, vmax, key, noise, random_prob, held)


def cup_place_expert(env: Env, state: State, key: jax.Array, noise=1.0, random_prob=0.0, grasp_offset=0.0) -> jax.Array:
    cfg = env.config
    qpos, qvel, info = state.data.qpos, state.data.qvel, state.info
    pos, _, vel, rzz = gripper.cup_state(qpos, qvel, 0)
    ep = _episode_params(state, noise, grasp_offset)
    drop = (info["goal"] + 0.5 * ep["drop_off"])[None]
    # placed well enough: leave it (retreat) instead of re-grasping; the success check does the rest
    placed = (_norm(pos[:2] - info["goal"]) < 0.75 * cfg.success_radius) & (rzz > 0.95) & (pos[2] < assets.CUP_HALF_HEIGHT + 0.01)
    placed = placed & (info["grip"] < 0.5)
    target, v_target, grip, vmax, held = pick_and_place(
        qpos[:3], qvel[:3], qpos[6], info["grip"], pos[None], vel[None], 0, ~placed, drop, ep, cfg.ctrl_dt)
    return _to_action(state, env, target, v_target, grip, vmax, key, noise, random_prob, held)


_EXPERTS = {"conveyor_cup": conveyor_expert, "cup_place": cup_place_expert}


# Largest grasp_offset accepted: the held-cup check wants the cup within 3 cm of the TCP, and a cylinder
# of radius 3.5 cm squeezed 2 cm off its axis is held by little more than friction.
MAX_GRASP_OFFSET = 0.02


def make_expert(env: Env, grasp_offset: float = 0.0):
    """expert(state, key, noise=1.0, random_prob=0.0) -> action [10] for `env` (one cached function per
    (env, grasp_offset), so rollouts built on it share their compiled programs).

    grasp_offset (m, default 0): each episode grasps the cup off its axis along x (across the fingers'
    closing direction) by a uniform draw in +- grasp_offset, fixed by info["rng"], and carries it to the
    goal aimed by the cup, not the TCP. A learned policy's grasp lands off-centre like this; clean
    demonstrations (offset std 0.4 mm) never show how the placement compensates for it. Demonstrations
    made this way did not train a better policy on the CPU (README, Task results; `envs.demos.generate`).
    """
    if env.name not in _EXPERTS:
        raise ValueError(f"no scripted expert for env {env.name!r}; available: {', '.join(_EXPERTS)}")
    grasp_offset = float(grasp_offset)
    if not 0.0 <= grasp_offset <= MAX_GRASP_OFFSET:
        raise ValueError(f"grasp_offset must lie in [0, {MAX_GRASP_OFFSET}] m; got {grasp_offset!r}")
    return _cached_expert(env, grasp_offset)  # one cache key however the offset was passed


@functools.lru_cache(maxsize=None)
def _cached_expert(env: Env, grasp_offset: float):
    fn = _EXPERTS[env.name]

    def expert(state: State, key: jax.Array, noise=1.0, random_prob=0.0) -> jax.Array:
        return fn(env, state, key, jnp.asarray(noise, jnp.float32), jnp.asarray(random_prob, jnp.float32),
                  grasp_offset)

    return expert
