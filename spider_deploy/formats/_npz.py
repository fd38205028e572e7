"""Shared machinery of every file format: safe reading, strict checks, atomic writing.

Rules the formats share:

* Files are ``.npz`` archives read with ``np.load(..., allow_pickle=False)``. An object
  array (pickled Python objects) is refused with :class:`FormatError`; nothing in it is
  ever unpickled, so nothing in it runs.
* Every entry is a numeric (or boolean) array or a 0-d/1-d unicode string array.
* Checks name the file, the field, the value and what was expected, e.g.
  ``dexmv.npz: field 'right_keypoints' has shape (122, 20, 3), expected (T, 21, 3)``.
* Unknown keys are ignored on read; writers write only the keys of their format.
* Writers validate first, then write to a temporary file in the target directory and
  rename it over the target (``os.replace``), so a reader never sees a half-written file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
import os
import pathlib
import re
import struct
import time
import zipfile
import zlib
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from spider_deploy.errors import FormatError

__all__ = [
    "Dims",
    "ModelIdentity",
    "NpzReader",
    "check_array",
    "check_names",
    "check_strictly_increasing",
    "check_unit_quat",
    "check_sha256",
    "hash_entries",
    "name_index",
    "readonly",
    "write_npz_atomic",
]

PathLike = str | os.PathLike

_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def _one_line(err: BaseException) -> str:
    """An exception's message on one line (a reader's error never spans lines)."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def _fmt_shape(shape: Iterable[Any]) -> str:
    s = tuple(shape)
    return "(" + ", ".join(str(d) for d in s) + ("," if len(s) == 1 else "") + ")"


class Dims:
    """Symbolic dimensions bound by the first field that uses them (``T``, ``n``, ...).

    ``check_array(..., shape=("T", 21, 3), dims=dims)`` binds ``T`` on first use and later
    fields must agree; the error then says where the binding came from.
    """

    def __init__(self, **fixed: int) -> None:
        self._v: dict[str, tuple[int, str]] = {k: (v, "given") for k, v in fixed.items()}

    def get(self, name: str) -> int | None:
        return self._v[name][0] if name in self._v else None

    def bind(self, name: str, value: int, field: str) -> None:
        self._v.setdefault(name, (value, field))

    def describe(self, name: str) -> str:
        v, src = self._v[name]
        return f"{name}={v}" + ("" if src == "given" else f" (from '{src}')")


