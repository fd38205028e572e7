"""The calibrated table frame as retargeting and playback use it.

A calibration file's table section (:mod:`spider_deploy.formats.calibration`) gives
``T_base_table``: the table frame in the robot base frame (``b = R p + t``, lengths in
metres), its z axis the table plane's normal. :class:`TableFrame` carries it (with the
file's identity) into :class:`retarget.pipeline.PipelineConfig` and into the checks of
``dry-run`` / ``play``:

* :meth:`TableFrame.height_at`: z [m] of the table plane at a base-frame (x, y);
* :meth:`TableFrame.placement_for`: the placement that puts a demo's object start at given
  table coordinates (x, y [m], yaw [rad]);
* :meth:`TableFrame.object_in_table`: an object pose (7,) in table coordinates
  (x, y, z [m] of the object's frame origin, yaw [rad]: the heading of its x axis about
  the table's z);
* :func:`check_episode_table`: does an episode fit this table: the table top it was
  planned on against the plane under the object's start, and (when it records the frame
  it was planned for) the object's start in that frame against this one.

Yaw of an object: the heading of its frame's x axis projected on the table plane (its y
axis when the x axis is within 10° of the normal).
"""

from __future__ import annotations

import hashlib
import math
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError
from spider_deploy.robots.spec import MountTransform

__all__ = ["CalibrationRef", "TableCheck", "TableFrame", "TableTolerance", "calibration_ref", "check_episode_table"]

#: largest tilt of the calibrated table a scene's level table stands for [deg]: the plane
#: then rises 5 mm over 30 cm
MAX_TILT_DEG = 1.0


def _heading(R: np.ndarray) -> float:
    """Heading [rad] of a rotation's x axis in the xy plane (its y axis, less 90°, when x is
    within 10° of vertical)."""
    x = R[:, 0]
    if math.hypot(x[0], x[1]) > math.sin(math.radians(10.0)):
        return math.atan2(x[1], x[0])
    y = R[:, 1]
    return math.atan2(y[1], y[0]) - 0.5 * math.pi


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class TableFrame:
    """The table frame in the robot base frame (see the module docstring).

    Attributes:
        T_base_table: 4×4 row-major, a proper rotation and a translation [m].
        max_tilt_deg: refuse a table tilted more than this from level [deg] (the scenes'
            tables are level).
        calibration_sha256: the calibration file's content hash ("" when not from a file).
        created_utc: when the table section was measured (``YYYY-MM-DDTHH:MM:SSZ``).
    """

    T_base_table: tuple[tuple[float, float, float, float], tuple[float, float, float, float],
                        tuple[float, float, float, float], tuple[float, float, float, float]]
    max_tilt_deg: float = MAX_TILT_DEG
    calibration_sha256: str = ""
    created_utc: str = ""

    def __post_init__(self) -> None:
        T = np.asarray(self.T_base_table, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ConfigError(f"TableFrame.T_base_table: expected a finite 4×4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise ConfigError(f"TableFrame.T_base_table: not a proper rotation (|RᵀR − I| = {err:.2e})")
        if not 0.0 < self.max_tilt_deg <= 10.0:
            raise ConfigError(f"TableFrame.max_tilt_deg {self.max_tilt_deg} must be in (0, 10] deg")
        if self.tilt_deg > self.max_tilt_deg:
            raise ConfigError(f"the calibrated table is tilted {self.tilt_deg:.2f}° from level (limit "
                              f"{self.max_tilt_deg:g}°): the scene's table is level; level the table and "
                              "register it again")

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) ``T_base_table``."""
        return np.asarray(self.T_base_table, float)

    @property
    def normal(self) -> np.ndarray:
        """(3,) the table plane's unit normal (the table z axis) in the base frame."""
        n = self.matrix[:3, 2]
        return n if n[2] >= 0 else -n

    @property
    def tilt_deg(self) -> float:
        """Angle between the table normal and the base +z [deg]."""
        return math.degrees(math.acos(min(1.0, abs(float(self.matrix[2, 2])))))

    @property
    def yaw(self) -> float:
        """Heading of the table x axis in the base frame [rad]."""
        return _heading(self.matrix[:3, :3])

    def height_at(self, xy: Any) -> float:
        """z [m] of the table plane at base-frame ``xy`` (2,)."""
        T = self.matrix
        n, t = self.normal, T[:3, 3]
        x, y = float(xy[0]), float(xy[1])
        return float(t[2] - (n[0] * (x - t[0]) + n[1] * (y - t[1])) / n[2])

    def to_base(self, p_table: Any) -> np.ndarray:
        """Points (..., 3) table frame → base frame [m]."""
        T = self.matrix
        return np.asarray(p_table, float) @ T[:3, :3].T + T[:3, 3]

    def to_table(self, p_base: Any) -> np.ndarray:
        """Points (..., 3) base frame → table frame [m]."""
        T = self.matrix
        return (np.asarray(p_base, float) - T[:3, 3]) @ T[:3, :3]

    def object_in_table(self, pose: Any) -> dict[str, float]:
        """Object pose (7,) base frame → ``{"x", "y", "z"}`` [m] and ``"yaw"`` [rad] in the
        table frame (module docstring)."""
        pose = np.asarray(pose, float)
        p = self.to_table(pose[:3])
        R = self.matrix[:3, :3].T @ geo.quat_to_matrix(pose[3:7])
        return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2]), "yaw": _wrap(_heading(R))}

    def placement_for(self, object_start: Any, demo_table_height: float, x: float, y: float, yaw: float) -> Any:
        """The :class:`~spider_deploy.formats.placement.Placement` that puts a demo whose object
        starts at ``object_start`` (7,) (demo frame) with its frame origin at table ``(x, y)``
        [m] and heading ``yaw`` [rad] (table frame), on the table plane's height there."""
        from spider_deploy.formats.placement import Placement

        o = np.asarray(object_start, float)
        psi = _wrap(yaw + self.yaw - _heading(geo.quat_to_matrix(o[3:7])))
        target = self.to_base([x, y, 0.0])
        c, s = math.cos(psi), math.sin(psi)
        off = target[:2] - np.array([c * o[0] - s * o[1], s * o[0] + c * o[1]])
        return Placement(yaw=psi, x=float(off[0]), y=float(off[1]), table_height=self.height_at(target[:2]),
                         demo_table_height=float(demo_table_height), source="calibration")

    def record(self) -> dict[str, Any]:
        """JSON-ready record for reports and episodes: the matrix, the file's hash and date,
        tilt and yaw [deg]."""
        return {"T_base_table": [list(r) for r in self.T_base_table], "calibration_sha256": self.calibration_sha256,
                "created_utc": self.created_utc, "tilt_deg": self.tilt_deg, "yaw_deg": math.degrees(self.yaw)}


