"""The scene builder and the cached convex decomposition."""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest

from spider_deploy.demos.default import BOX_SIZE, box_mesh
from spider_deploy.errors import ConfigError
from spider_deploy.mesh import ConvexPiece, convex_decomposition, mesh_hash
from spider_deploy.scene import (
    OBJECT_BODY,
    OBJECT_JOINT,
    TABLE_GEOM,
    ObjectSpec,
    TableSpec,
    build_scene,
)


def _box_object(pose=(0.55, 0.0, 0.04, 1.0, 0.0, 0.0, 0.0), density=500.0):
    v, f = box_mesh()
    piece = ConvexPiece(v, f)  # a box is its own convex piece
    return ObjectSpec.from_mesh("box", v, f, np.array(pose), density=density, pieces=[piece])


def test_scene_has_table_object_and_robot():
    obj = _box_object()
    sc = build_scene("franka_allegro", obj, table=TableSpec(height=0.0))
    m = sc.compile()
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST  # scene.SCENE_INTEGRATOR
    assert m.opt.timestep == pytest.approx(0.01)
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM)
    assert m.geom_pos[gid, 2] + m.geom_size[gid, 2] == pytest.approx(0.0)  # table top at z = 0
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
    a, b, c = BOX_SIZE
    assert m.body_mass[bid] == pytest.approx(500.0 * a * b * c, rel=1e-9)
    np.testing.assert_allclose(np.sort(m.body_inertia[bid]),
                               np.sort(m.body_mass[bid] / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])),
                               rtol=1e-6)
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)
    assert m.jnt_type[jid] == mujoco.mjtJoint.mjJNT_FREE
    # every robot joint and actuator of the spec is there, by name
    from spider_deploy.robots import get_robot_spec

    for n in get_robot_spec("franka_allegro").joint_names:
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) >= 0
    assert sc.object_geoms and all(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) >= 0 for g in sc.object_geoms)


def test_object_rests_on_the_table_and_the_robot_base_does_not_touch_it():
    obj = _box_object(pose=(0.55, 0.0, BOX_SIZE[2] / 2, 1.0, 0.0, 0.0, 0.0))
    m = build_scene("franka_allegro", obj).compile()
    d = mujoco.MjData(m)
    d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)]:][:7] = obj.pose
    from spider_deploy.robots import get_robot_spec

    spec = get_robot_spec("franka_allegro")
    for i, n in enumerate(spec.joint_names):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = spec.home[i]
        d.ctrl[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)] = spec.home[i]
    mujoco.mj_forward(m, d)
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM)
    robot_root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "panda_link0")
    for _ in range(50):
        mujoco.mj_step(m, d)
        for c in d.contact[: d.ncon]:
            if table in (c.geom1, c.geom2):  # the arm base stands on the table: no contact
                other = c.geom2 if c.geom1 == table else c.geom1
                assert m.geom_bodyid[other] != robot_root
    oa = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)]
    assert abs(d.qpos[oa + 2] - obj.pose[2]) < 2e-3  # the box stays on the table


def test_floating_hand_scene_and_bad_inputs():
    sc = build_scene("allegro_floating", _box_object())
    m = sc.compile()
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "wrist_x") >= 0
    with pytest.raises(ConfigError, match="integrator"):
        build_scene("franka_allegro", _box_object(), integrator="leapfrog")
    v, f = box_mesh()
    with pytest.raises(ConfigError, match="density"):
        ObjectSpec.from_mesh("box", v, f, np.array([0, 0, 0, 1.0, 0, 0, 0]), pieces=[ConvexPiece(v, f)])
    with pytest.raises(ConfigError, match="quaternion"):
        ObjectSpec.from_mesh("box", v, f, np.array([0, 0, 0, 2.0, 0, 0, 0]), density=1.0, pieces=[ConvexPiece(v, f)])
    empty = build_scene("franka_allegro", None)
    assert empty.object_body is None and empty.compile().nbody > 1


def test_convex_decomposition_is_cached_by_mesh_hash(tmp_path):
    # a non-convex L-shaped prism: CoACD must split it
    pts2 = np.array([[0, 0], [0.06, 0], [0.06, 0.02], [0.02, 0.02], [0.02, 0.06], [0, 0.06]], float)
    n = len(pts2)
    v = np.concatenate([np.c_[pts2, np.zeros(n)], np.c_[pts2, np.full(n, 0.03)]])
    faces = []
    tri = [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)]
    for a, b, c in tri:
        faces.append((a, c, b))  # bottom, normal -z
        faces.append((a + n, b + n, c + n))  # top, +z
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, j + n), (i, j + n, i + n)]
    f = np.array(faces)
    from spider_deploy.mesh import mass_properties

    assert mass_properties(v, f, density=1.0).volume == pytest.approx(0.03 * (0.06 * 0.02 + 0.02 * 0.04), rel=1e-9)
    t0 = time.perf_counter()
    p1 = convex_decomposition(v, f, threshold=0.02, cache=tmp_path)
    t1 = time.perf_counter()
    p2 = convex_decomposition(v, f, threshold=0.02, cache=tmp_path)
    t2 = time.perf_counter()
    assert len(p1) >= 2
    assert len(list(tmp_path.glob("*.npz"))) == 1
    for a, b in zip(p1, p2, strict=True):
        np.testing.assert_array_equal(a.vertices, b.vertices)
    assert t2 - t1 < max(0.2, 0.5 * (t1 - t0))  # the second call reads the cache
    # a different setting is a different entry; the hash covers the mesh
    convex_decomposition(v, f, threshold=0.05, cache=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    v2 = v.copy()
    v2[0, 0] += 1e-4
    assert mesh_hash(v, f) != mesh_hash(v2, f)
    with pytest.raises(ConfigError, match="threshold"):
        convex_decomposition(v, f, threshold=1.5, cache=False)
