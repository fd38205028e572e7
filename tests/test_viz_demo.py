"""Demo recordings: hand keypoints and bones, object mesh and pose, contact flags (read back)."""

from __future__ import annotations

import numpy as np
import pytest

from spider_deploy import geometry as geo
from spider_deploy.errors import FormatError
from spider_deploy.formats import Demo, load_demo
from spider_deploy.viz.demo_log import bone_strips, log_demo
from spider_deploy.viz.rr_util import close_recording, open_recording
from spider_deploy.viz.rrd_read import read_column, read_rrd

FINGERS = ("thumb", "index", "middle", "ring", "pinky")


def _synthetic_demo(T: int = 20) -> Demo:
    """A rigid right hand sliding along +x past a unit-cube object (kept small and exact)."""
    base = np.zeros((21, 3))
    for f in range(5):
        y = -0.04 + 0.02 * f  # thumb on -y
        for j in range(4):
            base[4 * f + 1 + j] = [0.08 + 0.025 * j, y, 0.0]
    base[1:5, 0] -= 0.05  # thumb shorter / set back so the palm frame is well defined
    kp = base[None] + np.linspace(0, 0.2, T)[:, None, None] * np.array([1.0, 0, 0])
    kp[..., 2] += 0.05
    obj = np.tile([0.3, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0], (T, 1))
    v = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Demo.from_keypoints(kp, fps=10.0, object_pose=obj, object_name="cube", object_vertices=v,
                               object_faces=f)


def test_bone_strips_follow_mano21():
    kp = np.arange(2 * 21 * 3, dtype=float).reshape(2, 21, 3)
    s = bone_strips(kp)
    assert s.shape == (2, 5, 5, 3)
    np.testing.assert_array_equal(s[1, 2, :, 0], kp[1, [0, 9, 10, 11, 12], 0])  # middle finger chain
    with pytest.raises(FormatError, match=r"\(T, 21, 3\)"):
        bone_strips(np.zeros((2, 20, 3)))


def test_synthetic_demo_recording(tmp_path):
    demo = _synthetic_demo()
    T = demo.n_frames
    flags = np.zeros((T, 5), dtype=bool)
    flags[5:12, 1] = True  # index touches from frame 5 to 11
    flags[8:, 0] = True  # thumb from frame 8 to the end
    path = tmp_path / "demo.rrd"
    rec = open_recording("demo", path)
    st = log_demo(rec, demo, contact_flags=flags)
    close_recording(rec)
    assert st.has_contacts and st.has_mesh and st.frames == T
    s = read_rrd(path)
    assert s.application_id == "spider-deploy-demo" and s.has_blueprint
    e = s.entities
    for ent in ("world/object", "world/hand/right/keypoints", "world/hand/right/bones",
                "world/hand/right/fingertips", "world/hand/right/wrist", "plots/object/height"):
        assert e["/" + ent].rows == T, ent
        assert e["/" + ent].timelines == {"episode_time"}
    for f in FINGERS:
        assert e[f"/plots/contact/{f}"].rows == T
    assert "/plots/contact_distance/thumb" not in e  # no distances given
    assert e["/world/object/mesh"].static and e["/world/table"].static and e["/info/demo"].static
    t, kp = read_column(path, "world/hand/right/keypoints", "Points3D:positions", "episode_time")
    np.testing.assert_allclose(t, np.arange(T) / 10.0, atol=1e-9)
    assert all(len(row) == 21 for row in kp)
    np.testing.assert_allclose(np.array(kp[3]), demo.right_keypoints[3], atol=1e-6)
    _, bones = read_column(path, "world/hand/right/bones", "LineStrips3D:strips", "episode_time")
    assert all(len(row) == 5 and all(len(s_) == 5 for s_ in row) for row in bones)
    _, tri = read_column(path, "world/object/mesh", "Mesh3D:triangle_indices")
    assert len(tri[0]) == 12
    _, c = read_column(path, "plots/contact/index", "Scalars:scalars", "episode_time")
    np.testing.assert_array_equal(np.array(c)[:, 0], flags[:, 1].astype(float))
    # contacting fingertips turn red; the others keep their finger colour
    _, cols = read_column(path, "world/hand/right/fingertips", "Points3D:colors", "episode_time")
    assert cols[6][1] == 0xE61E1EFF and cols[6][0] != 0xE61E1EFF
    # one event per contact change: index on/off, thumb on
    et, ev = read_column(path, "events", "TextLog:text", "episode_time")
    assert [x[0] for x in ev] == ["index: contact on", "thumb: contact on", "index: contact off"]
    np.testing.assert_allclose(et, [0.5, 0.8, 1.2], atol=1e-9)


