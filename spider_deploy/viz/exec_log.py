"""Execution (dry-run or play) to Rerun, off the control thread.

:class:`ExecutionRerunLogger` is what the streamer holds. Its :meth:`~ExecutionRerunLogger.push`
runs on the 1 kHz control thread and only copies the tick into a preallocated ring
buffer: no allocation, no lock, no Rerun call, bounded cost (measured by
``benchmarks/rerun_push.py``). A worker thread drains the ring every ``period_s`` and
sends whole columns (``rr.send_columns``), yielding the GIL between entities so the
control thread never waits long for it. When the worker falls behind by more than the
ring's capacity, the oldest ticks are dropped and counted (never the control loop
blocked). Events (:meth:`~ExecutionRerunLogger.event`) and CAN frame times
(:meth:`~ExecutionRerunLogger.can_frame`) go through bounded deques from any thread.

Threading rules: ``push`` from ONE thread (the control thread); ``event`` and
``can_frame`` from any thread; ``close`` once, from the owner. An exception in the worker
is re-raised by ``close``.

Entities (timelines ``episode_time`` and ``wall_clock`` on every row):

* ``plots/joints/<group>/<joint>``: commanded and measured position [rad] (2 series);
* ``plots/joint_error/<group>``: ``cmd - meas`` [rad], one series per joint of the group;
* ``world/scene/<body>``: the robot at the measured joints (needs ``model``), at
  ``pose_rate_hz``; ``world/twin/object``: the object pose in the twin;
  ``world/target/object``: the episode's object track (:meth:`set_reference`);
* ``plots/object/{pos_err,rot_err}``: twin object vs episode object [m, rad];
* ``plots/loop/{compute_ms,overruns,logger_dropped}``;
* ``plots/can/{rate_hz,jitter_ms}``: received CAN frame rate and the largest per-id
  standard deviation of the frame period, per worker batch;
* ``events`` (``events/<source>``): safety events, faults, stage messages as text logs.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError, FormatError, SpiderDeployError
from spider_deploy.formats.execlog import PAUSE_EVENT, PLAY_EVENT, playback_times, run_speed
from spider_deploy.geometry import wxyz_to_xyzw
from spider_deploy.viz.rr_util import (
    EVENTS,
    TIMELINE_EPISODE,
    TIMELINE_WALL,
    RecordingTarget,
    entity_name,
    joint_group,
    joint_groups,
    make_blueprint,
    open_recording,
    time_column,
)
from spider_deploy.viz.scene_log import SceneLogger, model_focus

__all__ = ["LEVELS", "ExecLogTee", "ExecutionRerunLogger", "LiveRecording", "LoggerStats", "log_execlog"]

LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
_LEVEL_ALIASES = {"WARNING": "WARN", "FAULT": "CRITICAL", "FATAL": "CRITICAL"}


def _level(level: str) -> str:
    lv = str(level).upper()
    lv = _LEVEL_ALIASES.get(lv, lv)
    if lv not in LEVELS:
        raise ConfigError(f"event level {level!r}; valid: {list(LEVELS)} (or WARNING, FAULT)")
    return lv


@dataclass(frozen=True)
class LoggerStats:
    """Counters of an :class:`ExecutionRerunLogger` (exact after ``close``)."""

    pushed: int
    logged: int
    dropped: int
    decimated: int
    events: int
    events_dropped: int
    batches: int
    worker_busy_s: float  # total time the worker spent writing [s]
    max_batch_s: float  # longest single batch write [s]
    flushes: int = 0  # sink flushes by the worker (crash safety)
    sink_errors: int = 0  # flushes / the final close that a sink failed (e.g. a viewer not reachable)
    sink_error: str = ""  # the first such failure


class _Writer:
    """Writes tick columns to a recording (shared by the live logger and the file logger)."""

    def __init__(self, rec: rr.RecordingStream, joint_names: Sequence[str], *, model=None,
                 object_body: str | None = None, geoms: str = "auto", yield_gil: bool = True) -> None:
        self.rec = rec
        self.joint_names = tuple(joint_names)
        self.groups = joint_groups(self.joint_names)
        self.group_idx = {g: np.array([i for i, n in enumerate(self.joint_names) if joint_group(n) == g])
                          for g in self.groups}
        self.joint_paths = [f"plots/joints/{joint_group(n)}/{entity_name(n)}" for n in self.joint_names]
        self.yield_gil = yield_gil
        self.ref_t: np.ndarray | None = None
        self.ref_obj: np.ndarray | None = None
        self.speed = 1.0
        self.play_t: float | None = None  # log time of the playback's start (its event)
        self.pause_t: float | None = None  # log time of its first pause
        self.overruns = 0
        for n, p in zip(self.joint_names, self.joint_paths, strict=True):
            rec.log(p, rr.SeriesLines(names=[f"{n} cmd", f"{n} meas"]), static=True)
        for g, ix in self.group_idx.items():
            rec.log(f"plots/joint_error/{g}", rr.SeriesLines(names=[self.joint_names[i] for i in ix]), static=True)
        rec.log("plots/loop/compute_ms", rr.SeriesLines(names=["tick compute [ms]"]), static=True)
        rec.log("plots/loop/overruns", rr.SeriesLines(names=["overruns (cumulative)"]), static=True)
        rec.log("plots/can/rate_hz", rr.SeriesLines(names=["CAN rx [frames/s]"]), static=True)
        rec.log("plots/can/jitter_ms", rr.SeriesLines(names=["CAN period jitter [ms]"]), static=True)
        self.scene: SceneLogger | None = None
        self.object_body = object_body
        if model is not None:
            self.scene = SceneLogger(model, geoms=geoms)
            self.scene.log_static(rec)
            import mujoco

            missing = [n for n in self.joint_names
                       if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) < 0]
            if missing:
                raise ConfigError(f"execution logger: joints {missing} not in the model")
        rec.log("world/twin/object", rr.TransformAxes3D(0.05), static=True)

    def _send(self, entity: str, idx, columns) -> None:
        self.rec.send_columns(entity, indexes=idx, columns=columns)
        if self.yield_gil:
            time.sleep(0)  # let the control thread take the GIL between entities

    def set_reference(self, times: np.ndarray, object_pose: np.ndarray | None, speed: float = 1.0) -> None:
        self.ref_t = np.asarray(times, dtype=np.float64)
        self.speed = float(speed)
        self.ref_obj = None if object_pose is None else np.asarray(object_pose, dtype=np.float64)
        if self.ref_obj is not None:
            if self.ref_obj.shape != (self.ref_t.shape[0], 7):
                raise FormatError(f"reference object pose: expected shape ({self.ref_t.shape[0]}, 7), "
                                  f"got {self.ref_obj.shape}")
            self.rec.send_columns("world/target/object", indexes=[time_column(TIMELINE_EPISODE, self.ref_t)],
                                  columns=rr.Transform3D.columns(
                                      translation=self.ref_obj[:, :3],
                                      quaternion=wxyz_to_xyzw(self.ref_obj[:, 3:], name="episode object pose")))
            self.rec.log("world/target/object", rr.TransformAxes3D(0.05), static=True)

    def write_ticks(self, t, wall, qc, qm, obj=None, compute=None, overrun=None, pose_stride: int = 1,
                    tick_index=None) -> None:
        """Columns for ``n`` ticks: ``t``, ``wall`` (n,) [s]; ``qc``, ``qm`` (n, J) [rad];
        ``obj`` (n, 7) or None; ``compute`` (n,) [s]; ``overrun`` (n,) bool. 3D poses and the
        object use the ticks whose global index (``tick_index``, default 0..n-1) is a
        multiple of ``pose_stride``, so their rate does not depend on how ticks are batched."""
        n = t.shape[0]
        if n == 0:
            return
        idx = [time_column(TIMELINE_EPISODE, t), time_column(TIMELINE_WALL, wall, "timestamp")]
        both = np.stack([qc, qm], axis=2)  # (n, J, 2)
        for j, p in enumerate(self.joint_paths):
            self._send(p, idx, rr.Scalars.columns(scalars=both[:, j, :]))
        err = qc - qm
        for g, ix in self.group_idx.items():
            self._send(f"plots/joint_error/{g}", idx, rr.Scalars.columns(scalars=err[:, ix]))
        if compute is not None and np.any(np.isfinite(compute)):
            self._send("plots/loop/compute_ms", idx, rr.Scalars.columns(scalars=compute * 1e3))
        if overrun is not None:
            cum = self.overruns + np.cumsum(overrun.astype(np.int64))
            self.overruns = int(cum[-1])
            self._send("plots/loop/overruns", idx, rr.Scalars.columns(scalars=cum.astype(np.float64)))
        ks = np.arange(n) if tick_index is None else np.asarray(tick_index)
        sel = np.flatnonzero(ks % max(1, pose_stride) == 0)
        if obj is not None:
            sel_obj = sel[np.all(np.isfinite(obj[sel]), axis=1)]  # ticks that carry an object pose
            if sel_obj.size:
                o = obj[sel_obj]
                oidx = [time_column(TIMELINE_EPISODE, t[sel_obj]),
                        time_column(TIMELINE_WALL, wall[sel_obj], "timestamp")]
                self._send("world/twin/object", oidx, rr.Transform3D.columns(
                    translation=o[:, :3], quaternion=wxyz_to_xyzw(o[:, 3:], name="twin object pose")))
                if self.ref_obj is not None and self.ref_t is not None:
                    # the episode's object where the playback was (events: start, pause)
                    te = playback_times(t[sel_obj], float(self.ref_t[0]), self.play_t, self.speed, self.pause_t)
                    ok = np.isfinite(te)
                    if ok.any():
                        tq = np.clip(te[ok], self.ref_t[0], self.ref_t[-1])
                        ref = geo.interpolate_poses(self.ref_t, self.ref_obj, tq)
                        eidx = [time_column(TIMELINE_EPISODE, t[sel_obj][ok]),
                                time_column(TIMELINE_WALL, wall[sel_obj][ok], "timestamp")]
                        self._send("plots/object/pos_err", eidx, rr.Scalars.columns(
                            scalars=np.linalg.norm(o[ok, :3] - ref[:, :3], axis=1)))
                        self._send("plots/object/rot_err", eidx, rr.Scalars.columns(
                            scalars=geo.quat_angle(o[ok, 3:], ref[:, 3:])))
        if self.scene is not None and sel.size:
            have_obj = obj is not None and bool(np.all(np.isfinite(obj[sel])))
            free = {self.object_body: obj[sel]} if (have_obj and self.object_body) else None
            qpos = self.scene.qpos_from(self.joint_names, qm[sel], free_bodies=free)
            xpos, xquat = self.scene.body_poses(qpos)
            self.scene.log_poses(self.rec, t[sel], xpos=xpos, xquat=xquat,
                                 extra_indexes=[time_column(TIMELINE_WALL, wall[sel], "timestamp")])

    def write_events(self, ev: list[tuple[float, float, str, str, str]]) -> None:
        """``(t, wall, level, source, text)`` rows, grouped by source."""
        by_src: dict[str, list] = collections.defaultdict(list)
        for e in ev:
            by_src[e[3]].append(e)
            if e[3] == "stream":  # the playback's time line (before the ticks that follow)
                if e[4] == PLAY_EVENT and self.play_t is None:
                    self.play_t = float(e[0])
                elif e[4] == PAUSE_EVENT and self.pause_t is None:
                    self.pause_t = float(e[0])
        for src, rows in by_src.items():
            rows.sort(key=lambda r: r[0])
            path = EVENTS if not src else f"{EVENTS}/{entity_name(src)}"
            idx = [time_column(TIMELINE_EPISODE, np.array([r[0] for r in rows])),
                   time_column(TIMELINE_WALL, np.array([r[1] for r in rows]), "timestamp")]
            self._send(path, idx, rr.TextLog.columns(text=[r[4] for r in rows], level=[r[2] for r in rows]))

    def write_can(self, frames: list[tuple[float, int]], t_log: float, wall_log: float) -> None:
        """Rate [frames/s] and period jitter [ms] of a window of ``(t, arbitration_id)`` frames."""
        if len(frames) < 2:
            return
        ts = np.array([f[0] for f in frames])
        ids = np.array([f[1] for f in frames])
        span = ts.max() - ts.min()
        if span <= 0:
            return
        rate = (len(frames) - 1) / span
        jit = 0.0
        for i in np.unique(ids):
            d = np.diff(np.sort(ts[ids == i]))
            if d.size >= 2:
                jit = max(jit, float(d.std()))
        idx = [time_column(TIMELINE_EPISODE, np.array([t_log])), time_column(TIMELINE_WALL, np.array([wall_log]), "timestamp")]
        self._send("plots/can/rate_hz", idx, rr.Scalars.columns(scalars=np.array([rate])))
        self._send("plots/can/jitter_ms", idx, rr.Scalars.columns(scalars=np.array([jit * 1e3])))


class ExecutionRerunLogger:
    """Off-thread Rerun logger for the 1 kHz execution loop (see the module docstring).

    Args:
        target: ``.rrd`` path, :class:`RecordingTarget` or an open :class:`rerun.RecordingStream`.
        joint_names: order of ``q_cmd`` / ``q_meas`` in every :meth:`push` (n joints).
        capacity: ring size in ticks (default 8192 = 8 s at 1 kHz); older ticks are dropped
            when the worker falls that far behind.
        period_s: worker drain period [s].
        decimate: keep every ``decimate``-th tick (1 = all). Skipped ticks count as ``decimated``.
        model: MuJoCo scene to show the robot (FK of the measured joints) in 3D.
        object_body: the scene body that carries the object (its free joint takes the twin pose).
        pose_rate_hz: rate of the 3D poses (FK is the worker's most expensive part).
        flush_every_s: the worker flushes the recording's sinks at least this often [s], so
            that a process that dies (crash, kill) leaves an ``.rrd`` that reads back up to
            about that long before (None: only at :meth:`close`).
    """

    def __init__(
        self,
        target: RecordingTarget | str | Path | rr.RecordingStream,
        joint_names: Sequence[str],
        *,
        capacity: int = 8192,
        period_s: float = 0.25,
        decimate: int = 1,
        model=None,
        object_body: str | None = None,
        pose_rate_hz: float = 30.0,
        nominal_rate_hz: float = 1000.0,
        event_capacity: int = 4096,
        can_capacity: int = 16384,
        flush_every_s: float | None = 1.0,
    ) -> None:
        self.joint_names = tuple(joint_names)
        J = len(self.joint_names)
        if J == 0:
            raise ConfigError("ExecutionRerunLogger: joint_names is empty")
        if capacity < 16:
            raise ConfigError(f"ExecutionRerunLogger capacity {capacity}: must be >= 16")
        if not period_s > 0:
            raise ConfigError(f"ExecutionRerunLogger period_s {period_s}: must be > 0")
        if decimate < 1:
            raise ConfigError(f"ExecutionRerunLogger decimate {decimate}: must be >= 1")
        if flush_every_s is not None and not flush_every_s > 0:
            raise ConfigError(f"ExecutionRerunLogger flush_every_s {flush_every_s}: must be > 0 (or None)")
        if isinstance(target, rr.RecordingStream):
            self.rec, self._owns = target, False
        else:
            focus = model_focus(model) if model is not None else None
            self.rec = open_recording("execution", target, blueprint=make_blueprint(
                "execution", joint_names=self.joint_names, focus=focus))
            self._owns = True
        self._writer = _Writer(self.rec, self.joint_names, model=model, object_body=object_body)
        self._cap = int(capacity)
        self._J = J
        self._t = np.zeros(capacity)
        self._wall = np.zeros(capacity)
        self._qc = np.zeros((capacity, J))
        self._qm = np.zeros((capacity, J))
        self._obj = np.full((capacity, 7), np.nan)
        self._compute = np.full(capacity, np.nan)
        self._overrun = np.zeros(capacity, dtype=bool)
        self._head = 0  # ticks ever written (producer only)
        self._tail = 0  # ticks consumed or dropped (worker only)
        self._dropped = 0
        self._logged = 0
        self._decimate = int(decimate)
        # 3D poses every `stride` raw ticks (a multiple of `decimate`, so kept ticks carry them)
        stride = max(1, int(round(nominal_rate_hz / pose_rate_hz)))
        self._pose_stride = -(-stride // self._decimate) * self._decimate
        self._events: collections.deque = collections.deque(maxlen=event_capacity)
        self._events_pushed = 0
        self._events_dropped = 0
        self._ev_lock = threading.Lock()  # events are rare; the lock makes the counts exact
        self._events_logged = 0
        self._can: collections.deque = collections.deque(maxlen=can_capacity)
        self._period = float(period_s)
        self._batches = 0
        self._busy = 0.0
        self._max_batch = 0.0
        self._flush_s = flush_every_s
        self._next_flush = time.monotonic() + (flush_every_s or 0.0)
        self._flushes = 0
        self._sink_errors = 0
        self._sink_error = ""
        self._na = -1  # arm joints in push_parts (known at the first call)
        self._last_t = 0.0
        self._last_wall = time.time()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="rerun-exec-logger", daemon=True)
        self._thread.start()

    # --- producer side (control thread) ------------------------------------------------

    def push(self, t: float, q_cmd, q_meas, *, wall: float | None = None, object_pose=None,
             compute_s: float | None = None, overrun: bool = False) -> None:
        """Record one tick. Never blocks, never allocates a Rerun object.

        ``t`` episode time [s]; ``q_cmd``/``q_meas`` (n,) [rad] in ``joint_names`` order;
        ``wall`` [s since epoch] (default now); ``object_pose`` (7,) xyz+wxyz of the object
        in the twin; ``compute_s`` the tick's compute time [s]; ``overrun`` whether the tick
        missed its deadline. Call from one thread only.
        """
        h = self._head
        if h % self._decimate:
            self._head = h + 1
            return
        i = h % self._cap
        self._t[i] = t
        self._wall[i] = time.time() if wall is None else wall
        self._qc[i] = q_cmd
        self._qm[i] = q_meas
        if object_pose is not None:
            self._obj[i] = object_pose
        else:
            self._obj[i, 0] = np.nan
        self._compute[i] = np.nan if compute_s is None else compute_s
        self._overrun[i] = overrun
        self._head = h + 1  # publish after the slot is complete

    def push_parts(self, t: float, arm_q_cmd, arm_q_meas, hand_q_cmd, hand_q_meas, *,
                   wall: float | None = None, object_pose=None, compute_s: float | None = None,
                   overrun: bool = False) -> None:
        """:meth:`push` with the arm and hand parts given apart (``joint_names`` = arm names
        then hand names, as in an execution log). Same cost class: a few array stores."""
        h = self._head
        if h % self._decimate:
            self._head = h + 1
            return
        i = h % self._cap
        na = self._na
        if na < 0:
            na = self._na = len(arm_q_cmd)
        self._t[i] = t
        self._wall[i] = time.time() if wall is None else wall
        self._qc[i, :na] = arm_q_cmd
        self._qc[i, na:] = hand_q_cmd
        self._qm[i, :na] = arm_q_meas
        self._qm[i, na:] = hand_q_meas
        if object_pose is not None:
            self._obj[i] = object_pose
        else:
            self._obj[i, 0] = np.nan
        self._compute[i] = np.nan if compute_s is None else compute_s
        self._overrun[i] = overrun
        self._head = h + 1

    def event(self, t: float, level: str, text: str, *, source: str = "", wall: float | None = None) -> None:
        """A text event (safety event, fault, stage message) at episode time ``t`` [s]. Any thread."""
        lv = _level(level)
        row = (float(t), time.time() if wall is None else float(wall), lv, str(source), str(text))
        with self._ev_lock:
            if len(self._events) == self._events.maxlen:
                self._events_dropped += 1
            self._events.append(row)
            self._events_pushed += 1

    def can_frame(self, t: float, arbitration_id: int) -> None:
        """One received CAN frame at time ``t`` [s] (same clock as ``push``). Any thread."""
        self._can.append((t, arbitration_id))

    def set_reference(self, times: np.ndarray, object_pose: np.ndarray | None = None, speed: float = 1.0) -> None:
        """The episode's object track (N, 7) at ``times`` (N,) [s]: drawn, and the twin
        object's error is measured against it, at the episode time the playback (``speed``,
        dated by the streamer's events) had reached. Call before the loop starts."""
        self._writer.set_reference(times, object_pose, speed)

    # --- worker ----------------------------------------------------------------------------

    def _take(self):
        h = self._head
        start = max(self._tail, h - self._cap + 1)
        if h <= start:
            return None
        ks = np.arange(start, h)
        ks = ks[ks % self._decimate == 0]
        sl = ks % self._cap
        batch = (ks, self._t[sl], self._wall[sl], self._qc[sl], self._qm[sl], self._obj[sl],
                 self._compute[sl], self._overrun[sl])
        h2 = self._head
        valid_from = max(start, h2 - self._cap + 1)  # slots overwritten while we copied
        keep = ks >= valid_from
        n_lost = int((np.arange(self._tail, valid_from) % self._decimate == 0).sum()) if valid_from > self._tail else 0
        self._dropped += n_lost
        self._tail = h
        if not keep.all():
            batch = tuple(a[keep] for a in batch)
        return batch

    def _drain(self) -> None:
        t0 = time.perf_counter()
        # events first: the playback's start event dates the ticks that follow it
        with self._ev_lock:
            ev = list(self._events)
            self._events.clear()
        if ev:
            self._writer.write_events(ev)
            self._events_logged += len(ev)
        b = self._take()
        if b is not None and b[0].size:
            ks, t, wall, qc, qm, obj, comp, ovr = b
            o = obj if np.any(np.isfinite(obj[:, 0])) else None
            self._writer.write_ticks(t, wall, qc, qm, obj=o, compute=comp, overrun=ovr,
                                     pose_stride=self._pose_stride, tick_index=ks)
            self._logged += int(ks.size)
            self._last_t, self._last_wall = float(t[-1]), float(wall[-1])
        can = []
        while self._can:
            can.append(self._can.popleft())
        if can:
            self._writer.write_can(can, max(c[0] for c in can), self._last_wall)
        wrote = b is not None or ev or can
        if wrote and self._flush_s is not None and time.monotonic() >= self._next_flush:
            # to the file now: what a crash would leave readable. A viewer that cannot be
            # reached makes the flush fail or time out; the file sink is written all the same
            self._flush_sinks(max(0.25, self._flush_s))
            self._flushes += 1
            self._next_flush = time.monotonic() + self._flush_s
        dt = time.perf_counter() - t0
        if wrote:
            self._batches += 1
            self._busy += dt
            self._max_batch = max(self._max_batch, dt)

    def _flush_sinks(self, timeout: float) -> None:
        try:
            self.rec.flush(timeout_sec=timeout)
        except RuntimeError as err:  # rerun: "gRPC has been unable to connect", "Flush timed out"
            self._sink_failed(err)

    def _sink_failed(self, err: BaseException) -> None:
        self._sink_errors += 1
        if not self._sink_error:
            self._sink_error = str(err).strip().splitlines()[0][:300]

    def _close_sinks(self) -> None:
        """Flush (bounded) and disconnect the owned recording; a failing sink is counted."""
        self._flush_sinks(5.0)
        try:
            self.rec.disconnect()
        except RuntimeError as err:
            self._sink_failed(err)

    def _run(self) -> None:
        try:
            while not self._stop.wait(self._period):
                self._drain()
            self._drain()
        except BaseException as err:  # re-raised by close()
            self._error = err

    # --- lifecycle -------------------------------------------------------------------------

    def stats(self) -> LoggerStats:
        """Current counters (exact after :meth:`close`)."""
        written = self._head
        kept = (written + self._decimate - 1) // self._decimate
        return LoggerStats(pushed=written, logged=self._logged, dropped=self._dropped,
                           decimated=written - kept, events=self._events_logged,
                           events_dropped=self._events_dropped,
                           batches=self._batches, worker_busy_s=self._busy, max_batch_s=self._max_batch,
                           flushes=self._flushes, sink_errors=self._sink_errors, sink_error=self._sink_error)

    def close(self, timeout: float = 30.0) -> LoggerStats:
        """Drain everything still queued, stop the worker, close the recording (if owned).

        Returns the final :class:`LoggerStats`; re-raises a worker failure as
        :class:`SpiderDeployError`. Idempotent.
        """
        if self._closed:
            return self.stats()
        self._closed = True
        self._stop.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise SpiderDeployError(f"execution logger: worker did not finish within {timeout} s")
        st = self.stats()
        if self._error is None:
            try:
                self.rec.reset_time()
                self.rec.set_time(TIMELINE_EPISODE, duration=self._last_t)
                self.rec.set_time(TIMELINE_WALL, timestamp=self._last_wall)
                self.rec.log(f"{EVENTS}/logger", rr.TextLog(
                    f"rerun logger: {st.pushed} ticks pushed, {st.logged} logged, {st.dropped} dropped, "
                    f"{st.decimated} decimated, {st.events} events", level="WARN" if st.dropped else "INFO"))
                self.rec.log("plots/loop/logger_dropped", rr.Scalars([float(st.dropped)]))
                self.rec.reset_time()
            finally:
                if self._owns:
                    self._close_sinks()
                else:
                    self._flush_sinks(5.0)
        elif self._owns:
            self._close_sinks()
        if self._error is not None:
            raise SpiderDeployError(f"execution logger worker failed: {self._error!r}") from self._error
        return self.stats()

    def __enter__(self) -> ExecutionRerunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ExecLogTee:
    """The streamer's ``log`` that writes the execution log AND the live Rerun recording.

    Wraps an :class:`~spider_deploy.formats.execlog.ExecLogWriter` (the file of record)
    and an :class:`ExecutionRerunLogger` built with ``joint_names = arm + hand names``;
    ``append`` / ``event`` / ``fault`` go to both (the Rerun side is a few array stores,
    never blocks), everything else (``path``, ``flush``, ``rows_written`` ...) is the
    writer's. ``close`` closes the writer (the file of record) first, then the Rerun
    logger (its stats in :attr:`rerun_stats`); an exception that ended the run (``exc``)
    is an ``ERROR`` event in both. The writer's header (when it has one) becomes the
    recording's ``info/execution`` document. Use it wherever the streamer takes an
    ``ExecLogWriter``::

        log = ExecLogTee(ExecLogWriter(path, header), ExecutionRerunLogger(rrd, names, model=twin_model))
    """

    def __init__(self, writer, rerun_logger: ExecutionRerunLogger) -> None:
        self.writer = writer
        self.rerun = rerun_logger
        self.rerun_stats: LoggerStats | None = None
        self._t_last = 0.0
        h = getattr(writer, "header", None)
        if h is not None and hasattr(h, "robot_name"):
            rerun_logger.rec.log("info/execution", rr.TextDocument(_info_markdown(h, live=True),
                                                                    media_type=rr.MediaType.MARKDOWN), static=True)

    def append(self, t: float, arm_q_cmd, arm_q_meas, hand_q_cmd, hand_q_meas, *, compute_s: float = 0.0,
               overrun: bool = False, object_pose_twin=None) -> None:
        self.writer.append(t, arm_q_cmd, arm_q_meas, hand_q_cmd, hand_q_meas, compute_s=compute_s,
                           overrun=overrun, object_pose_twin=object_pose_twin)
        self.rerun.push_parts(t, arm_q_cmd, arm_q_meas, hand_q_cmd, hand_q_meas, object_pose=object_pose_twin,
                              compute_s=compute_s, overrun=overrun)
        self._t_last = t

    def event(self, t: float, level: str, source: str, text: str) -> None:
        self.writer.event(t, level, source, text)
        self.rerun.event(t, level, text, source=source)

    def fault(self, t: float, source: str, text: str) -> None:
        self.event(t, "fault", source, text)

    def close(self, exc: BaseException | None = None) -> None:
        """Close the execution log (``exc``: what ended the run), then the recording."""
        try:
            if exc is not None and self.rerun_stats is None:
                self.rerun.event(self._t_last, "ERROR", f"closed by exception: {type(exc).__name__}: {exc}",
                                 source="execlog")
        finally:
            try:
                self.writer.close(exc)
            finally:
                if self.rerun_stats is None:
                    self.rerun_stats = self.rerun.close()

    def __getattr__(self, name: str):
        return getattr(self.writer, name)

    def __enter__(self) -> ExecLogTee:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(exc)


class LiveRecording:
    """A log sink factory for :func:`hardware.dry_run` / :func:`hardware.play`
    (``log_sink=``): each run's execution log AND a live Rerun recording of it, an
    :class:`ExecLogTee` over the :class:`~spider_deploy.formats.execlog.ExecLogWriter` and
    an :class:`ExecutionRerunLogger` with the header's arm + hand joints.

    Args:
        target: ``.rrd`` path or :class:`RecordingTarget` (file and/or live viewer).
        scene: also draw the twin (the robot at the measured joints, the object) in 3D, at
            30 Hz, when the run has a twin model (a dry-run).
        options: more :class:`ExecutionRerunLogger` arguments.

    With an episode (a dry-run) the recording also holds the episode's object track, on the
    playback's time line. The recording is opened first: when it cannot be opened, nothing
    else is. :attr:`recording_path`: the ``.rrd`` file (None: a viewer only).
    """

    def __init__(self, target: RecordingTarget | str | Path, *, scene: bool = False, **options) -> None:
        self.target, self.scene, self.options = target, scene, options

    @property
    def recording_path(self) -> str | None:
        p = getattr(self.target, "path", self.target)
        return None if p is None else str(p)

    def __call__(self, path, header, *, overwrite: bool, episode=None, model=None) -> ExecLogTee:
        from spider_deploy.formats.execlog import ExecLogWriter

        names = tuple(header.arm_joint_names) + tuple(header.hand_joint_names)
        opts = dict(self.options)
        if self.scene and model is not None:
            opts.setdefault("model", model)
            opts.setdefault("object_body", "object")
        rl = ExecutionRerunLogger(self.target, names, **opts)
        try:
            if episode is not None:
                rl.set_reference(np.asarray(episode.times), np.asarray(episode.object_pose), speed=run_speed(header))
            writer = ExecLogWriter(path, header, overwrite=overwrite)
        except BaseException:
            rl.close()
            raise
        return ExecLogTee(writer, rl)

def log_execlog(rec: rr.RecordingStream, log, *, model=None, object_body: str | None = None,
                episode=None) -> int:
    """Log a saved :class:`~spider_deploy.formats.execlog.ExecLog` to ``rec``.

    Same entities as :class:`ExecutionRerunLogger`. The wall clock is
    ``header.start_wall_time + (t - t[0])``. ``episode`` (the one executed) adds the
    object reference and the error of the twin's object against it. The file holds no
    CAN frame times, so ``plots/can/*`` exist only in live recordings. Returns the number
    of ticks logged.
    """
    h = log.header
    names = tuple(h.arm_joint_names) + tuple(h.hand_joint_names)
    t = np.asarray(log.t, dtype=np.float64)
    if t.shape[0] == 0:
        return 0
    qc = np.concatenate([np.asarray(log.arm_q_cmd, dtype=np.float64).reshape(t.shape[0], -1),
                         np.asarray(log.hand_q_cmd, dtype=np.float64)], axis=1)
    qm = np.concatenate([np.asarray(log.arm_q_meas, dtype=np.float64).reshape(t.shape[0], -1),
                         np.asarray(log.hand_q_meas, dtype=np.float64)], axis=1)
    wall = h.start_wall_time + (t - t[0])
    if model is not None and object_body is None:
        from spider_deploy.viz.retarget_log import free_body_name

        object_body = free_body_name(model)
    w = _Writer(rec, names, model=model, object_body=object_body, yield_gil=False)
    if episode is not None:
        w.set_reference(episode.times, episode.object_pose, speed=run_speed(h))
    rate = 1.0 / h.tick_dt
    stride = max(1, int(round(rate / 30.0)))
    rows = [(float(et), float(h.start_wall_time + et - t[0]), _level(lv), src, text)
            for et, lv, src, text in log.events]
    if rows:  # first: the playback's events date the ticks
        w.write_events(rows)
    w.write_ticks(t, wall, qc, qm, obj=log.object_pose_twin, compute=np.asarray(log.compute_s, dtype=np.float64),
                  overrun=np.asarray(log.overrun, dtype=bool), pose_stride=stride)
    info = _info_markdown(h, ticks=f"{log.n_ticks} ticks at {rate:g} Hz, {t[-1] - t[0]:.2f} s, "
                          f"complete: {log.complete}")
    rec.log("info/execution", rr.TextDocument(info, media_type=rr.MediaType.MARKDOWN), static=True)
    return int(t.shape[0])


def _info_markdown(h, *, ticks: str = "", live: bool = False) -> str:
    """The ``info/execution`` document of an execution log header ``h``."""
    first = ticks or ("recorded live, tick by tick, while the run went on" if live else "")
    return (f"# Execution log: {h.mode} of {h.robot_name}\n\n{first}\n\nepisode {h.episode_hash[:12]}, "
            f"model {h.model.name} ({h.model.sha256[:12]})\n\n```json\n{h.config}\n```\n")
