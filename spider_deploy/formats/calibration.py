"""Calibration file: where the table is, how the hand sits on the flange, the hand's encoder zeros (JSON).

One file per robot set-up, each part optional and dated on its own::

    {"format": "spider-deploy/calibration/1", "robot_name": "franka_allegro",
     "created_utc": "2026-12-18T09:30:00Z", "comment": "",
     "T_base_table": [[r00, r01, r02, x], [..], [..], [0, 0, 0, 1]],   # table registration
     "residuals_m": [..],                                              # one per mark
     "table": {"points": [{"name": "A", "table_xyz": [..], "base_xyz": [..]}, ..],
               "tool": "index_tip", "rms_m": .., "max_residual_m": .., "plane_normal": [..],
               "plane_rms_m": .., "tilt_deg": .., "yaw_deg": .., "std_translation_m": [..],
               "std_rotation_deg": [..], "created_utc": ".."},
     "hand_mount": {"pos": [x, y, z], "quat": [w, x, y, z], "source": "default" | "touch",
                    "residuals_m": [..], "points": [..], "created_utc": ".."},
     "joint_offsets": {"joint_names": [16 names, CAN order], "offsets_rad": [16],
                       "repeatability_rad": [16], "reference": "flat", "n_trials": 3,
                       "residuals_rad": [16], "created_utc": ".."}}

Lengths in metres, angles in radians unless the key says ``_deg``. ``T_base_table`` is the
table frame in the robot base frame, row-major (``b = R p + t``); ``residuals_m`` the fit's
residual of each mark, in ``table.points`` order. Offsets are what the encoders read at the
true zero: the driver reports ``q = encoder − offset``.

Validation is strict: unknown keys are refused (naming them), every number must be finite,
shapes must match (4×4, 3-vectors, one residual per mark, 16 joint values), rotations must
be orthonormal and quaternions unit, dates ISO-8601 UTC (``YYYY-MM-DDTHH:MM:SSZ``), the
robot a known one and the joint names its hand's. Errors (:class:`FormatError`) name the
file, the field, the value and what was expected. Writing is atomic.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import pathlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from spider_deploy.errors import ConfigError, FormatError

__all__ = [
    "CALIBRATION_FORMAT",
    "Calibration",
    "HandMountCalibration",
    "JointOffsetCalibration",
    "MountPoint",
    "TableCalibration",
    "TablePoint",
    "calibration_age_s",
    "describe_calibration",
    "describe_twin_dynamics",
    "load_calibration",
    "save_calibration",
    "utc_now",
]

CALIBRATION_FORMAT = "spider-deploy/calibration/1"
_DATE_FMT = "%Y-%m-%dT%H:%M:%SZ"
_ORTHO_TOL = 1e-6


def utc_now() -> str:
    """The current UTC time as ``YYYY-MM-DDTHH:MM:SSZ``."""
    return _dt.datetime.now(_dt.UTC).strftime(_DATE_FMT)


def _parse_date(where: str, s: Any) -> _dt.datetime:
    if not isinstance(s, str):
        raise FormatError(f"{where}: expected a date 'YYYY-MM-DDTHH:MM:SSZ' (UTC), got {s!r}")
    try:
        return _dt.datetime.strptime(s, _DATE_FMT).replace(tzinfo=_dt.UTC)
    except ValueError as err:
        raise FormatError(f"{where}: {s!r} is not a date 'YYYY-MM-DDTHH:MM:SSZ' (UTC)") from err


def calibration_age_s(created_utc: str, now: _dt.datetime | None = None) -> float:
    """Seconds since ``created_utc`` (at ``now``, default the current time)."""
    now = now or _dt.datetime.now(_dt.UTC)
    return (now - _parse_date("created_utc", created_utc)).total_seconds()


# --- strict scalar / vector checks --------------------------------------------------------


def _num(where: str, v: Any, *, lo: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FormatError(f"{where}: expected a finite number, got {v!r}")
    if lo is not None and v < lo:
        raise FormatError(f"{where}: {v!r} is below {lo}")
    return float(v)


def _vec(where: str, v: Any, n: int | None, *, lo: float | None = None) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
        want = f"{n} numbers" if n is not None else "a list of numbers"
        raise FormatError(f"{where}: expected {want}, got {v!r}")
    return tuple(_num(f"{where}[{i}]", x, lo=lo) for i, x in enumerate(v))


def _str(where: str, v: Any) -> str:
    if not isinstance(v, str) or not v.strip():
        raise FormatError(f"{where}: expected a non-empty string, got {v!r}")
    return v


def _keys(where: str, d: Any, required: Sequence[str], optional: Sequence[str] = ()) -> Mapping[str, Any]:
    if not isinstance(d, Mapping):
        raise FormatError(f"{where}: expected a JSON object, got {type(d).__name__}")
    allowed = set(required) | set(optional)
    extra = sorted(set(d) - allowed)
    if extra:
        raise FormatError(f"{where}: unknown key(s) {extra}; valid keys: {sorted(allowed)}")
    missing = [k for k in required if k not in d]
    if missing:
        raise FormatError(f"{where}: missing key(s) {missing}")
    return d


def _rotation(where: str, R: np.ndarray) -> None:
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > _ORTHO_TOL or np.linalg.det(R) < 0:
        raise FormatError(f"{where}: the rotation part is not a proper rotation (|RᵀR − I| = {err:.2e}, "
                          f"det {np.linalg.det(R):.6f}; limit {_ORTHO_TOL:g}, det +1)")


def _mat44(where: str, v: Any) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, (list, tuple)) or len(v) != 4:
        raise FormatError(f"{where}: expected a 4×4 matrix as 4 rows of 4 numbers (row-major), got {v!r}")
    rows = tuple(_vec(f"{where}[{i}]", r, 4) for i, r in enumerate(v))
    T = np.array(rows)
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
        raise FormatError(f"{where}: last row is {list(rows[3])}, expected [0, 0, 0, 1]")
    _rotation(where, T[:3, :3])
    return rows


# --- sections ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TablePoint:
    """A registration mark: table frame and base frame coordinates [m]."""

    name: str
    table_xyz: tuple[float, float, float]
    base_xyz: tuple[float, float, float]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "table_xyz": list(self.table_xyz), "base_xyz": list(self.base_xyz)}

    @classmethod
    def from_dict(cls, where: str, d: Any) -> TablePoint:
        d = _keys(where, d, ("name", "table_xyz", "base_xyz"))
        return cls(_str(f"{where}.name", d["name"]), _vec(f"{where}.table_xyz", d["table_xyz"], 3),  # type: ignore[arg-type]
                   _vec(f"{where}.base_xyz", d["base_xyz"], 3))  # type: ignore[arg-type]


_TABLE_KEYS = ("points", "tool", "rms_m", "max_residual_m", "plane_normal", "plane_rms_m", "tilt_deg",
               "yaw_deg", "std_translation_m", "std_rotation_deg", "created_utc")


@dataclass(frozen=True)
class TableCalibration:
    """The table frame in the robot base frame, from N marks (see the module docstring)."""

    T_base_table: tuple[tuple[float, ...], ...]
    residuals_m: tuple[float, ...]
    points: tuple[TablePoint, ...]
    tool: str
    plane_normal: tuple[float, float, float]
    plane_rms_m: float
    tilt_deg: float
    yaw_deg: float
    std_translation_m: tuple[float, float, float]
    std_rotation_deg: tuple[float, float, float]
    created_utc: str

    def __post_init__(self) -> None:
        w = "T_base_table"
        _mat44(w, [list(r) for r in self.T_base_table])
        if len(self.residuals_m) != len(self.points):
            raise FormatError(f"residuals_m: {len(self.residuals_m)} values for {len(self.points)} marks in "
                              "table.points (one residual per mark)")
        if len(self.points) < 3:
            raise FormatError(f"table.points: {len(self.points)} marks, a frame needs at least 3")
        names = [p.name for p in self.points]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise FormatError(f"table.points: mark name(s) {dup} appear more than once")
        n = np.asarray(self.plane_normal)
        if abs(np.linalg.norm(n) - 1.0) > 1e-6:
            raise FormatError(f"table.plane_normal {list(self.plane_normal)} is not a unit vector")
        _parse_date("table.created_utc", self.created_utc)

    @property
    def matrix(self) -> np.ndarray:
        """``T_base_table`` as a (4, 4) array."""
        return np.array(self.T_base_table, dtype=float)

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.residuals_m))))

    @property
    def max_residual_m(self) -> float:
        return float(max(self.residuals_m))

    def table_to_base(self, p: np.ndarray) -> np.ndarray:
        """Points (..., 3) [m] in the table frame → robot base frame."""
        T = self.matrix
        return np.asarray(p, float) @ T[:3, :3].T + T[:3, 3]

    def base_to_table(self, b: np.ndarray) -> np.ndarray:
        """Points (..., 3) [m] in the robot base frame → table frame."""
        T = self.matrix
        return (np.asarray(b, float) - T[:3, 3]) @ T[:3, :3]

    def section(self) -> dict[str, Any]:
        return {"points": [p.to_dict() for p in self.points], "tool": self.tool, "rms_m": self.rms_m,
                "max_residual_m": self.max_residual_m, "plane_normal": list(self.plane_normal),
                "plane_rms_m": self.plane_rms_m, "tilt_deg": self.tilt_deg, "yaw_deg": self.yaw_deg,
                "std_translation_m": list(self.std_translation_m), "std_rotation_deg": list(self.std_rotation_deg),
                "created_utc": self.created_utc}

    @classmethod
    def from_json(cls, T: Any, residuals: Any, section: Any) -> TableCalibration:
        s = _keys("table", section, _TABLE_KEYS)
        pts = s["points"]
        if not isinstance(pts, list):
            raise FormatError(f"table.points: expected a list of marks, got {type(pts).__name__}")
        cal = cls(
            T_base_table=_mat44("T_base_table", T),
            residuals_m=_vec("residuals_m", residuals, None, lo=0.0),
            points=tuple(TablePoint.from_dict(f"table.points[{i}]", p) for i, p in enumerate(pts)),
            tool=_str("table.tool", s["tool"]),
            plane_normal=_vec("table.plane_normal", s["plane_normal"], 3),  # type: ignore[arg-type]
            plane_rms_m=_num("table.plane_rms_m", s["plane_rms_m"], lo=0.0),
            tilt_deg=_num("table.tilt_deg", s["tilt_deg"]),
            yaw_deg=_num("table.yaw_deg", s["yaw_deg"]),
            std_translation_m=_vec("table.std_translation_m", s["std_translation_m"], 3, lo=0.0),  # type: ignore[arg-type]
            std_rotation_deg=_vec("table.std_rotation_deg", s["std_rotation_deg"], 3, lo=0.0),  # type: ignore[arg-type]
            created_utc=s["created_utc"],
        )
        for k in ("rms_m", "max_residual_m"):  # derived values must agree with the residuals
            v = _num(f"table.{k}", s[k], lo=0.0)
            if abs(v - getattr(cal, k)) > 1e-9:
                raise FormatError(f"table.{k} {v} disagrees with residuals_m ({getattr(cal, k)})")
        return cal


@dataclass(frozen=True)
class MountPoint:
    """A touch point of the hand-mount check: a fingertip ``site`` at arm joints ``arm_q``
    [rad] and hand joints ``hand_q`` [rad] touched a point known at ``base_xyz`` [m]."""

    site: str
    arm_q: tuple[float, ...]
    hand_q: tuple[float, ...]
    base_xyz: tuple[float, float, float]

    def to_dict(self) -> dict[str, Any]:
        return {"site": self.site, "arm_q": list(self.arm_q), "hand_q": list(self.hand_q),
                "base_xyz": list(self.base_xyz)}

    @classmethod
    def from_dict(cls, where: str, d: Any) -> MountPoint:
        d = _keys(where, d, ("site", "arm_q", "hand_q", "base_xyz"))
        return cls(_str(f"{where}.site", d["site"]), _vec(f"{where}.arm_q", d["arm_q"], 7),
                   _vec(f"{where}.hand_q", d["hand_q"], 16), _vec(f"{where}.base_xyz", d["base_xyz"], 3))  # type: ignore[arg-type]


@dataclass(frozen=True)
class HandMountCalibration:
    """Pose of the hand base frame in the flange frame: ``pos`` [m], ``quat`` (w, x, y, z).

    ``source``: ``"default"`` (the robot spec's mount adapter, no measurement: no
    residuals) or ``"touch"`` (checked or fitted from touch points, one residual [m] each).
    """

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    source: str
    residuals_m: tuple[float, ...] = ()
    points: tuple[MountPoint, ...] = ()
    created_utc: str = ""

    def __post_init__(self) -> None:
        if self.source not in ("default", "touch"):
            raise FormatError(f"hand_mount.source {self.source!r}: expected 'default' or 'touch'")
        n = math.sqrt(sum(c * c for c in self.quat))
        if abs(n - 1.0) > 1e-6:
            raise FormatError(f"hand_mount.quat {list(self.quat)} is not a unit quaternion (norm {n:.6f})")
        if len(self.residuals_m) != len(self.points):
            raise FormatError(f"hand_mount.residuals_m: {len(self.residuals_m)} values for {len(self.points)} points")
        if self.source == "touch" and not self.points:
            raise FormatError("hand_mount: source 'touch' needs its touch points")
        _parse_date("hand_mount.created_utc", self.created_utc)

    @property
    def transform(self) -> Any:
        """The mount as :class:`~spider_deploy.robots.spec.MountTransform` (what model builds take)."""
        from spider_deploy.robots.spec import MountTransform

        try:
            return MountTransform(pos=self.pos, quat=self.quat)
        except ConfigError as err:
            raise FormatError(f"hand_mount: {err}") from err

    def section(self) -> dict[str, Any]:
        return {"pos": list(self.pos), "quat": list(self.quat), "source": self.source,
                "residuals_m": list(self.residuals_m), "points": [p.to_dict() for p in self.points],
                "created_utc": self.created_utc}

    @classmethod
    def from_json(cls, d: Any) -> HandMountCalibration:
        d = _keys("hand_mount", d, ("pos", "quat", "source", "residuals_m", "points", "created_utc"))
        pts = d["points"]
        if not isinstance(pts, list):
            raise FormatError("hand_mount.points: expected a list")
        return cls(_vec("hand_mount.pos", d["pos"], 3), _vec("hand_mount.quat", d["quat"], 4),  # type: ignore[arg-type]
                   d["source"], _vec("hand_mount.residuals_m", d["residuals_m"], None, lo=0.0),
                   tuple(MountPoint.from_dict(f"hand_mount.points[{i}]", p) for i, p in enumerate(pts)),
                   d["created_utc"])


@dataclass(frozen=True)
class JointOffsetCalibration:
    """Encoder zero offsets of the hand joints [rad] (16,) in CAN order: the driver reports
    ``q = encoder − offset``. ``repeatability_rad``: per joint, the spread (standard
    deviation) of the offset over ``n_trials`` visits of the ``reference`` pose;
    ``residuals_rad``: the largest deviation of one trial from the mean."""

    joint_names: tuple[str, ...]
    offsets_rad: tuple[float, ...]
    repeatability_rad: tuple[float, ...]
    residuals_rad: tuple[float, ...]
    reference: str
    n_trials: int
    created_utc: str

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        for k in ("offsets_rad", "repeatability_rad", "residuals_rad"):
            if len(getattr(self, k)) != n:
                raise FormatError(f"joint_offsets.{k}: {len(getattr(self, k))} values for {n} joints")
        dup = sorted({j for j in self.joint_names if self.joint_names.count(j) > 1})
        if dup:
            raise FormatError(f"joint_offsets.joint_names: {dup} appear more than once")
        if self.n_trials < 1:
            raise FormatError(f"joint_offsets.n_trials {self.n_trials} must be >= 1")
        _parse_date("joint_offsets.created_utc", self.created_utc)

    def section(self) -> dict[str, Any]:
        return {"joint_names": list(self.joint_names), "offsets_rad": list(self.offsets_rad),
                "repeatability_rad": list(self.repeatability_rad), "residuals_rad": list(self.residuals_rad),
                "reference": self.reference, "n_trials": self.n_trials, "created_utc": self.created_utc}

    @classmethod
    def from_json(cls, d: Any) -> JointOffsetCalibration:
        w = "joint_offsets"
        d = _keys(w, d, ("joint_names", "offsets_rad", "repeatability_rad", "residuals_rad", "reference",
                         "n_trials", "created_utc"))
        names = d["joint_names"]
        if not isinstance(names, list) or not all(isinstance(x, str) and x for x in names):
            raise FormatError(f"{w}.joint_names: expected a list of joint names, got {names!r}")
        n = len(names)
        nt = d["n_trials"]
        if isinstance(nt, bool) or not isinstance(nt, int):
            raise FormatError(f"{w}.n_trials: expected an integer, got {nt!r}")
        return cls(tuple(names), _vec(f"{w}.offsets_rad", d["offsets_rad"], n),
                   _vec(f"{w}.repeatability_rad", d["repeatability_rad"], n, lo=0.0),
                   _vec(f"{w}.residuals_rad", d["residuals_rad"], n, lo=0.0),
                   _str(f"{w}.reference", d["reference"]), nt, d["created_utc"])

    def offsets_for(self, joint_names: Sequence[str]) -> np.ndarray:
        """Offsets (len(joint_names),) [rad] in the order of ``joint_names`` (the driver's);
        a joint this file lacks raises FormatError naming it."""
        lut = dict(zip(self.joint_names, self.offsets_rad, strict=True))
        missing = [j for j in joint_names if j not in lut]
        if missing:
            raise FormatError(f"joint_offsets: no offset for joint(s) {missing}; the file has {list(self.joint_names)}")
        return np.array([lut[j] for j in joint_names])


# --- the file ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Calibration:
    """A calibration file (see the module docstring); every section is optional."""

    robot_name: str
    created_utc: str = field(default_factory=utc_now)
    comment: str = ""
    table: TableCalibration | None = None
    hand_mount: HandMountCalibration | None = None
    joint_offsets: JointOffsetCalibration | None = None

    def __post_init__(self) -> None:
        from spider_deploy.robots import get_robot_spec

        try:
            robot = get_robot_spec(self.robot_name)
        except ConfigError as err:
            raise FormatError(f"robot_name: {err}") from err
        _parse_date("created_utc", self.created_utc)
        if self.joint_offsets is not None and tuple(self.joint_offsets.joint_names) != tuple(robot.hand.joint_names):
            raise FormatError(f"joint_offsets.joint_names {list(self.joint_offsets.joint_names)} are not "
                              f"{self.robot_name}'s hand joints in CAN order {list(robot.hand.joint_names)}")
        if self.hand_mount is not None and robot.arm is None:
            raise FormatError(f"hand_mount: robot {self.robot_name} has no arm (no flange to mount on)")
        if self.hand_mount is not None:
            sites = set(robot.fingertip_sites) | {robot.palm_site}
            bad = sorted({p.site for p in self.hand_mount.points} - sites)
            if bad:
                raise FormatError(f"hand_mount.points: unknown site(s) {bad}; valid: {sorted(sites)}")

    def with_section(self, **sections: Any) -> Calibration:
        """A copy with the given sections replaced (``table=``, ``hand_mount=``,
        ``joint_offsets=``) and a new ``created_utc``."""
        return replace(self, created_utc=utc_now(), **sections)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"format": CALIBRATION_FORMAT, "robot_name": self.robot_name,
                               "created_utc": self.created_utc, "comment": self.comment}
        if self.table is not None:
            out["T_base_table"] = [list(r) for r in self.table.T_base_table]
            out["residuals_m"] = list(self.table.residuals_m)
            out["table"] = self.table.section()
        if self.hand_mount is not None:
            out["hand_mount"] = self.hand_mount.section()
        if self.joint_offsets is not None:
            out["joint_offsets"] = self.joint_offsets.section()
        return out

    @classmethod
    def from_json(cls, d: Any) -> Calibration:
        d = _keys("calibration", d, ("format", "robot_name", "created_utc"),
                  ("comment", "T_base_table", "residuals_m", "table", "hand_mount", "joint_offsets"))
        if d["format"] != CALIBRATION_FORMAT:
            raise FormatError(f"format {d['format']!r}, expected {CALIBRATION_FORMAT!r}")
        table_keys = [k for k in ("T_base_table", "residuals_m", "table") if k in d]
        if table_keys and len(table_keys) != 3:
            missing = sorted({"T_base_table", "residuals_m", "table"} - set(table_keys))
            raise FormatError(f"table registration incomplete: has {table_keys}, lacks {missing}")
        comment = d.get("comment", "")
        if not isinstance(comment, str):
            raise FormatError(f"comment: expected a string, got {comment!r}")
        return cls(
            robot_name=_str("robot_name", d["robot_name"]),
            created_utc=d["created_utc"],
            comment=comment,
            table=TableCalibration.from_json(d["T_base_table"], d["residuals_m"], d["table"]) if table_keys else None,
            hand_mount=HandMountCalibration.from_json(d["hand_mount"]) if "hand_mount" in d else None,
            joint_offsets=JointOffsetCalibration.from_json(d["joint_offsets"]) if "joint_offsets" in d else None,
        )


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read and validate a calibration file. Raises FormatError naming the file and field."""
    from spider_deploy.files import read_json_file

    p = pathlib.Path(path)
    data = read_json_file(p, what="calibration file")
    try:
        return Calibration.from_json(data)
    except FormatError as err:
        raise FormatError(f"calibration file {p}: {err}") from err


def save_calibration(cal: Calibration, path: str | os.PathLike) -> pathlib.Path:
    """Write ``cal`` (validated on construction) atomically (never through a link); returns the path."""
    from spider_deploy.files import write_json_atomic

    data = cal.to_json()
    Calibration.from_json(json.loads(json.dumps(data)))  # what is written must read back
    return write_json_atomic(path, data)


def _age(created: str, now: _dt.datetime | None) -> str:
    s = calibration_age_s(created, now)
    if s < 0:
        return "in the future: check the clock"
    for unit, n in (("d", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if s >= n:
            return f"{s / n:.1f} {unit} ago"
    return f"{s:.0f} s ago"


def describe_calibration(cal: Calibration, now: _dt.datetime | None = None) -> list[str]:
    """One line per section with its residuals and age (for pre-flight reports)."""
    out = [f"calibration for {cal.robot_name}, written {cal.created_utc} ({_age(cal.created_utc, now)})"]
    t = cal.table
    if t is not None:
        o = t.matrix[:3, 3]
        out.append(f"  table frame: {len(t.points)} marks, rms {t.rms_m * 1e3:.2f} mm, max {t.max_residual_m * 1e3:.2f} mm; "
                   f"origin ({o[0]:.4f}, {o[1]:.4f}, {o[2]:.4f}) m, yaw {t.yaw_deg:.2f}°, tilt {t.tilt_deg:.2f}°; "
                   f"measured {t.created_utc} ({_age(t.created_utc, now)})")
    else:
        out.append("  table frame: not calibrated")
    m = cal.hand_mount
    if m is not None:
        res = f"max residual {max(m.residuals_m) * 1e3:.2f} mm over {len(m.residuals_m)} touches" if m.residuals_m \
            else "no touch check"
        out.append(f"  hand mount: {m.source}, pos ({m.pos[0]:.4f}, {m.pos[1]:.4f}, {m.pos[2]:.4f}) m, {res}; "
                   f"{m.created_utc} ({_age(m.created_utc, now)})")
    else:
        out.append("  hand mount: the robot model's default")
    j = cal.joint_offsets
    if j is not None:
        k = int(np.argmax(np.abs(j.offsets_rad)))
        out.append(f"  hand joint offsets: largest {j.joint_names[k]} {j.offsets_rad[k]:+.4f} rad, repeatability "
                   f"<= {max(j.repeatability_rad):.4f} rad ({j.n_trials} trials at '{j.reference}'); "
                   f"{j.created_utc} ({_age(j.created_utc, now)})")
    else:
        out.append("  hand joint offsets: none (encoders taken as zeroed)")
    return out


def describe_twin_dynamics(record: Any, now: _dt.datetime | None = None) -> list[str]:
    """Lines for a twin-dynamics file's record (:class:`~spider_deploy.formats.twin_dynamics.TwinDynamicsRecord`):
    robot, date and age, and per fitted parameter its value, interval and whether the logs
    identified it; the prediction errors before / after on held-out logs."""
    if record.created_utc:
        when = f"{record.created_utc} ({_age(record.created_utc, now)})"
    else:
        when = "undated"
    out = [f"twin dynamics for {record.robot_name or 'an unnamed robot'}, {when}"]
    params = record.fit.get("parameters", {}) if isinstance(record.fit, dict) else {}
    for k, v in params.items():
        if not isinstance(v, dict):
            continue
        ci = v.get("ci95", [float("nan"), float("nan")])
        mark = "" if v.get("identifiable", True) else "  (not identifiable: " + str(v.get("why_not", "")) + ")"
        out.append(f"  {k:<22} {v.get('value', float('nan')):.5g}  95 % [{ci[0]:.5g}, {ci[1]:.5g}]{mark}")
    for h in record.fit.get("held_out", []) if isinstance(record.fit, dict) else []:
        b, a = h.get("before", {}), h.get("after", {})
        out.append(f"  held-out {h.get('log', '?')}: hand RMS {b.get('hand_rms_rad', float('nan')):.3e} -> "
                   f"{a.get('hand_rms_rad', float('nan')):.3e} rad, arm {b.get('arm_rms_rad', float('nan')):.3e} -> "
                   f"{a.get('arm_rms_rad', float('nan')):.3e} rad")
    if not params:
        out.append("  hand-written (no fit record)")
    return out