@dataclass(frozen=True)
class CalibrationRef:
    """What a run takes from a calibration file: its identity and the sections models and
    placement use.

    Attributes:
        robot_name: the robot the file is for.
        sha256: the file's content hash; ``created_utc``: the file's date.
        table: the table frame (None: the file has no table section).
        mount: the hand mount (flange → hand base) every model build takes (None: the
            robot spec's default); ``mount_source``: ``"default"`` or ``"touch"``;
            ``mount_created_utc``: when it was measured.
    """

    robot_name: str
    sha256: str = ""
    created_utc: str = ""
    table: TableFrame | None = None
    mount: MountTransform | None = None
    mount_source: str = ""
    mount_created_utc: str = ""

    def record(self) -> dict[str, Any]:
        """JSON-ready record (reports, episodes): hash, dates, the table frame and the mount."""
        out: dict[str, Any] = {"robot_name": self.robot_name, "sha256": self.sha256, "created_utc": self.created_utc}
        if self.table is not None:
            t = self.table.record()
            out.update(T_base_table=t["T_base_table"], table_created_utc=t["created_utc"], table_tilt_deg=t["tilt_deg"],
                       table_yaw_deg=t["yaw_deg"])
        if self.mount is not None:
            out["hand_mount"] = {"pos": list(self.mount.pos), "quat": list(self.mount.quat),
                                 "source": self.mount_source, "created_utc": self.mount_created_utc}
        return out


def calibration_ref(cal: Any, path: str | pathlib.Path | None = None, *,
                    max_tilt_deg: float = MAX_TILT_DEG) -> CalibrationRef:
    """The :class:`CalibrationRef` of a :class:`~spider_deploy.formats.calibration.Calibration`
    (its file ``path`` hashed for the record). A tilted table raises ConfigError."""
    sha = hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest() if path is not None else ""
    table = None
    if cal.table is not None:
        T = tuple(tuple(float(v) for v in row) for row in cal.table.T_base_table)
        table = TableFrame(T, max_tilt_deg=max_tilt_deg, calibration_sha256=sha,  # type: ignore[arg-type]
                           created_utc=cal.table.created_utc)
    m = cal.hand_mount
    return CalibrationRef(cal.robot_name, sha, cal.created_utc, table, None if m is None else m.transform,
                          "" if m is None else m.source, "" if m is None else m.created_utc)


