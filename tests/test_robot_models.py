"""The project's own robot models: names, limits, kinematics vs Menagerie and Pinocchio,
stability at home, the virtual wrist's pose maths, model identity, scene attachment."""

from __future__ import annotations

import math
import warnings

import mujoco
import numpy as np
import pytest

from spider_deploy.errors import ConfigError
from spider_deploy.robots import fidelity as F
from spider_deploy.robots import get_robot_spec, robot_names
from spider_deploy.robots import models as M
from spider_deploy.robots.spec import MountTransform

ROBOTS = robot_names()  # every registered robot (spider_deploy.robots.registry)
ARM_ROBOTS = ("franka_allegro", "fr3_allegro")


def _sites(rs):
    return ((rs.flange_site,) if rs.flange_site else ()) + (rs.palm_site,) + rs.fingertip_sites


def _random_q(rs, rng, n):
    lim = rs.limits()
    q = rng.uniform(lim["lower"], lim["upper"], size=(n, rs.n_joints))
    if rs.wrist_joints:  # keep the virtual wrist's slides near the origin, any rotation
        q[:, :3] = rng.uniform(-0.5, 0.5, size=(n, 3))
    return q


def _qadr(model, names):
    return model.jnt_qposadr[[model.joint(n).id for n in names]]


# --- names, order, limits ----------------------------------------------------------------


@pytest.mark.parametrize("robot", ROBOTS)
def test_joint_and_actuator_order_is_spec_order(robot):
    rs = get_robot_spec(robot)
    m = M.load_model(robot)
    assert [m.joint(i).name for i in range(m.njnt)] == list(rs.joint_names)
    assert [m.actuator(i).name for i in range(m.nu)] == list(rs.actuator_names)
    # actuator i drives joint i, and qpos address i is joint i (all 1-dof joints)
    assert list(m.actuator_trnid[:, 0]) == list(range(rs.n_joints))
    assert list(m.jnt_qposadr) == list(range(rs.n_joints)) and m.nq == m.nv == rs.n_joints
    assert set(_sites(rs)) <= {m.site(i).name for i in range(m.nsite)}
    assert {m.geom(n).name for n in rs.hand.fingertip_geoms} == set(rs.hand.fingertip_geoms)
    np.testing.assert_array_equal(m.key("home").qpos, rs.home)


@pytest.mark.parametrize("robot", ROBOTS)
@pytest.mark.parametrize("arm_act", ["position", "torque"])
@pytest.mark.parametrize("hand_act", ["position", "torque"])
def test_limits_in_compiled_model_equal_spec(robot, arm_act, hand_act):
    rs = get_robot_spec(robot)
    m = M.load_model(robot, arm_actuation=arm_act, hand_actuation=hand_act)
    lim = rs.limits()
    np.testing.assert_array_equal(m.jnt_range[:, 0], lim["lower"])
    np.testing.assert_array_equal(m.jnt_range[:, 1], lim["upper"])
    assert m.jnt_limited.all() and m.actuator_ctrllimited.all() and m.actuator_forcelimited.all()
    np.testing.assert_array_equal(m.jnt_actfrcrange[:, 1], lim["torque"])
    hand = rs.hand
    n_body = rs.n_joints - len(hand.joints)  # arm or virtual-wrist joints come first
    nm_per_pwm = hand.max_joint_torque / hand.pwm_full_scale["v4"]
    for i, js in enumerate(rs.joints):
        is_hand = i >= n_body
        mode = hand_act if is_hand else arm_act
        ctrl, force = m.actuator_ctrlrange[i], m.actuator_forcerange[i]
        if mode == "position":
            assert tuple(ctrl) == (js.lower, js.upper), js.name
            fmax = min(js.torque, hand.pwm_caps[i - n_body] * nm_per_pwm) if is_hand else js.torque
            np.testing.assert_allclose(force, (-fmax, fmax), rtol=1e-12, err_msg=js.name)
            kp = m.actuator_gainprm[i, 0]
            np.testing.assert_allclose(m.actuator_biasprm[i, :2], (0.0, -kp), err_msg=js.name)
            if is_hand:
                np.testing.assert_allclose(kp, hand.kp_pwm_per_rad * nm_per_pwm, rtol=1e-12)
                np.testing.assert_allclose(-m.actuator_biasprm[i, 2], hand.kd_pwm_s_per_rad * nm_per_pwm, rtol=1e-12)
        else:
            tmax = 0.7 if is_hand else js.torque
            np.testing.assert_allclose(ctrl, (-tmax, tmax), err_msg=js.name)
            np.testing.assert_allclose(force, (-tmax, tmax), err_msg=js.name)
            assert m.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_NONE and m.actuator_gainprm[i, 0] == 1.0


