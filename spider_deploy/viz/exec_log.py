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

Entities (timelines ``episode_time`` and ``wall_clock`` on every row): listed in
:mod:`spider_deploy.viz.exec_columns`, whose :class:`~spider_deploy.viz.exec_columns.ColumnWriter`
the worker writes them with; :func:`~spider_deploy.viz.exec_columns.log_execlog` (re-exported
here) writes the same ones from a saved execution log.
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

from spider_deploy.errors import ConfigError, SpiderDeployError
from spider_deploy.formats.execlog import run_speed
from spider_deploy.viz.exec_columns import (
    LEVELS,
    ColumnWriter,
    event_level,
    info_markdown,
    log_execlog,
)
from spider_deploy.viz.rr_util import (
    EVENTS,
    TIMELINE_EPISODE,
    TIMELINE_WALL,
    RecordingTarget,
    make_blueprint,
    open_recording,
)
from spider_deploy.viz.scene_log import model_focus

__all__ = ["LEVELS", "ExecLogTee", "ExecutionRerunLogger", "LiveRecording", "LoggerStats", "log_execlog"]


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
        self._writer = ColumnWriter(self.rec, self.joint_names, model=model, object_body=object_body)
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
        lv = event_level(level)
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
            rerun_logger.rec.log("info/execution", rr.TextDocument(info_markdown(h, live=True),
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
