"""Kinematic reference: the IK result cached between the IK and the physics stage.

File layout (``format == "spider-deploy/kinref/1"``):

=================== =========== ===========================================================
key                 shape       meaning
=================== =========== ===========================================================
``format``          ()          ``"spider-deploy/kinref/1"``
``robot_name``      ()          robot spec name (:func:`spider_deploy.robots.get_robot_spec`)
``model_name``      ()          model identity: name of the model file / compiled XML
``model_sha256``    ()          model identity: sha256 of its bytes (64 hex digits)
``joint_names``     (n,)        joint order of ``qpos`` (unique)
``times``           (T,)        [s] frame times, strictly increasing (the demo's clock)
``qpos``            (T, n)      [rad] / [m] joint positions
``object_pose``     (T, 7)      optional: object pose ``xyz + wxyz`` in the robot base frame
``placement``       (7,)        pose of the demo world in the robot base frame (``xyz + wxyz``)
``demo_hash``       ()          :attr:`Demo.content_hash` of the demo it was made from
``residual_names``  (R,)        names of the IK residual terms (e.g. ``wrist_pos``, ``thumb_tip``)
``ik_residuals``    (T, R)      per-frame residual of each term ([m] for positions, [rad] for
                                rotations, as the name says), >= 0
``provenance``      ()          free text (JSON recommended): tool version, solver settings
=================== =========== ===========================================================

All poses here are in the robot base frame (the scene world); ``placement`` maps demo-world
points into it: ``p_base = R(q) p_demo + xyz``.

**Limits** (from the headers before loading, and on every :class:`KinematicReference`):
at most :data:`MAX_FRAMES` = 200 000 frames spanning at most :data:`MAX_DURATION_S` =
600 s, 64 joints and 64 residual terms.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import FormatError
from spider_deploy.formats._npz import (
    Dims,
    ModelIdentity,
    NpzReader,
    check_array,
    check_names,
    check_sha256,
    check_strictly_increasing,
    check_unit_quat,
    hash_entries,
    name_index,
    readonly,
    write_npz_atomic,
)
from spider_deploy.formats.tags import KINREF_FORMAT

__all__ = ["KINREF_FORMAT", "KinematicReference", "load_kinref", "save_kinref"]

PathLike = str | os.PathLike
_W = "KinematicReference"
MAX_FRAMES = 200_000
MAX_DURATION_S = 600.0  # [s]
#: the symbolic sizes' limits (``NpzReader(caps=...)``, ``check_array(max_len=...)``)
LIMITS: dict[str, int] = {"T": MAX_FRAMES, "n": 64, "R": 64}
_SHAPES: dict[str, tuple[int | str, ...]] = {"times": ("T",), "qpos": ("T", "n"), "ik_residuals": ("T", "R"),
                                             "object_pose": ("T", 7)}


@dataclasses.dataclass(frozen=True, eq=False)
class KinematicReference:
    """IK joint trajectory of one robot for one demo (see the module docstring for units).

    Arrays are float64 and read-only; construction validates everything
    (:class:`FormatError` naming the field). ``placement`` may be given as (7,) or (4, 4).
    """

    robot_name: str
    model: ModelIdentity
    joint_names: tuple[str, ...]
    times: np.ndarray
    qpos: np.ndarray
    placement: np.ndarray
    demo_hash: str
    residual_names: tuple[str, ...]
    ik_residuals: np.ndarray
    object_pose: np.ndarray | None = None
    provenance: str = ""

    def __post_init__(self) -> None:
        w = _W
        if not isinstance(self.robot_name, str) or not self.robot_name.strip():
            raise FormatError(f"{w}: field 'robot_name' must be a non-empty string, got {self.robot_name!r}")
        if not isinstance(self.model, ModelIdentity):
            raise FormatError(f"{w}: field 'model' must be a ModelIdentity, got {type(self.model).__name__}")
        if not isinstance(self.provenance, str):
            raise FormatError(f"{w}: field 'provenance' must be a string")
        check_sha256(w, "demo_hash", self.demo_hash)
        dims = Dims()
        names = check_names(w, "joint_names", self.joint_names)
        dims.bind("n", len(names), "joint_names")
        rnames = check_names(w, "residual_names", self.residual_names)
        dims.bind("R", len(rnames), "residual_names")
        for field, dim in (("joint_names", "n"), ("residual_names", "R")):
            if dims.get(dim) > LIMITS[dim]:  # type: ignore[operator]
                raise FormatError(f"{w}: field '{field}' has {dims.get(dim)} names, above the limit of {LIMITS[dim]}")
        times = check_array(w, "times", self.times, ("T",), dims, min_len={"T": 1}, max_len=LIMITS)
        check_strictly_increasing(w, "times", times)
        if times[-1] - times[0] > MAX_DURATION_S:
            raise FormatError(
                f"{w}: field 'times' spans {times[-1] - times[0]:.6g} s, above the limit of {MAX_DURATION_S:g} s"
            )
        qpos = check_array(w, "qpos", self.qpos, ("T", "n"), dims)
        res = check_array(w, "ik_residuals", self.ik_residuals, ("T", "R"), dims)
        if (res < 0).any():
            idx = tuple(int(i) for i in np.argwhere(res < 0)[0])
            raise FormatError(f"{w}: field 'ik_residuals' value {res[idx]:.6g} at {idx} is negative, expected >= 0")
        obj = None
        if self.object_pose is not None:
            obj = check_array(w, "object_pose", self.object_pose, ("T", 7), dims)
            obj[:, 3:] = geo.quat_continuous(check_unit_quat(w, "object_pose", obj[:, 3:]))
        pl = np.asarray(self.placement, dtype=np.float64) if not isinstance(self.placement, np.ndarray) else self.placement
        if pl.shape == (4, 4):
            pl = _matrix_placement(w, pl)
        pl = check_array(w, "placement", pl, (7,))
        pl[3:] = check_unit_quat(w, "placement", pl[3:])
        s = object.__setattr__
        s(self, "joint_names", names)
        s(self, "residual_names", rnames)
        for k, v in (("times", times), ("qpos", qpos), ("ik_residuals", res), ("object_pose", obj),
                     ("placement", pl)):
            s(self, k, readonly(v))

    @property
    def n_frames(self) -> int:
        return int(self.times.shape[0])

    @property
    def placement_matrix(self) -> np.ndarray:
        """``placement`` as a 4x4 homogeneous transform (demo world → robot base)."""
        return geo.pose_to_matrix(self.placement)

    def joint_index(self, names: str | tuple[str, ...] | list[str]) -> np.ndarray:
        """Column indices of ``names`` in ``qpos``; unknown names list the valid ones."""
        return name_index(_W, self.joint_names, names)

    def residual(self, name: str) -> np.ndarray:
        """Per-frame residual (T,) of the term ``name``."""
        return self.ik_residuals[:, name_index(_W, self.residual_names, name, what="residual")[0]]

    @functools.cached_property
    def content_hash(self) -> str:
        """sha256 (hex) of the record's content (independent of compression)."""
        return hash_entries(_entries(self))