def test_timestep_and_integrator():
    for dt in (0.01, 0.001):
        m = M.load_model("allegro_floating", timestep=dt)
        assert m.opt.timestep == dt and m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


@pytest.mark.parametrize("robot", ROBOTS)
def test_collision_geometry_is_primitives_and_modest(robot):
    m = M.load_model(robot)
    allowed = {mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE}
    assert {int(t) for t in m.geom_type} <= {int(t) for t in allowed}
    assert m.ngeom <= 36
    for name in get_robot_spec(robot).hand.fingertip_geoms:
        g = m.geom(name)
        assert g.type[0] == mujoco.mjtGeom.mjGEOM_SPHERE and g.condim[0] == 4
        assert g.size[0] == pytest.approx(0.012) and g.friction[0] >= 1.0


# --- kinematics ------------------------------------------------------------------------------


@pytest.mark.parametrize("robot", ARM_ROBOTS)
def test_flange_and_palm_at_zero_configuration(robot):
    """Franka DH at q = 0: flange at (0.088, 0, 0.926) m, z pointing down; palm = flange ∘ mount."""
    rs = get_robot_spec(robot)
    mount = MountTransform(pos=(0.01, -0.02, 0.03), quat=(math.cos(0.3), 0.0, 0.0, math.sin(0.3)))
    m = M.load_model(robot, mount=mount)
    d = mujoco.MjData(m)
    d.qpos[:] = 0.0
    d.qpos[rs.n_joints - 16:] = rs.home[rs.n_joints - 16:]
    mujoco.mj_kinematics(m, d)
    f = m.site("flange").id
    np.testing.assert_allclose(d.site_xpos[f], [0.088, 0.0, 0.926], atol=1e-12)
    np.testing.assert_allclose(d.site_xmat[f].reshape(3, 3), np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    Rf = d.site_xmat[f].reshape(3, 3)
    p = m.site("palm").id
    np.testing.assert_allclose(d.site_xpos[p], d.site_xpos[f] + Rf @ np.array(mount.pos), atol=1e-12)
    c, s = math.cos(0.6), math.sin(0.6)
    np.testing.assert_allclose(d.site_xmat[p].reshape(3, 3), Rf @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), atol=1e-12)


@pytest.mark.parametrize("robot", ROBOTS)
def test_kinematic_fidelity_vs_menagerie(robot, menagerie_root):
    r = F.kinematic_fidelity(robot, n_configs=1000, seed=0)
    print(f"\n{robot} vs Menagerie ({r.get('arm_reference', '-')}, {r['hand_reference']}), 1000 configs: "
          f"flange {r.get('flange_pos_max', float('nan')):.2e} m / {r.get('flange_rot_max_deg', float('nan')):.2e} deg, "
          f"fingertips {r['fingertip_max']:.2e} m")
    assert r["n_configs"] == 1000
    if get_robot_spec(robot).arm:
        assert r["flange_pos_max"] < 1e-3
        assert r["flange_rot_max_deg"] < 0.5
    assert r["fingertip_max"] < 1e-3
    assert set(r["fingertip_max_by_site"]) == set(get_robot_spec(robot).fingertip_sites)


