"""The streamer records to Rerun WHILE it runs: a fault, a crash or a killed process still
leave a readable ``.rrd`` with the ticks up to then; a live viewer can be attached."""

from __future__ import annotations

import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import rerun as rr
from test_stream_standins import synthetic_episode

from hardware import safety
from hardware.safety import FaultSpec
from hardware.session import dry_run
from hardware.stream_types import StreamConfig
from spider_deploy.commands.hw import add_dry_run_parser, add_play_parser, dry_run_main
from spider_deploy.errors import ConfigError
from spider_deploy.formats.episode import save_episode
from spider_deploy.formats.execlog import load_execlog
from spider_deploy.viz.exec_log import LiveRecording
from spider_deploy.viz.rr_util import RecordingTarget
from spider_deploy.viz.rrd_read import read_column, read_rrd

CFG = StreamConfig(install_signal_handlers=False)
JOINT = "plots/joints/arm/panda_joint1"


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(duration=0.6, arm_amp=(0.05,) * 7, hand_amp=0.1, model_identity="project")


def _ep_time(rrd, entity=JOINT, component="Scalars:scalars"):
    t, v = read_column(rrd, entity, component, "episode_time")
    return t, v


def test_fault_dry_run_rrd_holds_the_fault_and_every_tick_up_to_it(episode, tmp_path):
    log, rrd = tmp_path / "f.npz", tmp_path / "f.rrd"
    res = dry_run(episode, log_path=str(log), config=CFG, faults=[FaultSpec("estop", 0.2)],
                  start_arm_q=np.asarray(episode.q[0, :7]), settle_s=0.05, log_sink=LiveRecording(rrd))
    rep = res.report()
    assert rep["stop_reason"] == "estop" and rep["recording_path"] == str(rrd)
    L = load_execlog(log)
    assert L.complete
    st = rep["rerun"]
    assert st["pushed"] == st["logged"] == L.n_ticks and st["dropped"] == 0 and st["sink_errors"] == 0
    # every tick of the execution log, with the same values
    t, v = _ep_time(rrd)
    np.testing.assert_allclose(t, L.t, atol=1e-9)
    np.testing.assert_allclose(np.array(v)[:, 0], L.arm_q_cmd[:, 0])
    np.testing.assert_allclose(np.array(v)[:, 1], L.arm_q_meas[:, 0])
    # the fault event (CRITICAL), at the time the execution log has it, before the last tick
    tf, txt = read_column(rrd, "events/estop", "TextLog:text", "episode_time")
    _, lv = read_column(rrd, "events/estop", "TextLog:level", "episode_time")
    assert [x[0] for x in txt] == ["e-stop callback fired"] and lv == [["CRITICAL"]]
    (fault,) = L.faults
    assert tf[0] == pytest.approx(fault[0]) and tf[0] < L.t[-1]
    _, stream_txt = read_column(rrd, "events/stream", "TextLog:text", "episode_time")
    assert any("done: estop" in x[0] for x in stream_txt)
    e = read_rrd(rrd).entities
    assert e["/plots/object/pos_err"].rows > 0  # the twin's object against the episode's
    assert e["/info/execution"].static


def test_crash_mid_run_leaves_a_readable_rrd_and_a_complete_log(episode, tmp_path, monkeypatch):
    """An exception escapes the loop at 0.15 s of playback: the execution log is closed
    complete (with the exception as an event), the .rrd holds every tick up to it."""
    def boom(self, streamer, t_play):
        if t_play >= 0.15:
            raise RuntimeError("driver exploded")

    monkeypatch.setattr(safety.FaultInjector, "__call__", boom)
    log, rrd = tmp_path / "c.npz", tmp_path / "c.rrd"
    with pytest.raises(RuntimeError, match="driver exploded"):
        dry_run(episode, log_path=str(log), config=CFG, faults=[FaultSpec("estop", 5.0)],
                start_arm_q=np.asarray(episode.q[0, :7]), settle_s=0.05,
                log_sink=LiveRecording(RecordingTarget(path=rrd)))
    L = load_execlog(log)
    assert L.complete and any("driver exploded" in e[3] for e in L.events)
    t, _ = _ep_time(rrd)
    np.testing.assert_allclose(t, L.t, atol=1e-9)
    _, txt = read_column(rrd, "events/execlog", "TextLog:text", "episode_time")
    _, lv = read_column(rrd, "events/execlog", "TextLog:level", "episode_time")
    assert "driver exploded" in txt[0][0] and lv == [["ERROR"]]


KILLED = textwrap.dedent("""
    import os, sys, time
    import numpy as np
    from spider_deploy.viz.exec_log import ExecutionRerunLogger
    lg = ExecutionRerunLogger(sys.argv[1], ("panda_joint1", "index_j0"), period_s=0.02, flush_every_s=0.05)
    for k in range(400):
        lg.push(k * 1e-3, np.full(2, 0.1), np.full(2, 0.2))
    lg.event(0.4, "fault", "about to die", source="stream")
    time.sleep(0.5)  # a few worker periods: drained and flushed
    for k in range(400, 450):  # never drained: lost with the process
        lg.push(k * 1e-3, np.zeros(2), np.zeros(2))
    os._exit(9)  # no close(), no footer: what a crash leaves
""")


