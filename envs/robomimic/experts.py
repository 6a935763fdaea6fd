"""Scripted waypoint experts for RoboMimic Lift, Can, Square and Transport over robosuite's OSC_POSE
controller, and the recording of one expert episode in RoboMimic's dataset layout.

    out = record_episode(env, "lift", seed=3, horizon=400, post_success_steps=10)
    out: obs {key: [T, size]}, actions [T, 7] ([T, 14] for Transport), rewards [T], dones [T], states [T, S] (MuJoCo's flat state
         before each step), model_file (the episode's MJCF, RoboMimic's per-demo attribute), success,
         success_step

The expert reads the true object pose from the simulator (it is the data generator, not a policy) and
commands the OSC controller's delta actions: position error / 5 cm (the controller's output_max at
input 1), clipped to a per-episode speed, and the axis-angle error to the start orientation (gripper
pointing down, turned about z where a waypoint says so) / 0.5 rad. A waypoint counts as reached after
SETTLE_STEPS steps inside its tolerance (not when the arm passes through it at speed), or is left after
a time-out when contact blocks it. Waypoints:
  Lift:   above the cube -> down to it -> close -> lift 20 cm.
  Can:    above the can -> down to it -> close -> up -> above the can's target quarter of bin 2 ->
          lower -> open -> up (the task counts the can placed once the gripper has left it).
  Square: turn the fingers across the nut's handle -> above the handle -> down -> close -> up 12 cm ->
          carry the nut's centre 4 cm above the square peg while turning its square onto the peg's
          axes (handle toward the robot or to a side: beyond the peg it is out of reach) -> lower it to
          the table -> open -> up. Near the peg the nut's remaining xy miss is integrated into the
          target: the OSC settles millimetres short under the nut's load and the peg leaves 6.75 mm.
Each episode draws its own speed, grasp height and hover height (`seed`), so the demonstrations differ
beyond their start states.

Transport (TwoArmTransport, two Pandas facing each other across two tables) is `TransportExpert`:
robot0 lifts the lid off the start bin and sets it on the table, takes the hammer by its handle and holds
it out over the gap; robot1 meanwhile drops the trash cube from the target bin into the trash bin, then
takes the hammer from robot0 and puts it in the target bin.
"""

from __future__ import annotations

import numpy as np

SINGLE_ARM = ("lift", "can", "square")
SCRIPTED = SINGLE_ARM + ("transport",)
POS_SCALE = 0.05  # m per unit action (OSC_POSE output_max)
ROT_SCALE = 0.5   # rad per unit action
OPEN, CLOSE = -1.0, 1.0
PHASE_STEPS = 40  # control steps (2 s) before a waypoint that cannot be reached is left
SETTLE_STEPS = 3  # consecutive steps within a waypoint's tolerance that count as reaching it


def _axis_angle(r_err: np.ndarray) -> np.ndarray:
    """Axis-angle vector [3] of a rotation matrix (world frame error target @ current.T)."""
    cos = np.clip((np.trace(r_err) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r_err[2, 1] - r_err[1, 2], r_err[0, 2] - r_err[2, 0], r_err[1, 0] - r_err[0, 1]])
    return axis / (2 * np.sin(angle)) * angle