def test_kinematic_fidelity_detects_a_wrong_mount_convention(menagerie_root, monkeypatch):
    """The comparison is not vacuous: shifting the documented hand-base offset by 2 mm shows up."""
    monkeypatch.setattr(F, "HAND_BASE_TO_BASE_LINK", (0.0, 0.0, 0.097))
    r = F.kinematic_fidelity("allegro_floating", n_configs=20)
    assert r["fingertip_max"] == pytest.approx(0.002, abs=1e-9)


@pytest.mark.parametrize("robot", ROBOTS)
def test_mujoco_and_pinocchio_agree(robot):
    pin = pytest.importorskip("pinocchio")
    rs = get_robot_spec(robot)
    m = M.load_model(robot)
    d = mujoco.MjData(m)
    pm = M.pinocchio_model(robot)
    pd = pm.createData()
    qi = M.pinocchio_q_indices(pm, robot)
    assert sorted(qi) == list(range(pm.nq)) and pm.nq == rs.n_joints
    frames = {s: pm.getFrameId(s, pin.FrameType.OP_FRAME) for s in _sites(rs)}
    rng = np.random.default_rng(3)
    worst_p = worst_r = 0.0
    for q in _random_q(rs, rng, 200):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        qp = np.zeros(pm.nq)
        qp[qi] = q
        pin.framesForwardKinematics(pm, pd, qp)
        for s, fid in frames.items():
            worst_p = max(worst_p, np.linalg.norm(pd.oMf[fid].translation - d.site_xpos[m.site(s).id]))
            worst_r = max(worst_r, np.abs(pd.oMf[fid].rotation - d.site_xmat[m.site(s).id].reshape(3, 3)).max())
    # MuJoCo's to_xml writes 6 significant digits, so the mount quaternion Pinocchio parses
    # differs by ~1e-6 rad from the double in the MjSpec: allow 1 µm and 5e-6 (rotation entries).
    assert worst_p < 1e-6 and worst_r < 5e-6
    # same inertia: joint-space mass matrices (armature included on both sides)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    Mm = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, Mm)
    Mp = pin.crba(pm, pd, qp)
    Mp = np.triu(Mp) + np.triu(Mp, 1).T
    np.testing.assert_allclose(Mp[np.ix_(qi, qi)], Mm, atol=1e-5 * np.abs(Mm).max())


def test_pinocchio_q_indices_rejects_unknown_joint():
    pm = M.pinocchio_model("allegro_floating")
    assert list(M.pinocchio_q_indices(pm, "allegro_floating", ["thumb_j3", "wrist_x"])) == [21, 0]
    with pytest.raises(ConfigError, match="panda_joint1"):
        M.pinocchio_q_indices(pm, "allegro_floating", ["panda_joint1"])


# --- dynamics --------------------------------------------------------------------------------

# Drift bounds over 10 s at home: arm joints 5e-4 rad (measured ~6e-5: the hand's weight is
# compensated at the palm's COM, the fingers' offset leaves ~0.15 N·m); virtual wrist 3e-3
# (measured 1.3e-3, same cause); fingers 0.03 rad (measured 0.022: gravity against the
# public host-loop stiffness 2.33 N·m/rad, as on the real hand without gravity compensation).
DRIFT = {"body": 5e-4, "wrist": 3e-3, "hand": 0.03}


@pytest.mark.parametrize("robot", ROBOTS)
@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_holds_home_for_10_s(robot, dt):
    rs = get_robot_spec(robot)
    m = M.load_model(robot, timestep=dt)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    assert d.ncon == 0, [(m.geom(c.geom1).name, m.geom(c.geom2).name) for c in d.contact[: d.ncon]]
    dev = np.zeros(rs.n_joints)
    for _ in range(int(round(10.0 / dt))):
        mujoco.mj_step(m, d)
        dev = np.maximum(dev, np.abs(d.qpos - rs.home))
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    n_body = rs.n_joints - 16
    assert dev[:n_body].max() < DRIFT["wrist" if rs.wrist_joints else "body"], dev[:n_body]
    assert dev[n_body:].max() < DRIFT["hand"], dev[n_body:]
    assert np.abs(d.qvel).max() < 1e-3
    assert d.ncon == 0


