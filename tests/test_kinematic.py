"""Kinematic reference: Pinocchio kinematics vs MuJoCo, IK accuracy, limits, table, placement."""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest

from retarget.kinematic import (
    HandGeometry,
    IKConfig,
    IKSolver,
    IKTargets,
    RobotKinematics,
    hand_targets,
    human_finger_lengths,
    human_hand_frames,
    human_palm_length,
)
from retarget.placement import PlacementConfig, auto_placement, transform_demo
from spider_deploy import geometry as geo
from spider_deploy.demos.default import make_default_demo
from spider_deploy.errors import FormatError
from spider_deploy.formats.placement import Placement, load_placement, save_placement
from spider_deploy.robots import models


@pytest.fixture(scope="module")
def kin():
    return RobotKinematics.for_robot("franka_allegro")


@pytest.fixture(scope="module")
def demo():
    return make_default_demo(seed=0)


def _mj_sites(robot: str, q: np.ndarray, names) -> dict:
    m = models.load_model(robot)
    d = mujoco.MjData(m)
    spec = models.get_robot_spec(robot)
    for i, n in enumerate(spec.joint_names):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = q[i]
    mujoco.mj_forward(m, d)
    out = {}
    for n in names:
        s = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[s])
        out[n] = np.concatenate([d.site_xpos[s], quat])
    return out


@pytest.mark.parametrize("robot", ["franka_allegro", "allegro_floating"])
def test_pinocchio_kinematics_match_mujoco(robot):
    k = RobotKinematics.for_robot(robot)
    rng = np.random.default_rng(3)
    names = (k.spec.palm_site,) + k.tip_names
    for _ in range(3):
        q = rng.uniform(k.lower, k.upper)
        mj = _mj_sites(robot, q, names)
        palm = k.palm_pose(q)
        np.testing.assert_allclose(palm[:3], mj[names[0]][:3], atol=1e-6)
        assert geo.quat_angle(palm[3:], mj[names[0]][3:]) < 1e-5
        np.testing.assert_allclose(k.tip_positions(q), np.array([mj[n][:3] for n in k.tip_names]), atol=1e-6)
    assert np.all(k.tip_radius > 0.005)
    if robot == "franka_allegro":
        assert k.palm_face is not None and k.palm_face[1] @ np.array([1.0, 0, 0]) > 0.99  # +x out of the palm


def test_ik_recovers_reachable_targets(kin):
    rng = np.random.default_rng(0)
    solver = IKSolver(kin, IKConfig(table_weight=0.0, object_weight=0.0, first_iterations=400))
    n_ok = 0
    for _ in range(4):
        q_true = kin.clip(kin.spec.home + rng.normal(0, 0.3, kin.n), 0.3)
        q_true[7:] = kin.clip(rng.uniform(kin.lower, kin.upper), 0.2)[7:]
        palm = kin.palm_pose(q_true)
        tips = kin.tip_positions(q_true)
        tg = IKTargets(palm=palm[None], tips=tips[None], contact=np.zeros((1, 4)), table_height=-1.0)
        res = solver.solve(tg)
        assert np.all(res.q >= kin.lower - 1e-9) and np.all(res.q <= kin.upper + 1e-9)
        if res.palm_pos_err[0] < 1e-3 and res.palm_rot_err[0] < 0.01 and res.tip_err.max() < 3e-3:
            n_ok += 1
    assert n_ok >= 3  # cold starts may land in another branch; most must converge