def test_killed_process_leaves_a_readable_rrd(tmp_path):
    rrd = tmp_path / "k.rrd"
    r = subprocess.run([sys.executable, "-c", KILLED, str(rrd)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 9, r.stderr[-2000:]
    with pytest.warns(Warning):  # rerun: no footer (legacy whole-file scan)
        t, v = _ep_time(rrd)
    assert t.shape[0] >= 400 and np.allclose(np.array(v)[:400], [0.1, 0.2])
    with pytest.warns(Warning):
        _, txt = read_column(rrd, "events/stream", "TextLog:text", "episode_time")
    assert txt == [["about to die"]]


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _parse(add, argv):
    import argparse

    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    add(sub)
    return ap.parse_args(argv)


def test_cli_recording_options(tmp_path):
    from spider_deploy.commands.hw import _rerun_target

    a = _parse(add_dry_run_parser, ["dry-run", "ep.npz", "--log", str(tmp_path / "l.npz"), "--report", "r.json"])
    assert _rerun_target(a, a.log) == RecordingTarget(path=tmp_path / "l.rrd")
    a = _parse(add_dry_run_parser, ["dry-run", "ep.npz", "--log", "l.npz", "--report", "r.json", "--no-rrd"])
    assert _rerun_target(a, a.log) is None
    a = _parse(add_play_parser, ["play", "ep.npz", "--robot", "franka_allegro", "--arm", "franka:h", "--hand", "can:virtual:x", "--no-rrd",
                                 "--rerun-connect", "127.0.0.1:9876"])
    assert _rerun_target(a, "x.npz") == RecordingTarget(path=None, connect="127.0.0.1:9876")
    a = _parse(add_play_parser, ["play", "ep.npz", "--robot", "franka_allegro", "--arm", "franka:h", "--hand", "can:virtual:x",
                                 "--rrd", str(tmp_path / "p.rrd"), "--rerun-spawn"])
    assert _rerun_target(a, "x.npz") == RecordingTarget(path=tmp_path / "p.rrd", spawn=True)
    with pytest.raises(ConfigError, match="--log"):
        _rerun_target(a, None)


def test_cli_dry_run_streams_to_a_live_viewer_and_the_file(episode, tmp_path, capsys):
    """--rerun-connect to a running gRPC server (what a viewer serves) while the file is
    written too; the scene is drawn in 3D (--rerun-scene)."""
    port = _free_port()
    viewer = rr.RecordingStream("stand-in-viewer")
    viewer.serve_grpc(grpc_port=port)
    try:
        ep_path = tmp_path / "ep.npz"
        save_episode(episode, ep_path)
        log, report = tmp_path / "run.npz", tmp_path / "run.json"
        args = _parse(add_dry_run_parser, ["dry-run", str(ep_path), "--log", str(log), "--report", str(report),
                                           "--no-model-check", "--rerun-connect", f"127.0.0.1:{port}",
                                           "--rerun-scene"])
        assert dry_run_main(args) == 0
    finally:
        viewer.disconnect()
    import json

    rep = json.loads(report.read_text())
    st = rep["rerun"]
    assert st["sink_errors"] == 0, st["sink_error"]
    assert st["logged"] == st["pushed"] == rep["ticks"] and rep["recording_path"] == str(log.with_suffix(".rrd"))
    e = read_rrd(log.with_suffix(".rrd")).entities
    assert e["/" + JOINT].rows == rep["ticks"]
    assert any(k.startswith("/world/scene/") and v.rows > 0 for k, v in e.items())
    assert f"{rep['ticks']} of {rep['ticks']} ticks recorded" in capsys.readouterr().out


def test_play_records_live_to_rerun(episode, tmp_path, monkeypatch):
    """``play`` wired to the twin in place of pylibfranka and the CAN bus: the execution
    log and the live recording both hold every tick; the counters come back in the result."""
    from hardware.allegro import driver as allegro_driver
    from hardware.franka import libfranka_backend
    from hardware.robots import allegro_twin
    from hardware.session import play
    from hardware.twin.franka_server import TwinFrankaServer
    from hardware.twin.twin import Twin, build_twin_model
    from spider_deploy.robots import get_robot_spec

    robot = get_robot_spec(episode.robot_name)
    twin = Twin(build_twin_model(robot.name, object_pose=np.asarray(episode.object_pose[0])), robot)
    twin.set_state(arm_q=np.asarray(episode.q[0, :7]), hand_q=robot.home[7:],
                   object_pose=np.asarray(episode.object_pose[0]))
    server = TwinFrankaServer(twin, flange_site=robot.flange_site)
    hand, _fw, close_hand = allegro_twin(twin)
    monkeypatch.setattr(libfranka_backend, "LibfrankaRobot", lambda host, realtime: server)
    monkeypatch.setattr(allegro_driver, "AllegroDriver", lambda cfg, clock: hand)
    log, rrd = tmp_path / "p.npz", tmp_path / "p.rrd"
    try:
        res = play(episode, host="twin", can_interface="virtual", can_channel="x", log_path=str(log), config=CFG,
                   log_sink=LiveRecording(RecordingTarget(path=rrd)))
    finally:
        close_hand()
    assert res.completed and res.limit_violations == 0
    L = load_execlog(log)
    assert L.complete and L.n_ticks == res.ticks
    assert res.rerun["pushed"] == res.rerun["logged"] == res.ticks and res.rerun["dropped"] == 0
    t, _ = _ep_time(rrd)
    np.testing.assert_allclose(t, L.t, atol=1e-9)