class ArmScript:
    """One arm's phase machine over waypoints: per-episode speed, grasp height and hover height, and the
    OSC delta action toward a waypoint. `robot` indexes `env.robots` (0 for the single-arm tasks)."""

    def __init__(self, env, rng: np.random.Generator, robot: int = 0):
        self.robot, self.rng = robot, rng
        self.speed = rng.uniform(0.5, 0.8)            # max |position action| (x 5 cm per step)
        self.grasp_dz = rng.uniform(-0.005, 0.005)    # grasp height offset
        self.hover = rng.uniform(0.06, 0.10)          # approach height above the object
        self.gain = 1.0
        self.bias = np.zeros(3)  # Square: integral of the nut's xy error over the peg (see _square_action)
        self.r_goal = self._eef_rot(env)
        self.phase, self.count, self.within = 0, 0, 0

    # -- simulator reads (of robot `self.robot`) --------------------------------------------------
    def _eef_pos(self, env) -> np.ndarray:
        return np.array(env.sim.data.site_xpos[env.robots[self.robot].eef_site_id["right"]])

    def _eef_rot(self, env) -> np.ndarray:
        return np.array(env.sim.data.site_xmat[env.robots[self.robot].eef_site_id["right"]]).reshape(3, 3)

    def _move(self, env, target: np.ndarray, grip: float) -> tuple[np.ndarray, float]:
        err = target - self._eef_pos(env)
        dpos = np.clip(self.gain * err / POS_SCALE, -self.speed, self.speed)
        drot = np.clip(_axis_angle(self.r_goal @ self._eef_rot(env).T) / ROT_SCALE, -1, 1)
        return np.concatenate([dpos, drot, [grip]]), float(np.linalg.norm(err))


    def _follow(self, env, plan) -> np.ndarray:
        """Step toward plan[phase] = (target [3] or None, grip, tol, hold[, gate]); returns the [7] action.

        gate (default True): the waypoint is not left before it holds; it makes one arm wait for the
        other (Transport's hand-over)."""
        target, grip, tol, hold, *rest = plan[min(self.phase, len(plan) - 1)]
        gate = rest[0] if rest else True
        if target is None:  # hold still while the fingers move
            if not hasattr(self, "_held") or self.count == 0:
                self._held = self._eef_pos(env)
            a, _ = self._move(env, self._held, grip)
            self._advance(self.count + 1 >= hold and gate)
            return a
        a, err = self._move(env, target, grip)
        # a waypoint is reached once within `tol` for SETTLE_STEPS steps in a row (passing through it at
        # speed does not count), or given up on after `hold` (default PHASE_STEPS) steps: blocked by
        # contact (the fingers on the bin floor or the table)
        self.within = self.within + 1 if tol is not None and err < tol else 0
        reached = tol is not None and (self.within >= SETTLE_STEPS or self.count >= (hold or PHASE_STEPS))
        self._advance(reached and gate and self.phase < len(plan) - 1)
        return a

    def _turn_fingers(self, env, yaw: float) -> None:
        """Aim the fingers' closing axis along world yaw `yaw`, the smallest turn about z from the current
        orientation (the gripper is symmetric under a half turn). The Panda's fingers slide along the
        eef site's x axis (measured: the finger bodies' offset is +-x of `grip_site`)."""
        r = self._eef_rot(env)
        self.r_goal = _rot_z(_wrap(yaw - np.arctan2(r[1, 0], r[0, 0]), np.pi)) @ r

    def _advance(self, done: bool) -> None:
        if done:
            self.phase, self.count, self.within = self.phase + 1, 0, 0
        else:
            self.count += 1


