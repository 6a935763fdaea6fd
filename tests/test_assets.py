"""The MJCF scenes of envs/assets.py: every variant compiles, and the structure the envs rely on holds
(joint/qpos order, the explicit pair list as the only collisions, TCP at the slide origin, mirrored
fingers). Plain MuJoCo on the CPU: no MJX, milliseconds per scene."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from envs import assets, gripper

OBJ = mujoco.mjtObj
MIRROR = np.diag([1.0, -1.0, 1.0])  # reflection through the hand's xz plane (the fingers close along hand y)
PADS = ("finger_l_pad0", "finger_l_pad1", "finger_r_pad0", "finger_r_pad1")

# Every variant the envs build: conveyor_cup.py uses floor_condim 1 (belt emulation) or 3, cup_cup_pair
# from its cup_cup_contact option, and n_cups in 1..3; cup_place.py uses cup_place_xml().
CONVEYOR = list(itertools.product((1, 2, 3), (1, 3), (True, False)))
SCENES = [("cup_place", 1, 3, True, assets.cup_place_xml)] + [
    (f"conveyor_n{n}_condim{c}_{'cupcup' if cc else 'nocupcup'}", n, c, cc,
     lambda n=n, c=c, cc=cc: assets.conveyor_xml(n, floor_condim=c, cup_cup_pair=cc))
    for n, c, cc in CONVEYOR]


def _names(m, obj, count):
    return [mujoco.mj_id2name(m, obj, i) for i in range(count)]


def _model(build):
    return mujoco.MjModel.from_xml_string(build())


@pytest.fixture(params=SCENES, ids=[s[0] for s in SCENES])
def scene(request):
    name, n_cups, condim, cup_cup, build = request.param
    return name, n_cups, condim, cup_cup, _model(build)


def test_every_variant_compiles_with_the_expected_sizes(scene):
    name, n, _, _, m = scene
    assert m.nq == gripper.N_ROBOT_Q + 7 * n and m.nv == gripper.N_ROBOT_Q + 6 * n
    assert (m.nu, m.neq, m.nsite) == (7, 1, 1)
    assert m.nmocap == (1 if name == "cup_place" else 0)
    # the module's default arguments are the ones documented (condim 1, cup-cup pairs on)
    if name == "conveyor_n2_condim1_cupcup":
        assert assets.conveyor_xml(2) == assets.conveyor_xml(2, floor_condim=1, cup_cup_pair=True)


def test_joint_order_is_slides_hinges_fingers_then_cup_free_joints(scene):
    """The envs index qpos/qvel by position: [tcp x y z, yaw pitch roll, finger_l finger_r, cups (7 each)]."""
    _, n, _, _, m = scene
    J = mujoco.mjtJoint
    assert _names(m, OBJ.mjOBJ_JOINT, m.njnt) == (
        ["tcp_x", "tcp_y", "tcp_z", "yaw", "pitch", "roll", "finger_l", "finger_r"] + [f"cup{i}" for i in range(n)])
    assert list(m.jnt_type) == [J.mjJNT_SLIDE] * 3 + [J.mjJNT_HINGE] * 3 + [J.mjJNT_SLIDE] * 2 + [J.mjJNT_FREE] * n
    np.testing.assert_array_equal(m.jnt_axis[0:3], np.eye(3))  # slide x, y, z (world axes)
    np.testing.assert_array_equal(m.jnt_axis[3:6], np.eye(3)[[2, 1, 0]])  # yaw (z), pitch (y), roll (x)
    np.testing.assert_array_equal(m.jnt_qposadr, list(range(8)) + [8 + 7 * i for i in range(n)])
    np.testing.assert_array_equal(m.jnt_dofadr, list(range(8)) + [8 + 6 * i for i in range(n)])
    np.testing.assert_array_equal(m.jnt_range[6:8], [[0, assets.FINGER_OPEN]] * 2)
    # each cup is one body holding its free joint, its cylinder and its floor-contact base box
    for i in range(n):
        b = mujoco.mj_name2id(m, OBJ.mjOBJ_BODY, f"cup{i}")
        assert m.body_jntnum[b] == 1 and m.jnt_bodyid[8 + i] == b
        assert {mujoco.mj_id2name(m, OBJ.mjOBJ_GEOM, g) for g in np.flatnonzero(m.geom_bodyid == b)} == {
            f"cup{i}", f"cup{i}_base"}
    # actuators: position servos on the six TCP joints and on finger_l; finger_r follows by the equality
    assert _names(m, OBJ.mjOBJ_ACTUATOR, m.nu) == ["tcp_x", "tcp_y", "tcp_z", "yaw", "pitch", "roll", "fingers"]
    np.testing.assert_array_equal(m.actuator_trnid[:, 0], [0, 1, 2, 3, 4, 5, 6])
    assert m.eq_type[0] == mujoco.mjtEq.mjEQ_JOINT and (m.eq_obj1id[0], m.eq_obj2id[0]) == (7, 6)
    np.testing.assert_array_equal(m.eq_data[0, :5], [0, 1, 0, 0, 0])  # finger_r = finger_l


def test_pair_list_holds_exactly_the_intended_collisions(scene):
    """No geom collides by contype/conaffinity; the explicit pairs are cup-floor (base box), cup-pads,
    cup-palm and (optionally) cup-cup, with the condim the env asked for on the floor pair."""
    _, n, condim, cup_cup, m = scene
    np.testing.assert_array_equal(m.geom_contype, 0)
    np.testing.assert_array_equal(m.geom_conaffinity, 0)
    assert m.nexclude == 0

    def gname(g):
        return mujoco.mj_id2name(m, OBJ.mjOBJ_GEOM, int(g))

    got = [(gname(a), gname(b), int(d)) for a, b, d in zip(m.pair_geom1, m.pair_geom2, m.pair_dim)]
    want = []
    for i in range(n):
        want.append(("floor", f"cup{i}_base", condim))
        want += [(p, f"cup{i}", 3) for p in PADS] + [("palm", f"cup{i}", 3)]
        want += [(f"cup{i}", f"cup{j}", 3) for j in range(i + 1, n) if cup_cup]
    assert sorted(got) == sorted(want) and len(got) == len(set(got))
    # visual-only geoms never enter a pair (MJX has no cylinder-box/-plane collision for some of them)
    visual = {"belt", "wrist", "finger_l", "finger_r", "coaster"} | {f"basket_{s}" for s in "nsew"}
    assert not visual & {g for a, b, _ in got for g in (a, b)}
    present = set(_names(m, OBJ.mjOBJ_GEOM, m.ngeom))
    assert visual & present  # the scene does hold some of them
    # only box-plane, capsule-cylinder and cylinder-cylinder: pair types MJX 3.17 supports
    G = mujoco.mjtGeom
    kinds = {tuple(sorted((int(m.geom_type[a]), int(m.geom_type[b])))) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    supported = ((G.mjGEOM_PLANE, G.mjGEOM_BOX), (G.mjGEOM_CAPSULE, G.mjGEOM_CYLINDER),
                 (G.mjGEOM_CYLINDER, G.mjGEOM_CYLINDER))
    assert kinds <= {tuple(sorted(int(t) for t in k)) for k in supported}


def test_tcp_site_is_the_slide_position_for_any_orientation(scene):
    """The hinges rotate about the TCP, so the x/y/z slide positions are the TCP position."""
    _, _, _, _, m = scene
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    site = mujoco.mj_name2id(m, OBJ.mjOBJ_SITE, "tcp")
    for _ in range(5):
        d.qpos[:6] = np.r_[rng.uniform(-0.5, 0.5, 3), rng.uniform(-np.pi, np.pi, 3)]
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site_xpos[site], d.qpos[:3], atol=1e-12)


def _finger_geoms(m, side):
    return [mujoco.mj_name2id(m, OBJ.mjOBJ_GEOM, f"finger_{side}{s}") for s in ("", "_pad0", "_pad1")]


def test_fingers_are_mirror_images(scene):
    """finger_r is finger_l reflected through the hand's xz plane: same body, inertia and geoms, opposite
    slide axis, and at equal finger positions every geom sits at the mirrored place in the hand frame."""
    _, _, _, _, m = scene
    body = {s: mujoco.mj_name2id(m, OBJ.mjOBJ_BODY, f"finger_{s}") for s in "lr"}
    jnt = {s: mujoco.mj_name2id(m, OBJ.mjOBJ_JOINT, f"finger_{s}") for s in "lr"}
    hand = mujoco.mj_name2id(m, OBJ.mjOBJ_BODY, "hand")
    bl, br = body["l"], body["r"]
    assert m.body_parentid[bl] == m.body_parentid[br] == hand
    for attr in ("body_pos", "body_quat", "body_mass", "body_inertia", "body_ipos", "body_gravcomp"):
        np.testing.assert_array_equal(getattr(m, attr)[bl], getattr(m, attr)[br], err_msg=attr)
    jl, jr = jnt["l"], jnt["r"]
    np.testing.assert_array_equal(m.jnt_axis[jr], MIRROR @ m.jnt_axis[jl])
    assert m.jnt_axis[jl] @ m.jnt_axis[jr] == -1.0  # opposite along the closing axis
    for attr in ("jnt_range", "jnt_pos"):
        np.testing.assert_array_equal(getattr(m, attr)[jl], getattr(m, attr)[jr], err_msg=attr)
    assert m.dof_armature[m.jnt_dofadr[jl]] == m.dof_armature[m.jnt_dofadr[jr]]
    gl, gr = _finger_geoms(m, "l"), _finger_geoms(m, "r")
    for attr in ("geom_type", "geom_size", "geom_rgba", "geom_friction", "geom_contype", "geom_conaffinity"):
        np.testing.assert_array_equal(getattr(m, attr)[gl], getattr(m, attr)[gr], err_msg=attr)
    np.testing.assert_array_equal(m.geom_pos[gr], m.geom_pos[gl] @ MIRROR)

    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    for _ in range(4):
        d.qpos[:6] = np.r_[rng.uniform(-0.5, 0.5, 3), rng.uniform(-np.pi, np.pi, 3)]
        d.qpos[6] = d.qpos[7] = rng.uniform(0, assets.FINGER_OPEN)
        mujoco.mj_kinematics(m, d)
        R, p = d.xmat[hand].reshape(3, 3), d.xpos[hand]
        for a, b in zip(gl, gr):
            pa, pb = R.T @ (d.geom_xpos[a] - p), R.T @ (d.geom_xpos[b] - p)
            np.testing.assert_allclose(pb, MIRROR @ pa, atol=1e-12)
            # capsule axes (geom z) mirror too; a capsule is symmetric, so up to sign
            za, zb = R.T @ d.geom_xmat[a].reshape(3, 3)[:, 2], R.T @ d.geom_xmat[b].reshape(3, 3)[:, 2]
            assert abs((MIRROR @ za) @ zb) == pytest.approx(1.0, abs=1e-12)
        # the pads of the two fingers face each other across the TCP axis, the finger slide apart
        pad_l = R.T @ (d.geom_xpos[gl[1]] - p)
        assert pad_l[1] == pytest.approx(d.qpos[6], abs=1e-12)
