"""Execution log: what the streamer commanded and measured, written incrementally.

**Writing** (:class:`ExecLogWriter`): joint rows go into preallocated numpy blocks, the
per-tick scalars into lists (a few stores per tick, no array allocation). Every ``flush_every_s`` (default 0.5 s, wall clock) or
when a block is full, the block is handed to a private I/O thread that writes it as one
complete chunk ``<path>.parts/chunk_NNNNNN.npz`` (temporary file + rename, fsync). An
event of level ``error``/``fault`` is handed off at once. A crash therefore loses at most
the rows of the last ``flush_every_s`` (plus a chunk in flight). :meth:`ExecLogWriter.close`
(also run by the context manager on an exception) writes the rest, consolidates the parts
into the final ``<path>`` (atomically) and removes ``<path>.parts/``.

**A full disk**: the writer holds ``reserve_bytes`` (4 MiB by default, ~9 s of ticks) in
``<path>.parts/reserve.bin`` from the start. When a chunk cannot be written for lack of
space (``ENOSPC``, ``EDQUOT``) it frees the reserve, writes the chunk into it and raises
:class:`ExecLogDiskFull` once, at the next hand-off: the streamer stops the motion in a
controlled way and its last seconds (the stop, the fault event) go into the space held
back. The consolidation at ``close`` may then fail for lack of space too: the parts stay,
complete, for :func:`load_execlog` / :func:`recover_execlog`.

**Threading**: one thread — the control loop — calls ``append``/``event``/``flush``/
``close``; the writer is not thread-safe beyond that. It owns one background I/O thread
(``background=True``), joined by ``close``. A hand-off costs the control thread O(1) (swap
in a spare block, enqueue the full one); converting, checking and writing happen on the
I/O thread. Non-finite values and times that do not increase are found there and raise
:class:`FormatError` naming the field and the tick; that error, or an I/O failure, is
raised in the control thread from the next hand-off (``append`` at a flush point,
``flush``, ``event`` of level error/fault, or ``close``). After such an error nothing more
is written; ``close`` raises it and leaves the parts directory for :func:`load_execlog`.
With ``background=False`` the same happens synchronously inside the hand-off.

**Reading** (:func:`load_execlog`): a consolidated file, or — after a crash — the parts
directory (``complete=False``). :func:`recover_execlog` turns a parts directory into the
final file.

Consolidated file (``format == "spider-deploy/execlog/1"``), N ticks, E events:

===================== ========== ==============================================================
key                   shape      meaning
===================== ========== ==============================================================
``episode_hash``      ()         :attr:`Episode.content_hash` of the episode executed
``robot_name``        ()         robot spec name; ``model_name``/``model_sha256`` its model
``mode``              ()         ``"dry-run"`` or ``"play"``
``start_wall_time``   ()         [s] Unix time when the log was opened
``tick_dt``           ()         [s] nominal tick period
``config``            ()         JSON object: streamer settings (speed scale, limits, ...)
``arm_joint_names``   (na,)      columns of ``arm_q_*`` (may be empty)
``hand_joint_names``  (nh,)      columns of ``hand_q_*``
``t``                 (N,)       [s] tick time on the executor's clock, strictly increasing
``arm_q_cmd/_meas``   (N, na)    [rad] commanded / measured arm joint positions
``hand_q_cmd/_meas``  (N, nh)    [rad] commanded / measured hand joint positions
``object_pose_twin``  (N, 7)     only if ``has_object_pose``: twin object pose ``xyz + wxyz``
``compute_s``         (N,)       [s] compute time of the tick
``overrun``           (N,)       bool: the tick missed its deadline
``event_t``           (E,)       [s] event times; ``event_level``/``event_source``/``event_text`` (E,)
``complete``          ()         bool: closed normally (False: recovered after a crash)
===================== ========== ==============================================================

**Limits** (from the headers before any array is loaded, and on every :class:`ExecLog`):
at most :data:`MAX_TICKS` = 4 000 000 ticks (over an hour at 1 kHz), 16 arm and 32 hand
joints, :data:`MAX_EVENTS` = 1 000 000 events and :data:`MAX_CHUNKS` = 100 000 chunks in
a parts directory; ``tick_dt`` in [10 µs, 1 s].
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import pathlib
import queue
import re
import shutil
import threading
import time
from collections.abc import Callable
from typing import Any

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
    write_npz_atomic,
)
from spider_deploy.formats.episode import canonical_json
from spider_deploy.formats.tags import EXECLOG_FORMAT

__all__ = [
    "EVENT_LEVELS",
    "EXECLOG_FORMAT",
    "PAUSE_EVENT",
    "PLAY_EVENT",
    "RESUME_EVENT",
    "EXEC_MODES",
    "ExecLog",
    "ExecLogDiskFull",
    "ExecLogHeader",
    "ExecLogWriter",
    "load_execlog",
    "log_path_of",
    "playback_times",
    "recover_execlog",
    "run_speed",
]

_CHUNK_FORMAT = "spider-deploy/execlog-chunk/1"
_HEADER_FORMAT = "spider-deploy/execlog-header/1"
EVENT_LEVELS = ("debug", "info", "warning", "error", "fault")
EXEC_MODES = ("dry-run", "play")
PathLike = str | os.PathLike
_CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")
MAX_TICKS = 4_000_000
MAX_EVENTS = 1_000_000
MAX_CHUNKS = 100_000
MIN_TICK_DT, MAX_TICK_DT = 1e-5, 1.0  # [s]
#: the symbolic sizes' limits (``NpzReader(caps=...)``, ``check_array(max_len=...)``)
LIMITS: dict[str, int] = {"N": MAX_TICKS, "na": 16, "nh": 32, "E": MAX_EVENTS}
_SHAPES: dict[str, tuple[int | str, ...]] = {
    "t": ("N",), "arm_q_cmd": ("N", "na"), "arm_q_meas": ("N", "na"), "hand_q_cmd": ("N", "nh"),
    "hand_q_meas": ("N", "nh"), "object_pose_twin": ("N", 7), "compute_s": ("N",), "overrun": ("N",),
    "event_t": ("E",), "event_level": ("E",), "event_source": ("E",), "event_text": ("E",),
}

#: Event texts of the streamer (source ``stream``) that fix the playback's time line: the
#: start of the playback, and a pause / resume of it (the rate ramps to 0 / back to 1).
PLAY_EVENT = "phase play"
PAUSE_EVENT = "pause"
RESUME_EVENT = "resume"
_ROW_FIELDS = ("t", "arm_q_cmd", "arm_q_meas", "hand_q_cmd", "hand_q_meas", "object_pose_twin",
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
    """What a log is about (see the module docstring for units)."""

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
    """A loaded execution log (read-only arrays; shapes in the module docstring)."""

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
        for k in _ROW_FIELDS:
            v = getattr(self, k)
            if v is not None:
                e[k] = v
        e.update(event_t=self.event_t, event_level=list(self.event_level), event_source=list(self.event_source),
                 event_text=list(self.event_text), complete=np.bool_(self.complete), n_chunks=np.int64(self.n_chunks))
        return e


# --- reading --------------------------------------------------------------------------


def _read_rows(r: NpzReader, header: ExecLogHeader, dims: Dims) -> dict[str, Any]:
    r.bound(_SHAPES)
    out: dict[str, Any] = {}
    for k in _ROW_FIELDS:
        if k == "object_pose_twin" and not header.has_object_pose:
            continue
        out[k] = r.raw(k)
    out["event_t"] = r.raw("event_t")
    for k in ("event_level", "event_source", "event_text"):
        out[k] = r.text_list(k, dims, "E")
    return out


def _load_consolidated(path: pathlib.Path) -> ExecLog:
    with NpzReader(path, caps=LIMITS) as r:
        r.expect_format(EXECLOG_FORMAT)
        header = ExecLogHeader._read(r)
        fields = _read_rows(r, header, Dims())
        complete = bool(r.array("complete", (), kind="b"))
        n_chunks = int(r.array("n_chunks", (), kind="i"))
    try:
        return ExecLog(header=header, complete=complete, n_chunks=n_chunks, **fields)
    except FormatError as err:
        raise FormatError(f"{path.name}: {err}") from err


def _load_parts(parts: pathlib.Path, *, complete: bool) -> ExecLog:
    hp = parts / "header.npz"
    if not hp.is_file():
        raise FormatError(f"{parts}: no header.npz: not an execution-log parts directory")
    with NpzReader(hp, caps=LIMITS) as r:
        r.expect_format(_HEADER_FORMAT)
        header = ExecLogHeader._read(r)
    chunks = []
    for f in parts.iterdir():
        if (m := _CHUNK_RE.match(f.name)):
            chunks.append((int(m.group(1)), f))
            if len(chunks) > MAX_CHUNKS:
                raise FormatError(f"{parts.name}: more than {MAX_CHUNKS} chunks, the limit")
    chunks.sort()
    for expect, (idx, f) in enumerate(chunks):
        if idx != expect:
            raise FormatError(f"{parts}: chunk {expect:06d} is missing (found {f.name})")
    ticks = events = 0
    for _, f in chunks:  # the sizes the chunks declare, before any is loaded
        with NpzReader(f, caps=LIMITS) as r:
            ticks += r.declared("t").shape[0] if r.has("t") and r.declared("t").shape else 0
            events += r.declared("event_t").shape[0] if r.has("event_t") and r.declared("event_t").shape else 0
    if ticks > MAX_TICKS or events > MAX_EVENTS:
        raise FormatError(f"{parts.name}: its chunks declare {ticks} ticks and {events} events, above the limits "
                          f"of {MAX_TICKS} ticks and {MAX_EVENTS} events")
    cols: dict[str, list[Any]] = {k: [] for k in _ROW_FIELDS + ("event_t", "event_level", "event_source", "event_text")}
    for _, f in chunks:
        with NpzReader(f, caps=LIMITS) as r:
            r.expect_format(_CHUNK_FORMAT)
            part = _read_rows(r, header, Dims())
        for k, v in part.items():
            cols[k].append(v)
    na, nh = len(header.arm_joint_names), len(header.hand_joint_names)
    empty = {"t": (0,), "arm_q_cmd": (0, na), "arm_q_meas": (0, na), "hand_q_cmd": (0, nh),
             "hand_q_meas": (0, nh), "object_pose_twin": (0, 7), "compute_s": (0,), "overrun": (0,), "event_t": (0,)}
    fields: dict[str, Any] = {}
    for k, parts_list in cols.items():
        if k in ("event_level", "event_source", "event_text"):
            fields[k] = tuple(s for p in parts_list for s in p)
        elif k == "object_pose_twin" and not header.has_object_pose:
            continue
        else:
            arrs = [np.asarray(p) for p in parts_list]
            fields[k] = np.concatenate(arrs, axis=0) if arrs else np.zeros(empty[k], dtype=bool if k == "overrun" else float)
    try:
        return ExecLog(header=header, complete=complete, n_chunks=len(chunks), **fields)
    except FormatError as err:
        raise FormatError(f"{parts.name}: {err}") from err


def log_path_of(path: PathLike) -> pathlib.Path:
    """The log path ``path`` stands for: ``L`` for ``L`` itself or for its ``L.parts`` directory."""
    p = pathlib.Path(path)
    if p.name.endswith(".parts") and p.is_dir():
        return p.with_name(p.name[: -len(".parts")])
    return p


def load_execlog(path: PathLike) -> ExecLog:
    """Load an execution log: the consolidated file, else its crash-left parts directory.

    ``path`` is the log ``L`` or its parts directory ``L.parts`` (what a killed run
    leaves). From a parts directory the result has ``complete=False``. A consolidated file
    wins over a parts directory left beside it (consolidation writes the file first).
    """
    p = log_path_of(path)
    if p.is_file():
        return _load_consolidated(p)
    if p.exists():
        from spider_deploy.files import check_input_file

        check_input_file(p, what="execution log")  # a FIFO, a device, a directory: refused
    parts = parts_dir(p)
    if parts.is_dir():
        return _load_parts(parts, complete=False)
    raise FormatError(f"{p}: no such execution log (nor a parts directory {parts.name})")


def recover_execlog(path: PathLike) -> pathlib.Path:
    """Consolidate a parts directory left by a crash into ``<path>`` (``complete=False``);
    ``path`` is the log ``L`` or its ``L.parts`` directory. Returns ``L``."""
    p = log_path_of(path)
    parts = parts_dir(p)
    if p.is_file():
        if parts.is_dir():
            shutil.rmtree(parts)
        return p
    log = _load_parts(parts, complete=False)
    write_npz_atomic(p, log._entries())
    shutil.rmtree(parts)
    return p


# --- writing --------------------------------------------------------------------------


class _Block:
    """Preallocated joint-array rows; per-tick scalars go to lists (cheaper than 0-d stores)."""

    __slots__ = ("arm_cmd", "arm_meas", "compute", "hand_cmd", "hand_meas", "obj", "overrun", "t")

    def __init__(self, rows: int, na: int, nh: int, has_obj: bool) -> None:
        self.t: list[float] = []
        self.arm_cmd = np.empty((rows, na))
        self.arm_meas = np.empty((rows, na))
        self.hand_cmd = np.empty((rows, nh))
        self.hand_meas = np.empty((rows, nh))
        self.obj = np.empty((rows, 7)) if has_obj else None
        self.compute: list[float] = []
        self.overrun: list[bool] = []


class ExecLogDiskFull(OSError):
    """The disk was full while the log was written (``errno`` ENOSPC): the writer goes on
    in the space it held back (``reserve_bytes``); the run should stop now."""

    def __init__(self, message: str) -> None:
        super().__init__(errno.ENOSPC, message)

    def __str__(self) -> str:
        return str(self.strerror)


_FULL_ERRNOS = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC))


class ExecLogWriter:
    """Incremental, crash-tolerant writer of one execution log (see the module docstring).

    ``flush_every_s`` [s]: the longest time rows stay only in memory (measured with
    ``clock``, default :func:`time.monotonic`). ``block_rows``: rows per preallocated block
    (a full block is handed off at once). ``background``: write chunks on a private I/O
    thread (default) or synchronously in ``append``. ``overwrite``: replace an existing
    (consolidated) log. A parts directory ``<path>.parts`` is never removed, whatever
    ``overwrite`` says: it is what a killed run left (open it with :func:`load_execlog`,
    consolidate it with :func:`recover_execlog`), so a writer refuses to start beside one.
    """

    def __init__(
        self,
        path: PathLike,
        header: ExecLogHeader,
        *,
        flush_every_s: float = 0.5,
        block_rows: int = 1024,
        background: bool = True,
        fsync: bool = True,
        overwrite: bool = False,
        clock: Callable[[], float] = time.monotonic,
        reserve_bytes: int = 4 << 20,
    ) -> None:
        if not isinstance(header, ExecLogHeader):
            raise FormatError(f"ExecLogWriter: header must be an ExecLogHeader, got {type(header).__name__}")
        if not (flush_every_s > 0 and np.isfinite(flush_every_s)):
            raise FormatError(f"ExecLogWriter: flush_every_s {flush_every_s} must be a finite value > 0")
        if not (isinstance(block_rows, int) and block_rows >= 1):
            raise FormatError(f"ExecLogWriter: block_rows {block_rows!r} must be an integer >= 1")
        self.path = pathlib.Path(path)
        self.parts = parts_dir(self.path)
        self.header = header
        if os.path.lexists(self.parts):
            raise FormatError(
                f"{self.parts}: the parts of an unfinished execution log (a killed run) are there; they are "
                f"never deleted: open them with `spider-deploy view {self.parts}`, or move them away"
            )
        if os.path.lexists(self.path):
            if not overwrite:
                raise FormatError(f"{self.path}: execution log exists; pass overwrite=True (--force)")
            if self.path.is_dir():
                raise FormatError(f"{self.path}: is a directory, expected an execution log file")
            self.path.unlink()
        if not (isinstance(reserve_bytes, int) and reserve_bytes >= 0):
            raise FormatError(f"ExecLogWriter: reserve_bytes {reserve_bytes!r} must be an integer >= 0")
        self.parts.mkdir(parents=True)
        self._fsync = fsync
        self._store(self.parts / "header.npz", {"format": _HEADER_FORMAT, **header._entries()},
                    compress=False, fsync=fsync)
        self._reserve_path: pathlib.Path | None = None
        self._full: ExecLogDiskFull | None = None
        if reserve_bytes:
            self._reserve_path = self.parts / "reserve.bin"
            self._reserve(self._reserve_path, reserve_bytes)
        self._na = len(header.arm_joint_names)
        self._nh = len(header.hand_joint_names)
        self._has_obj = header.has_object_pose
        self._rows = block_rows
        self._flush_s = float(flush_every_s)
        self._clock = clock
        self._blk = _Block(block_rows, self._na, self._nh, self._has_obj)
        self._n = 0
        self._rows_total = 0
        self._last_t = -np.inf  # owned by the writing side (I/O thread)
        self._t_handed: float = 0.0
        self._written = 0
        self._events: list[tuple[float, str, str, str]] = []
        self._chunk = 0
        self._next_flush = clock() + self._flush_s
        self._closed = False
        self._error: BaseException | None = None
        self._queue: queue.SimpleQueue[Any] | None = None
        self._spare: queue.SimpleQueue[_Block] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.SimpleQueue()
            self._spare.put(_Block(block_rows, self._na, self._nh, self._has_obj))
            self._thread = threading.Thread(target=self._io_loop, args=(self._queue,),
                                            name=f"execlog-io:{self.path.name}", daemon=True)
            self._thread.start()

    # --- context manager --------------------------------------------------------------

    def __enter__(self) -> ExecLogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        self.close(exc)

    # --- hot path ---------------------------------------------------------------------

    def append(
        self,
        t: float,
        arm_q_cmd: Any,
        arm_q_meas: Any,
        hand_q_cmd: Any,
        hand_q_meas: Any,
        *,
        compute_s: float = 0.0,
        overrun: bool = False,
        object_pose_twin: Any = None,
    ) -> None:
        """Record one tick: time [s], arm (na,) and hand (nh,) commanded/measured [rad].

        Costs a few array stores; at a flush point it hands the block off (see class doc).
        """
        if self._closed:
            raise FormatError(f"{self.path.name}: append after close")
        i = self._n
        b = self._blk
        try:
            b.arm_cmd[i] = arm_q_cmd
            b.arm_meas[i] = arm_q_meas
            b.hand_cmd[i] = hand_q_cmd
            b.hand_meas[i] = hand_q_meas
            if b.obj is not None:
                b.obj[i] = object_pose_twin
        except (ValueError, TypeError) as err:
            raise self._row_error(t, arm_q_cmd, arm_q_meas, hand_q_cmd, hand_q_meas, object_pose_twin) from err
        b.t.append(t)
        b.compute.append(compute_s)
        b.overrun.append(overrun)
        self._n = i + 1
        if self._n == self._rows or self._clock() >= self._next_flush:
            self._handoff()

    def event(self, t: float, level: str, source: str, text: str) -> None:
        """Record an event (time [s], level in :data:`EVENT_LEVELS`, source, text).

        ``error`` and ``fault`` events are handed off to disk at once.
        """
        if self._closed:
            raise FormatError(f"{self.path.name}: event after close")
        if level not in EVENT_LEVELS:
            raise FormatError(f"{self.path.name}: event level {level!r}, expected one of {list(EVENT_LEVELS)}")
        if not (isinstance(source, str) and source and isinstance(text, str)):
            raise FormatError(f"{self.path.name}: event source must be a non-empty string and text a string")
        if not np.isfinite(t):
            raise FormatError(f"{self.path.name}: event time {t} is not finite")
        self._events.append((float(t), level, source, text))
        if level in ("error", "fault"):
            self._handoff()

    def fault(self, t: float, source: str, text: str) -> None:
        """Shorthand for ``event(t, "fault", source, text)``."""
        self.event(t, "fault", source, text)

    @property
    def rows_written(self) -> int:
        """Rows appended so far (in memory or on disk)."""
        return self._rows_total + self._n

    @property
    def chunks_handed_off(self) -> int:
        """Chunks handed off to be written so far (written ones may lag behind)."""
        return self._chunk

    def flush(self) -> None:
        """Hand the rows and events gathered so far to disk now."""
        self._handoff()

    # --- internals --------------------------------------------------------------------

    def _row_error(self, t: Any, *vals: Any) -> FormatError:
        names = ("arm_q_cmd", "arm_q_meas", "hand_q_cmd", "hand_q_meas", "object_pose_twin")
        want = {"arm_q_cmd": (self._na,), "arm_q_meas": (self._na,), "hand_q_cmd": (self._nh,),
                "hand_q_meas": (self._nh,), "object_pose_twin": (7,)}
        for n, v in zip(names, vals, strict=True):
            if n == "object_pose_twin" and not self._has_obj:
                continue
            if v is None or np.shape(v) != want[n]:
                return FormatError(f"{self.path.name}: tick t={t}: field '{n}' has shape {np.shape(v)}, expected {want[n]}")
        return FormatError(f"{self.path.name}: tick t={t}: a value is not a number")

    # --- the file system (the seam a test's simulated disk replaces) ----------------------

    def _store(self, path: pathlib.Path, entries: dict[str, Any], **kw: Any) -> None:
        """Write one ``.npz`` atomically (:func:`write_npz_atomic`)."""
        write_npz_atomic(path, entries, **kw)

    def _reserve(self, path: pathlib.Path, nbytes: int) -> None:
        """Hold ``nbytes`` of disk space in ``path`` (written and synced, not sparse)."""
        with open(path, "xb") as f:
            f.write(b"\0" * nbytes)
            f.flush()
            if self._fsync:
                os.fsync(f.fileno())

    def _unlink(self, path: pathlib.Path) -> None:
        path.unlink()

    def _free_reserve(self) -> bool:
        """Give the reserve's space back; False when there is none (left)."""
        if self._reserve_path is None:
            return False
        path, self._reserve_path = self._reserve_path, None
        self._unlink(path)
        return True

    def _raise_io_error(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def _raise_full(self) -> None:
        if self._full is not None:
            err, self._full = self._full, None
            raise err

    def _handoff(self) -> None:
        """Pass the current block and events on (to the I/O thread, or write them now).

        In the control thread this is O(1): swap in a spare block and enqueue the full one.
        Conversion, checks and the file write happen on the I/O thread; a problem found
        there is raised from a later hand-off.
        """
        self._raise_io_error()
        n = self._n
        self._next_flush = self._clock() + self._flush_s
        if n == 0 and not self._events:
            return
        item = (self._rows_total, n, self._blk, self._events)
        if n:
            self._t_handed = self._blk.t[-1]
        self._rows_total += n
        self._n = 0
        self._events = []
        self._chunk += 1
        if self._queue is not None:
            try:
                self._blk = self._spare.get_nowait()
            except queue.Empty:
                self._blk = _Block(self._rows, self._na, self._nh, self._has_obj)
            self._queue.put(item)
        else:
            self._blk = _Block(self._rows, self._na, self._nh, self._has_obj)
            self._write_item(item)
        self._raise_full()  # after the hand-off: the writer goes on

    def _write_item(self, item: tuple[int, int, _Block, list[tuple[float, str, str, str]]]) -> None:
        first_row, n, b, events = item
        index = self._written  # consecutive on disk: only successful writes take a number
        try:
            t = np.array(b.t, dtype=np.float64).reshape(n)
            compute = np.array(b.compute, dtype=np.float64).reshape(n)
            overrun = np.array(b.overrun, dtype=bool).reshape(n)
        except (TypeError, ValueError) as err:
            raise FormatError(
                f"{self.path.name}: ticks {first_row}..{first_row + n - 1}: a tick time, compute_s or "
                "overrun value is not a number"
            ) from err
        chunk: dict[str, Any] = {
            "format": _CHUNK_FORMAT,
            "index": np.int64(index),
            "t": t, "arm_q_cmd": b.arm_cmd[:n], "arm_q_meas": b.arm_meas[:n],
            "hand_q_cmd": b.hand_cmd[:n], "hand_q_meas": b.hand_meas[:n],
            "compute_s": compute, "overrun": overrun,
            "event_t": np.array([e[0] for e in events], dtype=np.float64),
            "event_level": [e[1] for e in events],
            "event_source": [e[2] for e in events],
            "event_text": [e[3] for e in events],
        }
        if b.obj is not None:
            chunk["object_pose_twin"] = b.obj[:n]
        self._check_chunk(chunk, first_row, n)
        path = self.parts / f"chunk_{index:06d}.npz"
        kw = dict(compress=False, fsync=self._fsync, cooperative=self._queue is not None)
        try:
            self._store(path, chunk, **kw)
        except OSError as err:
            if err.errno not in _FULL_ERRNOS or not self._free_reserve():
                raise
            self._store(path, chunk, **kw)  # into the space held back
            self._full = ExecLogDiskFull(
                f"{self.path.name}: the disk is full ({os.strerror(err.errno or 0)}) at tick {first_row}: the log "
                "goes on in the space reserved for the end of the run")
        self._written += 1

    def _check_chunk(self, chunk: dict[str, Any], first_row: int, n: int) -> None:
        for k in ("t", "arm_q_cmd", "arm_q_meas", "hand_q_cmd", "hand_q_meas", "compute_s", "object_pose_twin"):
            a = chunk.get(k)
            if a is None or a.size == 0:
                continue
            fin = np.isfinite(a)
            if not fin.all():
                row = int(np.argwhere(~fin)[0][0])
                raise FormatError(
                    f"{self.path.name}: field '{k}' has a non-finite value at tick {first_row + row} "
                    f"(t={chunk['t'][row]:.6f} s)"
                )
        if not np.isfinite(chunk["event_t"]).all():
            raise FormatError(f"{self.path.name}: an event time is not finite")
        t = chunk["t"]
        if n:
            prev = np.concatenate([[self._last_t], t[:-1]])
            bad = np.flatnonzero(t <= prev)
            if bad.size:
                i = int(bad[0])
                raise FormatError(
                    f"{self.path.name}: field 't' is not strictly increasing: {t[i]:.9g} at tick "
                    f"{first_row + i} after {prev[i]:.9g}"
                )
            self._last_t = float(t[-1])

    def _io_loop(self, q: queue.SimpleQueue[Any]) -> None:
        while True:
            item = q.get()
            if item is None:
                return
            if self._error is not None:
                continue  # keep draining; the first error is reported
            try:
                self._write_item(item)
            except BaseException as err:  # reported to the control thread at the next hand-off
                self._error = err
            # a fresh spare block, allocated here rather than in the control thread
            self._spare.put(_Block(self._rows, self._na, self._nh, self._has_obj))

    def close(self, exc: BaseException | None = None) -> None:
        """Write what is left, stop the I/O thread, consolidate into ``path``. Idempotent.

        ``exc``: the exception that ended the run, if any (recorded as an ``error`` event).
        If chunks could not be written the parts directory is left in place and the I/O
        error is raised.
        """
        if self._closed:
            return
        handoff_error: BaseException | None = None
        try:
            if exc is not None:
                t_last = self._blk.t[-1] if self._n else self._t_handed
                self._events.append((float(t_last), "error", "execlog", f"closed by exception: {type(exc).__name__}: {exc}"))
            self._handoff()
        except ExecLogDiskFull:
            pass  # the last chunk went into the reserve
        except BaseException as err:  # still stop the thread and keep what is on disk
            handoff_error = err
        finally:
            self._closed = True
            if self._thread is not None and self._queue is not None:
                self._queue.put(None)
                self._thread.join()
                self._thread = None
        self._full = None
        if handoff_error is not None:
            raise handoff_error
        self._raise_io_error()
        self._free_reserve()  # its space for the consolidated file
        log = _load_parts(self.parts, complete=True)
        self._store(self.path, log._entries(), fsync=self._fsync)
        shutil.rmtree(self.parts)

