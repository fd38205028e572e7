"""An execution's Rerun entities, written as whole columns; a saved execution log to Rerun.

:class:`ColumnWriter` turns batches of ticks, events and CAN frame times into
``rr.send_columns`` calls (optionally yielding the GIL between entities); the live
logger (:class:`~spider_deploy.viz.exec_log.ExecutionRerunLogger`, on its worker thread)
and :func:`log_execlog` (a saved :class:`~spider_deploy.formats.execlog.ExecLog`) share
it, so both recordings hold the same entities.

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
import time
from collections.abc import Sequence

import numpy as np
import rerun as rr

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.execlog import PAUSE_EVENT, PLAY_EVENT, playback_times, run_speed
from spider_deploy.geometry import wxyz_to_xyzw
from spider_deploy.viz.rr_util import (
    EVENTS,
    TIMELINE_EPISODE,
    TIMELINE_WALL,
    entity_name,
    joint_group,
    joint_groups,
    time_column,
)
from spider_deploy.viz.scene_log import SceneLogger

__all__ = ["LEVELS", "ColumnWriter", "event_level", "info_markdown", "log_execlog"]

LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
_LEVEL_ALIASES = {"WARNING": "WARN", "FAULT": "CRITICAL", "FATAL": "CRITICAL"}


def event_level(level: str) -> str:
    """``level`` as a Rerun text-log level (``WARNING`` -> ``WARN``, ``FAULT`` -> ``CRITICAL``)."""
    lv = str(level).upper()
    lv = _LEVEL_ALIASES.get(lv, lv)
    if lv not in LEVELS:
        raise ConfigError(f"event level {level!r}; valid: {list(LEVELS)} (or WARNING, FAULT)")
    return lv


class ColumnWriter:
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
    w = ColumnWriter(rec, names, model=model, object_body=object_body, yield_gil=False)
    if episode is not None:
        w.set_reference(episode.times, episode.object_pose, speed=run_speed(h))
    rate = 1.0 / h.tick_dt
    stride = max(1, int(round(rate / 30.0)))
    rows = [(float(et), float(h.start_wall_time + et - t[0]), event_level(lv), src, text)
            for et, lv, src, text in log.events]
    if rows:  # first: the playback's events date the ticks
        w.write_events(rows)
    w.write_ticks(t, wall, qc, qm, obj=log.object_pose_twin, compute=np.asarray(log.compute_s, dtype=np.float64),
                  overrun=np.asarray(log.overrun, dtype=bool), pose_stride=stride)
    info = info_markdown(h, ticks=f"{log.n_ticks} ticks at {rate:g} Hz, {t[-1] - t[0]:.2f} s, "
                          f"complete: {log.complete}")
    rec.log("info/execution", rr.TextDocument(info, media_type=rr.MediaType.MARKDOWN), static=True)
    return int(t.shape[0])


def info_markdown(h, *, ticks: str = "", live: bool = False) -> str:
    """The ``info/execution`` document of an execution log header ``h``."""
    first = ticks or ("recorded live, tick by tick, while the run went on" if live else "")
    return (f"# Execution log: {h.mode} of {h.robot_name}\n\n{first}\n\nepisode {h.episode_hash[:12]}, "
            f"model {h.model.name} ({h.model.sha256[:12]})\n\n```json\n{h.config}\n```\n")
