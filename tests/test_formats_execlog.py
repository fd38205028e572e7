"""Execution log: incremental chunks, consolidation, crash recovery, hot-path cost."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from spider_deploy.errors import FormatError
from spider_deploy.formats import (
    ExecLogHeader,
    ExecLogWriter,
    ModelIdentity,
    load_execlog,
    recover_execlog,
)

ARM = tuple(f"panda_joint{i}" for i in range(1, 8))
HAND = tuple(f"allegro_j{i}" for i in range(16))


def header(**over) -> ExecLogHeader:
    kw = dict(
        episode_hash=hashlib.sha256(b"episode").hexdigest(),
        robot_name="panda_allegro_right",
        model=ModelIdentity.of_bytes("panda_allegro_right.xml", b"<mujoco/>"),
        mode="dry-run",
        arm_joint_names=ARM,
        hand_joint_names=HAND,
        start_wall_time=1.7e9,
        tick_dt=0.001,
        config={"speed_scale": 0.5},
    )
    kw.update(over)
    return ExecLogHeader(**kw)


class FakeClock:
    """Simulated monotonic clock: advanced by the test, 1 ms per tick."""

    def __init__(self) -> None:
        self.ticks = 0

    def __call__(self) -> float:
        return self.ticks / 1000.0


def rows(k: int):
    t = 0.001 * k
    a = np.sin(t + np.arange(7))
    h = np.cos(t + np.arange(16))
    return t, a, a + 1e-3, h, h - 1e-3


def write_ticks(w: ExecLogWriter, clock: FakeClock, start: int, n: int) -> None:
    for k in range(start, start + n):
        w.append(*rows(k), compute_s=1e-4, overrun=(k % 100 == 0))
        clock.ticks += 1


@pytest.mark.parametrize("background", [True, False])
def test_chunks_then_consolidated(tmp_path, background):
    clock = FakeClock()
    path = tmp_path / "run.execlog.npz"
    with ExecLogWriter(path, header(), flush_every_s=0.5, clock=clock, background=background) as w:
        write_ticks(w, clock, 0, 1200)
        w.event(0.3, "info", "streamer", "start")
        # 1200 ticks at 1 ms: hand-offs at 0.5 s and 1.0 s
        assert w.chunks_handed_off == 2
        assert w.rows_written == 1200
        write_ticks(w, clock, 1200, 1800)
        w.fault(2.5, "safety", "joint panda_joint4 velocity 2.61 rad/s exceeds limit 2.175")
    assert path.is_file() and not (tmp_path / "run.execlog.npz.parts").exists()
    log = load_execlog(path)
    assert log.complete and log.n_ticks == 3000
    # hand-offs when the clock reaches 0.5, 1.0, ... 2.5 s (5 chunks), then one for the fault
    assert log.n_chunks == 6
    k = np.arange(3000)
    np.testing.assert_allclose(log.t, 0.001 * k)
    np.testing.assert_allclose(log.arm_q_cmd[1234], rows(1234)[1])
    np.testing.assert_allclose(log.hand_q_meas[2999], rows(2999)[4])
    assert log.overrun.sum() == 30 and log.overrun.dtype == bool
    assert log.events == [(0.3, "info", "streamer", "start"),
                          (2.5, "fault", "safety", "joint panda_joint4 velocity 2.61 rad/s exceeds limit 2.175")]
    assert len(log.faults) == 1
    assert log.header == header()
    assert log.header.config == '{"speed_scale":0.5}'


def test_exception_in_block_still_consolidates(tmp_path):
    clock = FakeClock()
    path = tmp_path / "run.npz"
    with pytest.raises(RuntimeError, match="driver died"):
        with ExecLogWriter(path, header(), clock=clock) as w:
            write_ticks(w, clock, 0, 700)
            raise RuntimeError("driver died")
    log = load_execlog(path)
    assert log.complete and log.n_ticks == 700
    assert log.events[-1][1:3] == ("error", "execlog")
    assert "RuntimeError: driver died" in log.events[-1][3]


def test_abandoned_writer_is_recovered(tmp_path):
    """A writer that is never closed (as after a crash): the parts directory is readable."""
    clock = FakeClock()
    path = tmp_path / "run.npz"
    w = ExecLogWriter(path, header(mode="play", has_object_pose=True), clock=clock, background=False)
    pose = np.array([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])
    for k in range(1300):
        w.append(*rows(k), object_pose_twin=pose)
        clock.ticks += 1
    w.event(1.25, "warning", "twin", "slip")
    # nothing closed: the rows after the last hand-off (at clock 1.0 s, tick 1000) are lost
    log = load_execlog(path)
    assert not log.complete and log.n_ticks == 1001
    assert log.header.mode == "play"
    np.testing.assert_allclose(log.object_pose_twin[1000], pose)
    out = recover_execlog(path)
    assert out.is_file() and not w.parts.exists()
    again = load_execlog(out)
    assert not again.complete and again.n_ticks == 1001


def test_killed_process_loses_at_most_flush_interval(tmp_path):
    """A real crash: a child process streams at ~1 kHz wall clock and is SIGKILLed."""
    path = tmp_path / "crash.npz"
    code = textwrap.dedent(f"""
        import hashlib, os, signal, time, numpy as np
        from spider_deploy.formats import ExecLogHeader, ExecLogWriter, ModelIdentity
        h = ExecLogHeader(episode_hash=hashlib.sha256(b"e").hexdigest(), robot_name="r",
                          model=ModelIdentity.of_bytes("m", b"m"), mode="dry-run",
                          arm_joint_names=("a",), hand_joint_names=("h",), start_wall_time=time.time())
        w = ExecLogWriter({str(path)!r}, h, flush_every_s=0.5)
        t0 = time.monotonic(); k = 0
        while True:
            t = time.monotonic() - t0
            w.append(t, [t], [t], [t], [t])
            k += 1
            if t > 1.3:
                os.kill(os.getpid(), signal.SIGKILL)
            time.sleep(0.001)
    """)
    proc = subprocess.run([sys.executable, "-c", code], timeout=60, capture_output=True)
    assert proc.returncode == -9, proc.stderr.decode()
    assert not path.exists()
    log = load_execlog(path)
    assert not log.complete
    lost_s = 1.3 - log.t[-1]
    assert 0.0 < lost_s <= 0.5 + 0.05, lost_s
    assert log.n_ticks > 300


def test_bad_rows_are_refused(tmp_path):
    clock = FakeClock()
    w = ExecLogWriter(tmp_path / "a.npz", header(), clock=clock, background=False)
    with pytest.raises(FormatError, match=r"field 'hand_q_meas' has shape \(15,\), expected \(16,\)"):
        w.append(0.0, np.zeros(7), np.zeros(7), np.zeros(16), np.zeros(15))
    w.append(0.0, np.zeros(7), np.full(7, np.nan), np.zeros(16), np.zeros(16))
    with pytest.raises(FormatError, match=r"field 'arm_q_meas' has a non-finite value at tick 0 \(t=0.000000 s\)"):
        w.flush()
    w2 = ExecLogWriter(tmp_path / "b.npz", header(), clock=clock, background=False)
    w2.append(1.0, *rows(0)[1:])
    w2.append(1.0, *rows(1)[1:])
    with pytest.raises(FormatError, match=r"field 't' is not strictly increasing: 1 at tick 1 after 1"):
        w2.close()
    with pytest.raises(FormatError, match="the parts of an unfinished execution log"):
        ExecLogWriter(tmp_path / "b.npz", header())  # its parts stay (never deleted)
    with pytest.raises(FormatError, match="event level 'loud'"):
        ExecLogWriter(tmp_path / "c.npz", header(), background=False).event(0.0, "loud", "x", "y")
    with pytest.raises(FormatError, match="field 'mode' is 'run'"):
        header(mode="run")


def test_io_failure_is_raised_to_the_control_thread(tmp_path):
    clock = FakeClock()
    path = tmp_path / "io.npz"
    w = ExecLogWriter(path, header(), clock=clock)
    write_ticks(w, clock, 0, 200)
    shutil.rmtree(w.parts)
    w.parts.write_text("not a directory")  # the next chunk cannot be written
    write_ticks(w, clock, 200, 400)  # hands off at 0.5 s; the I/O thread fails
    with pytest.raises(OSError):
        w.close()
    assert w._thread is None  # the I/O thread was stopped and joined


def test_append_cost(tmp_path, capsys):
    """Per-tick cost of append in the hot loop (1 kHz needs << 1 ms)."""
    w = ExecLogWriter(tmp_path / "bench.npz", header(), fsync=False)
    a, h = np.zeros(7), np.zeros(16)
    n = 20000
    with w:
        t0 = time.perf_counter()
        for k in range(n):
            w.append(k * 1e-3, a, a, h, h, compute_s=1e-4)
        per = (time.perf_counter() - t0) / n
    with capsys.disabled():
        print(f"\nExecLogWriter.append: {per * 1e6:.2f} µs/tick (mean of {n}, 7+16 joints, background I/O)")
    assert per < 50e-6
    assert load_execlog(tmp_path / "bench.npz").n_ticks == n


def test_missing_log(tmp_path):
    with pytest.raises(FormatError, match="no such execution log"):
        load_execlog(tmp_path / "none.npz")
    os.makedirs(tmp_path / "x.npz.parts")
    with pytest.raises(FormatError, match="no header.npz"):
        load_execlog(tmp_path / "x.npz")
