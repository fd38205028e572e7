"""Which format a file is, from its content: the one sniffer every command uses.

:func:`file_kind` reads only the archive's member names and its ``format`` entry, so every
command that takes "a demo, an episode or a log" accepts the same files and names the
same kinds: ``view`` opens what ``retarget`` and ``dry-run`` take, and the other way round.
"""

from __future__ import annotations

import pathlib
from typing import Literal

from spider_deploy.errors import FormatError
from spider_deploy.formats._npz import NpzReader, PathLike
from spider_deploy.formats.tags import EPISODE_FORMAT, EXECLOG_FORMAT, HOI_FORMAT, KINREF_FORMAT

__all__ = ["KINDS", "FileKind", "file_kind", "is_demo"]

FileKind = Literal["demo-hoi", "demo-spider", "episode", "kinref", "execution", "rrd"]

#: Every kind :func:`file_kind` returns, with what it is.
KINDS: dict[str, str] = {
    "demo-hoi": "a demo in HOI-npz v1",
    "demo-spider": "a demo in SPIDER's keypoint layout (needs its frame rate)",
    "episode": "an episode",
    "kinref": "a kinematic reference",
    "execution": "an execution log (.npz, or the .parts folder a killed run left)",
    "rrd": "a Rerun recording",
}


def file_kind(path: PathLike) -> FileKind:
    """The kind of the file (or ``.parts`` folder) at ``path``; :class:`FormatError` when
    it is none of :data:`KINDS`, naming what was found."""
    p = pathlib.Path(path)
    if p.is_dir():
        if p.name.endswith(".parts"):
            return "execution"
        raise FormatError(f"{p}: a directory that is not an execution log's .parts directory")
    if not p.exists():
        raise FormatError(f"{p}: no such file")
    if p.suffix == ".rrd":
        return "rrd"
    with NpzReader(p) as r:
        fmt = r.string("format") if r.has("format") else ""
        keys = r.keys
    by_format = {HOI_FORMAT: "demo-hoi", EPISODE_FORMAT: "episode", EXECLOG_FORMAT: "execution",
                 KINREF_FORMAT: "kinref"}
    if fmt in by_format:
        return by_format[fmt]  # type: ignore[return-value]
    if not fmt and "qpos_wrist_right" in keys:
        return "demo-spider"
    known = ", ".join(repr(f) for f in by_format)
    if fmt:
        raise FormatError(f"{p}: field 'format' is {fmt!r}; expected one of {known}")
    raise FormatError(f"{p}: no 'format' field and not SPIDER keypoints (keys {sorted(keys)[:8]}); "
                      f"expected one of {known}")


def is_demo(kind: str) -> bool:
    """True for the demo kinds."""
    return kind.startswith("demo-")