def check_array(
    where: str,
    field: str,
    value: Any,
    shape: tuple[int | str, ...],
    dims: Dims | None = None,
    *,
    kind: str = "f",
    finite: bool = True,
    min_len: Mapping[str, int] | None = None,
    max_len: Mapping[str, int] | None = None,
) -> np.ndarray:
    """Validate one array field and return it as a fresh C-contiguous array.

    ``kind``: ``'f'`` any real number (returned as float64), ``'i'`` integers (returned as
    int64; floats are refused), ``'b'`` booleans (bools or 0/1 integers, returned as bool).
    ``shape`` entries are ints (fixed) or names bound through ``dims``. ``min_len`` gives
    lower bounds for symbolic dims (e.g. ``{"T": 2}``), ``max_len`` upper bounds (a format's
    limits, e.g. ``{"T": 100_000}``).
    """
    if value is None:
        raise FormatError(f"{where}: field '{field}' is missing")
    arr = np.asarray(value)
    if arr.dtype.kind == "O":
        raise FormatError(f"{where}: field '{field}' is an object array; only numeric and unicode arrays are allowed")
    if arr.dtype.kind in "USV" or arr.dtype.kind not in "biuf":
        raise FormatError(
            f"{where}: field '{field}' has dtype {arr.dtype}, expected a "
            + {"f": "real number", "i": "integer", "b": "boolean"}[kind]
            + " array"
        )
    if kind == "f" and arr.dtype.kind == "b":
        raise FormatError(f"{where}: field '{field}' has dtype bool, expected a real number array")
    if kind == "i" and arr.dtype.kind not in "iu":
        raise FormatError(f"{where}: field '{field}' has dtype {arr.dtype}, expected an integer dtype")
    if kind == "b" and arr.dtype.kind not in "biu":
        raise FormatError(f"{where}: field '{field}' has dtype {arr.dtype}, expected booleans")
    dims = dims if dims is not None else Dims()
    expected = _fmt_shape(shape)
    if arr.ndim != len(shape):
        raise FormatError(f"{where}: field '{field}' has shape {_fmt_shape(arr.shape)}, expected {expected}")
    for axis, (got, want) in enumerate(zip(arr.shape, shape, strict=True)):
        if isinstance(want, int):
            if got != want:
                raise FormatError(f"{where}: field '{field}' has shape {_fmt_shape(arr.shape)}, expected {expected}")
            continue
        bound = dims.get(want)
        if bound is not None and bound != got:
            raise FormatError(
                f"{where}: field '{field}' has shape {_fmt_shape(arr.shape)}, expected {expected} "
                f"with {dims.describe(want)}"
            )
        lo = (min_len or {}).get(want)
        if lo is not None and got < lo:
            raise FormatError(
                f"{where}: field '{field}' has shape {_fmt_shape(arr.shape)}: axis {axis} ({want}) "
                f"must be at least {lo}"
            )
        hi = (max_len or {}).get(want)
        if hi is not None and got > hi:
            raise FormatError(
                f"{where}: field '{field}' has shape {_fmt_shape(arr.shape)}: {want}={got} is above the limit of {hi}"
            )
        dims.bind(want, got, field)
    if kind == "b":
        if arr.dtype.kind != "b":
            bad = ~np.isin(arr, (0, 1))
            if bad.any():
                idx = tuple(int(i) for i in np.argwhere(bad)[0])
                raise FormatError(f"{where}: field '{field}' value {arr[idx]} at index {idx} is not 0/1")
        return np.array(arr, dtype=bool, order="C", copy=True)
    if kind == "i":
        return np.array(arr, dtype=np.int64, order="C", copy=True)
    out = np.array(arr, dtype=np.float64, order="C", copy=True)
    if finite and out.size and not np.isfinite(out).all():
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(out))[0])
        raise FormatError(f"{where}: field '{field}' has a non-finite value {out[idx]} at index {idx}")
    return out


def check_unit_quat(where: str, field: str, q: np.ndarray, *, tol: float = 1e-3) -> np.ndarray:
    """Check quaternions (..., 4) are unit within ``tol``; return them renormalised (idempotent)."""
    n = np.linalg.norm(q, axis=-1)
    bad = np.abs(n - 1.0) > tol
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise FormatError(
            f"{where}: field '{field}' quaternion at index {idx} has norm {n[idx]:.6g}, "
            f"expected a unit quaternion (|norm - 1| <= {tol:g})"
        )
    # renormalise only what is off by more than rounding, so that load(save(x)) == x bit for bit
    fix = np.abs(n - 1.0) > 1e-12
    return np.where(fix[..., None], q / n[..., None], q)


def check_strictly_increasing(where: str, field: str, t: np.ndarray) -> None:
    """Check a time vector (N,) is strictly increasing; name the first offending index."""
    d = np.diff(t)
    if (d <= 0).any():
        i = int(np.argmax(d <= 0)) + 1
        raise FormatError(
            f"{where}: field '{field}' is not strictly increasing: {t[i]:.9g} at index {i} "
            f"after {t[i - 1]:.9g}"
        )


def check_names(where: str, field: str, names: Any, *, count: int | None = None) -> tuple[str, ...]:
    """Check a sequence of non-empty, unique names and return it as a tuple of str."""
    if isinstance(names, str):
        raise FormatError(f"{where}: field '{field}' must be a sequence of names, got the string {names!r}")
    arr = np.asarray(names if not isinstance(names, tuple) else list(names))
    if arr.dtype.kind == "O":
        if not all(isinstance(n, str) for n in names):
            raise FormatError(f"{where}: field '{field}' must hold strings only")
        arr = np.asarray(list(names), dtype=str)
    if arr.size == 0:
        arr = arr.reshape(0).astype(str)
    if arr.dtype.kind != "U":
        raise FormatError(f"{where}: field '{field}' has dtype {arr.dtype}, expected unicode strings")
    if arr.ndim != 1:
        raise FormatError(f"{where}: field '{field}' has shape {_fmt_shape(arr.shape)}, expected (n,)")
    out = tuple(str(n) for n in arr)
    if count is not None and len(out) != count:
        raise FormatError(f"{where}: field '{field}' has {len(out)} names, expected {count}")
    for i, n in enumerate(out):
        if not n or n != n.strip():
            raise FormatError(f"{where}: field '{field}' name {i} ({n!r}) is empty or padded with spaces")
    seen: set[str] = set()
    dup = [n for n in out if n in seen or seen.add(n)]  # type: ignore[func-returns-value]
    if dup:
        raise FormatError(f"{where}: field '{field}' has duplicate names {sorted(set(dup))}")
    return out


