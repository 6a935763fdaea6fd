"""MJCF scenes for the single-arm tasks, composed in code (nothing is read from disk or the network).

Layout (world frame, metres): z up, origin on the table surface; the belt runs along +x through the
origin. Every scene holds:
- one world plane (table and belt are the same plane; MJX-JAX 3.17 has no moving planes),
- a floating parallel gripper (slide x/y/z, hinges yaw/pitch/roll, two coupled slide fingers), whose
  rotation centre is the tool centre point (TCP) so the x/y/z slide positions *are* the TCP position,
- `n_cups` free cylinder cups,
- visual-only geoms (belt, basket, coaster): contype/conaffinity 0 and not in the pair list, so MJX
  never builds a collision function for them (cylinder-box and cylinder-mesh are unsupported in MJX).

Collisions come only from the explicit `<pair>` list (cup-floor, cup-fingers, cup-palm, cup-cup), which
keeps the contact count static and small (MJX pads every candidate pair).

MuJoCo Warp (`impl='warp'`) collides cylinders with boxes and honours `surfacevel`, so its scenes can
be truer (`true_cylinders`): the cup's floor contact is the cylinder itself rather than the thin box
inscribed in its base, and the conveyor's belt can be a real, collidable box whose `surfacevel` moves
the cups (`belt_speed`), its top BELT_TOP above the table plane so a cup on the belt touches only the
belt (the plane contact is 2 mm clear).
"""

from __future__ import annotations

CUP_RADIUS = 0.035
CUP_HALF_HEIGHT = 0.05
CUP_MASS = 0.1
BASE_HALF = CUP_RADIUS / 2**0.5  # the floor-contact box's corners lie on the cup's bottom rim

# Gripper geometry in the hand frame (hand z = approach direction; it points down at the home pose).
FINGER_RADIUS = 0.01
FINGER_OPEN = 0.065  # finger slide at fully open: inner surface 5.5 cm from the TCP axis
FINGER_CLOSED_TARGET = -0.04  # set-point beyond contact so the 30 N force limit sets the grip force
FINGER_TIP = 0.02  # fingertips 2 cm below the TCP
# Finger pads: two horizontal capsules per finger (axis along hand x). A vertical round finger pinching a
# round cup pushes it out sideways once it is off-centre (the contact normal tilts with the offset) and
# the soft contacts let it creep out within seconds; a horizontal pad keeps the normal along the closing
# axis for offsets up to +-PAD_HALF, and two pads at different heights resist the cup swinging.
PAD_HALF = 0.018
PAD_Z = (-0.012, 0.01)
PALM_Z = -0.075  # palm capsule 7.5 cm above the TCP, clear of the cup top when grasping at the centre

# Position-servo gains (kp, kv) of the TCP slides; the experts feed forward the lag v * kv / kp.
SLIDE_KP, SLIDE_KV = 4000.0, 150.0
HINGE_KP, HINGE_KV = 200.0, 10.0
FINGER_KP, FINGER_FORCE = 400.0, 30.0

# Conveyor layout.
BELT_HALF_WIDTH = 0.1
BELT_X = (-1.2, 1.4)
BASKET_CENTER = (0.15, 0.27)
BASKET_HALF = 0.09
BASKET_RIM = 0.06
COASTER_RADIUS = 0.045
BELT_TOP = 0.002  # m, top of the collidable surfacevel belt above the table plane (Warp scenes only)
BELT_HALF_THICKNESS = 0.005

_CONTACT = 'solref="0.01 1" solimp="0.95 0.99 0.001"'