@pytest.mark.parametrize("robot", ROBOTS)
def test_gravity_compensation_goes_through_arm_actuators_only(robot):
    """Torque mode, zero ctrl, at rest: arm (wrist) actuators hold the arm links and the hand's
    weight (within the fingers' COM offset); finger actuators output nothing."""
    rs = get_robot_spec(robot)
    m = M.load_model(robot, arm_actuation="torque", hand_actuation="torque")
    d = mujoco.MjData(m)
    d.qpos[:] = rs.home
    mujoco.mj_forward(m, d)
    n_body = rs.n_joints - 16
    gravity = d.qfrc_bias[:n_body]  # qvel = 0: bias force is gravity
    assert np.abs(d.qfrc_actuator[:n_body] - gravity).max() < 0.25
    assert np.abs(gravity).max() > 5.0  # the check above is not trivially met
    np.testing.assert_array_equal(d.qfrc_actuator[n_body:], 0.0)
    assert np.abs(d.qfrc_bias[n_body:]).max() > 1e-3  # fingers feel gravity


# --- virtual wrist ---------------------------------------------------------------------------


def test_wrist_qpos_is_the_palm_world_pose():
    rs = get_robot_spec("allegro_floating")
    m = M.load_model("allegro_floating")
    d = mujoco.MjData(m)
    rng = np.random.default_rng(7)
    palm = m.site("palm").id
    q6 = np.column_stack([rng.uniform(-1, 1, (300, 3)), rng.uniform(-math.pi, math.pi, (300, 3))])
    pos, quat = M.wrist_qpos_to_palm_pose(q6)
    for k in range(len(q6)):
        d.qpos[:] = rs.home
        d.qpos[:6] = q6[k]
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site_xpos[palm], pos[k], atol=1e-12)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, quat[k])
        np.testing.assert_allclose(d.site_xmat[palm], R, atol=1e-12)
    back = M.palm_pose_to_wrist_qpos(pos, quat)
    pos2, quat2 = M.wrist_qpos_to_palm_pose(back)
    np.testing.assert_allclose(pos2, pos, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(quat2 * quat, axis=-1)), 1.0, atol=1e-12)
    # with the true angles as reference, the same angles come back (either Euler branch, any 2π)
    np.testing.assert_allclose(M.palm_pose_to_wrist_qpos(pos, quat, reference=q6 + 0.1), q6, atol=1e-9)
    turned = q6 + np.r_[0.0, 0.0, 0.0, 2 * math.pi, -2 * math.pi, 2 * math.pi]
    np.testing.assert_allclose(M.palm_pose_to_wrist_qpos(pos, -quat, reference=turned), turned, atol=1e-9)


def test_wrist_trajectory_has_no_angle_jumps():
    t = np.linspace(0.0, 1.0, 400)
    q = np.column_stack([0.1 * t, 0 * t, 0.2 + 0 * t, 4.0 * t, 0.3 * np.sin(3 * t), -5.0 * t])  # rz passes -π
    pos, quat = M.wrist_qpos_to_palm_pose(q)
    naive = M.palm_pose_to_wrist_qpos(pos, quat)
    assert np.abs(np.diff(naive[:, 3:], axis=0)).max() > 3.0  # principal values wrap
    smooth = M.palm_pose_to_wrist_qpos(pos, quat, continuous=True, reference=q[0])
    np.testing.assert_allclose(smooth, q, atol=1e-9)


def test_wrist_conversion_rejects_bad_input():
    with pytest.raises(ConfigError):
        M.palm_pose_to_wrist_qpos(np.zeros(3), np.zeros(4))
    with pytest.raises(ConfigError):
        M.palm_pose_to_wrist_qpos(np.zeros((2, 3)), np.ones((3, 4)))
    with pytest.raises(ConfigError):
        M.wrist_qpos_to_palm_pose(np.zeros(5))


# --- identity, attachment, options -------------------------------------------------------------


