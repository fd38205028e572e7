"""Execution recordings: the off-thread ExecutionRerunLogger and log_execlog (read back)."""

from __future__ import annotations

import threading
import time

import mujoco
import numpy as np
import pytest

from spider_deploy.errors import ConfigError, SpiderDeployError
from spider_deploy.formats import ExecLog, ExecLogHeader, ModelIdentity
from spider_deploy.viz.exec_columns import log_execlog
from spider_deploy.viz.exec_log import ExecutionRerunLogger
from spider_deploy.viz.rr_util import close_recording, open_recording
from spider_deploy.viz.rrd_read import read_column, read_rrd

ARM = ("panda_joint1", "panda_joint2")
HAND = ("index_j0", "thumb_j0")
JOINTS = ARM + HAND
XML = """
<mujoco>
  <worldbody>
    <body name="l1"><joint name="panda_joint1" axis="0 0 1"/><geom type="capsule" size="0.03 0.1"/>
      <body name="l2" pos="0 0 0.2"><joint name="panda_joint2" axis="0 1 0"/><geom type="box" size="0.02 0.02 0.1"/>
        <body name="i" pos="0 0 0.2"><joint name="index_j0" axis="0 1 0"/><geom type="sphere" size="0.01"/></body>
        <body name="t" pos="0 0.03 0.2"><joint name="thumb_j0" axis="0 1 0"/><geom type="sphere" size="0.01"/></body>
      </body>
    </body>
    <body name="obj" pos="0.3 0 0.05"><freejoint/><geom type="box" size="0.03 0.03 0.03"/></body>
  </worldbody>
</mujoco>
"""


def _ticks(n):
    t = np.arange(n) * 1e-3
    qc = np.stack([np.sin(t * k) for k in range(1, 5)], axis=1)
    qm = qc - 0.001 * np.arange(1, 5)
    return t, qc, qm


