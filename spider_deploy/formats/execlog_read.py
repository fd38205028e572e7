"""Reading an execution log (:mod:`spider_deploy.formats.execlog`).

:func:`load_execlog`: a consolidated file, or — after a crash — the parts directory
(``complete=False``; :func:`load_parts`). :func:`~spider_deploy.formats.execlog_writer.recover_execlog`
turns a parts directory into the final file. Every member's header is bounded
(:data:`~spider_deploy.formats.execlog_records.LIMITS`) before an array is loaded.
"""

from __future__ import annotations

import pathlib
import re
from typing import Any

import numpy as np

from spider_deploy.errors import FormatError
from spider_deploy.formats._npz import Dims, NpzReader
from spider_deploy.formats.execlog_records import (
    CHUNK_FORMAT,
    EXECLOG_FORMAT,
    HEADER_FORMAT,
    LIMITS,
    MAX_CHUNKS,
    MAX_EVENTS,
    MAX_TICKS,
    ROW_FIELDS,
    ExecLog,
    ExecLogHeader,
    PathLike,
    parts_dir,
)

__all__ = ["CHUNK_RE", "SHAPES", "load_execlog", "load_parts", "log_path_of"]

CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")  # a chunk's name in a parts directory
#: every member's shape in symbolic sizes (``NpzReader.bound``)
SHAPES: dict[str, tuple[int | str, ...]] = {
    "t": ("N",), "arm_q_cmd": ("N", "na"), "arm_q_meas": ("N", "na"), "hand_q_cmd": ("N", "nh"),
    "hand_q_meas": ("N", "nh"), "object_pose_twin": ("N", 7), "compute_s": ("N",), "overrun": ("N",),
    "event_t": ("E",), "event_level": ("E",), "event_source": ("E",), "event_text": ("E",),
}


def _read_rows(r: NpzReader, header: ExecLogHeader, dims: Dims) -> dict[str, Any]:
    r.bound(SHAPES)
    out: dict[str, Any] = {}
    for k in ROW_FIELDS:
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


def load_parts(parts: pathlib.Path, *, complete: bool) -> ExecLog:
    """The log held by the parts directory ``parts``: its header and every chunk, in order.

    Raises:
        FormatError: no header, a chunk missing from the sequence, more than
            :data:`MAX_CHUNKS` chunks, or more ticks / events declared than the limits.
    """
    hp = parts / "header.npz"
    if not hp.is_file():
        raise FormatError(f"{parts}: no header.npz: not an execution-log parts directory")
    with NpzReader(hp, caps=LIMITS) as r:
        r.expect_format(HEADER_FORMAT)
        header = ExecLogHeader._read(r)
    chunks = []
    for f in parts.iterdir():
        if (m := CHUNK_RE.match(f.name)):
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
    cols: dict[str, list[Any]] = {k: [] for k in ROW_FIELDS + ("event_t", "event_level", "event_source", "event_text")}
    for _, f in chunks:
        with NpzReader(f, caps=LIMITS) as r:
            r.expect_format(CHUNK_FORMAT)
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
        return load_parts(parts, complete=False)
    raise FormatError(f"{p}: no such execution log (nor a parts directory {parts.name})")