def test_ik_tracks_a_smooth_path_with_limits_and_table(kin):
    """A palm path dipping under the table: the solution stays above it and within limits."""
    q0 = kin.clip(np.array(kin.spec.home, float), 0.2)
    palm0 = kin.palm_pose(q0)
    tips0 = kin.tip_positions(q0)
    T = 60
    s = np.linspace(0, 1, T)
    dz = -0.12 * np.sin(np.pi * s)
    palm = np.repeat(palm0[None], T, axis=0)
    palm[:, 0] += 0.10 * s
    palm[:, 2] += dz
    tips = tips0[None] + (palm[:, None, :3] - palm0[None, None, :3])
    low0 = min(tips0[:, 2].min(), palm0[2])
    table = float(low0 - 0.08)  # the lowest target dives 4 cm under the table at mid-path
    tg = IKTargets(palm=palm, tips=tips, contact=np.zeros((T, 4)), table_height=table)
    res = IKSolver(kin).solve(tg)
    assert np.all(res.q >= kin.lower + 0.01 - 1e-9) and np.all(res.q <= kin.upper - 0.01 + 1e-9)
    above = low0 + dz > table + 0.05
    assert above.sum() >= 10
    assert res.palm_pos_err[above].max() < 5e-3  # accurate where the targets are reachable
    # fingertip pads above the table everywhere (radius + margin, small tolerance)
    assert (res.tips[..., 2] - table).min() > kin.tip_radius.max() + 0.005
    # smooth arm: no jumps between consecutive frames (fingers may curl fast to clear the table)
    assert np.abs(np.diff(res.q[:, kin.arm_mask], axis=0)).max() < 0.1
    # the arm links' surface points (capsule ends + radius) stay above the table too
    import pinocchio as pin

    assert kin.link_points and all(j != kin.joint_ids[0] for j, _o, _r in kin.link_points)
    low = np.inf
    for q in res.q:
        pin.forwardKinematics(kin.model, kin.data, kin.pin_q(q))
        for j, off, rad in kin.link_points:
            M = kin.data.oMi[j]
            low = min(low, float((M.rotation @ off + M.translation)[2]) - rad)
    assert low > table - 2e-3, low - table


def test_ik_step_bound_keeps_every_joint_within_its_speed(kin):
    """A palm target that jumps 15 cm: unbounded, the arm jumps with it in one frame; with a
    step bound every joint moves at most its bound per frame and catches up over frames."""
    q0 = kin.clip(np.array(kin.spec.home, float), 0.2)
    palm0 = kin.palm_pose(q0)
    tips0 = kin.tip_positions(q0)
    T = 40
    palm = np.repeat(palm0[None], T, axis=0)
    palm[10:, 1] += 0.15
    tips = tips0[None] + (palm[:, None, :3] - palm0[None, None, :3])
    tg = IKTargets(palm=palm, tips=tips, contact=np.zeros((T, 4)), table_height=-1.0)
    free = IKSolver(kin).solve(tg, q_init=q0)
    bound = np.full(kin.n, 0.02)
    lim = IKSolver(kin).solve(tg, q_init=q0, step_bound=bound)
    assert np.abs(np.diff(free.q, axis=0)).max() > 0.05  # the unbounded solution jumps
    assert np.abs(np.diff(lim.q, axis=0)).max() <= 0.02 + 1e-12
    assert lim.palm_pos_err[11] > 0.03 > free.palm_pos_err[11]  # it lags the jump ...
    assert lim.palm_pos_err[-1] < 5e-3  # ... and catches up
    with pytest.raises(Exception, match="velocity_fraction"):
        IKConfig(velocity_fraction=1.5)


def test_hand_step_bound_bounds_the_fingers_only(kin, demo):
    """``hand_velocity_fraction`` bounds each frame's step of the hand's joints (velocity
    limit x fraction x dt) and leaves the arm's free; 0 leaves both free."""
    from retarget.kinematic import build_reference

    geom = HandGeometry.from_kinematics(kin)
    hf = human_hand_frames(demo.wrist_pose, human_palm_length(demo))
    palm, _ = hand_targets(hf, demo.fingertips, geom, knuckles_h=demo.right_keypoints[:, [1, 5, 9, 13, 17]],
                           finger_length_h=human_finger_lengths(demo))
    pl = auto_placement(demo, kin, palm, PlacementConfig(n_distance=2, n_bearing=2, n_yaw=4, refine_steps=1))
    d = transform_demo(demo, pl)
    dt = 0.005
    cfg = IKConfig(limit_fraction=0.0)  # the raw per-frame solutions, no limit smoothing
    free = build_reference(d, kin, dt=dt, ik_config=cfg)
    bounded = build_reference(d, kin, dt=dt, ik_config=dataclasses.replace(cfg, hand_velocity_fraction=0.1))
    hand = kin.index([j.name for j in kin.spec.hand.joints])
    arm = np.setdiff1d(np.arange(kin.n), hand)
    cap = np.asarray(kin.spec.limits()["vel"], float)[hand] * 0.1 * dt
    step = lambda q: np.abs(np.diff(q, axis=0))  # noqa: E731
    assert (step(free.q)[:, hand] > cap + 1e-6).any()  # the free fingers move faster than the bound
    assert (step(bounded.q)[:, hand] <= cap + 1e-9).all()
    # the arm is not bounded: it moves as fast as without the hand bound somewhere
    assert step(bounded.q)[:, arm].max() > 0.5 * step(free.q)[:, arm].max()
    with pytest.raises(Exception, match="hand_velocity_fraction"):
        IKConfig(hand_velocity_fraction=2.0)