def test_contact_from_distances_and_shape_errors(tmp_path):
    demo = _synthetic_demo(T=6)
    dist = np.full((6, 5), 0.05)
    dist[2:4, 2] = 0.004  # middle within 1 cm -> contact
    path = tmp_path / "d.rrd"
    rec = open_recording("demo", path)
    log_demo(rec, demo, tip_distance=dist)
    with pytest.raises(FormatError, match=r"tip_distance: expected shape \(6, 5\)"):
        log_demo(rec, demo, tip_distance=np.zeros((6, 4)))
    close_recording(rec)
    _, c = read_column(path, "plots/contact/middle", "Scalars:scalars", "episode_time")
    np.testing.assert_array_equal(np.array(c)[:, 0], [0, 0, 1, 1, 0, 0])
    _, d = read_column(path, "plots/contact_distance/middle", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(np.array(d)[:, 0], dist[:, 2])


def test_dexmv_demo_recording(tmp_path, dexmv_path):
    from spider_deploy.mesh import MeshSDF

    demo = load_demo(dexmv_path)
    tips = geo.pose_apply(geo.pose_inverse(demo.object_pose)[:, None, :], demo.fingertips)
    dist = MeshSDF(demo.object_vertices, demo.object_faces).signed_distance(tips.reshape(-1, 3)).reshape(-1, 5)
    path = tmp_path / "dexmv.rrd"
    rec = open_recording("demo", path)
    log_demo(rec, demo, tip_distance=dist)
    close_recording(rec)
    s = read_rrd(path)
    assert s.entities["/world/hand/right/keypoints"].rows == 122
    assert s.entities["/plots/contact_distance/index"].rows == 122
    _, tri = read_column(path, "world/object/mesh", "Mesh3D:triangle_indices")
    assert len(tri[0]) == 4998
    # README: the bottle lifts 16.8 cm; the logged object height says the same
    _, h = read_column(path, "plots/object/height", "Scalars:scalars", "episode_time")
    h = np.array(h)[:, 0]
    assert h.max() - h[0] == pytest.approx(0.168, abs=0.01)
    assert s.size_bytes < 600_000  # mesh once + 122 frames


def test_default_demo_recording_opens(tmp_path):
    """The embedded default demo (what ``spider-deploy demo`` runs) becomes a readable recording
    through the same path ``spider-deploy view`` takes (contact distances from the mesh)."""
    from spider_deploy.demos.default import write_default_demo
    from spider_deploy.viz.recordings import build_recording
    from spider_deploy.viz.rrd_read import blueprint_views

    src = write_default_demo(tmp_path / "default.npz")
    kind, notes = build_recording(src, tmp_path / "default.rrd")
    assert kind == "demo" and notes == []
    s = read_rrd(tmp_path / "default.rrd")
    T = load_demo(src).n_frames
    assert s.entities["/world/hand/right/keypoints"].rows == T
    assert s.entities["/plots/contact_distance/thumb"].rows == T
    _, c = read_column(tmp_path / "default.rrd", "plots/contact/index", "Scalars:scalars", "episode_time")
    assert 0 < sum(x[0] for x in c) < T  # the box grasp: the index touches for part of the demo
    assert ("3D", "3D", "world") in blueprint_views(tmp_path / "default.rrd")
