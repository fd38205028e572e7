"""Table / object frame registration: marks known in the table frame, measured in the base frame.

Given N >= 3 marks with coordinates ``p_i`` in the table frame (a printed sheet, holes of
a plate, corners of the table) and the same marks ``b_i`` measured in the robot base frame
(touched with a fingertip or the flange), :func:`fit_table_frame` finds the rigid transform
``T_base_table = [R | t]`` minimizing ``sum_i |R p_i + t - b_i|²`` (closed form: the SVD of
the cross-covariance, Umeyama's method without scale; ``det R = +1`` enforced), the table
plane through the measured marks (least-squares plane: the smallest singular vector of the
centred points) and, per mark, the residual ``|R p_i + t - b_i|`` [m].

Refused before fitting (:class:`DegenerateMarksError`, naming the marks): fewer than 3
marks, duplicate names, non-finite coordinates, two marks closer than
``min_separation_m`` (in either frame), marks (nearly) on one line (the farthest mark is
less than ``min_line_offset_m`` from the best line through them, in either frame), and
after the fit a residual above ``max_residual_m`` (a mark touched in the wrong place, or
listed with the wrong table coordinates). The standard errors of the pose follow from the
fit's Jacobian and the residuals (``σ² = SSE / (3N − 6)``; with N = 3 they rest on three
degrees of freedom).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from spider_deploy.errors import ConfigError

__all__ = [
    "DegenerateMarksError",
    "Mark",
    "TableFit",
    "TableFitConfig",
    "check_marks",
    "fit_plane",
    "fit_rigid",
    "fit_table_frame",
    "marks_from_dict",
    "rotation_angle",
]


class DegenerateMarksError(ConfigError):
    """The marks cannot fix a frame (too few, collinear, too close, duplicate, non-finite,
    or inconsistent with the fit); the message names the marks."""


@dataclass(frozen=True)
class Mark:
    """One registration mark: ``table_xyz`` [m] in the table frame, ``base_xyz`` [m] in the
    robot base frame (None before it is measured)."""

    name: str
    table_xyz: tuple[float, float, float]
    base_xyz: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class TableFitConfig:
    """Refusal thresholds of :func:`fit_table_frame` [m]."""

    min_points: int = 3
    min_separation_m: float = 0.02  # two marks closer than this cannot fix an orientation
    min_line_offset_m: float = 0.02  # farthest mark from the best line through all of them
    max_residual_m: float = 0.003  # a larger residual means a wrong touch or wrong coordinates
    max_tilt_deg: float = 20.0  # table z axis from base +z; ~180 deg: marks listed mirrored

    def __post_init__(self) -> None:
        if self.min_points < 3:
            raise ConfigError(f"TableFitConfig.min_points {self.min_points} must be >= 3")
        for k in ("min_separation_m", "min_line_offset_m", "max_residual_m", "max_tilt_deg"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"TableFitConfig.{k} {v} must be finite and > 0")


@dataclass(frozen=True)
class TableFit:
    """Result of :func:`fit_table_frame`. Lengths [m], angles [rad].

    ``T_base_table`` (4, 4): table frame in the base frame (``b = R p + t``).
    ``residuals_m`` (N,): per mark, in ``names`` order. ``plane_normal`` (3,): unit normal
    of the least-squares plane through the measured marks (pointing to base +z), with
    ``plane_offset_m`` = n·x on the plane and ``plane_rms_m`` the marks' RMS distance from
    it. ``tilt_rad``: angle between the table frame's z axis and base +z; ``yaw_rad``: the
    table x axis's heading about base z. ``std_translation_m`` / ``std_rotation_rad``
    (3,): 1-σ standard errors of the origin and of the rotation (about base x, y, z).
    """

    T_base_table: np.ndarray
    names: tuple[str, ...]
    table_xyz: np.ndarray
    base_xyz: np.ndarray
    residuals_m: np.ndarray
    plane_normal: np.ndarray
    plane_offset_m: float
    plane_rms_m: float
    tilt_rad: float
    yaw_rad: float
    std_translation_m: np.ndarray
    std_rotation_rad: np.ndarray

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_m ** 2)))

    @property
    def max_residual_m(self) -> float:
        return float(np.max(self.residuals_m))

    def table_to_base(self, p: np.ndarray) -> np.ndarray:
        """Points (..., 3) table frame → base frame."""
        T = self.T_base_table
        return np.asarray(p, float) @ T[:3, :3].T + T[:3, 3]

    def base_to_table(self, b: np.ndarray) -> np.ndarray:
        """Points (..., 3) base frame → table frame."""
        T = self.T_base_table
        return (np.asarray(b, float) - T[:3, 3]) @ T[:3, :3]


def marks_from_dict(data: Mapping[str, Any], *, where: str = "points", need_base: bool = True) -> list[Mark]:
    """Marks from the POINTS.json shape ``{"points": [{"name", "table_xyz", "base_xyz"}, ...]}``.

    ``need_base=False`` accepts marks without ``base_xyz`` (the list an interactive session
    measures). Unknown keys, missing fields and non-numeric coordinates are refused
    (ConfigError naming the entry).
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a JSON object with key 'points', got {type(data).__name__}")
    extra = sorted(set(data) - {"points"})
    if extra:
        raise ConfigError(f"{where}: unknown key(s) {extra}; valid keys: ['points']")
    pts = data.get("points")
    if not isinstance(pts, list):
        raise ConfigError(f"{where}: 'points' must be a list of marks, got {type(pts).__name__}")
    out = []
    allowed = {"name", "table_xyz", "base_xyz"}
    for i, p in enumerate(pts):
        w = f"{where}.points[{i}]"
        if not isinstance(p, Mapping):
            raise ConfigError(f"{w}: expected an object, got {type(p).__name__}")
        name = p.get("name")
        if not isinstance(name, str) or not name.strip():
            raise ConfigError(f"{w}: 'name' must be a non-empty string, got {name!r}")
        w = f"{where}.points[{i}] ({name})"
        extra = sorted(set(p) - allowed)
        if extra:
            raise ConfigError(f"{w}: unknown key(s) {extra}; valid keys: {sorted(allowed)}")
        table = _xyz(p.get("table_xyz"), f"{w}.table_xyz")
        if "base_xyz" in p:
            base = _xyz(p.get("base_xyz"), f"{w}.base_xyz")
        elif need_base:
            raise ConfigError(f"{w}: 'base_xyz' is missing (measured position in the robot base frame, m)")
        else:
            base = None
        out.append(Mark(name, table, base))
    return out