def _cup_bodies(n_cups: int) -> str:
    colors = ["0.85 0.25 0.2 1", "0.2 0.45 0.85 1", "0.25 0.7 0.3 1", "0.8 0.7 0.2 1"]
    out = []
    for i in range(n_cups):
        out.append(
            f'<body name="cup{i}" pos="{-1.5 - 0.2 * i} -0.6 {CUP_HALF_HEIGHT}">'
            f'<freejoint name="cup{i}"/>'
            f'<geom name="cup{i}" type="cylinder" size="{CUP_RADIUS} {CUP_HALF_HEIGHT}" mass="{CUP_MASS}" '
            f'rgba="{colors[i % len(colors)]}" contype="0" conaffinity="0"/>'
            # Floor contact through a thin box inscribed in the base (box-plane is robust in MJX):
            # MJX 3.17's plane_cylinder picks its contact directions from a float32 near-zero vector
            # when the cup stands upright with some yaw, and lifts the cup ~9 mm at yaw ~ +-2 rad.
            f'<geom name="cup{i}_base" type="box" size="{BASE_HALF} {BASE_HALF} 0.004" '
            f'pos="0 0 {-CUP_HALF_HEIGHT + 0.004}" mass="0" rgba="{colors[i % len(colors)]}" '
            'contype="0" conaffinity="0" group="3"/>'
            "</body>"
        )
    return "\n".join(out)


def _pairs(n_cups: int, floor_condim: int, cup_cup: bool = True, true_cylinders: bool = False,
           belt: bool = False) -> str:
    """The explicit contact pairs; cup_cup=False leaves out the cylinder-cylinder cup pairs (MJX tests
    every listed pair every substep whether or not the cups are near each other). true_cylinders: the
    floor touches the cup cylinder instead of its inscribed base box (Warp only: MJX-JAX's
    plane-cylinder lifts a yawed upright cup); belt: a cup-belt pair (cylinder-box: Warp only)."""
    out = []
    floor_geom = "" if true_cylinders else "_base"
    for i in range(n_cups):
        cup = f"cup{i}"
        # condim 1 (frictionless) when the belt friction is emulated by xfrc_applied, else table friction.
        # Default (softer) solref/solimp here: the stiff grasp parameters made a standing cup rock in float32.
        out.append(f'<pair geom1="floor" geom2="{cup}{floor_geom}" condim="{floor_condim}" friction="1 1 0.005 0.0001 0.0001"/>')
        if belt:
            out.append(f'<pair geom1="belt" geom2="{cup}" condim="3" friction="1 1 0.005 0.0001 0.0001"/>')
        for g in ("finger_l_pad0", "finger_l_pad1", "finger_r_pad0", "finger_r_pad1"):
            out.append(f'<pair geom1="{g}" geom2="{cup}" condim="3" friction="1.5 1.5 0.005 0.0001 0.0001" {_CONTACT}/>')
        out.append(f'<pair geom1="palm" geom2="{cup}" condim="3" friction="1 1 0.005 0.0001 0.0001" {_CONTACT}/>')
        for j in range(i + 1, n_cups if cup_cup else 0):
            out.append(f'<pair geom1="{cup}" geom2="cup{j}" condim="3" friction="0.5 0.5 0.005 0.0001 0.0001" {_CONTACT}/>')
    return "\n".join(out)


