"""MuJoCo model geometry -> static Rerun entities, then body poses per frame.

The geometry of every body is logged **once**, statically, in the body's own frame
(``world/scene/<body>/<geom>``, with the geom's fixed pose in the body as a static
transform). Per frame only the body transforms ``world/scene/<body>`` change, sent as
columns (``rr.send_columns``), so a recording of a long trajectory stays small.
Bodies welded to the world (table, fixed base) get one static transform.

Geometry kinds: plane, sphere, capsule, ellipsoid, cylinder, box (Rerun primitives) and
mesh (``rr.Mesh3D`` with per-vertex normals). Height fields and SDF geoms are skipped
and counted in :class:`SceneStats`.

Which geoms: ``geoms="auto"`` logs, per body, its visual-only geoms (``contype ==
conaffinity == 0``) when it has any, else all its geoms (e.g. an object that only has
convex collision pieces); ``"visual"``, ``"collision"`` and ``"all"`` force a choice.
Geoms with alpha 0 are never logged.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
import rerun as rr

from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.geometry import quat_to_matrix, wxyz_to_xyzw
from spider_deploy.viz.rr_util import TIMELINE_EPISODE, entity_name, time_column

__all__ = ["SceneLogger", "SceneStats", "model_focus", "vertex_normals"]

_GEOM_CHOICES = ("auto", "visual", "collision", "all")
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
_PLANE_INF_HALF = 1.0  # [m] half extent drawn for an infinite plane (size 0)
_PLANE_THICK = 0.0005  # [m] half thickness of the slab drawn for a plane
_SOLID = rr.components.FillMode.Solid
# Rerun archetype that draws each MuJoCo primitive (one batch per archetype and body)
_BATCH = {"plane": rr.Boxes3D, "box": rr.Boxes3D, "sphere": rr.Ellipsoids3D, "ellipsoid": rr.Ellipsoids3D,
          "capsule": rr.Capsules3D, "cylinder": rr.Cylinders3D}


@dataclass
class SceneStats:
    """What :meth:`SceneLogger.log_static` wrote."""

    bodies: int = 0
    geoms: Counter = field(default_factory=Counter)  # by kind name
    skipped: list[str] = field(default_factory=list)  # "geom <name>: <why>"
    mesh_vertices: int = 0
    mesh_faces: int = 0


def _name(model: mujoco.MjModel, obj: mujoco.mjtObj, i: int, fallback: str) -> str:
    n = mujoco.mj_id2name(model, obj, i)
    return n if n else f"{fallback}{i}"


def model_focus(model: mujoco.MjModel) -> tuple[np.ndarray, float]:
    """(centre (3,) [m], radius [m]) of a model's bodies at ``qpos0`` (MuJoCo's
    ``stat.center`` / ``stat.extent``), for :func:`~spider_deploy.viz.rr_util.make_blueprint`."""
    return np.asarray(model.stat.center, dtype=np.float64).copy(), float(max(model.stat.extent, 0.05)) * 0.6


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    n = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(n > 0, n, 1.0)


class SceneLogger:
    """Logs one MuJoCo model's geometry and its body poses to Rerun.

    ``model``: the scene (robot + table + object) the trajectory was computed in.
    ``root``: entity path of the scene (default ``world/scene``). ``geoms``: see the
    module docstring. ``alpha``: opacity multiplier (e.g. 0.3 for a "ghost" copy of
    the reference trajectory under another root).

    Names, not indices: bodies and joints are resolved by name once here.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        root: str = "world/scene",
        geoms: str = "auto",
        alpha: float = 1.0,
    ) -> None:
        if geoms not in _GEOM_CHOICES:
            raise ConfigError(f"SceneLogger geoms={geoms!r}; valid: {list(_GEOM_CHOICES)}")
        if not 0.0 < alpha <= 1.0:
            raise ConfigError(f"SceneLogger alpha {alpha}: must be in (0, 1]")
        self.model = model
        self.root = root.strip("/")
        self.geoms = geoms
        self.alpha = float(alpha)
        self._data = mujoco.MjData(model)
        self.body_names = [_name(model, mujoco.mjtObj.mjOBJ_BODY, b, "body") for b in range(model.nbody)]
        self.body_paths = [f"{self.root}/{entity_name(n)}" for n in self.body_names]
        # A body moves iff it is not welded to the world or is a mocap body.
        weld = np.asarray(model.body_weldid)
        mocap = np.asarray(model.body_mocapid) >= 0
        self.dynamic = (weld != 0) | mocap
        self.dynamic[0] = False
        self._selected = self._select_geoms()

    # --- geometry ------------------------------------------------------------------

    def _select_geoms(self) -> dict[int, list[int]]:
        m = self.model
        visual = (np.asarray(m.geom_contype) == 0) & (np.asarray(m.geom_conaffinity) == 0)
        out: dict[int, list[int]] = {}
        for b in range(m.nbody):
            ids = [g for g in np.flatnonzero(np.asarray(m.geom_bodyid) == b) if m.geom_rgba[g, 3] > 0]
            if self.geoms == "visual":
                ids = [g for g in ids if visual[g]]
            elif self.geoms == "collision":
                ids = [g for g in ids if not visual[g]]
            elif self.geoms == "auto" and any(visual[g] for g in ids):
                ids = [g for g in ids if visual[g]]
            if ids:
                out[b] = [int(g) for g in ids]
        return out

    def _rgba(self, g: int) -> np.ndarray:
        m = self.model
        rgba = np.asarray(m.geom_rgba[g], dtype=np.float32).copy()
        mat = int(m.geom_matid[g])
        if mat >= 0 and np.allclose(rgba, _DEFAULT_RGBA):
            rgba = np.asarray(m.mat_rgba[mat], dtype=np.float32).copy()
        rgba[3] *= self.alpha
        return np.clip(np.round(rgba * 255), 0, 255).astype(np.uint8)

    def _mesh_archetype(self, g: int, stats: SceneStats):
        m = self.model
        mid = int(m.geom_dataid[g])
        if mid < 0:
            stats.skipped.append(f"geom {_name(m, mujoco.mjtObj.mjOBJ_GEOM, g, 'geom')}: mesh without data")
            return None
        va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        fa, fnum = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
        v = np.asarray(m.mesh_vert[va:va + vn], dtype=np.float32)
        f = np.asarray(m.mesh_face[fa:fa + fnum], dtype=np.uint32)
        stats.mesh_vertices += vn
        stats.mesh_faces += fnum
        return rr.Mesh3D(vertex_positions=v, triangle_indices=f,
                         vertex_normals=vertex_normals(v, f.astype(np.int64)), albedo_factor=self._rgba(g))

    def _primitives(self, gids: list[int], stats: SceneStats) -> tuple[list, list[int]]:
        """One batched archetype per primitive kind of a body (instances placed in the body
        frame, labelled with the geom names); returns (archetypes, mesh geom ids)."""
        m = self.model
        G = mujoco.mjtGeom
        kinds: dict[type, dict[str, list]] = {}
        meshes: list[int] = []

        def add(kind: str, **fields) -> None:
            stats.geoms[kind] += 1
            d = kinds.setdefault(_BATCH[kind], {})
            for k, v in fields.items():
                d.setdefault(k, []).append(v)

        for g in gids:
            t = mujoco.mjtGeom(int(m.geom_type[g]))
            size = np.asarray(m.geom_size[g], dtype=np.float64)
            pos = np.asarray(m.geom_pos[g], dtype=np.float64)
            qw = np.asarray(m.geom_quat[g], dtype=np.float64)
            rot = quat_to_matrix(qw)
            common = dict(quaternions=wxyz_to_xyzw(qw), colors=self._rgba(g),
                          labels=_name(m, mujoco.mjtObj.mjOBJ_GEOM, g, "geom"))
            if t == G.mjGEOM_PLANE:
                hx = size[0] if size[0] > 0 else _PLANE_INF_HALF
                hy = size[1] if size[1] > 0 else _PLANE_INF_HALF
                # a thin slab whose top face is the plane
                add("plane", centers=pos + rot @ [0, 0, -_PLANE_THICK], half_sizes=[hx, hy, _PLANE_THICK], **common)
            elif t == G.mjGEOM_BOX:
                add("box", centers=pos, half_sizes=size, **common)
            elif t == G.mjGEOM_SPHERE:
                add("sphere", centers=pos, half_sizes=[size[0]] * 3, **common)
            elif t == G.mjGEOM_ELLIPSOID:
                add("ellipsoid", centers=pos, half_sizes=size, **common)
            elif t == G.mjGEOM_CAPSULE:
                # MuJoCo: centred, half-length size[1] along z; Rerun: from the origin along +z
                add("capsule", translations=pos + rot @ [0, 0, -size[1]], lengths=2 * size[1], radii=size[0],
                    **common)
            elif t == G.mjGEOM_CYLINDER:
                add("cylinder", centers=pos, lengths=2 * size[1], radii=size[0], **common)
            elif t == G.mjGEOM_MESH:
                meshes.append(g)
            else:
                stats.skipped.append(f"geom {_name(m, mujoco.mjtObj.mjOBJ_GEOM, g, 'geom')}: type {t.name} not drawn")
        archs = [cls(**f, fill_mode=_SOLID, show_labels=False) for cls, f in kinds.items()]
        return archs, meshes

    def log_static(self, rec: rr.RecordingStream) -> SceneStats:
        """Log every selected geom once (static) and the static transforms of fixed bodies.

        Per body: ``<body>/primitives`` holds all its primitive geoms (one batched archetype
        per kind, labelled with the geom names; boxes and planes share one ``Boxes3D``,
        spheres and ellipsoids one ``Ellipsoids3D``), and each mesh geom is its own entity
        ``<body>/<geom>`` with the geom's pose as a static transform. Few entities keep
        the file small (each static chunk carries its own schema).
        """
        m, d = self.model, self._data
        mujoco.mj_forward(m, d)  # default pose for bodies welded to the world
        stats = SceneStats()
        for b, gids in self._selected.items():
            stats.bodies += 1
            body = self.body_paths[b]
            archs, meshes = self._primitives(gids, stats)
            if archs:
                rec.log(f"{body}/primitives", *archs, static=True)
            for g in meshes:
                arch = self._mesh_archetype(g, stats)
                if arch is None:
                    continue
                stats.geoms["mesh"] += 1
                rec.log(f"{body}/{entity_name(_name(m, mujoco.mjtObj.mjOBJ_GEOM, g, 'geom'))}",
                        rr.Transform3D(translation=m.geom_pos[g], quaternion=rr.Quaternion(xyzw=wxyz_to_xyzw(m.geom_quat[g]))),
                        arch, static=True)
        for b in range(m.nbody):
            if not self.dynamic[b] and b in self._selected:
                rec.log(self.body_paths[b], rr.Transform3D(translation=d.xpos[b],
                                                            quaternion=rr.Quaternion(xyzw=wxyz_to_xyzw(d.xquat[b]))), static=True)
        return stats

    # --- trajectories ----------------------------------------------------------------

    def qpos_from(
        self,
        joint_names: Sequence[str],
        q: np.ndarray,
        *,
        free_bodies: Mapping[str, np.ndarray] | None = None,
        base_qpos: np.ndarray | None = None,
    ) -> np.ndarray:
        """Full ``qpos`` trajectory ``(N, nq)`` from named joint values.

        ``q`` ``(N, len(joint_names))`` [rad or m] goes to those (hinge/slide) joints;
        ``free_bodies`` maps a body name to its pose track ``(N, 7)`` (xyz, wxyz) for
        that body's free joint (e.g. the object). Other coordinates keep ``base_qpos``
        (default ``model.qpos0``).
        """
        m = self.model
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != len(joint_names):
            raise FormatError(f"q: expected shape (N, {len(joint_names)}), got {q.shape}")
        n = q.shape[0]
        base = np.asarray(m.qpos0 if base_qpos is None else base_qpos, dtype=np.float64)
        qpos = np.tile(base, (n, 1))
        valid = [_name(m, mujoco.mjtObj.mjOBJ_JOINT, j, "joint") for j in range(m.njnt)]
        for k, jn in enumerate(joint_names):
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jn)
            if jid < 0:
                raise ConfigError(f"joint {jn!r} not in the model; valid: {valid}")
            if int(m.jnt_type[jid]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise ConfigError(f"joint {jn!r}: only hinge/slide joints take a scalar value")
            qpos[:, m.jnt_qposadr[jid]] = q[:, k]
        for bname, pose in (free_bodies or {}).items():
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, bname)
            if bid < 0:
                raise ConfigError(f"body {bname!r} not in the model; valid: {self.body_names}")
            jids = [j for j in range(m.njnt) if m.jnt_bodyid[j] == bid and int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)]
            if not jids:
                raise ConfigError(f"body {bname!r} has no free joint")
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (n, 7):
                raise FormatError(f"pose of body {bname!r}: expected shape ({n}, 7), got {pose.shape}")
            a = m.jnt_qposadr[jids[0]]
            qpos[:, a:a + 7] = pose
        return qpos

    def body_poses(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics of a ``(N, nq)`` trajectory -> ``xpos (N, nbody, 3)``, ``xquat (N, nbody, 4)`` (wxyz)."""
        m, d = self.model, self._data
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.ndim != 2 or qpos.shape[1] != m.nq:
            raise FormatError(f"qpos: expected shape (N, {m.nq}), got {qpos.shape}")
        n = qpos.shape[0]
        xpos = np.empty((n, m.nbody, 3))
        xquat = np.empty((n, m.nbody, 4))
        for i in range(n):
            d.qpos[:] = qpos[i]
            mujoco.mj_kinematics(m, d)
            xpos[i] = d.xpos
            xquat[i] = d.xquat
        return xpos, xquat

    def log_poses(
        self,
        rec: rr.RecordingStream,
        times: np.ndarray,
        qpos: np.ndarray | None = None,
        *,
        xpos: np.ndarray | None = None,
        xquat: np.ndarray | None = None,
        timeline: str = TIMELINE_EPISODE,
        extra_indexes: Sequence[rr.TimeColumn] = (),
    ) -> int:
        """Send the pose of every moving body at ``times`` ``(N,)`` [s] as columns.

        Give either ``qpos`` ``(N, nq)`` or precomputed ``xpos``/``xquat``. Returns the
        number of body columns sent.
        """
        times = np.asarray(times, dtype=np.float64)
        if qpos is not None:
            xpos, xquat = self.body_poses(qpos)
        if xpos is None or xquat is None:
            raise ConfigError("log_poses: give qpos or both xpos and xquat")
        if xpos.shape[0] != times.shape[0] or xquat.shape[0] != times.shape[0]:
            raise FormatError(f"times ({times.shape[0]}) and poses ({xpos.shape[0]}) differ in length")
        idx = [time_column(timeline, times), *extra_indexes]
        sent = 0
        for b in np.flatnonzero(self.dynamic):
            if b not in self._selected:
                continue
            rec.send_columns(self.body_paths[b], indexes=idx, columns=rr.Transform3D.columns(
                translation=xpos[:, b], quaternion=wxyz_to_xyzw(xquat[:, b], name=f"body {self.body_names[b]}")))
            sent += 1
        return sent

    def log_data(self, rec: rr.RecordingStream, data: mujoco.MjData) -> None:
        """Log the current pose of every moving body from a live ``MjData`` (at the stream's current time)."""
        for b in np.flatnonzero(self.dynamic):
            if b in self._selected:
                rec.log(self.body_paths[b], rr.Transform3D(translation=data.xpos[b],
                                                            quaternion=rr.Quaternion(xyzw=wxyz_to_xyzw(data.xquat[b]))))