def check_sha256(where: str, field: str, value: object) -> str:
    """Check a sha256 hex digest (64 lowercase hex digits)."""
    if not isinstance(value, str) or not _SHA256.match(value):
        raise FormatError(f"{where}: field '{field}' is {value!r}, expected 64 lowercase hex digits (sha256)")
    return value


def readonly(a: np.ndarray | None) -> np.ndarray | None:
    """Mark an array read-only (records are immutable); ``None`` passes through."""
    if a is not None:
        a.setflags(write=False)
    return a


def name_index(where: str, names: tuple[str, ...], query: str | Iterable[str], *, what: str = "joint") -> np.ndarray:
    """Indices (k,) of ``query`` names in ``names``; unknown names list the valid ones."""
    q = [query] if isinstance(query, str) else list(query)
    lut = {n: i for i, n in enumerate(names)}
    missing = [n for n in q if n not in lut]
    if missing:
        raise FormatError(f"{where}: unknown {what}(s) {missing}; valid: {list(names)}")
    return np.array([lut[n] for n in q], dtype=int)


@dataclasses.dataclass(frozen=True)
class ModelIdentity:
    """Which robot model a file was made for: a name and the sha256 of the model's bytes.

    ``name`` is e.g. the MJCF file name or a spec name (``"panda_allegro_right"``);
    ``sha256`` is 64 lowercase hex digits of the model file (or compiled XML) bytes.
    """

    name: str
    sha256: str

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise FormatError(f"ModelIdentity: name {self.name!r} must be a non-empty string")
        if not isinstance(self.sha256, str) or not _SHA256.match(self.sha256):
            raise FormatError(f"ModelIdentity: sha256 {self.sha256!r} must be 64 lowercase hex digits")

    @classmethod
    def of_bytes(cls, name: str, data: bytes) -> ModelIdentity:
        """Identity of a model given as bytes (e.g. the XML string, encoded)."""
        return cls(name, hashlib.sha256(data).hexdigest())

    @classmethod
    def of_file(cls, path: PathLike, name: str | None = None) -> ModelIdentity:
        """Identity of a model file; ``name`` defaults to the file name."""
        p = pathlib.Path(path)
        return cls.of_bytes(name or p.name, p.read_bytes())


# --- reading --------------------------------------------------------------------------


#: Most fields (archive members) one ``.npz`` may hold.
MAX_FIELDS = 4096
#: Largest array one field may declare [bytes] (1 GiB); the formats bound their dimensions
#: more tightly (frames, joints, vertices: see each format's ``LIMITS``).
MAX_FIELD_BYTES = 1024**3
#: Largest text field (a unicode array) [bytes]: 16 MiB.
MAX_TEXT_BYTES = 16 * 1024**2
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"
_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, struct.error,
                NotImplementedError, OverflowError, KeyError, UnicodeDecodeError)


@dataclasses.dataclass(frozen=True)
class Declared:
    """What an ``.npy`` member's header declares, read before any data is."""

    shape: tuple[int, ...]
    dtype: np.dtype
    nbytes: int


def _human_bytes(n: float) -> str:
    """``n`` bytes in binary units (the limits are powers of two: "1 GiB", not "1.1 GB")."""
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} TiB"  # pragma: no cover