def _matrix_placement(where: str, m: np.ndarray) -> np.ndarray:
    m = check_array(where, "placement", m, (4, 4))
    r = m[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0 or np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-12:
        raise FormatError(f"{where}: field 'placement' 4x4 matrix is not a rigid transform (rotation not orthonormal, or last row not 0 0 0 1)")
    return geo.matrix_to_pose(m)


def _entries(k: KinematicReference) -> dict[str, object]:
    e: dict[str, object] = {
        "format": KINREF_FORMAT,
        "robot_name": k.robot_name,
        "model_name": k.model.name,
        "model_sha256": k.model.sha256,
        "joint_names": list(k.joint_names),
        "times": k.times,
        "qpos": k.qpos,
        "placement": k.placement,
        "demo_hash": k.demo_hash,
        "residual_names": list(k.residual_names),
        "ik_residuals": k.ik_residuals,
        "provenance": k.provenance,
    }
    if k.object_pose is not None:
        e["object_pose"] = k.object_pose
    return e


def save_kinref(ref: KinematicReference, path: PathLike) -> pathlib.Path:
    """Write ``ref`` atomically (it was validated when constructed). Returns the path."""
    if not isinstance(ref, KinematicReference):
        raise FormatError(f"save_kinref: expected a KinematicReference, got {type(ref).__name__}")
    return write_npz_atomic(path, _entries(ref))


def load_kinref(path: PathLike) -> KinematicReference:
    """Load and validate a kinematic reference file (unknown keys ignored)."""
    with NpzReader(path, caps=LIMITS) as r:
        w = r.where
        r.expect_format(KINREF_FORMAT)
        r.bound(_SHAPES)
        try:
            model = ModelIdentity(r.string("model_name"), r.string("model_sha256"))
        except FormatError as err:
            raise FormatError(f"{w}: {err}") from err
        fields = dict(
            robot_name=r.string("robot_name"),
            model=model,
            joint_names=r.names("joint_names", dim="n"),
            times=r.raw("times"),
            qpos=r.raw("qpos"),
            placement=r.raw("placement"),
            demo_hash=r.string("demo_hash"),
            residual_names=r.names("residual_names", dim="R"),
            ik_residuals=r.raw("ik_residuals"),
            object_pose=r.raw("object_pose") if r.has("object_pose") else None,
            provenance=r.string("provenance"),
        )
    try:
        return KinematicReference(**fields)  # type: ignore[arg-type]
    except FormatError as err:
        raise FormatError(f"{w}: {err}") from err
