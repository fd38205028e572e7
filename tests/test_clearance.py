"""retarget.clearance: commanded finger poses lifted above the table."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from retarget.clearance import TableClearance
from spider_deploy.errors import ConfigError
from spider_deploy.robots import get_robot_spec
from spider_deploy.scene import build_scene

SPEC = get_robot_spec("franka_allegro")
NAMES = SPEC.joint_names
HAND = SPEC.hand.joint_names


@pytest.fixture(scope="module")
def setup():
    model = build_scene("franka_allegro", None).compile()
    q = np.asarray(SPEC.home, float).copy()
    # curl every finger: flex the three distal joints of each
    for f in ("index", "middle", "ring"):
        for j in (1, 2, 3):
            q[NAMES.index(f"{f}_j{j}")] = 1.2
    probe = TableClearance(model, NAMES, SPEC.fingertip_sites, -10.0, HAND, clearance=0.0)
    probe._set(q)
    finger_low = min(probe._lowest_point(g)[0] for geoms, _ in probe.fingers for g in geoms)
    # the table top 1 cm above the lowest finger point
    return model, q, finger_low + 0.01


def _geom_lowest_brute(tc: TableClearance, g: int) -> float:
    # sample the geom's surface with MuJoCo's own ray casting from below (primitives only)
    d = tc.d
    c = d.geom_xpos[g]
    up = np.array([0.0, 0.0, 1.0])
    best = np.inf
    for dx in np.linspace(-0.03, 0.03, 13):
        for dy in np.linspace(-0.03, 0.03, 13):
            start = np.array([c[0] + dx, c[1] + dy, c[2] - 0.5])
            dist = mujoco.mju_rayGeom(d.geom_xpos[g], d.geom_xmat[g], tc.m.geom_size[g], start, up,
                                      int(tc.m.geom_type[g]))
            if dist >= 0:
                best = min(best, start[2] + dist)
    return best


def test_lowest_points_are_exact(setup):
    model, q, _ = setup
    tc = TableClearance(model, NAMES, SPEC.fingertip_sites, 0.0, HAND, clearance=0.0)
    tc._set(q)
    checked = 0
    for geoms, _ in tc.fingers:
        for g in geoms:
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                continue
            z, _ = tc._lowest_point(g)
            brute = _geom_lowest_brute(tc, g)
            assert z <= brute + 1e-6  # never above the surface
            assert z == pytest.approx(brute, abs=1.5e-3)  # and within the ray grid's resolution
            checked += 1
    assert checked >= 8


def test_fingers_below_the_table_are_lifted_and_nothing_else_moves(setup):
    model, q, table = setup
    tc = TableClearance(model, NAMES, SPEC.fingertip_sites, table, HAND, clearance=0.002)
    assert tc.lowest(q) < -0.005
    ctrl = np.stack([q, q])
    out, changed = tc.project(ctrl)
    assert changed == 2
    assert tc.lowest(out[0]) > -1e-3
    arm = [NAMES.index(n) for n in SPEC.arm.joint_names]
    np.testing.assert_array_equal(out[:, arm], ctrl[:, arm])
    moved = np.abs(out[0] - q) > 1e-9
    assert moved.any() and all(NAMES[i] in HAND for i in np.flatnonzero(moved))
    lo = np.array([j.lower for j in SPEC.hand.joints])
    hi = np.array([j.upper for j in SPEC.hand.joints])
    h = [NAMES.index(n) for n in HAND]
    assert (out[0, h] >= lo - 1e-12).all() and (out[0, h] <= hi + 1e-12).all()


def test_a_clear_pose_is_left_alone(setup):
    model, q, table = setup
    tc = TableClearance(model, NAMES, SPEC.fingertip_sites, table - 0.1, HAND)
    out, changed = tc.project(q[None])
    assert changed == 0
    np.testing.assert_array_equal(out[0], q)


def test_unknown_names_are_refused(setup):
    model, _, _ = setup
    with pytest.raises(ConfigError, match="not in the model"):
        TableClearance(model, ("nope",) + NAMES[1:], SPEC.fingertip_sites, 0.0, HAND)
    with pytest.raises(ConfigError, match="site"):
        TableClearance(model, NAMES, ("no_site",), 0.0, HAND)


def _ray_lowest(tc: TableClearance, g: int) -> float:
    # the lowest surface point by ray casting from below: a 1 cm grid over the geom's
    # bounding sphere, then a 1 mm grid around the best ray
    d, m = tc.d, tc.m
    up = np.array([0.0, 0.0, 1.0])

    def cast(cx, cy, half, n):
        best = (np.inf, cx, cy)
        for x in np.linspace(cx - half, cx + half, n):
            for y in np.linspace(cy - half, cy + half, n):
                start = np.array([x, y, d.geom_xpos[g][2] - 1.0])
                dist = mujoco.mju_rayGeom(d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g], start, up,
                                          int(m.geom_type[g]))
                if dist >= 0 and start[2] + dist < best[0]:
                    best = (start[2] + dist, x, y)
        return best

    r = float(m.geom_rbound[g])
    _, x, y = cast(d.geom_xpos[g][0], d.geom_xpos[g][1], r, int(2 * r / 0.01) + 1)
    return cast(x, y, 0.01, 21)[0]


def test_arm_link_lowest_points_are_exact(setup):
    """The arm links' capsules, tilted as in a low reach: the lowest point is the surface's
    (MuJoCo's ray casting from below), not the corner of a bounding box (the geom type
    arrives as a numpy integer, which a membership test of the enum does not match:
    panda_link6 came out 5.2 cm too low). The pre-flight measures with the same function."""
    model, q0, _ = setup
    tc = TableClearance(model, NAMES, SPEC.fingertip_sites, -10.0, HAND, arm_link_clearance=0.0)
    assert tc.link_geoms and {int(model.geom_type[g]) for g in tc.link_geoms} >= {int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
    rng = np.random.default_rng(3)
    arm = [NAMES.index(n) for n in SPEC.arm.joint_names]
    checked = 0
    for _ in range(4):
        q = q0.copy()
        q[arm] += rng.uniform(-0.8, 0.8, len(arm))
        q = np.clip(q, [j.lower for j in SPEC.joints], [j.upper for j in SPEC.joints])
        tc._set(q)
        for g in tc.link_geoms:
            z, p = tc._lowest_point(g)
            assert p[2] == z
            if int(model.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_MESH):
                brute = _ray_lowest(tc, g)
                assert z <= brute + 1e-6
                assert z == pytest.approx(brute, abs=1.5e-3)
                checked += 1
    assert checked >= 20


def test_a_low_flange_is_lifted_straight_up_by_the_arm(setup):
    """An arm site (the flange) below its clearance is lifted by the arm's joints to the
    clearance, its orientation held; the hand's joints stay (no fingertips watched here)."""
    model, q, _ = setup
    d = mujoco.MjData(model)
    tc0 = TableClearance(model, NAMES, SPEC.fingertip_sites, -10.0, HAND)
    tc0._set(q)
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "flange")
    z0, R0 = tc0.d.site_xpos[sid].copy(), tc0.d.site_xmat[sid].reshape(3, 3).copy()
    table = float(z0[2]) - 0.03  # the flange 3 cm above the table: 2 cm too low for 5 cm
    tc = TableClearance(model, NAMES, (), table, HAND, arm_sites={"flange": 0.05})
    assert tc.arm_site_gap(q) == pytest.approx(-0.02, abs=1e-9)
    out, changed = tc.project(q[None])
    assert changed == 1 and tc.arm_site_gap(out[0]) > -1e-4
    arm = [NAMES.index(n) for n in SPEC.arm.joint_names]
    hand = [NAMES.index(n) for n in HAND]
    np.testing.assert_array_equal(out[0, hand], q[hand])
    assert np.abs(out[0, arm] - q[arm]).max() > 1e-3
    d.qpos[[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in NAMES]] = out[0]
    mujoco.mj_kinematics(model, d)
    z1, R1 = d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3)
    assert z1[2] - z0[2] == pytest.approx(0.02, abs=1.5e-3)  # straight up
    assert np.linalg.norm(z1[:2] - z0[:2]) < 2e-3
    assert np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1))) < 1.0
    with pytest.raises(ConfigError, match="arm site"):
        TableClearance(model, NAMES, SPEC.fingertip_sites, 0.0, HAND, arm_sites={"nope": 0.05})