class NpzReader:
    """Safe, checking reader of one ``.npz`` file (a context manager).

    Every getter raises :class:`FormatError` naming the file and the field. Keys that no
    getter asks for are never loaded (unknown keys are ignored).

    Before anything is loaded, the file must be a regular file (a FIFO or a device is
    refused at once, :func:`spider_deploy.files.open_input_file`) holding a zip archive,
    and every member's ``.npy`` header is read: an object or structured dtype, a shape
    that needs more bytes than the member holds (truncated or forged), more than
    :data:`MAX_FIELD_BYTES` (:data:`MAX_TEXT_BYTES` for text) or a dimension above the
    format's ``caps`` (``{"T": 100_000, ...}``, checked by :meth:`array` and :meth:`bound`)
    is refused before a byte of it is allocated.
    """

    def __init__(self, path: PathLike, *, caps: Mapping[str, int] | None = None) -> None:
        from spider_deploy.files import open_input_file

        self.path = pathlib.Path(path)
        self.where = self.path.name
        self.caps = dict(caps or {})
        self._fh = open_input_file(self.path, what="file")
        try:
            head = self._fh.read(6)
            self._fh.seek(0)
            if not head:
                raise FormatError(f"{self.where}: is empty (0 bytes), expected an .npz archive")
            if head.startswith(_NPY_MAGIC):
                raise FormatError(f"{self.where}: holds a single array (.npy), expected an .npz archive of named fields")
            if not head.startswith(_ZIP_MAGIC):
                raise FormatError(f"{self.where}: not a readable .npz archive (no zip signature)")
            try:
                self._zip = zipfile.ZipFile(self._fh)
            except _READ_ERRORS as err:
                raise FormatError(f"{self.where}: not a readable .npz archive ({_one_line(err)})") from err
            infos = self._zip.infolist()
            if len(infos) > MAX_FIELDS:
                raise FormatError(f"{self.where}: holds {len(infos)} fields, above the limit of {MAX_FIELDS}")
            self._members = {(i.filename[:-4] if i.filename.endswith(".npy") else i.filename): i for i in infos}
            self.keys = frozenset(self._members)
            self._declared: dict[str, Declared | str] = {}
        except BaseException:
            self._fh.close()
            raise

    def declared(self, key: str) -> Declared:
        """The shape, dtype and size field ``key``'s header declares (read, not loaded).

        Raises :class:`FormatError` when the header is damaged, the dtype is an object or
        structured one, or the declared size is above the limits or beyond the member.
        """
        if key not in self._members:
            raise FormatError(f"{self.where}: field '{key}' is missing")
        got = self._declared.get(key)
        if got is None:
            got = self._declared[key] = self._read_header(key)
        if isinstance(got, str):
            raise FormatError(got)
        return got

    def _read_header(self, key: str) -> Declared | str:
        info = self._members[key]
        w = f"{self.where}: field '{key}'"
        if not info.filename.endswith(".npy"):
            return f"{w} is not an .npy array member"
        try:
            with self._zip.open(info) as fp:
                version = np.lib.format.read_magic(fp)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fp)
                elif version == (2, 0):
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fp)
                else:
                    return f"{w} is an .npy of version {version}, expected 1.0 or 2.0"
                header_len = fp.tell()
        except _READ_ERRORS as err:
            return f"{w} has a damaged .npy header ({_one_line(err)})"
        if dtype.hasobject:
            return (f"{w} is an object array (pickled Python objects); refused: only numeric and "
                    "unicode arrays are allowed")
        if dtype.kind == "V" or dtype.fields is not None or dtype.subdtype is not None:
            return f"{w} has a structured dtype {dtype}; only numeric and unicode arrays are allowed"
        if any(d < 0 for d in shape):
            return f"{w} declares a negative dimension in shape {_fmt_shape(shape)}"
        count = math.prod(shape)
        nbytes = count * dtype.itemsize
        what = f"{w} declares shape {_fmt_shape(shape)} {dtype} ({_human_bytes(nbytes)})"
        limit = MAX_TEXT_BYTES if dtype.kind in "SU" else MAX_FIELD_BYTES
        if nbytes > limit:
            return f"{what}, above the limit of {_human_bytes(limit)} per field"
        if header_len + nbytes > info.file_size:
            return (f"{what} but holds {_human_bytes(max(info.file_size - header_len, 0))}: "
                    "the file is truncated or damaged")
        return Declared(tuple(int(d) for d in shape), dtype, int(nbytes))

    def bound(self, shapes: Mapping[str, tuple[int | str, ...]]) -> None:
        """Check the declared shapes of the fields in ``shapes`` (those present) before any
        is loaded: the number of axes, fixed sizes, and symbolic sizes against ``caps``.
        Symbolic sizes shared between fields are checked when the fields are loaded."""
        for key, shape in shapes.items():
            if key in self.keys:
                self._check_declared(key, shape)

    def _check_declared(self, key: str, shape: tuple[int | str, ...]) -> Declared:
        d = self.declared(key)
        w = f"{self.where}: field '{key}'"
        if len(d.shape) != len(shape) or any(isinstance(s, int) and s != g for s, g in zip(shape, d.shape, strict=False)):
            raise FormatError(f"{w} has shape {_fmt_shape(d.shape)}, expected {_fmt_shape(shape)}")
        for got, want in zip(d.shape, shape, strict=True):
            cap = self.caps.get(want) if isinstance(want, str) else None
            if cap is not None and got > cap:
                raise FormatError(f"{w} has shape {_fmt_shape(d.shape)}: {want}={got} is above the limit of {cap}")
        return d

    def __enter__(self) -> NpzReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._zip.close()
        self._fh.close()

    def has(self, key: str) -> bool:
        return key in self.keys

    def raw(self, key: str) -> np.ndarray:
        """The stored array of a required ``key``, its header checked first (:meth:`declared`);
        object arrays are refused without unpickling; any damage is a :class:`FormatError`."""
        self.declared(key)
        try:
            with self._zip.open(self._members[key]) as fp:
                return np.lib.format.read_array(fp, allow_pickle=False)
        except _READ_ERRORS as err:
            raise FormatError(f"{self.where}: field '{key}' cannot be read ({_one_line(err)})") from err

    def string(self, key: str) -> str:
        """A required 0-d unicode string field."""
        d = self.declared(key)
        if d.dtype.kind != "U" or d.shape != ():
            raise FormatError(
                f"{self.where}: field '{key}' has dtype {d.dtype} and shape {_fmt_shape(d.shape)}, "
                "expected a unicode string of shape ()"
            )
        a = self.raw(key)
        if a.dtype.kind != "U" or a.ndim != 0:
            raise FormatError(
                f"{self.where}: field '{key}' has dtype {a.dtype} and shape {_fmt_shape(a.shape)}, "
                "expected a unicode string of shape ()"
            )
        return str(a)

    def string_or(self, key: str, default: str) -> str:
        """An optional 0-d unicode string field (``default`` when absent)."""
        return self.string(key) if key in self.keys else default

    def names(self, key: str, *, count: int | None = None, dim: str | None = None) -> tuple[str, ...]:
        """A required 1-d unicode array of unique, non-empty names (``dim``: the symbolic size
        its length is capped by, see ``caps``)."""
        self._check_declared(key, (dim or "_names",))
        a = self.raw(key)
        if a.dtype.kind != "U" and not (a.size == 0 and a.ndim == 1):
            raise FormatError(f"{self.where}: field '{key}' has dtype {a.dtype}, expected unicode strings")
        return check_names(self.where, key, a, count=count)

    def text_list(self, key: str, dims: Dims, dim: str) -> tuple[str, ...]:
        """A 1-d unicode array (values may repeat or be empty), length bound to ``dim``."""
        self._check_declared(key, (dim,))
        a = self.raw(key)
        if a.ndim != 1 or (a.dtype.kind != "U" and a.size):
            raise FormatError(
                f"{self.where}: field '{key}' has dtype {a.dtype} and shape {_fmt_shape(a.shape)}, "
                f"expected unicode strings of shape ({dim},)"
            )
        bound = dims.get(dim)
        if bound is not None and bound != a.shape[0]:
            raise FormatError(
                f"{self.where}: field '{key}' has shape {_fmt_shape(a.shape)}, expected ({dim},) with {dims.describe(dim)}"
            )
        dims.bind(dim, a.shape[0], key)
        return tuple(str(s) for s in a)

    def scalar(self, key: str, *, positive: bool = False) -> float:
        """A required finite 0-d real number (``positive``: must be > 0)."""
        self._check_declared(key, ())
        x = float(check_array(self.where, key, self.raw(key), ()))
        if positive and not x > 0:
            raise FormatError(f"{self.where}: field '{key}' is {x:g}, expected a value > 0")
        return x

    def array(self, key: str, shape: tuple[int | str, ...], dims: Dims | None = None, *,
              kind: str = "f", min_len: Mapping[str, int] | None = None) -> np.ndarray:
        """A required, checked array field (see :func:`check_array`); its declared shape is
        checked against ``shape`` and the reader's ``caps`` before it is loaded."""
        self._check_declared(key, shape)
        return check_array(self.where, key, self.raw(key), shape, dims, kind=kind, min_len=min_len,
                           max_len=self.caps)

    def array_or_none(self, key: str, shape: tuple[int | str, ...], dims: Dims | None = None, *,
                      kind: str = "f", min_len: Mapping[str, int] | None = None) -> np.ndarray | None:
        """An optional, checked array field: ``None`` when absent."""
        if key not in self.keys:
            return None
        return self.array(key, shape, dims, kind=kind, min_len=min_len)

    def expect_format(self, expected: str) -> None:
        """Check the ``format`` field is exactly ``expected``."""
        got = self.string("format")
        if got != expected:
            raise FormatError(f"{self.where}: field 'format' is {got!r}, expected {expected!r}")