def test_model_identity_is_content_based(tmp_path):
    spec = M.robot_mjspec("franka_allegro")
    ident = M.model_identity(spec)
    assert ident["name"] == "franka_allegro" and len(ident["sha256"]) == 64
    spec.compile()
    xml = spec.to_xml()
    path = tmp_path / "robot.xml"
    path.write_text(xml)
    assert M.model_identity(xml) == ident
    assert M.model_identity(path) == ident
    assert M.model_identity(M.robot_mjspec("franka_allegro")) == ident
    others = [
        M.robot_mjspec("franka_allegro", timestep=0.001),
        M.robot_mjspec("franka_allegro", hand_actuation="torque"),
        M.robot_mjspec("franka_allegro", mount=MountTransform(pos=(0.0, 0.0, 0.02))),
        M.robot_mjspec("fr3_allegro"),
    ]
    assert len({M.model_identity(s)["sha256"] for s in others} | {ident["sha256"]}) == 5
    with pytest.raises(ConfigError):
        M.model_identity(tmp_path / "missing.xml")


def test_attach_into_a_scene_keeps_names_and_poses():
    rs = get_robot_spec("franka_allegro")
    scene = mujoco.MjSpec()
    scene.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.1])
    frame = scene.worldbody.add_frame(pos=[0.2, -0.1, 0.05])
    with warnings.catch_warnings():  # MuJoCo notes the option conflict and the empty prefix
        warnings.simplefilter("ignore", UserWarning)
        scene.attach(M.robot_mjspec("franka_allegro"), frame=frame, prefix="")
        m = scene.compile()
        xml = scene.to_xml()
    assert [m.joint(i).name for i in range(m.njnt)] == list(rs.joint_names)
    assert [m.actuator(i).name for i in range(m.nu)] == list(rs.joint_names)
    d = mujoco.MjData(m)
    d.qpos[:] = rs.home
    mujoco.mj_kinematics(m, d)
    alone = M.load_model("franka_allegro")
    da = mujoco.MjData(alone)
    da.qpos[:] = rs.home
    mujoco.mj_kinematics(alone, da)
    np.testing.assert_allclose(d.site_xpos[m.site("thumb_tip").id],
                               da.site_xpos[alone.site("thumb_tip").id] + [0.2, -0.1, 0.05], atol=1e-12)
    reloaded = mujoco.MjModel.from_xml_string(xml)
    assert reloaded.joint("thumb_j3").id == m.joint("thumb_j3").id


def test_scene_can_extend_the_robot_spec():
    spec = M.robot_mjspec("allegro_floating", timestep=0.001)
    obj = spec.worldbody.add_body(name="object", pos=[0.3, 0.0, 0.1])
    obj.add_freejoint()
    obj.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03], mass=0.2)
    m = spec.compile()
    assert m.opt.timestep == 0.001 and m.joint("wrist_x").id == 0 and m.nq == 22 + 7
    # MuJoCo pads the robot's home keyframe with the object's qpos0
    np.testing.assert_array_equal(m.key("home").qpos[:22], get_robot_spec("allegro_floating").home)
    np.testing.assert_array_equal(m.key("home").qpos[22:], [0.3, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0])


def test_bad_arguments_raise_config_error():
    with pytest.raises(ConfigError, match="franka_allegro"):
        M.robot_mjspec("ur5_allegro")
    with pytest.raises(ConfigError, match="hand_actuation"):
        M.robot_mjspec("franka_allegro", hand_actuation="velocity")
    with pytest.raises(ConfigError, match="arm_actuation"):
        M.robot_mjspec("franka_allegro", arm_actuation="impedance")
    with pytest.raises(ConfigError, match="timestep"):
        M.robot_mjspec("franka_allegro", timestep=0.0)
    with pytest.raises(ConfigError, match="source"):
        M.robot_mjspec("franka_allegro", source="urdf")
    with pytest.raises(ConfigError, match="mount"):
        M.robot_mjspec("allegro_floating", mount=MountTransform())


def test_menagerie_unavailable_is_a_config_error(tmp_path, monkeypatch):
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))  # an empty Menagerie: nothing found
    with pytest.raises(ConfigError, match="MENAGERIE_ROOT"):
        M.robot_mjspec("franka_allegro", source="menagerie")