def test_placement_scores_the_joint_speeds_along_the_path(kin, demo):
    geom = HandGeometry.from_kinematics(kin)
    hf = human_hand_frames(demo.wrist_pose, human_palm_length(demo))
    palm, _ = hand_targets(hf, demo.fingertips, geom, knuckles_h=demo.right_keypoints[:, [1, 5, 9, 13, 17]],
                           finger_length_h=human_finger_lengths(demo))
    base = PlacementConfig(n_distance=2, n_bearing=2, n_yaw=4, refine_steps=1)
    off = auto_placement(demo, kin, palm, base)
    on = auto_placement(demo, kin, palm, dataclasses.replace(base, velocity_fps=10.0))
    assert off.score["peak_velocity_of_limit"] == 0.0  # not scored
    v = on.score["peak_velocity_of_limit"]
    assert 0.0 < v < 5.0
    # weighted heavily, the term picks a placement asking for slower joints than the one chosen
    # without it (both measured at the same rate)
    blind = auto_placement(demo, kin, palm, dataclasses.replace(base, velocity_fps=10.0, w_vel=0.0))
    heavy = auto_placement(demo, kin, palm, dataclasses.replace(base, velocity_fps=10.0, w_vel=1000.0,
                                                                velocity_target=0.0))
    assert heavy.score["peak_velocity_of_limit"] <= blind.score["peak_velocity_of_limit"] + 1e-9


def test_hand_mapping_and_reference(kin, demo):
    geom = HandGeometry.from_kinematics(kin)
    assert geom.finger_length.min() > 0.08  # Allegro fingers are long
    hf = human_hand_frames(demo.wrist_pose, human_palm_length(demo))
    np.testing.assert_allclose(hf[:, :3], demo.right_keypoints[:, 9], atol=1e-9)  # origin at middle MCP
    # hand frame: +y toward the index MCP (from the pinky), +z along the fingers
    R = geo.quat_to_matrix(hf[0, 3:])
    spread = demo.right_keypoints[0, 5] - demo.right_keypoints[0, 17]
    assert R[:, 1] @ spread > 0
    lengths = human_finger_lengths(demo)
    palm, tips = hand_targets(hf, demo.fingertips, geom, knuckles_h=demo.right_keypoints[:, [1, 5, 9, 13, 17]],
                              finger_length_h=lengths)
    assert palm.shape == (demo.n_frames, 7) and tips.shape == (demo.n_frames, 4, 3)
    # scaled: robot fingertip targets are farther from the palm than the human's
    d_h = np.linalg.norm(demo.fingertips[:, 2] - demo.right_keypoints[:, 9], axis=1).mean()
    d_r = np.linalg.norm(tips[:, 1] - hf[:, :3], axis=1).mean()
    assert d_r > 1.2 * d_h


