"""Human hand–object demonstrations: one in-memory :class:`Demo` and its file loaders.

Sources:

* **HOI-npz v1** (``format == "hoi-npz/1"``, see ``shared/demos/README.md``): MANO-21
  right-hand keypoints, object poses and meshes. :func:`load_hoi_npz`, :func:`save_hoi_npz`.
* **SPIDER keypoints** (its ``trajectory_keypoints.npz``): ``qpos_wrist_right`` (T, 7),
  ``qpos_finger_right`` (T, 5, 7) fingertip poses thumb→pinky, ``qpos_obj_right`` (T, 7),
  quaternions w-x-y-z, z up, no frame rate and no mesh in the file.
  :func:`load_spider_keypoints`.
* :func:`load_demo` tells the two apart by their keys.

World frame: right-handed, metres, +z up, the table is the plane ``z = table_height``.

**Palm frame** (``Demo.wrist_pose`` when ``wrist_frame == "palm"``, derived from MANO-21
keypoints by :func:`palm_frame_from_keypoints`):

* origin at the wrist keypoint (0);
* **+x** from the wrist toward the middle-finger MCP (9): toward the fingers;
* **+z** the palm normal, pointing **out of the palm** (the side the fingers flex to):
  ``z ∝ (index MCP − pinky MCP) × x`` for a right hand;
* **+y = z × x**: for a right hand this points toward the **pinky** side (ulnar); the thumb
  is on the −y side. (x toward the fingers, z out of the palm and y toward the thumb cannot
  all hold in a right-handed frame for a right hand; we keep x and z.)

For a SPIDER file ``wrist_frame == "spider"``: the wrist pose is taken as stored, in the
convention of SPIDER's own preprocessing, and is not re-expressed.

**Limits** (checked from the file's headers before any array is loaded, and on every
:class:`Demo`; a value outside them is a :class:`FormatError` naming the field and the
limit): ``fps`` in [:data:`MIN_FPS`, :data:`MAX_FPS`] = [1, 1000] Hz; T frames in
[2, :data:`MAX_FRAMES` = 100 000] and ``T / fps`` at most :data:`MAX_DURATION_S` = 600 s;
at most :data:`MAX_OBJECTS` = 16 objects; a mesh of at most :data:`MAX_VERTICES` =
100 000 vertices and :data:`MAX_FACES` = 200 000 triangles (an OBJ file at most
:data:`MAX_OBJ_BYTES` = 64 MiB).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import FormatError
from spider_deploy.formats._npz import (
    Dims,
    NpzReader,
    check_array,
    check_unit_quat,
    hash_entries,
    readonly,
    write_npz_atomic,
)
from spider_deploy.formats.tags import HOI_FORMAT

__all__ = [
    "FINGERTIP_KEYPOINTS",
    "FINGER_NAMES",
    "HOI_FORMAT",
    "MANO21_NAMES",
    "WRIST_FRAMES",
    "Demo",
    "bone_length_series",
    "bone_lengths",
    "load_demo",
    "load_hoi_npz",
    "load_obj_mesh",
    "load_spider_keypoints",
    "palm_frame_from_keypoints",
    "save_hoi_npz",
]

MIN_FPS, MAX_FPS = 1.0, 1000.0  # [Hz]
MAX_FRAMES = 100_000
MAX_DURATION_S = 600.0  # [s] T / fps
MAX_OBJECTS = 16
MAX_VERTICES = 100_000
MAX_FACES = 200_000
MAX_OBJ_BYTES = 64 * 1024**2
#: the symbolic sizes above, as the readers' caps (``NpzReader(caps=...)``, ``check_array(max_len=...)``)
LIMITS: dict[str, int] = {"T": MAX_FRAMES, "K": MAX_OBJECTS, "V": MAX_VERTICES, "F": MAX_FACES,
                          **{f"V{k}": MAX_VERTICES for k in range(MAX_OBJECTS)},
                          **{f"F{k}": MAX_FACES for k in range(MAX_OBJECTS)}}
FINGER_NAMES = ("thumb", "index", "middle", "ring", "pinky")
MANO21_NAMES = ("wrist",) + tuple(
    f"{f}_{j}"
    for f, joints in zip(
        FINGER_NAMES,
        [("cmc", "mcp", "ip", "tip")] + [("mcp", "pip", "dip", "tip")] * 4,
        strict=True,
    )
    for j in joints
)
FINGERTIP_KEYPOINTS = (4, 8, 12, 16, 20)
WRIST_FRAMES = ("palm", "spider")

PathLike = str | os.PathLike
_WHERE = "Demo"


def palm_frame_from_keypoints(keypoints: np.ndarray, *, where: str = _WHERE) -> np.ndarray:
    """Palm-frame poses (..., 7) ``xyz + wxyz`` from MANO-21 right-hand keypoints (..., 21, 3).

    See the module docstring for the convention. For a sequence (T, 21, 3) the quaternions
    are sign-continuous over time. Degenerate hands (coincident wrist and middle MCP, or
    index/pinky MCP spread parallel to the wrist→middle-MCP axis) raise :class:`FormatError`.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim < 2 or kp.shape[-2:] != (21, 3):
        raise FormatError(f"{where}: keypoints have shape {kp.shape}, expected (..., 21, 3)")
    o = kp[..., 0, :]
    x = kp[..., 9, :] - o
    spread = kp[..., 5, :] - kp[..., 17, :]
    nx = np.linalg.norm(x, axis=-1)
    z = np.cross(spread, x)
    nz = np.linalg.norm(z, axis=-1)
    bad = (nx < 1e-6) | (nz < 1e-9 * np.maximum(nx, 1e-12))
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise FormatError(
            f"{where}: field 'right_keypoints' at frame {idx}: wrist, middle MCP and index/pinky "
            "MCPs are degenerate (no palm frame)"
        )
    x = x / nx[..., None]
    z = z / nz[..., None]
    y = np.cross(z, x)
    m = np.stack([x, y, z], axis=-1)  # columns are the palm axes in world coordinates
    q = geo.matrix_to_quat(m)
    if q.ndim == 2:
        q = geo.quat_continuous(q)
    return np.concatenate([o, q], axis=-1)