# --- writing --------------------------------------------------------------------------


def _to_entry(key: str, value: Any) -> np.ndarray:
    if isinstance(value, str):
        return np.array(value, dtype=str)
    if isinstance(value, (tuple, list)) and all(isinstance(v, str) for v in value):
        return np.array(list(value), dtype=str).reshape(len(value))
    arr = np.asarray(value)
    if arr.dtype.kind == "O":
        raise FormatError(f"writing field '{key}': object arrays are never written")
    if arr.dtype.kind == "U" and arr.ndim > 1:
        raise FormatError(f"writing field '{key}': string arrays must be 0-d or 1-d")
    if arr.dtype.kind not in "biufU":
        raise FormatError(f"writing field '{key}': dtype {arr.dtype} is not allowed")
    return arr


def _savez_yielding(f: Any, arrays: Mapping[str, np.ndarray]) -> None:
    """Uncompressed .npz like ``np.savez``, giving up the GIL between entries.

    A background writer that holds the GIL through a whole archive can stall a real-time
    thread for up to the interpreter's switch interval (5 ms); ``time.sleep(0)`` after each
    entry lets a waiting thread run at once.
    """
    with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for k, a in arrays.items():
            with zf.open(k + ".npy", mode="w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(a), allow_pickle=False)
            time.sleep(0)


def write_npz_atomic(path: PathLike, entries: Mapping[str, Any], *, compress: bool = True,
                     fsync: bool = True, cooperative: bool = False) -> pathlib.Path:
    """Write ``entries`` as an ``.npz`` to ``path`` atomically
    (:func:`spider_deploy.files.atomic_write`: a new temporary file in the target folder,
    never through a link, fsync, rename).

    Values: str (0-d unicode), sequences of str (1-d unicode), numeric/bool arrays.
    The temporary file is removed on failure.
    ``cooperative`` (uncompressed only): yield the GIL between entries, for writers on a
    background thread beside a real-time loop.
    """
    from spider_deploy.files import atomic_write

    path = pathlib.Path(path)
    arrays: dict[str, Any] = {k: _to_entry(k, v) for k, v in entries.items()}  # Any: see np.savez's **kwds
    with atomic_write(path, fsync=fsync) as f:
        if cooperative and not compress:
            _savez_yielding(f, arrays)
        else:
            (np.savez_compressed if compress else np.savez)(f, **arrays)
    return path


def hash_entries(entries: Mapping[str, Any]) -> str:
    """sha256 (hex) of named arrays/strings: independent of file compression and key order.

    ``None`` values are skipped. Floats are hashed as float64 bytes, so the hash of a record
    equals the hash of the same record loaded back from its file.
    """
    h = hashlib.sha256()
    for k in sorted(entries):
        v = entries[k]
        if v is None:
            continue
        a = _to_entry(k, v)
        if a.dtype.kind == "f":
            a = a.astype(np.float64)
        elif a.dtype.kind in "iu":
            a = a.astype(np.int64)
        buf = io.BytesIO()
        buf.write(k.encode())
        buf.write(b"\0")
        buf.write(a.dtype.str.encode())
        buf.write(repr(a.shape).encode())
        buf.write(np.ascontiguousarray(a).tobytes())
        h.update(buf.getvalue())
    return h.hexdigest()