def test_placement_search_is_deterministic_and_reachable(kin, demo):
    geom = HandGeometry.from_kinematics(kin)
    hf = human_hand_frames(demo.wrist_pose, human_palm_length(demo))
    palm, _ = hand_targets(hf, demo.fingertips, geom, knuckles_h=demo.right_keypoints[:, [1, 5, 9, 13, 17]],
                           finger_length_h=human_finger_lengths(demo))
    cfg = PlacementConfig(n_distance=2, n_bearing=2, n_yaw=4, refine_steps=1)
    p1 = auto_placement(demo, kin, palm, cfg)
    p2 = auto_placement(demo, kin, palm, cfg)
    assert p1 == p2
    sc = p1.score
    assert sc["palm_pos_err_max_m"] < 0.01 and sc["min_limit_margin_rad"] > 0.1
    start = p1.apply_points(demo.object_pose[0, :3])
    assert cfg.distance[0] - 1e-9 <= np.hypot(*start[:2]) <= cfg.distance[1] + 1e-9
    assert start[2] == pytest.approx(demo.object_pose[0, 2] - demo.table_height + cfg.table_height)
    dr = transform_demo(demo, p1)
    np.testing.assert_allclose(dr.object_pose[0, :3], start)
    assert geo.quat_angle(dr.wrist_pose[:, 3:], p1.apply_poses(demo.wrist_pose)[:, 3:]).max() < 1e-9


def test_placement_file_round_trip(tmp_path):
    p = Placement(yaw=0.3, x=0.5, y=-0.1, table_height=0.02)
    path = save_placement(p, tmp_path / "placement.json")
    q = load_placement(path)
    assert (q.yaw, q.x, q.y, q.table_height) == (p.yaw, p.x, p.y, p.table_height)
    assert q.source == "manual"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "spider-deploy/placement/1", "yaw": 0.0, "x": 0, "y": 0, "z": 1}))
    with pytest.raises(FormatError, match="unknown key"):
        load_placement(bad)
    bad.write_text(json.dumps({"yaw": 0.0}))
    with pytest.raises(FormatError, match="format"):
        load_placement(bad)


def _box_model(half_a, half_b) -> mujoco.MjModel:
    xml = f"""<mujoco><worldbody>
      <body name="a"><freejoint/><geom name="a" type="box" size="{' '.join(map(str, half_a))}"/></body>
      <body name="b"><freejoint/><geom name="b" type="box" size="{' '.join(map(str, half_b))}"/></body>
    </worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def _cube_piece(half: float):
    from spider_deploy.mesh import ConvexPiece

    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)])
    f = []
    for ax in range(3):  # two triangles per face (any winding: from_pieces orients them)
        for sgn in (0, 1):
            ids = [i for i in range(8) if ((i >> (2 - ax)) & 1) == sgn]
            a, b, c, d = ids  # a square's corners, (0, 1, 3) and (0, 3, 2) span it
            f += [[a, b, d], [a, d, c]]
    return ConvexPiece(v, np.array(f))


def test_box_distance_is_a_lower_bound_exact_across_a_face():
    """``ObjectProxy.box_distance`` against MuJoCo's box-box distance: never above it, equal
    where a face of the object separates them, negative where they overlap; the binding
    corner is the box's corner nearest the object."""
    from retarget.ik import ObjectProxy

    cube = 0.04
    proxy = ObjectProxy.from_pieces([_cube_piece(cube)])
    half = np.array([0.0098, 0.0138, 0.027])
    m = _box_model([cube] * 3, half)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    fromto = np.zeros(6)
    n_face = 0
    for _ in range(300):
        p = rng.uniform(-0.09, 0.09, 3)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        d.qpos[7:10], d.qpos[10:14] = p, q
        mujoco.mj_forward(m, d)
        exact = mujoco.mj_geomDistance(m, d, 0, 1, 1.0, fromto)
        R = geo.quat_to_matrix(q)
        E = (R * half).T  # rows: half-edge vectors
        keep, corner, dist, normal = proxy.box_distance(p[None], E[None])
        assert keep.tolist() == [0]
        assert dist[0] <= exact + 1e-6
        if exact < -1e-4:
            assert dist[0] < 0
        signs = np.array([(corner[0] >> 2) & 1, (corner[0] >> 1) & 1, corner[0] & 1]) * 2 - 1
        c = p + signs @ E
        np.testing.assert_allclose(normal[0] @ c - cube, dist[0], atol=1e-9)  # the binding plane's corner
        # outside one face's slab only (the nearest feature is that face): exact
        box_lo = p - np.abs(E).sum(axis=0)
        box_hi = p + np.abs(E).sum(axis=0)
        k = int(np.argmax(np.abs(p)))
        others = [i for i in range(3) if i != k]
        if (box_lo[k] > cube or box_hi[k] < -cube) and all(box_hi[i] < cube and box_lo[i] > -cube for i in others):
            n_face += 1
            np.testing.assert_allclose(dist[0], exact, atol=1e-6)
    assert n_face >= 5
    # far boxes are left out with a finite reach
    keep, *_ = proxy.box_distance(np.array([[0.5, 0, 0]]), np.diag(half)[None], reach=0.05)
    assert keep.size == 0