def test_push_from_control_thread_all_logged(tmp_path):
    path = tmp_path / "exec.rrd"
    n = 1500
    t, qc, qm = _ticks(n)
    obj_ref_t = np.array([0.0, 2.0])
    obj_ref = np.array([[0.3, 0, 0.05, 1, 0, 0, 0], [0.3, 0, 0.25, 1, 0, 0, 0]], dtype=float)
    lg = ExecutionRerunLogger(path, JOINTS, period_s=0.02)
    lg.set_reference(obj_ref_t, obj_ref)

    def control():
        lg.event(t[0], "info", "phase play", source="stream")  # the playback starts at once (dates the ticks)
        for k in range(n):
            pose = np.array([0.3, 0.0, 0.05 + 0.1 * t[k], 1, 0, 0, 0])  # reference + 0 (z = 0.05 + 0.1 t)
            lg.push(t[k], qc[k], qm[k], wall=1.7e9 + t[k], object_pose=pose, compute_s=2e-4,
                    overrun=(k % 500 == 499))
            if k == 700:
                lg.event(t[k], "warning", "joint panda_joint2 velocity near limit", source="safety")
            if k % 3 == 0:
                lg.can_frame(t[k], 0x400 + (k % 4))
        lg.event(t[-1], "fault", "stop requested", source="stream")

    th = threading.Thread(target=control)
    th.start()
    th.join()
    stats = lg.close()
    assert (stats.pushed, stats.logged, stats.dropped, stats.decimated) == (n, n, 0, 0)
    assert stats.events == 3 and stats.events_dropped == 0 and stats.batches >= 1
    s = read_rrd(path)
    assert s.application_id == "spider-deploy-execution" and s.has_blueprint
    assert {"episode_time", "wall_clock"} <= s.timelines
    e = s.entities
    for j, g in zip(JOINTS, ("arm", "arm", "index", "thumb"), strict=True):
        ent = e[f"/plots/joints/{g}/{j}"]
        assert ent.rows == n and ent.timelines == {"episode_time", "wall_clock"}
    tt, v = read_column(path, "plots/joints/index/index_j0", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(tt, t, atol=1e-9)
    np.testing.assert_allclose(np.array(v), np.stack([qc[:, 2], qm[:, 2]], axis=1))
    _, err = read_column(path, "plots/joint_error/arm", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(np.array(err), [[0.001, 0.002]] * n, atol=1e-12)
    wt, _ = read_column(path, "plots/joints/arm/panda_joint1", "Scalars:scalars", "wall_clock")
    np.testing.assert_allclose(wt, 1.7e9 + t, atol=1e-6)
    _, ov = read_column(path, "plots/loop/overruns", "Scalars:scalars", "episode_time")
    assert ov[-1][0] == 3.0
    n_pose = len(range(0, n, 33))  # 3D / object at ~30 Hz: every 33rd tick of the 1 kHz loop
    assert e["/world/twin/object"].rows == n_pose and e["/plots/object/pos_err"].rows == n_pose
    _, pe = read_column(path, "plots/object/pos_err", "Scalars:scalars", "episode_time")
    assert max(p[0] for p in pe) < 1e-9
    _, rate = read_column(path, "plots/can/rate_hz", "Scalars:scalars", "episode_time")
    assert rate and all(abs(r[0] - 1000 / 3) < 5 for r in rate)
    _, jit = read_column(path, "plots/can/jitter_ms", "Scalars:scalars", "episode_time")
    assert all(j[0] < 1e-6 for j in jit)  # perfectly periodic per id
    _, lv = read_column(path, "events/safety", "TextLog:level", "episode_time")
    assert lv == [["WARN"]]
    _, lv = read_column(path, "events/stream", "TextLog:level", "episode_time")
    assert lv == [["INFO"], ["CRITICAL"]]
    _, summary = read_column(path, "events/logger", "TextLog:text", "episode_time")
    assert f"{n} ticks pushed, {n} logged, 0 dropped" in summary[0][0]


def test_full_ring_drops_oldest_and_counts(tmp_path):
    path = tmp_path / "drop.rrd"
    lg = ExecutionRerunLogger(path, JOINTS, capacity=16, period_s=60.0)  # worker drains only at close
    t, qc, qm = _ticks(100)
    for k in range(100):
        lg.push(t[k], qc[k], qm[k])
    st = lg.close()
    assert st.pushed == 100 and st.logged + st.dropped == 100 and st.dropped >= 84
    tt, _ = read_column(path, "plots/joints/arm/panda_joint1", "Scalars:scalars", "episode_time")
    assert len(tt) == st.logged
    np.testing.assert_allclose(tt, t[100 - st.logged:])  # the newest survive


def test_decimate_and_3d_robot(tmp_path):
    model = mujoco.MjModel.from_xml_string(XML)
    path = tmp_path / "dec.rrd"
    lg = ExecutionRerunLogger(path, JOINTS, decimate=10, model=model, object_body="obj", pose_rate_hz=50)
    t, qc, qm = _ticks(200)
    for k in range(200):
        lg.push(t[k], qc[k], qm[k], object_pose=[0.3, 0, 0.05, 1, 0, 0, 0])
    st = lg.close()
    assert (st.logged, st.decimated, st.dropped) == (20, 180, 0)
    e = read_rrd(path).entities
    assert e["/plots/joints/arm/panda_joint2"].rows == 20
    assert e["/world/scene/l2"].rows == 10  # 1 kHz / 10 = 100 Hz kept, poses at 50 Hz
    assert e["/world/scene/l2"].timelines == {"episode_time", "wall_clock"}
    assert e["/world/scene/obj"].rows == 10


def test_errors_and_worker_failure(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="decimate"):
        ExecutionRerunLogger(tmp_path / "x.rrd", JOINTS, decimate=0)
    with pytest.raises(ConfigError, match=r"joints \['panda_joint1'"):
        ExecutionRerunLogger(tmp_path / "y.rrd", ("panda_joint1",),
                             model=mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>"))
    lg = ExecutionRerunLogger(tmp_path / "z.rrd", JOINTS, period_s=0.01)
    with pytest.raises(ConfigError, match="event level"):
        lg.event(0.0, "loud", "x")

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(lg._writer, "write_ticks", boom)
    lg.push(0.0, np.zeros(4), np.zeros(4))
    with pytest.raises(SpiderDeployError, match="disk full"):
        lg.close()


def test_push_cost_is_small(tmp_path):
    """Loose bound (the benchmark measures it properly): push must stay in microseconds."""
    lg = ExecutionRerunLogger(tmp_path / "cost.rrd", JOINTS, period_s=0.05)
    q = np.zeros(4)
    dt = []
    for k in range(3000):
        t0 = time.perf_counter()
        lg.push(k * 1e-3, q, q, compute_s=1e-4)
        dt.append(time.perf_counter() - t0)
    lg.close()
    assert np.median(dt) < 50e-6


def _execlog(n=300):
    t, qc, qm = _ticks(n)
    h = ExecLogHeader(episode_hash="a" * 64, robot_name="standin", model=ModelIdentity("standin", "b" * 64),
                      mode="dry-run", arm_joint_names=ARM, hand_joint_names=HAND, start_wall_time=1.7e9,
                      tick_dt=1e-3, has_object_pose=True)
    obj = np.tile([0.3, 0, 0.05, 1.0, 0, 0, 0], (n, 1))
    return ExecLog(header=h, t=t, arm_q_cmd=qc[:, :2], arm_q_meas=qm[:, :2], hand_q_cmd=qc[:, 2:],
                   hand_q_meas=qm[:, 2:], compute_s=np.full(n, 2e-4), overrun=np.zeros(n, dtype=bool),
                   event_t=np.array([0.1, 0.2]), event_level=("info", "fault"), event_source=("stream", "safety"),
                   event_text=("homing done", "e-stop"), object_pose_twin=obj)


def test_log_execlog_file(tmp_path):
    log = _execlog()
    path = tmp_path / "file.rrd"
    rec = open_recording("execution", path)
    assert log_execlog(rec, log, model=mujoco.MjModel.from_xml_string(XML)) == 300
    close_recording(rec)
    e = read_rrd(path).entities
    assert e["/plots/joints/thumb/thumb_j0"].rows == 300
    assert e["/plots/loop/compute_ms"].rows == 300
    assert e["/world/scene/l1"].rows == 10  # 1 kHz log drawn at ~30 Hz
    assert e["/world/scene/obj"].rows == 10  # the only free body carries the twin object
    wt, _ = read_column(path, "events/safety", "TextLog:text", "wall_clock")
    np.testing.assert_allclose(wt, [1.7e9 + 0.2], atol=1e-6)
    _, lv = read_column(path, "events/safety", "TextLog:level", "episode_time")
    assert lv == [["CRITICAL"]]
    assert e["/info/execution"].static


def test_tee_with_the_real_streamer_on_the_twin(tmp_path, monkeypatch):
    """A lockstep dry-run whose streamer log is an ExecLogTee: the .rrd holds every tick the
    execution log holds, the phase events, and the twin's object pose."""
    from hardware import dry_run
    from spider_deploy.formats import Episode, load_execlog
    from spider_deploy.formats import execlog as execlog_mod
    from spider_deploy.robots import get_robot_spec
    from spider_deploy.robots.models import model_identity, robot_mjspec
    from spider_deploy.viz.exec_log import ExecLogTee

    spec = get_robot_spec("franka_allegro")
    dt, dur = 0.01, 0.5
    t = np.arange(int(round(dur / dt)) + 1) * dt
    s = 0.5 * (1 - np.cos(np.pi * t / dur))
    amp = np.zeros(spec.n_joints)
    amp[0] = 0.05
    q = spec.home + s[:, None] * amp
    ident = model_identity(robot_mjspec("franka_allegro"))
    tips = spec.fingertip_sites
    ep = Episode(dt=dt, times=t, joint_names=spec.joint_names, q=q, qd=np.gradient(q, dt, axis=0),
                 tau_ff=np.zeros_like(q), object_pose=np.tile([0.55, 0.25, 0.025, 1.0, 0, 0, 0], (t.size, 1)),
                 tip_names=tips, tip_contact=np.zeros((t.size, len(tips)), dtype=bool), contact_links=(),
                 contact_wrench=np.zeros((t.size, 0, 6)), robot_name="franka_allegro",
                 model=ModelIdentity(ident["name"], ident["sha256"]), placement=np.array([0, 0, 0, 1.0, 0, 0, 0]),
                 table_height=0.0, provenance={"demo_hash": "0" * 64, "tool_version": "test"})
    rrd = tmp_path / "live.rrd"
    tees = []
    real_writer = execlog_mod.ExecLogWriter

    def writer_with_rerun(path, header, **kw):
        names = tuple(header.arm_joint_names) + tuple(header.hand_joint_names)
        tee = ExecLogTee(real_writer(path, header, **kw), ExecutionRerunLogger(rrd, names))
        tees.append(tee)
        return tee

    monkeypatch.setattr(execlog_mod, "ExecLogWriter", writer_with_rerun)
    res = dry_run(ep, log_path=str(tmp_path / "log.npz"), settle_s=0.05)
    assert res.report()["completed"]
    st = tees[0].rerun_stats
    log = load_execlog(tmp_path / "log.npz")
    assert st.pushed == log.n_ticks and st.logged == log.n_ticks and st.dropped == 0
    e = read_rrd(rrd).entities
    assert e["/plots/joints/arm/panda_joint1"].rows == log.n_ticks
    assert e["/plots/joints/thumb/thumb_j3"].rows == log.n_ticks
    assert e["/world/twin/object"].rows > 0
    _, txt = read_column(rrd, "events/stream", "TextLog:text", "episode_time")
    assert any("phase play" in x[0] for x in txt) and any("done: completed" in x[0] for x in txt)
    _, v = read_column(rrd, "plots/joints/arm/panda_joint1", "Scalars:scalars", "episode_time")
    np.testing.assert_allclose(np.array(v)[:, 1], log.arm_q_meas[:, 0])
