"""Files the commands read and write: paths checked before any work, every write atomic.

Two rules every command follows (``docs/reliability.md``):

* **Outputs are checked before the work starts** (:func:`check_outputs`): an output that
  exists is replaced only with ``force``; an output is never one of the inputs (the same
  path, a hard link to it, or a symbolic link to it — not even with ``force``); an output
  that is a directory, lies under a file, or sits in a folder where no file can be
  created is refused with one line naming the option. Two outputs never share a file.
* **Every write is atomic** (:func:`atomic_write` and the ``write_*_atomic`` helpers): the
  content goes to a new temporary file in the target folder, created exclusively
  (``O_CREAT | O_EXCL | O_NOFOLLOW``: never an existing file, never through a link), is
  flushed and ``fsync``-ed, then renamed over the target (``os.replace``) and the folder is
  ``fsync``-ed. A reader sees the old file or the new one, never half of one; a kill
  leaves at most a ``.NAME.*.tmp`` file beside the target; a symbolic link planted at the
  target or at any temporary name is replaced or refused, its target is never written.

Inputs are checked by :func:`check_input_file`: a regular file (a FIFO, a device or a
socket would block or stream forever) of at most :data:`MAX_INPUT_BYTES` unless the
caller gives its own bound.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import stat
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import IO, Any

from spider_deploy.errors import ConfigError, FormatError

__all__ = [
    "MAX_INPUT_BYTES",
    "MAX_JSON_BYTES",
    "atomic_write",
    "check_input_file",
    "check_outputs",
    "open_input_file",
    "read_json_file",
    "write_bytes_atomic",
    "write_json_atomic",
    "write_text_atomic",
]

PathLike = str | os.PathLike

#: Largest input file any loader reads [bytes] (4 GiB): far beyond a real demo, episode
#: or execution log; the formats bound their contents more tightly (``docs/reliability.md``).
MAX_INPUT_BYTES = 4 * 1024**3
#: Largest JSON input (placement, twin dynamics, calibration) [bytes]: 1 MiB.
MAX_JSON_BYTES = 1024**2


# --- inputs -----------------------------------------------------------------------------


def _kind_of_mode(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def open_input_file(path: PathLike, *, what: str = "input", max_bytes: int = MAX_INPUT_BYTES) -> IO[bytes]:
    """``path`` opened for reading (binary) once it is known to be a regular file of at most
    ``max_bytes`` [bytes]; else :class:`FormatError` naming ``what``, the path and what was
    found (missing, a directory, a FIFO, a device, too big).

    The file is opened non-blocking and checked with ``fstat`` on the open descriptor, so a
    FIFO (or a file swapped for one) is refused at once instead of blocking the reader.
    """
    p = pathlib.Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError as err:
        raise FormatError(f"{what} {p}: no such file") from err
    except NotADirectoryError as err:
        raise FormatError(f"{what} {p}: no such file (a part of the path is a file)") from err
    except IsADirectoryError as err:
        raise FormatError(f"{what} {p}: is a directory, expected a regular file") from err
    except OSError as err:
        raise FormatError(f"{what} {p}: cannot be opened ({err.strerror})") from err
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FormatError(f"{what} {p}: is {_kind_of_mode(st.st_mode)}, expected a regular file")
        if st.st_size > max_bytes:
            raise FormatError(f"{what} {p}: {st.st_size} bytes exceeds the limit of {max_bytes} bytes")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def check_input_file(path: PathLike, *, what: str = "input", max_bytes: int = MAX_INPUT_BYTES) -> pathlib.Path:
    """``path`` as a :class:`~pathlib.Path` once :func:`open_input_file` accepts it."""
    open_input_file(path, what=what, max_bytes=max_bytes).close()
    return pathlib.Path(path)


def read_json_file(path: PathLike, *, what: str, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """The JSON value in ``path`` (a regular file of at most ``max_bytes``); :class:`FormatError`
    for anything else (missing, a FIFO, too big, not UTF-8, not JSON, NaN/Infinity)."""
    p = pathlib.Path(path)
    with open_input_file(p, what=what, max_bytes=max_bytes) as f:
        try:
            data = f.read(max_bytes + 1)
        except OSError as err:
            raise FormatError(f"{what} {p}: cannot be read ({err.strerror})") from err
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise FormatError(f"{what} {p}: not UTF-8 text ({err.reason} at byte {err.start})") from err
    if not text.strip():
        raise FormatError(f"{what} {p}: is empty, expected a JSON object")

    def _no_constant(name: str) -> Any:
        raise ValueError(f"{name} is not allowed")

    try:
        return json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as err:
        raise FormatError(f"{what} {p}: invalid JSON ({str(err).splitlines()[0]})") from err


# --- outputs ----------------------------------------------------------------------------


def _identity(p: pathlib.Path) -> tuple[int, int] | None:
    """(device, inode) of what ``p`` names, links followed; None when it does not exist."""
    try:
        st = os.stat(p)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _probe_folder(option: str, p: pathlib.Path) -> None:
    """Refuse ``p`` (an output) unless a file can be created beside it."""
    parent = p.parent
    # the nearest part of the path that exists: it must be a directory
    anc = parent
    while not os.path.lexists(anc):
        if anc.parent == anc:
            break
        anc = anc.parent
    if os.path.lexists(anc) and not anc.is_dir():
        raise ConfigError(f"{option} {p}: {anc} is a file, not a folder")
    target = anc  # missing folders are created by the write: probe the nearest existing one
    try:
        fd, tmp = tempfile.mkstemp(prefix=".spider-deploy-probe.", dir=target)
    except OSError as err:
        raise ConfigError(f"{option} {p}: cannot create a file in {target} ({err.strerror})") from err
    os.close(fd)
    os.unlink(tmp)


def check_outputs(outputs: Sequence[tuple[str, PathLike | None]], *, inputs: Sequence[PathLike | None] = (),
                  force: bool = False, may_exist: Sequence[str] = (),
                  keep: Mapping[str, str] | None = None) -> list[pathlib.Path]:
    """Check every output path before any work starts; return them (``None`` entries skipped).

    Args:
        outputs: ``(option, path)`` pairs, e.g. ``("--log", "run.npz")``; ``option`` names
            the path in the error (the command-line option, or "the placement file").
        inputs: the files the command reads; no output may be one of them (same path, a
            hard link, a symbolic link to it), whatever ``force`` says.
        force: replace outputs that exist (else :class:`ConfigError` "exists; pass --force").
        may_exist: options whose existing file is replaced without ``force`` (caches).
        keep: options whose existing file (or directory) is never replaced, even with
            ``force``, each with the reason the error gives.

    Raises:
        ConfigError naming the option and the path: an output is a directory, lies under a
        file, sits in a folder where no file can be created, exists (without ``force``), is
        an input, is kept (``keep``), or two outputs are the same file.
    """
    ins = [(pathlib.Path(i), _identity(pathlib.Path(i))) for i in inputs if i is not None]
    seen: dict[str, str] = {}
    out: list[pathlib.Path] = []
    for option, path in outputs:
        if path is None:
            continue
        if str(path) == "":
            raise ConfigError(f"{option}: empty path")
        p = pathlib.Path(path)
        ident = _identity(p)
        for ip, iid in ins:
            if os.path.abspath(p) == os.path.abspath(ip) or (ident is not None and ident == iid):
                raise ConfigError(f"{option} {p}: is the input {ip} (the same file); an input is never overwritten")
        key = os.path.realpath(p) if ident is None else f"{ident[0]}:{ident[1]}"
        if key in seen:
            raise ConfigError(f"{option} {p}: is also {seen[key]}; two outputs cannot share a file")
        seen[key] = option
        if os.path.lexists(p):
            if keep and option in keep:
                raise ConfigError(f"{option} {p}: exists and is never replaced ({keep[option]})")
            if p.is_dir():
                raise ConfigError(f"{option} {p}: is a directory, expected a file name")
            if not force and option not in may_exist:
                raise ConfigError(f"{option} {p}: exists; pass --force to replace it")
        _probe_folder(option, p)
        out.append(p)
    return out


# --- atomic writes ----------------------------------------------------------------------


def _fsync_dir(folder: pathlib.Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems do not sync directories
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(path: PathLike, *, fsync: bool = True, mode: int = 0o666) -> Iterator[IO[bytes]]:
    """Write ``path`` atomically: yields a binary file object; on a clean exit the data is
    flushed, ``fsync``-ed and renamed over ``path``; on an exception the temporary file is
    removed and ``path`` is untouched.

    The temporary file ``.NAME.XXXXXXXX.tmp`` is created in ``path``'s folder (created if
    missing) with ``O_CREAT | O_EXCL | O_NOFOLLOW`` (:func:`tempfile.mkstemp`), so it is a
    new file and never a link; its permissions are ``mode`` less the umask (as ``open``
    gives). ``os.replace`` replaces a symbolic link at ``path`` itself, never its target.
    """
    p = pathlib.Path(path)
    folder = p.parent if str(p.parent) else pathlib.Path(".")
    folder.mkdir(parents=True, exist_ok=True)  # an OSError (a part is a file, no space) propagates
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=folder)
    try:
        os.fchmod(fd, mode & ~_umask())
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    if fsync:
        _fsync_dir(folder)


def write_bytes_atomic(path: PathLike, data: bytes, *, fsync: bool = True) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`). Returns the path."""
    with atomic_write(path, fsync=fsync) as f:
        f.write(data)
    return pathlib.Path(path)


def write_text_atomic(path: PathLike, text: str, *, fsync: bool = True) -> pathlib.Path:
    """Write ``text`` (UTF-8) to ``path`` atomically. Returns the path."""
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def write_json_atomic(path: PathLike, data: Any, *, indent: int | None = 2, sort_keys: bool = False,
                      default: Callable[[Any], Any] | None = None, fsync: bool = True) -> pathlib.Path:
    """Write ``data`` as JSON (plus a newline) to ``path`` atomically. The text is made in
    full before the file is opened, so an unserializable value leaves ``path`` untouched."""
    text = json.dumps(data, indent=indent, sort_keys=sort_keys, default=default) + "\n"
    return write_text_atomic(path, text, fsync=fsync)