def _gripper() -> str:
    inert = 'diaginertia="2e-3 2e-3 2e-3"'
    return f"""
<body name="gripper" pos="0 0 0" gravcomp="1">
  <joint name="tcp_x" type="slide" axis="1 0 0" ref="0"/>
  <joint name="tcp_y" type="slide" axis="0 1 0"/>
  <joint name="tcp_z" type="slide" axis="0 0 1"/>
  <inertial pos="0 0 0" mass="0.6" {inert}/>
  <body name="yaw_link" gravcomp="1">
    <joint name="yaw" type="hinge" axis="0 0 1" armature="0.01"/>
    <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
    <body name="pitch_link" gravcomp="1">
      <joint name="pitch" type="hinge" axis="0 1 0" armature="0.01"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
      <body name="roll_link" gravcomp="1">
        <joint name="roll" type="hinge" axis="1 0 0" armature="0.01"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
        <body name="hand" quat="0 1 0 0" gravcomp="1">
          <inertial pos="0 0 {PALM_Z}" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
          <site name="tcp" pos="0 0 0" size="0.006" rgba="1 1 0 1" group="2"/>
          <geom name="palm" type="capsule" fromto="0 -0.08 {PALM_Z} 0 0.08 {PALM_Z}" size="0.012"
                rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>
          <geom name="wrist" type="capsule" fromto="0 0 {PALM_Z - 0.012} 0 0 {PALM_Z - 0.09}" size="0.02"
                rgba="0.85 0.85 0.87 1" contype="0" conaffinity="0"/>
          <body name="finger_l" gravcomp="1">
            <joint name="finger_l" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" armature="0.01"/>
            <inertial pos="0 0 -0.02" mass="0.03" diaginertia="2e-5 2e-5 2e-5"/>
            <geom name="finger_l" type="capsule" fromto="0 0 {PALM_Z + 0.01} 0 0 {PAD_Z[0] - 0.012}" size="0.006"
                  rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0"/>
            <geom name="finger_l_pad0" type="capsule" fromto="-{PAD_HALF} 0 {PAD_Z[0]} {PAD_HALF} 0 {PAD_Z[0]}"
                  size="{FINGER_RADIUS}" rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0"/>
            <geom name="finger_l_pad1" type="capsule" fromto="-{PAD_HALF} 0 {PAD_Z[1]} {PAD_HALF} 0 {PAD_Z[1]}"
                  size="{FINGER_RADIUS}" rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0"/>
          </body>
          <body name="finger_r" gravcomp="1">
            <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" armature="0.01"/>
            <inertial pos="0 0 -0.02" mass="0.03" diaginertia="2e-5 2e-5 2e-5"/>
            <geom name="finger_r" type="capsule" fromto="0 0 {PALM_Z + 0.01} 0 0 {PAD_Z[0] - 0.012}" size="0.006"
                  rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0"/>
            <geom name="finger_r_pad0" type="capsule" fromto="-{PAD_HALF} 0 {PAD_Z[0]} {PAD_HALF} 0 {PAD_Z[0]}"
                  size="{FINGER_RADIUS}" rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0"/>
            <geom name="finger_r_pad1" type="capsule" fromto="-{PAD_HALF} 0 {PAD_Z[1]} {PAD_HALF} 0 {PAD_Z[1]}"
                  size="{FINGER_RADIUS}" rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0"/>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""


def _actuators() -> str:
    slide = f'kp="{SLIDE_KP}" kv="{SLIDE_KV}"'
    hinge = f'kp="{HINGE_KP}" kv="{HINGE_KV}"'
    return f"""
<actuator>
  <position name="tcp_x" joint="tcp_x" {slide}/>
  <position name="tcp_y" joint="tcp_y" {slide}/>
  <position name="tcp_z" joint="tcp_z" {slide}/>
  <position name="yaw" joint="yaw" {hinge}/>
  <position name="pitch" joint="pitch" {hinge}/>
  <position name="roll" joint="roll" {hinge}/>
  <position name="fingers" joint="finger_l" kp="{FINGER_KP}" forcelimited="true" forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
</actuator>
<equality>
  <joint joint1="finger_r" joint2="finger_l" polycoef="0 1 0 0 0" {_CONTACT}/>
</equality>"""


def _header(name: str) -> str:
    return f"""<mujoco model="{name}">
<compiler angle="radian" autolimits="true"/>
<option timestep="0.005" iterations="5" ls_iterations="8" solver="Newton" integrator="implicitfast"
        cone="pyramidal" impratio="1" jacobian="dense">
  <flag eulerdamp="disable"/>
</option>
<visual><global offwidth="1280" offheight="960"/><quality shadowsize="2048"/></visual>
<asset>
  <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.8" rgb2="0.1 0.1 0.15" width="64" height="64"/>
  <texture name="grid" type="2d" builtin="checker" rgb1="0.62 0.58 0.52" rgb2="0.56 0.52 0.47" width="256" height="256"/>
  <material name="table" texture="grid" texrepeat="8 8" reflectance="0.05"/>
  <material name="belt" rgba="0.12 0.12 0.13 1"/>
  <material name="basket" rgba="0.55 0.38 0.2 1"/>
  <material name="coaster" rgba="0.15 0.55 0.25 1"/>