def test_a_low_arm_link_is_lifted_and_the_hand_moves_little(setup):
    """The arm links' lowest point (the first link excepted) is lifted to its clearance by
    the arm's joints, the flange held softly: in a low reach (the start of a retargeted
    mug lift, whose wrist housing's capsule reaches 3.6 cm into the table) every link ends above the
    table, the flange moves about as much as the lift needs, the fingers stay."""
    model, q, _ = setup
    q = q.copy()
    arm = [NAMES.index(n) for n in SPEC.arm.joint_names]
    q[arm] = [-0.939, 1.128, 0.086, -1.468, 1.168, 1.205, 1.685]
    probe = TableClearance(model, NAMES, (), 0.0, HAND, arm_sites={"flange": -1.0}, arm_link_clearance=0.0)
    bodies = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g])) for g in probe.link_geoms}
    assert "panda_link1" not in bodies and {"panda_link2", "panda_link6", "panda_link7"} <= bodies
    probe._set(q)
    lows = {g: probe._lowest_point(g)[0] for g in probe.link_geoms}
    worst = min(lows, key=lows.get)
    assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[worst])) == "panda_link6"
    assert probe.link_gap(q) == pytest.approx(lows[worst], abs=1e-12) and lows[worst] < -0.03
    tc = TableClearance(model, NAMES, (), 0.0, HAND, arm_sites={"flange": -1.0}, arm_link_clearance=0.005)
    out, changed = tc.project(q[None])
    assert changed == 1 and tc.link_gap(out[0]) > -1e-3
    hand = [NAMES.index(n) for n in HAND]
    np.testing.assert_array_equal(out[0, hand], q[hand])
    assert np.abs(out[0, arm] - q[arm]).max() < 0.3  # no reconfiguration
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "flange")
    tc._set(q)
    f0 = tc.d.site_xpos[sid].copy()
    tc._set(out[0])
    assert np.linalg.norm(tc.d.site_xpos[sid] - f0) < 1.5 * (0.005 - lows[worst])  # ~ the lift, not more
    # without the option the links are not watched; a clear pose is left alone
    assert TableClearance(model, NAMES, (), 0.0, HAND).link_gap(q) == float("inf")
    again, n = tc.project(out)
    assert n == 0 and np.array_equal(again, out)