class WaypointExpert(ArmScript):
    """The single-arm tasks' expert (Lift, Can, Square); `action(env)` -> [7] OSC delta action."""

    def __init__(self, env, task: str, rng: np.random.Generator):
        if task not in SINGLE_ARM:
            raise ValueError(f"no single-arm scripted expert for RoboMimic task {task!r}; scripted: "
                             f"{', '.join(SINGLE_ARM)}")
        super().__init__(env, rng)
        self.task = task

    def _object_pos(self, env) -> np.ndarray:
        if self.task == "lift":
            return np.array(env.sim.data.body_xpos[env.cube_body_id])
        return np.array(env.sim.data.body_xpos[env.obj_body_id[env.objects[env.object_id].name]])

    # -- Square ---------------------------------------------------------------------------------
    def _nut(self, env):
        """(centre [3], handle [3], yaw of the nut's x axis) of the square nut."""
        body = env.obj_body_id[env.nuts[env.nut_id].name]
        rot = np.array(env.sim.data.body_xmat[body]).reshape(3, 3)
        handle = np.array(env.sim.data.site_xpos[env.object_site_ids[env.nut_id]])
        return np.array(env.sim.data.body_xpos[body]), handle, float(np.arctan2(rot[1, 0], rot[0, 0]))

    def _square_action(self, env) -> np.ndarray:
        centre, handle, yaw = self._nut(env)
        eef = self._eef_pos(env)
        peg = np.array(env.sim.data.body_xpos[env.peg1_body_id])
        if self.phase == 0:  # choose the grasp yaw once: the eef's y axis to the nut's yaw + 90 degrees, so
            # the fingers (they close along the eef's x axis) close along the nut's x axis, on its handle
            r = self._eef_rot(env)
            finger = np.arctan2(r[1, 1], r[0, 1])
            turn = _wrap(yaw + np.pi / 2 - finger, np.pi)  # the gripper is symmetric under a half turn
            self.r_goal = _rot_z(turn) @ self._eef_rot(env)
            self.phase, self.count = 1, 0
        if self.phase == 5 and self.count == 0:
            # carrying: turn the nut's square onto the peg's axes with its handle toward the robot or to
            # a side (the handle beyond the peg, at +x, is out of the arm's reach), the smallest turn
            turns = [_wrap(h - yaw, 2 * np.pi) for h in (np.pi, np.pi / 2, -np.pi / 2)]
            self.r_goal = _rot_z(min(turns, key=abs)) @ self._eef_rot(env)
        offset = eef - centre  # where the nut hangs from the gripper, kept while carrying
        if self.phase in (5, 6):
            # the OSC settles millimetres short of a goal under the nut's load and the peg leaves 6.75 mm:
            # integrate the remaining xy error once the nut is near the peg
            miss = np.array([peg[0] - centre[0], peg[1] - centre[1], 0.0])
            if np.linalg.norm(miss) < 0.02:
                self.bias = np.clip(self.bias + 0.2 * miss, -0.02, 0.02)
            offset = offset + self.bias
        above = peg[2] + 0.1 + 0.04  # peg top + 4 cm, for the nut's centre
        plan = [
            None,
            (handle + [0, 0, self.hover], OPEN, 0.008, None),
            (handle + [0, 0, self.grasp_dz], OPEN, 0.005, None),
            (None, CLOSE, None, 8),
            (handle + [0, 0, 0.12], CLOSE, 0.02, None),
            (np.array([peg[0], peg[1], above]) + offset, CLOSE, 0.004, 3 * PHASE_STEPS),  # a long carry
            (np.array([peg[0], peg[1], env.table_offset[2] + 0.02]) + offset, CLOSE, 0.01, None),
            (None, OPEN, None, 8),
            (handle + [0, 0, 0.15], OPEN, None, None),
        ]
        return self._follow(env, plan)

    def action(self, env) -> np.ndarray:
        if self.task == "square":
            return self._square_action(env)
        obj = self._object_pos(env)
        if self.task == "lift":
            plan = [  # (target, grip, reached-when error below / after steps)
                (obj + [0, 0, self.hover], OPEN, 0.01, None),
                (obj + [0, 0, self.grasp_dz], OPEN, 0.006, None),
                (None, CLOSE, None, 8),
                (obj + [0, 0, 0.25], CLOSE, None, None),
            ]
        else:
            place = np.array(env.target_bin_placements[env.object_id])
            plan = [  # the can's centre is 3 cm above the bin floor: grasp 1.5 cm above it
                (obj + [0, 0, self.hover], OPEN, 0.01, None),
                (obj + [0, 0, 0.015 + self.grasp_dz], OPEN, 0.008, None),
                (None, CLOSE, None, 8),
                (np.array([obj[0], obj[1], place[2] + 0.25]), CLOSE, 0.03, 3 * PHASE_STEPS),
                (place + [0, 0, 0.25], CLOSE, 0.015, 3 * PHASE_STEPS),  # a long carry: no early give-up
                (place + [0, 0, 0.15], CLOSE, 0.015, None),
                (None, OPEN, None, 8),
                (place + [0, 0, 0.30], OPEN, None, None),
            ]
        return self._follow(env, plan)