</asset>"""


def conveyor_xml(n_cups: int, floor_condim: int = 1, cup_cup_pair: bool = True, true_cylinders: bool = False,
                 belt_surfacevel: float | None = None) -> str:
    """Conveyor Cup scene: belt strip (visual), basket (visual walls), `n_cups` cups, gripper.

    cup_cup_pair=False drops the cup-cup contact pairs (the env's xy penalty force still separates cups).
    true_cylinders: cup floor contact on the cylinder (Warp). belt_surfacevel (m/s, Warp): the belt is a
    collidable box, top at BELT_TOP, moving the cups through geom surfacevel (belt_speed, 0, 0)."""
    bx, by = BASKET_CENTER
    h, rim = BASKET_HALF, BASKET_RIM
    x0, x1 = BELT_X
    if belt_surfacevel is None:
        belt = (f'<geom name="belt" type="box" pos="{(x0 + x1) / 2} 0 -0.0005" size="{(x1 - x0) / 2} {BELT_HALF_WIDTH} 0.001"\n'
                '        material="belt" contype="0" conaffinity="0"/>')
    else:
        belt = (f'<geom name="belt" type="box" pos="{(x0 + x1) / 2} 0 {BELT_TOP - BELT_HALF_THICKNESS}" '
                f'size="{(x1 - x0) / 2} {BELT_HALF_WIDTH} {BELT_HALF_THICKNESS}" surfacevel="{belt_surfacevel} 0 0"\n'
                '        material="belt" contype="0" conaffinity="0"/>')
    walls = "\n".join(
        f'<geom name="basket_{n}" type="box" pos="{px} {py} {rim / 2}" size="{sx} {sy} {rim / 2}" '
        'material="basket" contype="0" conaffinity="0"/>'
        for n, px, py, sx, sy in (
            ("n", bx, by + h, h + 0.005, 0.005),
            ("s", bx, by - h, h + 0.005, 0.005),
            ("e", bx + h, by, 0.005, h),
            ("w", bx - h, by, 0.005, h),
        )
    )
    return f"""{_header("conveyor_cup")}
<worldbody>
  <light pos="0.2 -0.3 1.6" dir="0 0.2 -1" diffuse="0.8 0.8 0.8" castshadow="true"/>
  <camera name="overview" pos="0.15 -1.15 0.95" xyaxes="1 0 0 0 0.62 0.78"/>
  <camera name="top" pos="0.15 0.05 1.5" xyaxes="1 0 0 0 1 0"/>
  <geom name="floor" type="plane" size="3 3 0.1" material="table" contype="0" conaffinity="0"/>
  {belt}
  {walls}
  {_gripper()}
  {_cup_bodies(n_cups)}
</worldbody>
<contact>
{_pairs(n_cups, floor_condim, cup_cup_pair, true_cylinders, belt=belt_surfacevel is not None)}
</contact>
{_actuators()}
</mujoco>"""


def cup_place_xml(true_cylinders: bool = False) -> str:
    """Cup Place scene: one cup with ordinary table friction, a visual mocap coaster, gripper.
    true_cylinders: the floor touches the cup cylinder, not its base box (Warp)."""
    return f"""{_header("cup_place")}
<worldbody>
  <light pos="0.1 -0.3 1.6" dir="0 0.2 -1" diffuse="0.8 0.8 0.8" castshadow="true"/>
  <camera name="overview" pos="0.05 -0.85 0.75" xyaxes="1 0 0 0 0.62 0.78"/>
  <camera name="top" pos="0.05 0.0 1.1" xyaxes="1 0 0 0 1 0"/>
  <geom name="floor" type="plane" size="3 3 0.1" material="table" contype="0" conaffinity="0"/>
  <body name="coaster" mocap="true" pos="0.18 0 0">
    <geom name="coaster" type="cylinder" size="{COASTER_RADIUS} 0.001" pos="0 0 0.001" material="coaster"
          contype="0" conaffinity="0"/>
  </body>
  {_gripper()}
  {_cup_bodies(1)}
</worldbody>
<contact>
{_pairs(1, 3, true_cylinders=true_cylinders)}
</contact>
{_actuators()}
</mujoco>"""