def test_the_export_alternates_clearance_and_smoothing_until_both_hold(monkeypatch):
    """retarget.deployable.limit_controls: while the exact clearance after the smoothing
    still lifts rows, the (padded clearance, smoothing, exact clearance) round is repeated,
    at most EXPORT_PROJECTION_ROUNDS more times (default 0: one round); the result is the
    last round's."""
    import retarget.deployable as dep

    class Lift:  # a projection that lifts column 0 to `floor` and counts the rows it moved
        def __init__(self, floor):
            self.floor, self.calls = floor, 0

        def project(self, x):
            self.calls += 1
            y = np.array(x, dtype=float, copy=True)
            low = y[:, 0] < self.floor - 1e-9
            y[low, 0] = self.floor
            return y, int(low.sum())

    import spider_deploy.trajectory as traj

    cuts = [0.08]  # the first smoothing rounds every value down by 8 cm, the later ones by 2 cm

    def undercut(c, dt, **kw):
        y = np.array(c, dtype=float, copy=True)
        y[:, 0] -= cuts.pop() if cuts else 0.02
        return y, None

    monkeypatch.setattr(traj, "smooth_within_limits", undercut)
    monkeypatch.setattr(dep, "EXPORT_PROJECTION_ROUNDS", 3)
    ctrl = np.zeros((200, 2))
    ctrl[95:105, 0] = -1.0
    limits = {k: np.zeros(2) for k in ("lower", "upper", "vel", "acc", "jerk")}
    before, after = Lift(0.05), Lift(0.0)
    x, _rep, lifted = dep.limit_controls(ctrl, 0.01, limits, (before, after), 0.1, 8.0, 0.8)
    # round 1: padded lift of every row to 5 cm, smoothed to -3 cm, all 200 lifted by the exact
    # projection; round 2: padded lift again, smoothed to 3 cm, nothing left to lift
    assert (before.calls, after.calls) == (2, 2)
    assert lifted == 600 and x[:, 0].min() == pytest.approx(0.03)
    # never more than the first round plus EXPORT_PROJECTION_ROUNDS
    monkeypatch.setattr(dep, "EXPORT_PROJECTION_ROUNDS", 0)
    cuts.append(0.08)
    before, after = Lift(0.05), Lift(0.0)
    x0, _rep, _ = dep.limit_controls(ctrl, 0.01, limits, (before, after), 0.1, 8.0, 0.8)
    assert (before.calls, after.calls) == (1, 1) and x0[:, 0].min() == pytest.approx(0.0)  # lifted, not smooth


def test_an_arm_assisted_lift_clears_the_table_and_changes_smoothly_with_the_depth(setup):
    """arm_assist: a finger below the table is lifted by its own joints and the wrist in
    one damped least-squares step; as the table rises through the curled fingers in 0.5 mm
    steps, every projected pose is clear of it and the commands change by small amounts
    from one step to the next (the finger-only projection may jump to a joint limit where
    the finger's lever is poor), and the wrist takes part."""
    model, q, top = setup
    arm = [i for i, n in enumerate(NAMES) if n not in HAND]
    prev, jumps = None, []
    for depth in np.arange(0.0, 0.0101, 0.0005):
        tc = TableClearance(model, NAMES, SPEC.fingertip_sites, top - 0.01 + depth, HAND, clearance=0.002,
                            arm_sites={SPEC.flange_site: 0.0}, arm_assist=True)
        out, n = tc.project(q[None])
        assert tc.lowest(out[0]) >= -1e-4, depth
        if prev is not None:
            jumps.append(np.abs(out[0] - prev).max())
        prev = out[0]
    assert max(jumps) < 0.1, max(jumps)
    assert np.abs(prev[arm] - q[arm]).max() > 1e-4  # the wrist took part