def bone_length_series(keypoints: np.ndarray) -> np.ndarray:
    """Bone lengths (..., 5, 4) [m] of MANO-21 keypoints (..., 21, 3).

    Row f is finger f (thumb→pinky); column 0 is wrist→first joint (thumb CMC or finger
    MCP), columns 1..3 the bones outward to the tip.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim < 2 or kp.shape[-2:] != (21, 3):
        raise FormatError(f"bone_length_series: keypoints have shape {kp.shape}, expected (..., 21, 3)")
    out = np.empty(kp.shape[:-2] + (5, 4))
    for f in range(5):
        chain = [0, 4 * f + 1, 4 * f + 2, 4 * f + 3, 4 * f + 4]
        for b in range(4):
            out[..., f, b] = np.linalg.norm(kp[..., chain[b + 1], :] - kp[..., chain[b], :], axis=-1)
    return out


def bone_lengths(demo: Demo | np.ndarray) -> np.ndarray:
    """Mean bone lengths (5, 4) [m] over time (see :func:`bone_length_series` for the layout)."""
    kp = demo.right_keypoints if isinstance(demo, Demo) else demo
    if kp is None:
        raise FormatError(f"{_WHERE}: field 'right_keypoints' is absent (demo from a SPIDER file); no bones")
    series = bone_length_series(kp)
    return series.mean(axis=0) if series.ndim == 3 else series


def _check_fps(where: str, field: str, fps: float) -> float:
    """``fps`` [Hz] within [MIN_FPS, MAX_FPS] (a tiny rate would make a demo of days)."""
    if not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise FormatError(f"{where}: field '{field}' is {fps:g} Hz, outside the limits [{MIN_FPS:g}, {MAX_FPS:g}] Hz")
    return float(fps)


def _check_mesh(where: str, vfield: str, ffield: str, v: Any, f: Any, dims: Dims, vdim: str, fdim: str,
                ) -> tuple[np.ndarray, np.ndarray]:
    V = check_array(where, vfield, v, (vdim, 3), dims, min_len={vdim: 3}, max_len={vdim: MAX_VERTICES})
    F = check_array(where, ffield, f, (fdim, 3), dims, kind="i", min_len={fdim: 1}, max_len={fdim: MAX_FACES})
    bad = (F < 0) | (F >= V.shape[0])
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise FormatError(
            f"{where}: field '{ffield}' vertex index {F[idx]} at {list(idx)} is out of range: "
            f"the mesh has {V.shape[0]} vertices (valid 0..{V.shape[0] - 1})"
        )
    return V, F.astype(np.int32)


@dataclasses.dataclass(frozen=True, eq=False)
class Demo:
    """A right-hand demonstration with one object, on a uniform clock ``t = k / fps``.

    Arrays are float64 and read-only. Shapes (T frames, T >= 2):

    * ``wrist_pose`` (T, 7): wrist pose ``xyz`` [m] + ``wxyz`` in the world, in the
      ``wrist_frame`` convention ("palm", see the module docstring, or "spider");
    * ``fingertips`` (T, 5, 3) [m]: fingertip positions, thumb→pinky (:data:`FINGER_NAMES`);
    * ``object_pose`` (T, 7): object frame → world, ``xyz`` [m] + ``wxyz``;
    * ``right_keypoints`` (T, 21, 3) [m], optional: MANO-21 keypoints. When present,
      ``fingertips`` and (for ``wrist_frame == "palm"``) ``wrist_pose`` must be the ones
      derived from them (use :meth:`from_keypoints`);
    * ``object_vertices`` (V, 3) [m] in the object frame and ``object_faces`` (F, 3) int32,
      counter-clockwise seen from outside; optional (both or neither);
    * ``table_height`` [m]: z of the supporting plane.

    Quaternions are unit and sign-continuous over time. Construction validates everything
    and raises :class:`FormatError` naming the field.
    """

    fps: float
    wrist_pose: np.ndarray
    fingertips: np.ndarray
    object_pose: np.ndarray
    object_name: str
    table_height: float = 0.0
    right_keypoints: np.ndarray | None = None
    object_vertices: np.ndarray | None = None
    object_faces: np.ndarray | None = None
    source: str = ""
    license: str = ""
    processing: str = ""
    wrist_frame: str = "palm"

    def __post_init__(self) -> None:
        w = _WHERE
        fps_arr = check_array(w, "fps", self.fps, ())
        if not fps_arr > 0:
            raise FormatError(f"{w}: field 'fps' is {float(fps_arr):g}, expected a value > 0")
        fps = _check_fps(w, "fps", float(fps_arr))
        dims = Dims()
        wrist = check_array(w, "wrist_pose", self.wrist_pose, ("T", 7), dims, min_len={"T": 2}, max_len=LIMITS)
        if wrist.shape[0] / fps > MAX_DURATION_S:
            raise FormatError(
                f"{w}: {wrist.shape[0]} frames at {fps:g} Hz last {wrist.shape[0] / fps:.6g} s, above the limit "
                f"of {MAX_DURATION_S:g} s (fields 'fps' and 'wrist_pose')"
            )
        tips = check_array(w, "fingertips", self.fingertips, ("T", 5, 3), dims)
        obj = check_array(w, "object_pose", self.object_pose, ("T", 7), dims)
        wrist[:, 3:] = geo.quat_continuous(check_unit_quat(w, "wrist_pose", wrist[:, 3:]))
        obj[:, 3:] = geo.quat_continuous(check_unit_quat(w, "object_pose", obj[:, 3:]))
        for name in ("object_name", "source", "license", "processing", "wrist_frame"):
            if not isinstance(getattr(self, name), str):
                raise FormatError(f"{w}: field '{name}' must be a string, got {type(getattr(self, name)).__name__}")
        if not self.object_name.strip():
            raise FormatError(f"{w}: field 'object_name' must not be empty")
        if self.wrist_frame not in WRIST_FRAMES:
            raise FormatError(f"{w}: field 'wrist_frame' is {self.wrist_frame!r}, expected one of {list(WRIST_FRAMES)}")
        table = float(check_array(w, "table_height", self.table_height, ()))
        kp = None
        if self.right_keypoints is not None:
            kp = check_array(w, "right_keypoints", self.right_keypoints, ("T", 21, 3), dims)
            derived = kp[:, FINGERTIP_KEYPOINTS, :]
            err = np.abs(derived - tips).max()
            if err > 1e-6:
                raise FormatError(
                    f"{w}: field 'fingertips' differs from right_keypoints[:, {list(FINGERTIP_KEYPOINTS)}] "
                    f"by {err:.3g} m (limit 1e-06); build the demo with Demo.from_keypoints"
                )
            if self.wrist_frame == "palm":
                palm = palm_frame_from_keypoints(kp, where=w)
                perr = np.abs(palm[:, :3] - wrist[:, :3]).max()
                rerr = geo.quat_angle(palm[:, 3:], wrist[:, 3:]).max()
                if perr > 1e-6 or rerr > 1e-6:
                    raise FormatError(
                        f"{w}: field 'wrist_pose' differs from the palm frame of right_keypoints by "
                        f"{perr:.3g} m / {rerr:.3g} rad (limit 1e-06); build the demo with Demo.from_keypoints"
                    )
        verts = faces = None
        if (self.object_vertices is None) != (self.object_faces is None):
            raise FormatError(f"{w}: fields 'object_vertices' and 'object_faces' must be given together")
        if self.object_vertices is not None:
            verts, faces = _check_mesh(w, "object_vertices", "object_faces", self.object_vertices,
                                       self.object_faces, dims, "V", "F")
        s = object.__setattr__
        s(self, "fps", float(fps))
        s(self, "table_height", table)
        for name, arr in (("wrist_pose", wrist), ("fingertips", tips), ("object_pose", obj),
                          ("right_keypoints", kp), ("object_vertices", verts), ("object_faces", faces)):
            s(self, name, readonly(arr))

    # --- construction -----------------------------------------------------------------

    @classmethod
    def from_keypoints(
        cls,
        right_keypoints: np.ndarray,
        *,
        fps: float,
        object_pose: np.ndarray,
        object_name: str,
        object_vertices: np.ndarray | None = None,
        object_faces: np.ndarray | None = None,
        table_height: float = 0.0,
        source: str = "",
        license: str = "",
        processing: str = "",
    ) -> Demo:
        """A demo whose wrist pose (palm frame) and fingertips are derived from MANO-21 keypoints."""
        kp = check_array(_WHERE, "right_keypoints", right_keypoints, ("T", 21, 3), min_len={"T": 2})
        return cls(
            fps=fps,
            wrist_pose=palm_frame_from_keypoints(kp),
            fingertips=kp[:, FINGERTIP_KEYPOINTS, :],
            object_pose=object_pose,
            object_name=object_name,
            table_height=table_height,
            right_keypoints=kp,
            object_vertices=object_vertices,
            object_faces=object_faces,
            source=source,
            license=license,
            processing=processing,
            wrist_frame="palm",
        )

    # --- derived ----------------------------------------------------------------------

    @property
    def n_frames(self) -> int:
        """T, the number of frames."""
        return int(self.wrist_pose.shape[0])

    @property
    def times(self) -> np.ndarray:
        """Frame times (T,) [s]: ``k / fps``, counted from the first frame."""
        return np.arange(self.n_frames) / self.fps

    @property
    def duration(self) -> float:
        """``T / fps`` [s]: each frame stands for 1/fps (the last frame is at ``duration - 1/fps``)."""
        return self.n_frames / self.fps

    @property
    def has_mesh(self) -> bool:
        return self.object_vertices is not None

    @functools.cached_property
    def content_hash(self) -> str:
        """sha256 (hex) of everything retargeting depends on.

        Covers fps, wrist/fingertip/object trajectories, keypoints, mesh, table height,
        object name and wrist frame; not ``source``/``license``/``processing`` (text notes).
        Equal for a demo and the same demo saved and loaded again.
        """
        return hash_entries({
            "kind": "spider-deploy/demo-hash/1",
            "fps": np.float64(self.fps),
            "wrist_pose": self.wrist_pose,
            "fingertips": self.fingertips,
            "object_pose": self.object_pose,
            "object_name": self.object_name,
            "table_height": np.float64(self.table_height),
            "right_keypoints": self.right_keypoints,
            "object_vertices": self.object_vertices,
            "object_faces": self.object_faces,
            "wrist_frame": self.wrist_frame,
        })

    def resample(self, fps: float) -> Demo:
        """The same demo on a new clock ``k / fps`` covering ``[0, times[-1]]``.

        Positions and keypoints are interpolated linearly, rotations by slerp. With
        keypoints, the wrist pose and fingertips are derived again from the resampled
        keypoints (so the demo stays self-consistent).
        """
        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise FormatError(f"{_WHERE}.resample: fps {fps!r} must be a finite number > 0")
        t = self.times
        tn = geo.resample_times(0.0, float(t[-1]), 1.0 / fps)
        if tn.size < 2:
            raise FormatError(f"{_WHERE}.resample: {fps:g} fps leaves {tn.size} frame(s) of {t[-1]:.3f} s; need 2")
        obj = geo.interpolate_poses(t, self.object_pose, tn)
        note = f"resampled from {self.fps:g} to {fps:g} fps (positions linear, rotations slerp)"
        processing = (self.processing + "\n" if self.processing else "") + note
        common = dict(
            fps=float(fps), object_pose=obj, object_name=self.object_name,
            object_vertices=self.object_vertices, object_faces=self.object_faces,
            table_height=self.table_height, source=self.source, license=self.license,
            processing=processing,
        )
        if self.right_keypoints is not None and self.wrist_frame == "palm":
            kp = geo.interpolate_linear(t, self.right_keypoints, tn)
            return Demo.from_keypoints(kp, **common)  # type: ignore[arg-type]
        kp_or_none = None if self.right_keypoints is None else geo.interpolate_linear(t, self.right_keypoints, tn)
        tips = (kp_or_none[:, FINGERTIP_KEYPOINTS] if kp_or_none is not None
                else geo.interpolate_linear(t, self.fingertips, tn))
        return Demo(wrist_pose=geo.interpolate_poses(t, self.wrist_pose, tn), fingertips=tips,
                    right_keypoints=kp_or_none, wrist_frame=self.wrist_frame, **common)  # type: ignore[arg-type]


# --- HOI-npz v1 -----------------------------------------------------------------------


def load_hoi_npz(path: PathLike, object_index: int = 0) -> Demo:
    """Load a HOI-npz v1 file; the right hand and object ``object_index`` become a :class:`Demo`.

    Every key of the format is validated (also those of the other objects and the left
    hand): the format string, fps > 0, shapes and one shared T, finite values, unit
    quaternions (within 1e-3, then renormalised), integer faces within range, non-empty
    meshes, string fields. Unknown keys are ignored. Raises :class:`FormatError`.
    """
    with NpzReader(path, caps=LIMITS) as r:
        w = r.where
        r.expect_format(HOI_FORMAT)
        dims = Dims()
        fps = _check_fps(w, "fps", r.scalar("fps", positive=True))
        kp = r.array_or_none("right_keypoints", ("T", 21, 3), dims, min_len={"T": 2})
        r.array_or_none("left_keypoints", ("T", 21, 3), dims, min_len={"T": 2})
        pose = r.array("object_pose", ("K", "T", 7), dims, min_len={"K": 1, "T": 2})
        check_unit_quat(w, "object_pose", pose[..., 3:])
        K = int(pose.shape[0])
        names = r.names("object_names", count=K)
        meshes = []
        for k in range(K):
            r.bound({f"object_{k}_vertices": (f"V{k}", 3), f"object_{k}_faces": (f"F{k}", 3)})
            V = r.raw(f"object_{k}_vertices")
            F = r.raw(f"object_{k}_faces")
            meshes.append(_check_mesh(w, f"object_{k}_vertices", f"object_{k}_faces", V, F, dims, f"V{k}", f"F{k}"))
        table = r.scalar("table_height")
        source = r.string("source")
        lic = r.string("license")
        processing = r.string_or("processing", "")
    if kp is None:
        raise FormatError(f"{w}: field 'right_keypoints' is missing: spider-deploy retargets a right hand")
    if not (isinstance(object_index, (int, np.integer)) and 0 <= object_index < K):
        raise FormatError(f"{w}: object_index {object_index!r} is out of range: the file has {K} object(s) {list(names)}")
    V, F = meshes[object_index]
    try:
        return Demo.from_keypoints(
            kp, fps=fps, object_pose=pose[object_index], object_name=names[object_index],
            object_vertices=V, object_faces=F, table_height=table,
            source=source, license=lic, processing=processing,
        )
    except FormatError as err:
        raise FormatError(f"{w}: {err}") from err


def save_hoi_npz(demo: Demo, path: PathLike) -> pathlib.Path:
    """Write ``demo`` as HOI-npz v1 (one object), atomically. Returns the path.

    HOI-npz stores keypoints, not wrist poses, so the demo needs ``right_keypoints`` and a
    mesh; a demo from a SPIDER file cannot be written (:class:`FormatError`).
    """
    if not isinstance(demo, Demo):
        raise FormatError(f"save_hoi_npz: expected a Demo, got {type(demo).__name__}")
    if demo.right_keypoints is None or demo.wrist_frame != "palm":
        raise FormatError(f"{pathlib.Path(path).name}: HOI-npz v1 needs right_keypoints (MANO-21); this demo has none")
    if not demo.has_mesh:
        raise FormatError(f"{pathlib.Path(path).name}: HOI-npz v1 needs the object mesh; this demo has none")
    entries = {
        "format": HOI_FORMAT,
        "fps": np.float64(demo.fps),
        "right_keypoints": demo.right_keypoints,
        "object_pose": demo.object_pose[None],
        "object_names": [demo.object_name],
        "object_0_vertices": demo.object_vertices,
        "object_0_faces": np.asarray(demo.object_faces, dtype=np.int32),
        "table_height": np.float64(demo.table_height),
        "source": demo.source,
        "license": demo.license,
    }
    if demo.processing:
        entries["processing"] = demo.processing
    return write_npz_atomic(path, entries)


# --- SPIDER trajectory_keypoints.npz ---------------------------------------------------


def load_obj_mesh(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) int32 of a Wavefront OBJ file (polygons fanned)."""
    from spider_deploy.files import open_input_file

    p = pathlib.Path(path)
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    with open_input_file(p, what="mesh", max_bytes=MAX_OBJ_BYTES) as f:
        try:
            text = f.read().decode("utf-8", errors="replace")
        except OSError as err:
            raise FormatError(f"{p}: cannot read mesh ({err})") from err
    for ln, line in enumerate(text.splitlines(), 1):
        if len(verts) > MAX_VERTICES or len(faces) > MAX_FACES:
            raise FormatError(f"{p.name}: more than {MAX_VERTICES} vertices or {MAX_FACES} triangles (the limits)")
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(c) for c in parts[1:4]])
                if len(verts[-1]) != 3:
                    raise ValueError("vertex needs 3 coordinates")
            elif parts[0] == "f":
                idx = []
                for tok in parts[1:]:
                    i = int(tok.split("/")[0])
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                if len(idx) < 3:
                    raise ValueError("face needs 3 vertices")
                faces.extend([idx[0], idx[j], idx[j + 1]] for j in range(1, len(idx) - 1))
        except ValueError as err:
            raise FormatError(f"{p.name}: line {ln}: {err}: {line.strip()!r}") from err
    V, F = _check_mesh(p.name, "vertices", "faces", np.array(verts).reshape(-1, 3),
                       np.array(faces, dtype=np.int64).reshape(-1, 3), Dims(), "V", "F")
    return V, F