@dataclass(frozen=True)
class TableTolerance:
    """How far an episode's table may be from the calibrated one.

    ``height_m``: table top the episode was planned on vs the calibrated plane under the
    object's start [m]; ``shift_m`` / ``yaw_deg``: the object's start in the table frame the
    episode was planned for vs in this one (horizontal distance [m], heading [deg])."""

    height_m: float = 0.005
    shift_m: float = 0.02
    yaw_deg: float = 3.0

    def __post_init__(self) -> None:
        for k, hi in (("height_m", 0.05), ("shift_m", 0.2), ("yaw_deg", 30.0)):
            v = getattr(self, k)
            if not (math.isfinite(v) and 0.0 < v <= hi):
                raise ConfigError(f"TableTolerance.{k} {v} must be in (0, {hi:g}]")


@dataclass(frozen=True)
class TableCheck:
    """The result of :func:`check_episode_table`.

    ``where``: the object's start in this table frame (x, y, z [m], yaw [rad]);
    ``planned_where``: in the frame the episode was planned for (None when it records none);
    ``height_error_m``: episode table top − calibrated plane under the object's start [m];
    ``problems``: one line per tolerance exceeded (empty: ok)."""

    where: dict[str, float]
    planned_where: dict[str, float] | None
    height_error_m: float
    problems: tuple[str, ...] = ()
    planned_sha256: str = ""
    tolerance: TableTolerance = field(default_factory=TableTolerance)

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        """What to tell the operator: where to put the object, and any problem."""
        w = self.where
        out = [f"place the object (its frame origin) at table x {w['x'] * 1e3:.1f} mm, y {w['y'] * 1e3:.1f} mm, "
               f"yaw {math.degrees(w['yaw']):.1f}° (its origin {w['z'] * 1e3:.1f} mm above the table); "
               f"episode table top {self.height_error_m * 1e3:+.1f} mm from the calibrated plane under it"]
        if self.planned_where is None:
            out.append("  the episode records no table frame (retargeted without --calibration): only its table "
                       "height is checked")
        out += [f"  REFUSED: {p}" for p in self.problems]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "where": self.where, "planned_where": self.planned_where,
                "height_error_m": self.height_error_m, "problems": list(self.problems),
                "planned_calibration_sha256": self.planned_sha256,
                "tolerance": {"height_m": self.tolerance.height_m, "shift_m": self.tolerance.shift_m,
                              "yaw_deg": self.tolerance.yaw_deg}}


def check_episode_table(episode: Any, frame: TableFrame, tolerance: TableTolerance = TableTolerance()) -> TableCheck:
    """Check an episode (:class:`~spider_deploy.formats.episode.Episode`) against the
    calibrated table ``frame`` (see :class:`TableCheck`; never raises for a mismatch)."""
    start = np.asarray(episode.object_pose[0], float)
    where = frame.object_in_table(start)
    dz = float(episode.table_height) - frame.height_at(start[:2])
    problems = []
    if abs(dz) > tolerance.height_m:
        problems.append(f"the episode was planned on a table top at z {float(episode.table_height):.4f} m; the "
                        f"calibrated table is at {frame.height_at(start[:2]):.4f} m under the object's start "
                        f"({dz * 1e3:+.1f} mm, tolerance {tolerance.height_m * 1e3:g} mm): retarget with this "
                        "--calibration")
    planned, sha = None, ""
    try:
        rec = episode.metrics_data.get("calibration") or {}
    except (AttributeError, ValueError):
        rec = {}
    T_old = rec.get("T_base_table") if isinstance(rec, dict) else None
    if T_old is not None:
        try:
            old = TableFrame(tuple(tuple(float(v) for v in r) for r in T_old), max_tilt_deg=10.0)  # type: ignore[arg-type]
        except (ConfigError, TypeError, ValueError) as err:
            problems.append(f"the episode's recorded table frame is unreadable ({err})")
            old = None
        if old is not None:
            sha = str(rec.get("sha256", ""))
            planned = old.object_in_table(start)
            shift = math.hypot(planned["x"] - where["x"], planned["y"] - where["y"])
            dyaw = abs(math.degrees(_wrap(planned["yaw"] - where["yaw"])))
            if shift > tolerance.shift_m or dyaw > tolerance.yaw_deg:
                problems.append(
                    f"the episode was planned for another table frame (calibration {sha[:12] or '?'}…): its object "
                    f"start is at table ({planned['x'] * 1e3:.1f}, {planned['y'] * 1e3:.1f}) mm, yaw "
                    f"{math.degrees(planned['yaw']):.1f}° there, ({where['x'] * 1e3:.1f}, {where['y'] * 1e3:.1f}) mm, "
                    f"yaw {math.degrees(where['yaw']):.1f}° in this one: {shift * 1e3:.1f} mm / {dyaw:.1f}° apart "
                    f"(tolerance {tolerance.shift_m * 1e3:g} mm / {tolerance.yaw_deg:g}°); retarget with this "
                    "--calibration")
    return TableCheck(where, planned, dz, tuple(problems), sha, tolerance)
