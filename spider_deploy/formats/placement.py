"""Placement file: where the demo's world frame lands in the robot base frame (JSON).

``{"format": "spider-deploy/placement/1", "yaw": .., "x": .., "y": .., "table_height": ..,
"demo_table_height": .., "source": .., "score": {..}}``, lengths in metres, yaw in radians.
Written by ``retarget`` next to the episode (``EPISODE.placement.json``) and read back by
``retarget --placement``. The search that chooses one is :mod:`retarget.placement`.

Limits: the file at most 1 MiB of UTF-8 JSON (no NaN / Infinity); ``x``, ``y``,
``table_height`` and ``demo_table_height`` within ±:data:`MAX_OFFSET_M` = 10 m.
Written atomically (:func:`spider_deploy.files.write_json_atomic`: a new temporary file,
never through a link, then a rename).
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.config import from_dict
from spider_deploy.errors import ConfigError, FormatError

__all__ = ["PLACEMENT_FORMAT", "Placement", "load_placement", "save_placement"]

PLACEMENT_FORMAT = "spider-deploy/placement/1"
MAX_OFFSET_M = 10.0  # [m]


@dataclass(frozen=True)
class Placement:
    """Demo world → robot base frame: yaw [rad] about +z, then ``(x, y)`` [m] and the table.

    Attributes:
        yaw: rotation of the demo frame about +z [rad].
        x, y: where the demo's origin (projected on its table) lands [m].
        table_height: z of the table top in the robot base frame [m].
        demo_table_height: z of the table in the demo frame [m].
        source: ``"auto"`` (searched), ``"file"`` or ``"manual"``.
        score: diagnostics of the search (plain numbers), empty for a file.
    """

    yaw: float
    x: float
    y: float
    table_height: float = 0.0
    demo_table_height: float = 0.0
    source: str = "manual"
    score: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for k in ("yaw", "x", "y", "table_height", "demo_table_height"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"Placement.{k}: expected a finite number, got {v!r}")
            if k != "yaw" and abs(v) > MAX_OFFSET_M:
                raise ConfigError(f"Placement.{k}: {v:g} m is outside the limits [-{MAX_OFFSET_M:g}, {MAX_OFFSET_M:g}] m")
            object.__setattr__(self, k, float(v))

    @property
    def pose(self) -> np.ndarray:
        """(7,) pose of the demo frame in the robot base frame."""
        half = 0.5 * self.yaw
        return np.array([self.x, self.y, self.table_height - self.demo_table_height,
                         math.cos(half), 0.0, 0.0, math.sin(half)])

    def apply_points(self, p: np.ndarray) -> np.ndarray:
        """Points (..., 3) demo frame → robot base frame."""
        return geo.pose_apply(self.pose, np.asarray(p, float))

    def apply_poses(self, poses: np.ndarray) -> np.ndarray:
        """Poses (..., 7) demo frame → robot base frame (quaternions stay continuous)."""
        return geo.pose_multiply(np.broadcast_to(self.pose, np.shape(poses)), np.asarray(poses, float))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["format"] = PLACEMENT_FORMAT
        return d


def save_placement(placement: Placement, path: str | os.PathLike) -> pathlib.Path:
    """Write ``placement`` as JSON atomically (a new temporary file in the folder, never
    through a link, fsync, rename). Returns the path."""
    from spider_deploy.files import write_json_atomic

    return write_json_atomic(path, placement.to_dict(), sort_keys=True)


def load_placement(path: str | os.PathLike) -> Placement:
    """Read a placement file; unknown keys and a wrong ``format`` raise :class:`FormatError`."""
    from spider_deploy.files import read_json_file

    p = pathlib.Path(path)
    data = read_json_file(p, what="placement file")
    if not isinstance(data, dict):
        raise FormatError(f"{p}: placement must be a JSON object, got {type(data).__name__}")
    fmt = data.pop("format", None)
    if fmt != PLACEMENT_FORMAT:
        raise FormatError(f"{p}: field 'format' is {fmt!r}, expected {PLACEMENT_FORMAT!r}")
    data.setdefault("source", "file")
    try:
        return from_dict(Placement, data)
    except ConfigError as err:
        raise FormatError(f"{p}: {err}") from err


