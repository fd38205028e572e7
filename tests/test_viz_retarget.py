"""Retargeting recordings: RetargetRecorder (live) and log_episode (files), read back."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats import Episode, ModelIdentity
from spider_deploy.viz.retarget_log import RetargetRecorder, free_body_name, log_episode
from spider_deploy.viz.rr_util import close_recording, open_recording
from spider_deploy.viz.rrd_read import read_column, read_rrd

XML = """
<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <body name="link1" pos="0 0 0.1">
      <joint name="panda_joint1" axis="0 0 1"/>
      <geom type="capsule" size="0.03 0.1" pos="0 0 0.1"/>
      <body name="f1" pos="0 0 0.2">
        <joint name="index_j0" axis="0 1 0"/>
        <geom type="box" size="0.01 0.01 0.03"/>
        <site name="index_tip" pos="0 0 0.03"/>
      </body>
      <body name="f2" pos="0 0.02 0.2">
        <joint name="thumb_j0" axis="0 1 0"/>
        <geom type="sphere" size="0.01"/>
      </body>
    </body>
    <body name="object" pos="0.3 0 0.05">
      <freejoint/>
      <geom type="box" size="0.03 0.03 0.03"/>
    </body>
  </worldbody>
</mujoco>
"""
JOINTS = ("panda_joint1", "index_j0", "thumb_j0")


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(XML)


def _traj(n):
    t = np.arange(n) * 0.01
    q = np.stack([np.sin(t), 0.5 * t, -0.3 * t], axis=1)
    obj = np.tile([0.3, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0], (n, 1))
    obj[:, 2] += 0.1 * t
    return t, q, obj


def test_recorder_all_streams(tmp_path, model):
    path = tmp_path / "retarget.rrd"
    n = 40
    t, q, obj = _traj(n)
    target = obj.copy()
    target[:, 0] += 0.01  # 1 cm off in x
    with RetargetRecorder(path, joint_names=JOINTS, model=model, tip_names=("index_tip", "thumb_tip"),
                          ghost_reference=True) as r:
        r.log_demo_target(t, target, np.eye(3) * 0.05, np.array([[0, 1, 2]]))
        r.log_variations([{"name": "nominal"}, {"name": "mu-0.5", "friction": 0.5}])
        r.log_trajectory(t, q + 0.01, kind="reference")
        for tick in range(3):
            for it in range(4):
                r.log_iteration(tick, it, best=-10.0 + tick + it, mean=-20.0 + it, guidance=1.0 - it / 4,
                                noise=0.5 ** it, n_valid=256)
            r.log_tick(tick, 0.1 * (tick + 1), cost=5.0 - tick, iterations=4, wall_s=1.5,
                       object_pos_err=0.01, object_rot_err=0.02,
                       variation_returns={"nominal": -3.0, "mu-0.5": -4.0}, message=f"tick {tick} done")
        r.log_trajectory(t, q, kind="optimized", free_bodies={"object": obj})
        mp, mr = r.log_object_error(t, obj, target)
        pts = [np.zeros((k % 3, 3)) + [0.3, 0, 0.05] for k in range(n)]
        frc = [np.tile([0.0, 0.0, 2.0], (k % 3, 1)) for k in range(n)]
        assert r.log_contacts(t, points=pts, forces=frc) == sum(k % 3 for k in range(n))
        r.log_contact_flags(t, np.ones((n, 2)))
        r.event("ik reference done", level="INFO", t=0.0)
        with pytest.raises(ConfigError, match="level"):
            r.event("x", level="LOUD")
    r.close()  # idempotent
    assert mp == pytest.approx(0.01) and mr == pytest.approx(0.0, abs=1e-9)
    s = read_rrd(path)
    e = s.entities
    assert s.application_id == "spider-deploy-retarget" and s.has_blueprint
    assert {"episode_time", "tick", "opt_step", "wall_clock"} <= s.timelines
    # per iteration: 12 rows on opt_step (and tick)
    assert e["/plots/optimizer/best"].rows == 12
    assert e["/plots/optimizer/best"].timelines == {"opt_step", "tick", "wall_clock"}
    st, best = read_column(path, "plots/optimizer/best", "Scalars:scalars", "opt_step")
    np.testing.assert_array_equal(st, np.arange(12))
    assert [b[0] for b in best][:5] == [-10, -9, -8, -7, -9]
    for k in ("mean", "guidance", "noise", "n_valid", "iteration"):
        assert e[f"/plots/optimizer/{k}"].rows == 12
    # per tick: 3 rows on episode_time + tick
    tt, cost = read_column(path, "plots/tick/cost", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(tt, [0.1, 0.2, 0.3])
    assert [c[0] for c in cost] == [5.0, 4.0, 3.0]
    assert e["/plots/tick/cost"].timelines == {"episode_time", "tick", "wall_clock"}
    assert e["/plots/variations/mu-0.5"].rows == 3
    # trajectories: reference and optimized per joint; scene bodies move with the optimized one
    for j, g in (("panda_joint1", "arm"), ("index_j0", "index"), ("thumb_j0", "thumb")):
        assert e[f"/plots/joints/{g}/{j}/ref"].rows == n
        assert e[f"/plots/joints/{g}/{j}/opt"].rows == n
    _, ref = read_column(path, "plots/joints/index/index_j0/ref", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(np.array(ref)[:, 0], q[:, 1] + 0.01)
    for b in ("link1", "f1", "f2", "object"):
        assert e[f"/world/scene/{b}"].rows == n
        assert e[f"/world/reference/{b}"].rows == n  # translucent IK ghost
    _, ot = read_column(path, "world/scene/object", "Transform3D:translation", "episode_time")
    np.testing.assert_allclose([o[0][2] for o in ot], obj[:, 2], atol=1e-6)
    assert e["/world/target/object"].rows == n and e["/world/target/object/mesh"].static
    # object error: from log_tick (3) + log_object_error (n)
    assert e["/plots/object/pos_err"].rows == n + 3
    # contacts: a variable number of points per frame
    _, cp = read_column(path, "world/contacts/points", "Points3D:positions", "episode_time")
    assert [len(p) for p in cp] == [k % 3 for k in range(n)]
    _, tf = read_column(path, "plots/contact/total_force", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(np.array(tf)[:, 0], [2.0 * (k % 3) for k in range(n)])
    assert e["/plots/contact/index_tip"].rows == n
    assert e["/info/variations"].static
    _, ev = read_column(path, "events", "TextLog:text", "episode_time")
    assert len(ev) == 4  # 3 tick messages + one event


def test_recorder_input_errors(tmp_path, model):
    with pytest.raises(ConfigError, match="joint_names is empty"):
        RetargetRecorder(tmp_path / "a.rrd", joint_names=())
    r = RetargetRecorder(tmp_path / "b.rrd", joint_names=JOINTS, model=model)
    try:
        with pytest.raises(ConfigError, match="kind"):
            r.log_trajectory(np.zeros(2), np.zeros((2, 3)), kind="ik")
        with pytest.raises(FormatError, match=r"expected shape \(N, 3\)"):
            r.log_trajectory(np.zeros(2), np.zeros((2, 2)), kind="optimized")
        with pytest.raises(FormatError, match="2 frames of points for 3 times"):
            r.log_contacts(np.zeros(3), points=[np.zeros((0, 3))] * 2)
    finally:
        r.close()


def _episode(n=30, robot="standin"):
    t, q, obj = _traj(n)
    wrench = np.zeros((n, 2, 6))
    wrench[:, 0, 2] = 3.0
    contact = np.zeros((n, 2), dtype=bool)
    contact[10:, 0] = True
    return Episode(
        dt=0.01, times=t, joint_names=JOINTS, q=q, qd=np.gradient(q, axis=0) / 0.01, tau_ff=np.zeros_like(q),
        object_pose=obj, tip_names=("index_tip", "thumb_tip"), tip_contact=contact, contact_links=("f1", "f2"),
        contact_wrench=wrench, robot_name=robot, model=ModelIdentity("standin", "0" * 64),
        placement=np.array([0, 0, 0, 1.0, 0, 0, 0]), table_height=0.0,
        provenance={"demo_hash": "1" * 64, "tool_version": "test"}, metrics={"success": True, "obj_err_m": 0.02},
        variations={"friction": [0.5, 1.0]},
    )


def test_log_episode(tmp_path, model):
    ep = _episode()
    assert free_body_name(model) == "object"
    path = tmp_path / "episode.rrd"
    rec = open_recording("episode", path)
    log_episode(rec, ep, model=model)
    close_recording(rec)
    s = read_rrd(path)
    e = s.entities
    n = ep.n_steps
    assert e["/plots/joints/arm/panda_joint1/opt"].rows == n
    assert e["/plots/joint_vel/thumb/thumb_j0/qd"].rows == n
    assert e["/plots/joint_tau/index/index_j0/tau"].rows == n
    assert e["/world/scene/object"].rows == n and e["/world/target/object"].rows == n
    _, c = read_column(path, "plots/contact/index_tip", "Scalars:scalars", "episode_time")
    np.testing.assert_array_equal(np.array(c)[:, 0], ep.tip_contact[:, 0].astype(float))
    _, f = read_column(path, "plots/contact_force/f1", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(np.array(f)[:, 0], 3.0)
    _, doc = read_column(path, "info/episode", "TextDocument:text")
    assert '"obj_err_m": 0.02' in doc[0][0] and "friction" in doc[0][0]
    assert json.loads(ep.metrics)["success"] is True


def test_optimizer_shortcuts(tmp_path, model):
    """progress_callback / log_result speak retarget.optimizer's types (field names checked)."""
    from types import SimpleNamespace

    from retarget.optimizer import ProgressEvent, TickStats

    path = tmp_path / "opt.rrd"
    r = RetargetRecorder(path, joint_names=JOINTS, model=model, tip_names=("index_tip", "thumb_tip"))
    cb = r.progress_callback()
    for tick in range(2):
        for it in range(3):
            cb(ProgressEvent(tick, 2, it, 3, 40 * tick, 80, 1.0 / (it + 1), 2.0, 1.0 - it / 2, 0.1 * it + tick))
        cb(ProgressEvent(tick, 2, 2, 3, 40 * (tick + 1), 80, 0.3, 0.4, 0.0, tick + 0.5, tick_done=True))
    n = 21
    t, q, obj = _traj(n)
    qpos = np.zeros((n, model.nq))
    qpos[:, [model.joint(j).qposadr[0] for j in JOINTS]] = q
    qpos[:, 3:10] = obj  # object free joint after the 3 hinges
    ticks = (TickStats(0, 3, np.ones(3), np.ones(3) * 0.5, np.zeros(3), 0.5, 1.0, False),)
    res = SimpleNamespace(time=t, qpos=qpos, object_pose=obj, tip_contact=np.ones((n - 1, 2), dtype=bool),
                          object_contact_force=np.full(n - 1, 4.0), costs=np.full(n - 1, 0.02),
                          terms={"object_pos": np.full(n - 1, 0.01)}, ticks=ticks)
    r.log_result(res, target_pose=obj)
    r.close()
    e = read_rrd(path).entities
    assert e["/plots/optimizer/best"].rows == 6  # live iterations; result.ticks not logged twice
    tt, cost = read_column(path, "plots/tick/cost", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(tt, [0.4, 0.8])  # step 40 and 80 at the model's dt 0.01
    _, wall = read_column(path, "plots/tick/wall_s", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose([w[0] for w in wall], [0.5, 1.0])
    _, its = read_column(path, "plots/tick/iterations", "Scalars:scalars", "episode_time")
    assert [i[0] for i in its] == [3, 3]
    _, opt = read_column(path, "plots/joints/arm/panda_joint1/opt", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(np.array(opt)[:, 0], q[:, 0])
    assert e["/world/scene/object"].rows == n
    assert e["/plots/cost/object_pos"].rows == n - 1 and e["/plots/contact/thumb_tip"].rows == n - 1
    _, pe = read_column(path, "plots/object/pos_err", "Scalars:scalars", "episode_time")
    assert max(p[0] for p in pe) == 0.0

    r2 = RetargetRecorder(tmp_path / "opt2.rrd", joint_names=JOINTS, model=model)
    r2.log_result(res)  # no live iterations: the tick histories are logged from the result
    r2.close()
    assert read_rrd(tmp_path / "opt2.rrd").entities["/plots/optimizer/best"].rows == 3
