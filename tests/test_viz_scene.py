"""MuJoCo model geometry -> static Rerun entities, body poses per frame (read back from the .rrd)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.viz.rr_util import close_recording, open_recording
from spider_deploy.viz.rrd_read import read_column, read_rrd
from spider_deploy.viz.scene_log import SceneLogger

# A stand-in scene with every primitive, a mesh, a visual-only geom, a free object and a
# hinge chain named like the project's joints.
SCENE_XML = """
<mujoco model="standin">
  <asset>
    <mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/>
    <material name="red" rgba="1 0 0 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="table" type="box" pos="0.5 0 0.2" size="0.3 0.3 0.02"/>
    <body name="base" pos="0 0 0.1">
      <geom name="base_col" type="cylinder" size="0.05 0.05"/>
      <body name="link1" pos="0 0 0.1">
        <joint name="panda_joint1" type="hinge" axis="0 0 1"/>
        <geom name="l1_col" type="capsule" size="0.03 0.1" pos="0 0 0.1"/>
        <geom name="l1_vis" type="ellipsoid" size="0.04 0.05 0.12" pos="0 0 0.1" contype="0" conaffinity="0"
              material="red"/>
        <body name="link2" pos="0 0 0.2">
          <joint name="index_j0" type="hinge" axis="0 1 0"/>
          <geom name="tip" type="sphere" size="0.02" pos="0.1 0 0"/>
          <geom name="tetra" type="mesh" mesh="tet"/>
        </body>
      </body>
    </body>
    <body name="object" pos="0.5 0 0.3">
      <freejoint name="object_free"/>
      <geom name="object_box" type="box" size="0.03 0.03 0.03" rgba="0 0 1 1"/>
      <geom name="hidden" type="sphere" size="0.01" rgba="0 0 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(SCENE_XML)


def _write(tmp_path, model, n=50, geoms="auto"):
    path = tmp_path / "scene.rrd"
    rec = open_recording("retarget", path)
    sl = SceneLogger(model, geoms=geoms)
    stats = sl.log_static(rec)
    t = np.arange(n) * 0.02
    q = np.stack([np.linspace(0, 1.0, n), np.linspace(0, -0.5, n)], axis=1)
    obj = np.tile([0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0], (n, 1))
    obj[:, 2] += np.linspace(0, 0.2, n)
    qpos = sl.qpos_from(["panda_joint1", "index_j0"], q, free_bodies={"object": obj})
    sent = sl.log_poses(rec, t, qpos)
    close_recording(rec)
    return path, sl, stats, sent, qpos, t


def test_static_geometry_and_poses(tmp_path, model):
    path, sl, stats, sent, qpos, t = _write(tmp_path, model)
    # auto: link1 shows its visual ellipsoid only; the alpha-0 geom is never drawn
    assert dict(stats.geoms) == {"plane": 1, "box": 2, "cylinder": 1, "ellipsoid": 1, "sphere": 1, "mesh": 1}
    assert stats.mesh_faces == 4 and stats.skipped == []
    assert sent == 3  # link1, link2, object move; base is welded to the world
    s = read_rrd(path)
    assert s.has_blueprint and s.timelines == {"episode_time"}
    e = s.entities
    # primitives of a body are batched into one entity, one archetype per kind, labelled by geom
    assert {"Boxes3D:half_sizes", "Boxes3D:fill_mode"} <= e["/world/scene/world/primitives"].components
    _, labels = read_column(path, "world/scene/world/primitives", "Boxes3D:labels")
    assert labels == [["floor", "table"]]
    # auto: link1 has a visual geom, so its collision capsule is not drawn
    assert "Capsules3D:lengths" not in e["/world/scene/link1/primitives"].components
    assert {"Ellipsoids3D:half_sizes"} <= e["/world/scene/link1/primitives"].components
    assert "Ellipsoids3D:half_sizes" in e["/world/scene/link2/primitives"].components  # the tip sphere
    assert {"Mesh3D:vertex_positions", "Mesh3D:triangle_indices", "Mesh3D:vertex_normals",
            "Transform3D:translation"} <= e["/world/scene/link2/tetra"].components
    _, labels = read_column(path, "world/scene/object/primitives", "Boxes3D:labels")
    assert labels == [["object_box"]]  # the alpha-0 sphere is never drawn
    assert "Ellipsoids3D:half_sizes" not in e["/world/scene/object/primitives"].components
    for body in ("link1", "link2", "object"):
        ent = e[f"/world/scene/{body}"]
        assert ent.rows == len(t) and ent.timelines == {"episode_time"}
    assert e["/world/scene/base"].static and e["/world/scene/base"].rows == 0
    # geometry is static: no per-frame rows below the bodies
    below = [v for k, v in e.items() if k.startswith("/world/scene/") and k.count("/") == 4]
    assert below and all(v.rows == 0 and v.static_rows for v in below)
    # poses read back equal MuJoCo's forward kinematics (float32 storage)
    xpos, xquat = sl.body_poses(qpos)
    b = model.body("link2").id
    tt, tr = read_column(path, "world/scene/link2", "Transform3D:translation", "episode_time")
    _, qu = read_column(path, "world/scene/link2", "Transform3D:quaternion", "episode_time")
    np.testing.assert_allclose(tt, t, atol=1e-9)
    np.testing.assert_allclose(np.array([r[0] for r in tr]), xpos[:, b], atol=1e-6)
    np.testing.assert_allclose(np.array([r[0] for r in qu]), xquat[:, b][:, [1, 2, 3, 0]], atol=1e-6)
    _, ot = read_column(path, "world/scene/object", "Transform3D:translation", "episode_time")
    np.testing.assert_allclose([r[0][2] for r in ot], 0.3 + np.linspace(0, 0.2, len(t)), atol=1e-6)


