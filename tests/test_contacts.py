"""Demo contact extraction, debouncing, signed distance and grasp adaptation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from retarget.contacts import (
    ContactConfig,
    GraspConfig,
    _runs,
    debounce,
    extract_contacts,
    flags_on_clock,
    robot_grasps,
)
from spider_deploy import geometry as geo
from spider_deploy.demos.default import BOX_SIZE, box_mesh, box_signed_distance, make_default_demo
from spider_deploy.mesh import MeshSDF, mass_properties

TIPS = ("index_tip", "middle_tip", "ring_tip", "thumb_tip")


@pytest.fixture(scope="module")
def default_demo():
    return make_default_demo(seed=0)


# --- signed distance ----------------------------------------------------------------------


def test_mesh_sdf_matches_the_analytic_box():
    v, f = box_mesh()
    sdf = MeshSDF(v, f, candidates=4)  # few candidates: exercises the exact fallback too
    assert sdf.closed
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.08, 0.08, size=(400, 3))
    r = sdf.query(p)
    np.testing.assert_allclose(r.distance, box_signed_distance(p), atol=1e-12)
    assert (r.distance < 0).sum() > 10  # some points inside
    # closest points lie on the surface, normals are unit and point outward
    np.testing.assert_allclose(box_signed_distance(r.closest), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(r.normal, axis=1), 1.0, atol=1e-9)
    out = sdf.project_outside(p, clearance=0.005)
    assert box_signed_distance(out).min() >= 0.005 - 1e-12


def test_mass_properties_of_a_box_are_exact():
    v, f = box_mesh()
    a, b, c = BOX_SIZE
    mp = mass_properties(v, f, density=500.0)
    assert mp.volume == pytest.approx(a * b * c, rel=1e-12)
    assert mp.mass == pytest.approx(500.0 * a * b * c, rel=1e-12)
    np.testing.assert_allclose(mp.com, 0.0, atol=1e-12)
    expect = mp.mass / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(np.diag(mp.inertia), expect, rtol=1e-10)
    assert mass_properties(v, f, mass=0.2).mass == pytest.approx(0.2)


# --- debouncing ---------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=80), st.integers(0, 6), st.integers(0, 6))
def test_debounce_properties(raw, n_on, n_off):
    fps = 10.0
    out = debounce(np.array(raw), fps, n_on / fps, n_off / fps)
    for a, b in _runs(out):  # every surviving contact is at least min_on long
        assert b - a >= n_on
    runs = _runs(out)
    for (_, a1), (b0, _) in zip(runs[:-1], runs[1:], strict=True):  # and no short gap remains
        assert b0 - a1 >= n_off
    if n_on == 0 and n_off == 0:
        np.testing.assert_array_equal(out, raw)


def test_debounce_drops_blips_and_fills_gaps():
    x = np.zeros(40, bool)
    x[5:7] = True  # 0.2 s blip at 10 Hz
    x[10:20] = True
    x[21:30] = True  # 0.1 s gap inside a contact
    y = debounce(x, 10.0, 0.3, 0.2)
    assert not y[5:7].any()
    assert y[10:30].all()


def test_flags_on_clock_nearest():
    t = np.array([0.0, 0.1, 0.2])
    f = np.array([[0], [1], [0]], bool)
    g = flags_on_clock(t, f, np.array([0.0, 0.04, 0.06, 0.14, 0.2]))
    assert g[:, 0].tolist() == [False, False, True, True, False]


# --- the default demo ---------------------------------------------------------------------


def test_default_demo_contacts(default_demo):
    c = extract_contacts(default_demo)
    idx = {f: c.finger_index(f) for f in c.fingers}
    t = default_demo.times
    hold = (t > 2.2) & (t < 4.5)  # hold .. place: thumb, index and middle touch the box
    for f in ("thumb", "index", "middle"):
        assert c.flags[hold, idx[f]].all(), f
        assert np.isfinite(c.points_obj[idx[f]]).all()
        assert abs(box_signed_distance(c.points_obj[idx[f]][None])[0]) < 1e-9  # on the surface
    for f in ("ring", "pinky"):  # curled clear of the box
        assert not c.flags[:, idx[f]].any(), f
    assert not c.flags[t < 1.3, :].any()  # nothing touches during the approach
    # thumb on the -x face, index/middle on the +x face (the demo's grasp)
    assert c.normals_obj[idx["thumb"]] @ np.array([-1.0, 0, 0]) > 0.9
    assert c.normals_obj[idx["index"]] @ np.array([1.0, 0, 0]) > 0.9
    s = c.summary()
    assert s["thumb"]["contact_s"] > 2.0 and s["ring"]["contact_s"] == 0.0


def test_robot_grasp_keeps_an_opposed_grasp(default_demo):
    sdf = MeshSDF(default_demo.object_vertices, default_demo.object_faces)
    c = extract_contacts(default_demo, sdf)
    rc = robot_grasps(default_demo, c, TIPS, sdf)
    (g,) = rc.grasps
    assert set(g["tips"]) == {"index_tip", "middle_tip", "thumb_tip"}
    n = rc.normal_obj
    assert n[3] @ n[0] < -0.9 and n[3] @ n[1] < -0.9  # thumb opposes index and middle
    assert np.linalg.norm(rc.point_obj[0] - rc.point_obj[1]) >= 0.02  # fingers apart


def test_grasp_adaptation_opposes_a_one_sided_human_grasp():
    """Human tips that all sank into one face become a thumb-vs-fingers grasp."""
    v, f = box_mesh((0.06, 0.06, 0.10))
    # a finer mesh: subdivide the box faces into a grid of vertices
    g = np.linspace(-1, 1, 7)
    pts = []
    for ax in range(3):
        for s in (-1, 1):
            for a in g:
                for b in g:
                    p = np.zeros(3)
                    p[ax] = s
                    p[(ax + 1) % 3], p[(ax + 2) % 3] = a, b
                    pts.append(p * np.array([0.03, 0.03, 0.05]))
    sdf = MeshSDF(v, f)
    sdf_v = np.unique(np.round(np.array(pts), 9), axis=0)
    # human tips: all just inside the -y face, thumb at the -x edge, fingers toward +x
    H = np.array([[0.02, -0.025, 0.0], [0.01, -0.025, -0.02], [0.0, -0.025, -0.04], [-0.022, -0.027, 0.0]])
    from retarget.contacts import _optimise_grasp

    class Dense:  # the box SDF with a dense vertex set (candidates) and their normals
        vertices = sdf_v
        _vn = sdf.query(sdf_v).normal

        @staticmethod
        def query(p):
            return sdf.query(p)

    before = sdf.query(H).normal
    assert before[3] @ before[:3].mean(0) > 0  # the human thumb pushes the same way as the fingers
    P, N, e0, e1 = _optimise_grasp(Dense, H, 3, np.zeros(3), np.ones(len(sdf_v), bool), GraspConfig(radius=0.05))
    assert e1 < e0
    nf = N[:3].mean(0)
    assert N[3] @ nf / np.linalg.norm(nf) < -0.7  # now the thumb opposes the fingers
    assert np.all(np.linalg.norm(P - H, axis=1) <= 0.05 + 1e-9)


def test_dexmv_contacts_hold_while_carried(dexmv_path):
    from spider_deploy.formats import load_demo

    d = load_demo(dexmv_path)
    sdf = MeshSDF(d.object_vertices, d.object_faces)
    c = extract_contacts(d, sdf, ContactConfig())
    i = {f: c.finger_index(f) for f in c.fingers}
    assert c.distance[75:, [i["index"], i["middle"], i["ring"]]].min() < -0.015  # the known ~2 cm sinking
    # the bottle is in the air until the end: the grasp holds to the last frame
    for f in ("thumb", "index", "middle", "ring"):
        assert c.flags[80:, i[f]].all(), f
    assert not c.flags[:40].any()  # the hand starts 52 cm away
    rc = robot_grasps(d, c, TIPS, sdf)
    n = rc.normal_obj
    nf = n[:3].mean(0)
    assert n[3] @ nf / np.linalg.norm(nf) < -0.5  # thumb opposes the fingers after adaptation
    # contact points are on the surface and above the table during the whole grasp
    r = sdf.query(rc.point_obj)
    assert np.abs(r.distance).max() < 1e-6
    g = rc.grasps[0]
    z = geo.pose_apply(d.object_pose[g["start"]:g["stop"]][:, None], rc.point_obj[None])[..., 2]
    assert z.min() >= d.table_height + 0.02 - 1e-9