class TransportExpert:
    """TwoArmTransport (arms opposed across two tables): `action(env)` -> [14], robot0's 7 then robot1's.

    robot0 (start table, y < 0): lid handle -> lift the lid off the start bin -> set it down beside the
    bin -> the hammer's handle, on robot0's side of its centre -> lift -> present the hammer over the gap
    between the tables, handle along y -> wait for robot1's grasp -> open -> back off.
    robot1 (target table, y > 0): the trash cube in the target bin -> lift -> over the trash bin -> lower
    -> open -> straight up out of the bin -> wait above the gap for the hammer -> grasp the handle on its
    own side of the centre -> wait for robot0 to let go -> carry over the target bin -> lower -> open -> up.
    The two arms run their own waypoint machines; gates make robot1 wait for the presented hammer and
    robot0 wait for robot1's closed fingers.

    The bins stand close to the arms' bases (y = +-0.45, the bases at +-0.81), where the Panda's elbow is
    nearly folded (joint 4 near its -3.07 limit): there an arm that turns its fingers about z or moves
    sideways while low winds its forearm and wrist (joints 5 and 6) round, and can run them or its elbow
    into a limit, where the OSC stalls. So each arm first rises straight to SAFE_Z with its orientation
    kept and turns its fingers only on the traverse at SAFE_Z (measured on seeds 0..23: robot1 heading for
    the gap straight out of the trash bin, and robot0 turning while it rose from the lid, stalled that way
    in 5 of 24 episodes)."""

    HANDOFF = np.array([0.0, 0.0, 1.02])  # the hammer's centre while it changes hands (between the tables)
    GRIP_OFFSET = 0.06  # each hand holds the handle this far from its centre, robot0 on its side, robot1 on its
    SAFE_Z = 1.08  # travel height: the bins' walls end at 0.956, the lid's handle sits at 0.975

    def __init__(self, env, rng: np.random.Generator):
        self.arms = (ArmScript(env, rng, 0), ArmScript(env, rng, 1))
        self.arms[0].speed = self.arms[1].speed = rng.uniform(0.5, 0.7)
        self.lid_drop = np.array([-0.2, -0.45, 0.0]) + [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0]
        self.init = True

    @staticmethod
    def _payload(env):
        """(centre [3], unit handle axis toward the head [3]) of the hammer."""
        t = env.transport
        body = env.sim.model.body_name2id(t.payload.root_body)
        rot = np.array(env.sim.data.body_xmat[body]).reshape(3, 3)
        head = np.array(env.sim.data.geom_xpos[env.sim.model.geom_name2id("payload_head")])
        centre = np.array(env.sim.data.body_xpos[body])
        axis = rot[:, 2] if np.dot(rot[:, 2], head - centre) > 0 else -rot[:, 2]
        return centre, axis

    def _latch(self, key: str, arm: ArmScript, value: np.ndarray) -> np.ndarray:
        """`value` as it was on the first step of `arm`'s current phase (targets that move with a held
        object would otherwise run away with it)."""
        if arm.count == 0 or key not in self.marks:
            self.marks[key] = np.array(value)
        return self.marks[key]

    def action(self, env) -> np.ndarray:
        a0, a1 = self.arms
        centre, axis = self._payload(env)
        if self.init:  # fingers across the lid handle (long along y) and across the trash cube's side
            self.marks = {"lid": self._site(env, "lid_handle_pos")}
            a0._turn_fingers(env, 0.0)
            tq = np.array(env.transport.trash_quat)  # (x, y, z, w)
            a1._turn_fingers(env, 2 * np.arctan2(tq[2], tq[3]))
            self.init = False
        lid = self.marks["lid"]
        trash = self._site(env, "trash_pos")
        trash_bin, target_bin = self._site(env, "trash_bin_pos"), self._site(env, "target_bin_pos")
        # the handle's direction toward robot1 (either end may carry the head): robot0 holds the handle on
        # its own side of the centre, robot1 on the other, and the hand-over turns it onto +y, a turn of
        # at most 90 degrees (turning a head that faces robot0 round to robot1 runs the wrist into its limit)
        axis = axis if axis[1] >= 0 else -axis
        handle_yaw = float(np.arctan2(axis[1], axis[0]))
        if a0.phase == 8 and a0.count == 0:  # fingers across the hammer's handle, turned at SAFE_Z (not rising)
            a0._turn_fingers(env, handle_yaw + np.pi / 2)
        if a0.phase == 11 and a0.count == 0:  # lifting: turn the handle onto +y for the hand-over
            a0.r_goal = _rot_z(np.pi / 2 - handle_yaw) @ a0._eef_rot(env)
        if a1.phase == 8 and a1.count == 0:  # fingers across a handle along y, turned at SAFE_Z (not rising)
            a1._turn_fingers(env, 0.0)
        tail = centre - self.GRIP_OFFSET * axis  # robot0's grip on the handle
        nose = centre + self.GRIP_OFFSET * axis  # robot1's
        eef0 = a0._eef_pos(env)
        safe = self.SAFE_Z
        flat = np.array([1.0, 1.0, 0.0])
        # bins and the lid are left and entered vertically: moving down while moving sideways catches
        # the fingers (or the lid's plate) on the bin walls
        plan0 = [
            (lid + [0, 0, a0.hover], OPEN, 0.01, None),                          # 0 above the lid handle
            (lid + [0, 0, -0.005], OPEN, 0.006, None),                           # 1 down to it
            (None, CLOSE, None, 8),                                              # 2 close
            (lid + [0, 0, 0.15], CLOSE, 0.02, None),                             # 3 lift the lid clear
            (self.lid_drop * flat + [0, 0, lid[2] + 0.15], CLOSE, 0.02, 2 * PHASE_STEPS),  # 4 beside the bin
            (self.lid_drop * flat + [0, 0, 0.87], CLOSE, 0.015, None),           # 5 down to the table
            (None, OPEN, None, 10),                                              # 6 let go of the lid
            (self._latch("up0", a0, eef0) * flat + [0, 0, safe], OPEN, 0.03, None),  # 7 straight up
            (tail * flat + [0, 0, safe], OPEN, 0.01, 2 * PHASE_STEPS),           # 8 above the tail, turning
            (tail + [0, 0, a0.grasp_dz], OPEN, 0.006, 2 * PHASE_STEPS),          # 9 down to it (25 cm)
            (None, CLOSE, None, 8),                                              # 10 close
            (self._latch("lift0", a0, eef0) * flat + [0, 0, safe], CLOSE, 0.02, None),  # 11 lift the hammer
            (self.HANDOFF - [0, self.GRIP_OFFSET, 0] + (eef0 - tail), CLOSE, 0.01, 4 * PHASE_STEPS,
             a1.phase >= 11),                                                    # 12 present; wait for robot1
            (None, OPEN, None, 10),                                              # 13 let go
            (self.HANDOFF + [0, -0.3, 0.12], OPEN, None, None),                   # 14 back off
        ]
        plan1 = [
            (trash * flat + [0, 0, safe], OPEN, 0.01, None),                     # 0 above the trash
            (trash + [0, 0, a1.grasp_dz], OPEN, 0.006, 2 * PHASE_STEPS),         # 1 down to it (25 cm)
            (None, CLOSE, None, 8),                                              # 2 close
            (self._latch("trash", a1, trash) * flat + [0, 0, safe], CLOSE, 0.02, None),  # 3 lift
            (trash_bin * flat + [0, 0, safe], CLOSE, 0.02, 2 * PHASE_STEPS),     # 4 over the trash bin
            (trash_bin * flat + [0, 0, 0.95], CLOSE, 0.015, None),               # 5 lower (a cube dropped from
            (None, OPEN, None, 10),                                              # 6 higher bounced out); drop it
            (trash_bin * flat + [0, 0, safe], OPEN, 0.02, None),                 # 7 straight up out of the bin
            (self.HANDOFF + [0, self.GRIP_OFFSET, 0.12], OPEN, 0.02, 8 * PHASE_STEPS,
             a0.phase == 12 and a0.within >= SETTLE_STEPS),                      # 8 wait above the gap, turning
            (nose + [0, 0, a1.grasp_dz], OPEN, 0.006, None),                     # 9 down onto the handle
            (None, CLOSE, None, 8),                                              # 10 close
            (None, CLOSE, None, 4, a0.phase >= 14),                              # 11 hold until robot0 lets go
            (target_bin * flat + [0, 0, safe], CLOSE, 0.02, 3 * PHASE_STEPS),    # 12 carry
            (target_bin * flat + [0, 0, 0.95], CLOSE, 0.015, None),              # 13 lower into the bin
            (None, OPEN, None, 10),                                              # 14 let go
            (target_bin * flat + [0, 0, safe + 0.05], OPEN, None, None),         # 15 up
        ]
        return np.concatenate([a0._follow(env, plan0), a1._follow(env, plan1)])

    @staticmethod
    def _site(env, name: str) -> np.ndarray:
        return np.array(getattr(env.transport, name))


