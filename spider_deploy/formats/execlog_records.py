"""Execution log records and their checks (:mod:`spider_deploy.formats.execlog`).

:class:`ExecLogHeader` (what a log is about) and :class:`ExecLog` (a loaded log), each
checked on construction (shapes, limits, strictly increasing time, unit quaternions,
event levels; errors name the field and the limit); the format's constants and limits;
the playback's time line (:func:`playback_times`, :func:`run_speed`); :func:`parts_dir`.
Units and shapes: the table in :mod:`spider_deploy.formats.execlog`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import numpy as np

from spider_deploy.errors import FormatError
from spider_deploy.formats._npz import (
    Dims,
    ModelIdentity,
    NpzReader,
    check_array,
    check_names,
    check_sha256,
    check_unit_quat,
    readonly,
)
from spider_deploy.formats.episode import canonical_json
from spider_deploy.formats.tags import EXECLOG_FORMAT

__all__ = [
    "CHUNK_FORMAT",
    "EVENT_LEVELS",
    "EXECLOG_FORMAT",
    "EXEC_MODES",
    "HEADER_FORMAT",
    "LIMITS",
    "MAX_CHUNKS",
    "MAX_EVENTS",
    "MAX_TICKS",
    "MAX_TICK_DT",
    "MIN_TICK_DT",
    "PAUSE_EVENT",
    "PLAY_EVENT",
    "RESUME_EVENT",
    "ROW_FIELDS",
    "ExecLog",
    "ExecLogHeader",
    "PathLike",
    "parts_dir",
    "playback_times",
    "run_speed",
]

CHUNK_FORMAT = "spider-deploy/execlog-chunk/1"  # one chunk of a parts directory
HEADER_FORMAT = "spider-deploy/execlog-header/1"  # a parts directory's header.npz
EVENT_LEVELS = ("debug", "info", "warning", "error", "fault")
EXEC_MODES = ("dry-run", "play")
PathLike = str | os.PathLike
MAX_TICKS = 4_000_000
MAX_EVENTS = 1_000_000
MAX_CHUNKS = 100_000
MIN_TICK_DT, MAX_TICK_DT = 1e-5, 1.0  # [s]
#: the symbolic sizes' limits (``NpzReader(caps=...)``, ``check_array(max_len=...)``)
LIMITS: dict[str, int] = {"N": MAX_TICKS, "na": 16, "nh": 32, "E": MAX_EVENTS}

#: Event texts of the streamer (source ``stream``) that fix the playback's time line: the
#: start of the playback, and a pause / resume of it (the rate ramps to 0 / back to 1).
PLAY_EVENT = "phase play"
PAUSE_EVENT = "pause"
RESUME_EVENT = "resume"
#: the per-tick fields, in the file's order
ROW_FIELDS = ("t", "arm_q_cmd", "arm_q_meas", "hand_q_cmd", "hand_q_meas", "object_pose_twin",
              "compute_s", "overrun")


def playback_times(t: np.ndarray, t0: float, t_play: float | None, speed: float,
                   t_pause: float | None = None) -> np.ndarray:
    """Episode time [s] at the log times ``t`` (N,) [s] of a playback that started at log
    time ``t_play`` (None: it never did) at ``speed``, the episode starting at ``t0``:
    ``t0`` before the playback, ``t0 + speed (t - t_play)`` during it; NaN from the first
    pause on (``t_pause``: the rate ramp is not in the log, so the time is not known)."""
    t = np.asarray(t, dtype=np.float64)
    out = np.full(t.shape, float(t0))
    if t_play is not None:
        on = t >= t_play
        out[on] = t0 + speed * (t[on] - t_play)
    if t_pause is not None:
        out[t >= t_pause] = np.nan
    return out


def run_speed(header: ExecLogHeader) -> float:
    """The playback speed of the run ``header`` describes (its streamer config's ``speed``)."""
    try:
        return float(json.loads(header.config).get("speed", 1.0))
    except (ValueError, TypeError, AttributeError) as err:
        raise FormatError(f"ExecLogHeader: field 'config' is not a JSON object with a numeric speed: {err}") from err


def parts_dir(path: PathLike) -> pathlib.Path:
    """The directory of incremental chunks for the log ``path``: ``<path>.parts``."""
    p = pathlib.Path(path)
    return p.with_name(p.name + ".parts")


@dataclasses.dataclass(frozen=True)
class ExecLogHeader:
    """What a log is about (units: :mod:`spider_deploy.formats.execlog`)."""

    episode_hash: str
    robot_name: str
    model: ModelIdentity
    mode: str
    arm_joint_names: tuple[str, ...]
    hand_joint_names: tuple[str, ...]
    start_wall_time: float
    tick_dt: float = 0.001
    has_object_pose: bool = False
    config: str = "{}"

    def __post_init__(self) -> None:
        w = "ExecLogHeader"
        check_sha256(w, "episode_hash", self.episode_hash)
        if not isinstance(self.robot_name, str) or not self.robot_name.strip():
            raise FormatError(f"{w}: field 'robot_name' must be a non-empty string, got {self.robot_name!r}")
        if not isinstance(self.model, ModelIdentity):
            raise FormatError(f"{w}: field 'model' must be a ModelIdentity, got {type(self.model).__name__}")
        if self.mode not in EXEC_MODES:
            raise FormatError(f"{w}: field 'mode' is {self.mode!r}, expected one of {list(EXEC_MODES)}")
        arm = check_names(w, "arm_joint_names", self.arm_joint_names)
        hand = check_names(w, "hand_joint_names", self.hand_joint_names)
        for field, names, dim in (("arm_joint_names", arm, "na"), ("hand_joint_names", hand, "nh")):
            if len(names) > LIMITS[dim]:
                raise FormatError(f"{w}: field '{field}' has {len(names)} names, above the limit of {LIMITS[dim]}")
        if set(arm) & set(hand):
            raise FormatError(f"{w}: joints {sorted(set(arm) & set(hand))} are in both arm and hand names")
        t0 = float(check_array(w, "start_wall_time", self.start_wall_time, ()))
        dt = float(check_array(w, "tick_dt", self.tick_dt, ()))
        if not MIN_TICK_DT <= dt <= MAX_TICK_DT:
            raise FormatError(f"{w}: field 'tick_dt' is {dt:g} s, outside the limits [{MIN_TICK_DT:g}, {MAX_TICK_DT:g}] s")
        if not isinstance(self.has_object_pose, (bool, np.bool_)):
            raise FormatError(f"{w}: field 'has_object_pose' must be a bool")
        s = object.__setattr__
        s(self, "arm_joint_names", arm)
        s(self, "hand_joint_names", hand)
        s(self, "start_wall_time", t0)
        s(self, "tick_dt", dt)
        s(self, "has_object_pose", bool(self.has_object_pose))
        s(self, "config", canonical_json(w, "config", self.config))

    def _entries(self) -> dict[str, object]:
        return {
            "episode_hash": self.episode_hash,
            "robot_name": self.robot_name,
            "model_name": self.model.name,
            "model_sha256": self.model.sha256,
            "mode": self.mode,
            "arm_joint_names": list(self.arm_joint_names),
            "hand_joint_names": list(self.hand_joint_names),
            "start_wall_time": np.float64(self.start_wall_time),
            "tick_dt": np.float64(self.tick_dt),
            "has_object_pose": np.bool_(self.has_object_pose),
            "config": self.config,
        }

    @classmethod
    def _read(cls, r: NpzReader) -> ExecLogHeader:
        try:
            return cls(
                episode_hash=r.string("episode_hash"),
                robot_name=r.string("robot_name"),
                model=ModelIdentity(r.string("model_name"), r.string("model_sha256")),
                mode=r.string("mode"),
                arm_joint_names=r.names("arm_joint_names", dim="na"),
                hand_joint_names=r.names("hand_joint_names", dim="nh"),
                start_wall_time=r.scalar("start_wall_time"),
                tick_dt=r.scalar("tick_dt"),
                has_object_pose=bool(r.array("has_object_pose", (), kind="b")),
                config=r.string("config"),
            )
        except FormatError as err:
            if str(err).startswith(r.where):
                raise
            raise FormatError(f"{r.where}: {err}") from err


@dataclasses.dataclass(frozen=True, eq=False)
class ExecLog:
    """A loaded execution log (read-only arrays; shapes: :mod:`spider_deploy.formats.execlog`)."""

    header: ExecLogHeader
    t: np.ndarray
    arm_q_cmd: np.ndarray
    arm_q_meas: np.ndarray
    hand_q_cmd: np.ndarray
    hand_q_meas: np.ndarray
    compute_s: np.ndarray
    overrun: np.ndarray
    event_t: np.ndarray
    event_level: tuple[str, ...]
    event_source: tuple[str, ...]
    event_text: tuple[str, ...]
    object_pose_twin: np.ndarray | None = None
    complete: bool = True
    n_chunks: int = 0

    def __post_init__(self) -> None:
        w = "ExecLog"
        h = self.header
        dims = Dims(na=len(h.arm_joint_names), nh=len(h.hand_joint_names))
        t = check_array(w, "t", self.t, ("N",), dims, max_len=LIMITS)
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise FormatError(f"{w}: field 't' is not strictly increasing: {t[i]:.9g} at tick {i} after {t[i - 1]:.9g}")
        arrays = {"t": t}
        for k, shape in (("arm_q_cmd", ("N", "na")), ("arm_q_meas", ("N", "na")), ("hand_q_cmd", ("N", "nh")),
                         ("hand_q_meas", ("N", "nh")), ("compute_s", ("N",))):
            arrays[k] = check_array(w, k, getattr(self, k), shape, dims)
        arrays["overrun"] = check_array(w, "overrun", self.overrun, ("N",), dims, kind="b")
        if h.has_object_pose:
            obj = check_array(w, "object_pose_twin", self.object_pose_twin, ("N", 7), dims)
            obj[:, 3:] = check_unit_quat(w, "object_pose_twin", obj[:, 3:])
            arrays["object_pose_twin"] = obj
        elif self.object_pose_twin is not None:
            raise FormatError(f"{w}: field 'object_pose_twin' given but the header says has_object_pose=False")
        arrays["event_t"] = check_array(w, "event_t", self.event_t, ("E",), dims, max_len=LIMITS)
        for k in ("event_level", "event_source", "event_text"):
            names = tuple(getattr(self, k))
            if len(names) != dims.get("E") or not all(isinstance(s, str) for s in names):
                raise FormatError(f"{w}: field '{k}' must hold {dims.get('E')} strings (one per event)")
            object.__setattr__(self, k, names)
        bad_lv = [lv for lv in self.event_level if lv not in EVENT_LEVELS]
        if bad_lv:
            raise FormatError(f"{w}: field 'event_level' has {bad_lv[0]!r}, expected one of {list(EVENT_LEVELS)}")
        for k, v in arrays.items():
            object.__setattr__(self, k, readonly(v))
        object.__setattr__(self, "complete", bool(self.complete))

    @property
    def n_ticks(self) -> int:
        return int(self.t.shape[0])

    @property
    def events(self) -> list[tuple[float, str, str, str]]:
        """All events as ``(t, level, source, text)``, in the order they were logged."""
        return [(float(t), lv, s, x) for t, lv, s, x in
                zip(self.event_t, self.event_level, self.event_source, self.event_text, strict=True)]

    def episode_times(self, t0: float = 0.0) -> np.ndarray:
        """(N,) the episode time [s] of every tick (:func:`playback_times`; the episode
        starting at ``t0``): from the streamer's playback-start and pause events and the
        run's speed (the header's config)."""
        t_play = next((e[0] for e in self.events if e[2] == "stream" and e[3] == PLAY_EVENT), None)
        t_pause = next((e[0] for e in self.events if e[2] == "stream" and e[3] == PAUSE_EVENT), None)
        return playback_times(self.t, t0, t_play, run_speed(self.header), t_pause)

    @property
    def faults(self) -> list[tuple[float, str, str, str]]:
        """The events of level ``fault``."""
        return [e for e in self.events if e[1] == "fault"]

    def _entries(self) -> dict[str, object]:
        e: dict[str, object] = {"format": EXECLOG_FORMAT, **self.header._entries()}
        for k in ROW_FIELDS:
            v = getattr(self, k)
            if v is not None:
                e[k] = v
        e.update(event_t=self.event_t, event_level=list(self.event_level), event_source=list(self.event_source),
                 event_text=list(self.event_text), complete=np.bool_(self.complete), n_chunks=np.int64(self.n_chunks))
        return e