def _xyz(v: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise ConfigError(f"{where}: expected [x, y, z] in metres, got {v!r}")
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
        raise ConfigError(f"{where}: expected three numbers, got {v!r}")
    return (float(v[0]), float(v[1]), float(v[2]))


def _line_offset(p: np.ndarray) -> tuple[float, int]:
    """Largest distance [m] of a point from the best-fit line through ``p`` (N, 3), and its index."""
    c = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    d = c - np.outer(c @ vt[0], vt[0])
    dist = np.linalg.norm(d, axis=1)
    i = int(np.argmax(dist))
    return float(dist[i]), i


def check_marks(names: Sequence[str], pts: np.ndarray, frame: str, config: TableFitConfig) -> None:
    """Refuse a degenerate set of points (N, 3) given in ``frame`` (names the marks)."""
    n = len(names)
    bad = [f"{names[i]}" for i in range(n) if not np.all(np.isfinite(pts[i]))]
    if bad:
        raise DegenerateMarksError(f"{frame} coordinates of mark(s) {bad} are not finite numbers")
    if n < config.min_points:
        raise DegenerateMarksError(f"{n} mark(s) {list(names)}: a frame needs at least {config.min_points} "
                                   "marks, not all on one line")
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    iu = np.triu_indices(n, 1)
    k = int(np.argmin(d[iu]))
    i, j = int(iu[0][k]), int(iu[1][k])
    if d[i, j] < config.min_separation_m:
        raise DegenerateMarksError(
            f"marks {names[i]} and {names[j]} are {d[i, j] * 1e3:.1f} mm apart in the {frame} frame, "
            f"need >= {config.min_separation_m * 1e3:.0f} mm (a duplicate, or too close to fix an orientation)")
    off, far = _line_offset(pts)
    if off < config.min_line_offset_m:
        raise DegenerateMarksError(
            f"marks {list(names)} are (nearly) collinear in the {frame} frame: the farthest ({names[far]}) lies "
            f"{off * 1e3:.1f} mm from the line through them, need >= {config.min_line_offset_m * 1e3:.0f} mm; "
            "add a mark off that line")


def fit_rigid(p: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rigid transform (4, 4) minimizing ``sum |R p_i + t - b_i|²`` for points (N, 3).

    Closed form (SVD of the cross-covariance, reflection removed: ``det R = +1``); exact
    for coplanar points as long as they are not collinear.
    """
    p = np.asarray(p, float)
    b = np.asarray(b, float)
    cp, cb = p.mean(axis=0), b.mean(axis=0)
    H = (p - cp).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ cp
    return T


def fit_plane(b: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane through points (N, 3): ``(normal, offset, rms)`` with ``n·x = offset``
    on the plane, the normal pointing to +z (of the points' frame), rms [m] of the distances."""
    b = np.asarray(b, float)
    c = b.mean(axis=0)
    _, s, vt = np.linalg.svd(b - c, full_matrices=True)
    n = vt[2]
    if n[2] < 0:
        n = -n
    dist = (b - c) @ n
    return n, float(n @ c), float(np.sqrt(np.mean(dist ** 2)))


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle [rad] of the rotation taking ``Ra`` to ``Rb`` (3, 3)."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(math.acos(min(1.0, max(-1.0, c))))


def _pose_std(R: np.ndarray, p: np.ndarray, res: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """1-σ standard errors of the translation [m] (3,) and rotation [rad] (3,) from the
    Jacobian of the residuals w.r.t. a left perturbation (rotation vector δθ, then δt)."""
    n = p.shape[0]
    rp = p @ R.T  # R p_i
    J = np.zeros((3 * n, 6))
    for i in range(n):
        x, y, z = rp[i]
        J[3 * i:3 * i + 3, :3] = -np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        J[3 * i:3 * i + 3, 3:] = np.eye(3)
    dof = 3 * n - 6
    sse = float(np.sum(res ** 2))
    sigma2 = sse / dof if dof > 0 else math.nan
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full(3, math.nan), np.full(3, math.nan)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return sd[3:], sd[:3]


def fit_table_frame(marks: Sequence[Mark], config: TableFitConfig = TableFitConfig()) -> TableFit:
    """Register the table frame from measured marks (see the module docstring).

    Raises:
        DegenerateMarksError: naming the marks (too few, duplicate names, non-finite,
            too close, collinear, or a residual above ``config.max_residual_m``).
    """
    names = [m.name for m in marks]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise DegenerateMarksError(f"mark name(s) {dup} appear more than once; each mark needs its own name")
    missing = [m.name for m in marks if m.base_xyz is None]
    if missing:
        raise DegenerateMarksError(f"mark(s) {missing} have no measured base_xyz")
    p = np.array([m.table_xyz for m in marks], dtype=float).reshape(-1, 3)
    b = np.array([m.base_xyz for m in marks], dtype=float).reshape(-1, 3)
    check_marks(names, p, "table", config)
    check_marks(names, b, "base", config)
    T = fit_rigid(p, b)
    R = T[:3, :3]
    res = np.linalg.norm(p @ R.T + T[:3, 3] - b, axis=1)
    worst = int(np.argmax(res))
    if res[worst] > config.max_residual_m:
        order = np.argsort(-res)
        listing = ", ".join(f"{names[i]} {res[i] * 1e3:.1f} mm" for i in order[:3])
        raise DegenerateMarksError(
            f"mark {names[worst]} is {res[worst] * 1e3:.1f} mm off the fitted frame (limit "
            f"{config.max_residual_m * 1e3:.1f} mm; largest residuals: {listing}): touched in the wrong "
            "place, or its table coordinates are wrong")
    normal, offset, prms = fit_plane(b)
    z = R[:, 2]
    tilt = float(math.acos(min(1.0, max(-1.0, z[2]))))
    if math.degrees(tilt) > config.max_tilt_deg:
        raise DegenerateMarksError(
            f"the fitted table frame's z axis is {math.degrees(tilt):.1f} deg from base +z (limit "
            f"{config.max_tilt_deg:g} deg): are the marks' table coordinates mirrored (x or y flipped, a "
            f"left-handed frame)? marks {names}")
    yaw = float(math.atan2(R[1, 0], R[0, 0]))
    sd_t, sd_r = _pose_std(R, p, res)
    return TableFit(T_base_table=T, names=tuple(names), table_xyz=p, base_xyz=b, residuals_m=res,
                    plane_normal=normal, plane_offset_m=offset, plane_rms_m=prms, tilt_rad=tilt, yaw_rad=yaw,
                    std_translation_m=sd_t, std_rotation_rad=sd_r)