def load_spider_keypoints(
    path: PathLike,
    *,
    fps: float,
    mesh: PathLike | tuple[np.ndarray, np.ndarray] | None = None,
    object_name: str | None = None,
    table_height: float = 0.0,
    source: str | None = None,
    license: str = "unknown (SPIDER processed data; see the original dataset)",
) -> Demo:
    """Load SPIDER's ``trajectory_keypoints.npz`` layout (right hand) as a :class:`Demo`.

    ``fps``: the file's frame rate (it is not stored there). ``mesh``: an OBJ path or a
    ``(vertices, faces)`` pair in the object frame, optional. Fingertip orientations in
    ``qpos_finger_right`` are validated and then dropped (retargeting uses positions).
    The wrist pose is kept in SPIDER's convention (``wrist_frame == "spider"``).
    """
    p = pathlib.Path(path)
    w = p.name
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.floating)) or not np.isfinite(fps) or fps <= 0:
        raise FormatError(f"{w}: fps {fps!r} must be a finite number > 0 (SPIDER files do not store it)")
    _check_fps(w, "fps", float(fps))
    with NpzReader(p, caps=LIMITS) as r:
        dims = Dims()
        wrist = r.array("qpos_wrist_right", ("T", 7), dims, min_len={"T": 2})
        fingers = r.array("qpos_finger_right", ("T", 5, 7), dims)
        obj = r.array("qpos_obj_right", ("T", 7), dims)
    check_unit_quat(w, "qpos_wrist_right", wrist[:, 3:])
    check_unit_quat(w, "qpos_finger_right", fingers[..., 3:])
    check_unit_quat(w, "qpos_obj_right", obj[:, 3:])
    V = F = None
    if mesh is not None:
        if isinstance(mesh, (str, os.PathLike)):
            V, F = load_obj_mesh(mesh)
            object_name = object_name or pathlib.Path(mesh).stem
        elif isinstance(mesh, Sequence) and len(mesh) == 2:
            V, F = _check_mesh(w, "mesh vertices", "mesh faces", mesh[0], mesh[1], Dims(), "V", "F")
        else:
            raise FormatError(f"{w}: mesh must be an OBJ path or a (vertices, faces) pair, got {type(mesh).__name__}")
    try:
        return Demo(
            fps=float(fps), wrist_pose=wrist, fingertips=fingers[..., :3], object_pose=obj,
            object_name=object_name or "object", table_height=table_height,
            object_vertices=V, object_faces=F,
            source=source or f"SPIDER trajectory_keypoints layout: {p.name}", license=license,
            processing=f"loaded from SPIDER keypoints ({p.name}) at an assumed {float(fps):g} fps",
            wrist_frame="spider",
        )
    except FormatError as err:
        raise FormatError(f"{w}: {err}") from err