# --- the Menagerie-based build ---------------------------------------------------------------


@pytest.mark.parametrize("robot", ["franka_allegro", "allegro_floating"])
def test_menagerie_source_matches_own_model(robot, menagerie_root):
    """Same names, order, limits, actuators and site kinematics; Menagerie meshes and masses."""
    rs = get_robot_spec(robot)
    own = M.load_model(robot)
    ref = M.load_model(robot, source="menagerie")
    assert [ref.joint(n).id for n in rs.joint_names] == sorted(ref.joint(n).id for n in rs.joint_names)
    assert [ref.actuator(i).name for i in range(ref.nu)] == list(rs.joint_names)
    for attr in ("actuator_ctrlrange", "actuator_forcerange", "actuator_gainprm", "actuator_biasprm"):
        np.testing.assert_array_equal(getattr(ref, attr), getattr(own, attr), err_msg=attr)
    np.testing.assert_array_equal(ref.jnt_range[[ref.joint(n).id for n in rs.joint_names]], own.jnt_range)
    assert mujoco.mjtGeom.mjGEOM_MESH in set(ref.geom_type)
    do, dr = mujoco.MjData(own), mujoco.MjData(ref)
    qo, qr = _qadr(own, rs.joint_names), _qadr(ref, rs.joint_names)
    for q in _random_q(rs, np.random.default_rng(5), 100):
        do.qpos[qo], dr.qpos[qr] = q, q
        mujoco.mj_kinematics(own, do)
        mujoco.mj_kinematics(ref, dr)
        for s in _sites(rs):
            np.testing.assert_allclose(dr.site_xpos[ref.site(s).id], do.site_xpos[own.site(s).id], atol=1e-9)
            np.testing.assert_allclose(dr.site_xmat[ref.site(s).id], do.site_xmat[own.site(s).id], atol=1e-9)
    mujoco.mj_resetDataKeyframe(ref, dr, ref.key("home").id)
    for _ in range(200):
        mujoco.mj_step(ref, dr)
    assert np.isfinite(dr.qpos).all() and np.abs(dr.qpos[qr] - rs.home).max() < 0.03


def test_own_arm_collision_primitives_cover_the_panda_meshes(menagerie_root):
    """Every vertex of Menagerie's panda collision meshes lies within 8 mm of the own link's
    primitives (so table and object contacts happen where the real links are)."""
    ref = mujoco.MjModel.from_xml_path(str(menagerie_root / "franka_emika_panda" / "panda_nohand.xml"))
    own = M.load_model("franka_allegro")
    for i in range(8):
        rb = ref.body(f"link{i}").id
        pts = []
        for g in np.flatnonzero((ref.geom_bodyid == rb) & (ref.geom_group == 3)):
            mid = ref.geom_dataid[g]
            v = ref.mesh_vert[ref.mesh_vertadr[mid]: ref.mesh_vertadr[mid] + ref.mesh_vertnum[mid]]
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, ref.geom_quat[g])
            pts.append(v @ R.reshape(3, 3).T + ref.geom_pos[g])
        P = np.vstack(pts)  # link frame (own and Menagerie link frames coincide)
        dist = np.full(len(P), np.inf)
        for g in np.flatnonzero(own.geom_bodyid == own.body(f"panda_link{i}").id):
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, own.geom_quat[g])
            local = (P - own.geom_pos[g]) @ R.reshape(3, 3)
            size = own.geom_size[g]
            if own.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
                z = np.clip(local[:, 2], -size[1], size[1])
                dg = np.linalg.norm(local - np.column_stack([0 * z, 0 * z, z]), axis=1) - size[0]
            else:
                qd = np.abs(local) - size
                dg = np.linalg.norm(np.maximum(qd, 0), axis=1) + np.minimum(qd.max(1), 0)
            dist = np.minimum(dist, dg)
        assert dist.max() < 0.008, f"panda_link{i}: a collision-mesh vertex is {dist.max() * 1e3:.1f} mm outside"