def test_primitive_conventions(tmp_path, model):
    path, *_ = _write(tmp_path, model, n=2, geoms="collision")
    # MuJoCo capsule: centred at its geom pos (0, 0, 0.1) in the body, half-length 0.1 ->
    # Rerun capsule of length 0.2 starting at the body-frame point (0, 0, 0)
    _, ln = read_column(path, "world/scene/link1/primitives", "Capsules3D:lengths")
    _, tr = read_column(path, "world/scene/link1/primitives", "Capsules3D:translations")
    assert ln == [[pytest.approx(0.2)]]
    np.testing.assert_allclose(tr[0][0], [0, 0, 0.0], atol=1e-7)
    _, hs = read_column(path, "world/scene/world/primitives", "Boxes3D:half_sizes")
    np.testing.assert_allclose(hs[0][0][:2], [1.0, 1.0])  # infinite plane drawn 2 m x 2 m
    _, c = read_column(path, "world/scene/world/primitives", "Boxes3D:centers")
    np.testing.assert_allclose(c[0][1], [0.5, 0, 0.2], atol=1e-7)  # the table box at its geom pos
    s = read_rrd(path)
    assert "Ellipsoids3D:half_sizes" not in s.entities["/world/scene/link1/primitives"].components


def test_material_colour_and_errors(tmp_path, model):
    path, *_ = _write(tmp_path, model, n=2)
    _, col = read_column(path, "world/scene/link1/primitives", "Ellipsoids3D:colors")
    assert col[0][0] == 0xFF0000FF  # material red, packed RGBA
    sl = SceneLogger(model)
    with pytest.raises(ConfigError, match=r"joint 'nope' not in the model; valid: .*panda_joint1"):
        sl.qpos_from(["nope"], np.zeros((2, 1)))
    with pytest.raises(ConfigError, match="body 'link1' has no free joint"):
        sl.qpos_from([], np.zeros((2, 0)), free_bodies={"link1": np.zeros((2, 7))})
    with pytest.raises(FormatError, match=r"expected shape \(N, 2\)"):
        sl.qpos_from(["panda_joint1", "index_j0"], np.zeros((2, 3)))
    with pytest.raises(ConfigError, match="geoms"):
        SceneLogger(model, geoms="pretty")


def test_menagerie_panda_static_once(tmp_path, menagerie_root):
    m = mujoco.MjModel.from_xml_path(str(menagerie_root / "franka_emika_panda" / "panda.xml"))
    path = tmp_path / "panda.rrd"
    rec = open_recording("retarget", path)
    sl = SceneLogger(m, geoms="collision")
    st = sl.log_static(rec)
    n = 100
    qpos = np.tile(m.qpos0, (n, 1))
    qpos[:, 0] = np.linspace(0, 1, n)
    sl.log_poses(rec, np.arange(n) * 0.01, qpos)
    close_recording(rec)
    s = read_rrd(path)
    assert st.geoms["mesh"] > 0 and not st.skipped
    assert s.entities["/world/scene/link7"].rows == n
    # the geometry is written once, not per frame: the file stays far below n x geometry
    assert s.size_bytes < 3 * (st.mesh_vertices * 24 + st.mesh_faces * 12) / 1.0 + 200_000