def load_demo(
    path: PathLike,
    *,
    object_index: int = 0,
    fps: float | None = None,
    mesh: PathLike | tuple[np.ndarray, np.ndarray] | None = None,
) -> Demo:
    """Load a demo from either layout, chosen by content.

    A file with a ``format`` field must be HOI-npz v1 (``object_index`` applies); a file
    with ``qpos_wrist_right`` is SPIDER's layout and needs ``fps`` (``mesh`` optional).
    """
    from spider_deploy.formats.sniff import file_kind

    w = pathlib.Path(path).name
    kind = file_kind(path)
    if kind == "demo-hoi":
        if fps is not None or mesh is not None:
            raise FormatError(f"{w}: fps and mesh are read from a HOI-npz file, do not pass them")
        return load_hoi_npz(path, object_index=object_index)
    if kind == "demo-spider":
        if fps is None:
            raise FormatError(f"{w}: a SPIDER keypoints file stores no frame rate: pass fps (--fps)")
        return load_spider_keypoints(path, fps=fps, mesh=mesh)
    raise FormatError(
        f"{w}: is {kind}, not a demo: expected HOI-npz v1 ('format' == {HOI_FORMAT!r}) "
        "or SPIDER keypoints ('qpos_wrist_right', 'qpos_finger_right', 'qpos_obj_right')"
    )