def test_hand_boxes_match_the_mujoco_model(kin):
    """The hand's collision boxes as the IK sees them (corners in Pinocchio joint frames)
    are MuJoCo's box geoms of the palm and phalanges at random configurations."""
    m = models.load_model("franka_allegro")
    d = mujoco.MjData(m)
    boxes = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
             and (m.geom_contype[g] or m.geom_conaffinity[g])
             and mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]).split("_")[0]
             in ("palm", "index", "middle", "ring", "thumb")
             or mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) == "panda_link7"]
    assert len(kin.hand_boxes) == len(boxes) >= 18
    rng = np.random.default_rng(1)
    signs = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])
    import pinocchio as pin

    for _ in range(3):
        q = rng.uniform(kin.lower, kin.upper)
        for i, n in enumerate(kin.names):
            d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = q[i]
        mujoco.mj_forward(m, d)
        pin.forwardKinematics(kin.model, kin.data, kin.pin_q(q))
        for (jid, corners), g in zip(kin.hand_boxes, boxes, strict=True):
            M = kin.data.oMi[jid]
            ref = d.geom_xpos[g] + (signs * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T
            np.testing.assert_allclose(corners @ M.rotation.T + M.translation, ref, atol=1e-6)


def _held_at(palm, tips, obj_pose, cube: float, T: int = 5):
    """IK targets holding the hand at ``palm`` / ``tips`` for T frames (no table), with a
    cube of half size ``cube`` at ``obj_pose``, and its proxy."""
    from retarget.ik import ObjectProxy

    tg = IKTargets(palm=np.repeat(palm[None], T, 0), tips=np.repeat(tips[None], T, 0), contact=np.zeros((T, 4)),
                   table_height=-1.0, object_pose=np.repeat(obj_pose[None], T, 0))
    return tg, ObjectProxy.from_pieces([_cube_piece(cube)])


def test_ik_keeps_the_hand_boxes_out_of_the_object(kin):
    """An object overlapping the palm's back: the joint-origin term leaves the palm box
    inside it; ``link_object_margin`` moves the hand until every box clears the object."""
    q0 = kin.clip(np.array(kin.spec.home, float), 0.2)
    palm0 = kin.palm_pose(q0)
    tips0 = kin.tip_positions(q0)
    R = geo.quat_to_matrix(palm0[3:])
    cube = 0.03
    # the palm box spans x in [-0.0297, 0.0111] in the palm frame: the cube overlaps its back 1 cm
    centre = palm0[:3] + R @ np.array([-0.0297 - cube + 0.01, 0.0, 0.0475])
    obj = np.concatenate([centre, palm0[3:]])
    tg, proxy = _held_at(palm0, tips0, obj, cube)

    def deepest(q):
        import pinocchio as pin

        pin.forwardKinematics(kin.model, kin.data, kin.pin_q(q))
        worst = np.inf
        for jid, corners in kin.hand_boxes:
            M = kin.data.oMi[jid]
            c = (corners @ M.rotation.T + M.translation - centre) @ R
            E = 0.5 * (c[[4, 2, 1]] - c[0])
            worst = min(worst, float(proxy.box_distance(c.mean(0)[None], E[None])[2][0]))
        return worst

    cfg = IKConfig(object_weight=30.0, first_starts=1)
    off = IKSolver(kin, cfg, object_proxy=proxy).solve(tg, q_init=q0)
    on = IKSolver(kin, dataclasses.replace(cfg, link_object_margin=0.002), object_proxy=proxy).solve(tg, q_init=q0)
    assert deepest(off.q[-1]) < -0.005  # the palm box stays ~1 cm inside
    assert deepest(on.q[-1]) > 0.0  # clear (a soft term: the palm target pulls it back towards the margin)
    with pytest.raises(Exception, match="link_object_margin"):
        IKConfig(link_object_margin=float("nan"))


def test_table_shortfall_and_repair():
    """``IKSolver.table_shortfall`` measures how far the deepest watched point is under its
    clearance; ``IKSolver.repair`` re-solves the given rows from themselves, lifting them
    over the table, and leaves the others as they are (a floating hand: every point can move)."""
    kin = RobotKinematics.for_robot("allegro_floating")
    q0 = kin.clip(np.array(kin.spec.home, float), 0.2)
    palm0 = kin.palm_pose(q0)
    tips0 = kin.tip_positions(q0)
    cfg = IKConfig(smooth_weight=1.0)
    solver = IKSolver(kin, cfg)
    assert solver.table_shortfall(q0[None], float(palm0[2]) - 1.0)[0] == 0.0
    table = float(palm0[2]) - 0.01  # the palm 2 cm under its 3 cm clearance
    short = solver.table_shortfall(q0[None], table)[0]
    pad_short = table + kin.tip_radius.max() + cfg.table_margin - tips0[:, 2].min()
    assert short >= max(0.02, pad_short) - 1e-9
    # piecewise linear in the table height, slope 1 where short
    assert solver.table_shortfall(q0[None], table + 0.01)[0] == pytest.approx(short + 0.01, abs=1e-9)
    T = 3
    tg = IKTargets(palm=np.repeat(palm0[None], T, 0), tips=np.repeat(tips0[None], T, 0), contact=np.zeros((T, 4)),
                   table_height=table)
    qs = np.repeat(q0[None], T, 0)
    fixed = solver.repair(qs, tg, np.array([1]))
    np.testing.assert_array_equal(fixed[[0, 2]], qs[[0, 2]])
    after = solver.table_shortfall(fixed[1:2], table)[0]
    assert after < 0.2 * short, (short, after)
    with pytest.raises(Exception, match="limit_repair_rounds"):
        IKConfig(limit_repair_rounds=-1)


def test_limit_repair_reports_and_does_not_deepen(kin, demo):
    """``limit_repair_rounds``: the reference's stats say how many rows were under the table
    clearance in each round, and the repaired reference is not deeper than the smoothed one."""
    from retarget.kinematic import build_reference

    geom = HandGeometry.from_kinematics(kin)
    hf = human_hand_frames(demo.wrist_pose, human_palm_length(demo))
    palm, _ = hand_targets(hf, demo.fingertips, geom, knuckles_h=demo.right_keypoints[:, [1, 5, 9, 13, 17]],
                           finger_length_h=human_finger_lengths(demo))
    pl = auto_placement(demo, kin, palm, PlacementConfig(n_distance=2, n_bearing=2, n_yaw=4, refine_steps=1))
    d = transform_demo(demo, pl)
    d = dataclasses.replace(d, table_height=float(d.table_height) + 0.03)  # a table 3 cm higher: rows to repair
    base = IKConfig(limit_repair_tolerance=0.001)
    plain = build_reference(d, kin, dt=0.01, ik_config=base)
    fixed = build_reference(d, kin, dt=0.01, ik_config=dataclasses.replace(base, limit_repair_rounds=2))
    assert "limit_repair" not in plain.ik.stats
    rounds = fixed.ik.stats["limit_repair"]
    assert 1 <= len(rounds) <= 3 and all(r["rows"] >= 0 for r in rounds)
    s = IKSolver(kin, base)
    before = s.table_shortfall(plain.q, float(d.table_height)).max()
    after = s.table_shortfall(fixed.q, float(d.table_height)).max()
    assert after <= before + 1e-3
    assert rounds[0]["max_shortfall_m"] == pytest.approx(before, abs=1e-3)
    # the reported shifts are from the per-frame solution (every round), not the last smoothing's
    raw = build_reference(d, kin, dt=0.01, ik_config=dataclasses.replace(base, limit_fraction=0.0))
    shift = np.abs(fixed.q - raw.q).max(axis=0)
    got = np.array([fixed.ik.stats["limits"]["max_shift"][n] for n in kin.names])
    np.testing.assert_allclose(got, shift, atol=1e-4)


def test_ik_keeps_the_arm_capsules_out_of_the_object_when_asked(kin):
    """``arm_object_margin``: an object on the forearm's capsule end; off, the IK leaves the
    capsule in it (the arm is watched against the table only); on, the capsule clears it."""
    q0 = kin.clip(np.array(kin.spec.home, float), 0.2)
    palm0 = kin.palm_pose(q0)
    tips0 = kin.tip_positions(q0)
    import pinocchio as pin

    j5 = kin.joint_ids[kin.names.index("panda_joint5")]
    pts = [(j, off, rad) for j, off, rad in kin.link_points if j == j5]
    assert pts
    pin.forwardKinematics(kin.model, kin.data, kin.pin_q(q0))
    j, off, rad = pts[0]
    M = kin.data.oMi[j]
    p = M.rotation @ off + M.translation
    # the arm's self-motion (the palm's pose fixed) moves the point along v: the object sits
    # against it there, its +z face 1 cm into the capsule (turned so that +z is v)
    arm = np.nonzero(kin.arm_mask)[0]
    eps = 1e-6

    def pose_and_point(q):
        pin.forwardKinematics(kin.model, kin.data, kin.pin_q(q))
        pin.updateFramePlacements(kin.model, kin.data)
        Mj = kin.data.oMi[j]
        oM = kin.data.oMf[kin.palm_fid]
        return np.concatenate([oM.translation, pin.log3(oM.rotation)]), Mj.rotation @ off + Mj.translation

    y0, p0 = pose_and_point(q0)
    J, Jp = np.zeros((6, len(arm))), np.zeros((3, len(arm)))
    for c, i in enumerate(arm):
        dq = q0.copy()
        dq[i] += eps
        y, pp = pose_and_point(dq)
        J[:, c], Jp[:, c] = (y - y0) / eps, (pp - p0) / eps
    null = np.linalg.svd(J)[2][-1]
    v = Jp @ null
    v /= np.linalg.norm(v)
    z = np.array([0.0, 0.0, 1.0])
    ax = np.cross(z, v)
    ang = np.arctan2(np.linalg.norm(ax), z @ v)
    quat = np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * ax / max(np.linalg.norm(ax), 1e-12)])
    cube = 0.03
    centre = p - v * (cube + rad - 0.01)
    obj = np.concatenate([centre, quat])
    Rq = geo.quat_to_matrix(quat)
    tg, proxy = _held_at(palm0, tips0, obj, cube)

    def depth(q):
        pin.forwardKinematics(kin.model, kin.data, kin.pin_q(q))
        M = kin.data.oMi[j]
        d, _ = proxy.distance(((M.rotation @ off + M.translation - centre) @ Rq)[None])
        return float(d[0]) - rad

    cfg = IKConfig(object_weight=30.0, first_starts=1)
    off_ = IKSolver(kin, cfg, object_proxy=proxy).solve(tg, q_init=q0)
    on = IKSolver(kin, dataclasses.replace(cfg, arm_object_margin=0.005), object_proxy=proxy).solve(tg, q_init=q0)
    assert depth(q0) == pytest.approx(-0.01, abs=1e-6)
    assert depth(off_.q[-1]) < -0.005
    assert depth(on.q[-1]) > 0.0
    assert on.palm_pos_err[-1] < 0.01  # the elbow moves out of the way, the palm stays