def _wrap(angle: float, period: float) -> float:
    """angle folded into [-period / 2, period / 2)."""
    return float((angle + period / 2) % period - period / 2)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_expert(env, task: str, rng: np.random.Generator):
    """The scripted expert of `task`: an object with `action(env)` -> the env's action vector."""
    if task == "transport":
        return TransportExpert(env, rng)
    return WaypointExpert(env, task, rng)


def record_episode(env, task: str, *, seed: int, horizon: int, post_success_steps: int = 10,
                   obs_keys: tuple[str, ...] | None = None) -> dict:
    """One scripted episode from the start state of `seed` (suite.reset), RoboMimic-layout arrays.

    obs_keys: the dataset keys recorded (None: every low-dim key robosuite gives, 'object-state' named
    'object', the '*proprio-state' concatenations left out). Ends `post_success_steps` after the first
    success, or at `horizon` (then success is False)."""
    from envs.robomimic import suite

    raw = suite.reset(env, seed)
    model_file = env.sim.model.get_xml()
    keys = obs_keys or tuple(sorted(next((a for a, b in suite.OBS_ALIASES.items() if b == k), k)
                                    for k, v in raw.items() if np.ndim(v) == 1 and not k.endswith("proprio-state")))
    expert = make_expert(env, task, np.random.default_rng([seed, 1]))
    obs = {k: [] for k in keys}
    actions, rewards, states = [], [], []
    success_step = None
    for t in range(horizon):
        for k, v in suite.dataset_obs(raw, keys).items():
            obs[k].append(v)
        states.append(suite.flat_state(env))
        a = expert.action(env)
        raw, r, _, _ = env.step(a)
        actions.append(a.astype(np.float32))
        rewards.append(float(env._check_success()))
        if success_step is None and rewards[-1] > 0:
            success_step = t
        if success_step is not None and t >= success_step + post_success_steps:
            break
    n = len(actions)
    dones = np.zeros(n, np.int64)
    dones[-1] = 1
    return {"obs": {k: np.stack(v) for k, v in obs.items()}, "actions": np.stack(actions),
            "rewards": np.asarray(rewards, np.float32), "dones": dones, "states": np.stack(states),
            "model_file": model_file, "success": success_step is not None, "success_step": success_step}
