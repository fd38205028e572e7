"""Writing an execution log incrementally, and recovering one (:mod:`spider_deploy.formats.execlog`).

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

:func:`recover_execlog` consolidates the parts directory a killed run left.
"""

from __future__ import annotations

import errno
import os
import pathlib
import queue
import shutil
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from spider_deploy.errors import FormatError
from spider_deploy.formats._npz import write_npz_atomic
from spider_deploy.formats.execlog_read import load_parts, log_path_of
from spider_deploy.formats.execlog_records import (
    CHUNK_FORMAT,
    EVENT_LEVELS,
    HEADER_FORMAT,
    ExecLogHeader,
    PathLike,
    parts_dir,
)

__all__ = ["ExecLogDiskFull", "ExecLogWriter", "recover_execlog"]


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
        self._store(self.parts / "header.npz", {"format": HEADER_FORMAT, **header._entries()},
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
            "format": CHUNK_FORMAT,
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
        log = load_parts(self.parts, complete=True)
        self._store(self.path, log._entries(), fsync=self._fsync)
        shutil.rmtree(self.parts)


def recover_execlog(path: PathLike) -> pathlib.Path:
    """Consolidate a parts directory left by a crash into ``<path>`` (``complete=False``);
    ``path`` is the log ``L`` or its ``L.parts`` directory. Returns ``L``."""
    p = log_path_of(path)
    parts = parts_dir(p)
    if p.is_file():
        if parts.is_dir():
            shutil.rmtree(parts)
        return p
    log = load_parts(parts, complete=False)
    write_npz_atomic(p, log._entries())
    shutil.rmtree(parts)
    return p
