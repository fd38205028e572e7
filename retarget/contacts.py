"""Contacts in the human demo: per fingertip, when it touches the object and where.

Per frame, the signed distance of each human fingertip to the object mesh (negative
inside; :class:`retarget.mesh.MeshSDF`, exact, sign by pseudo-normals of the closed mesh)
is thresholded, then **debounced**: gaps shorter than ``min_off`` are closed first, then
contacts shorter than ``min_on`` are dropped (brief, spurious touches). The contact point
of a fingertip is the mean of its closest surface points **in the object frame** over its
contact frames, projected back onto the surface (``points_obj``), with the outward normal
there; :attr:`HumanContacts.segments` lists every contact interval with its own point.

The human fingers (thumb→pinky) map to the robot fingertips by name
(:data:`retarget.kinematic.HUMAN_FINGER_OF_TIP`: thumb → ``thumb_tip``, index, middle,
ring; the pinky is not used: the Allegro has no fourth finger).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retarget.mesh import MeshSDF
from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError, FormatError

__all__ = [
    "ContactConfig",
    "ContactSegment",
    "HumanContacts",
    "debounce",
    "extract_contacts",
    "flags_on_clock",
    "robot_contacts",
]

FINGERS = ("thumb", "index", "middle", "ring", "pinky")


@dataclass(frozen=True)
class ContactConfig:
    """Contact detection on the human fingertips.

    Attributes:
        threshold: a fingertip touches when its signed distance is below this [m].
        min_on: contacts shorter than this are dropped [s].
        min_off: gaps shorter than this inside a contact are closed [s].
        table_clearance: a contact point must stay this high above the table [m] during its
            contact (a robot fingertip cannot reach under an object standing on the table);
            a point that does not is replaced by the nearest surface point that does.
    """

    threshold: float = 0.015
    min_on: float = 0.15
    min_off: float = 0.15
    table_clearance: float = 0.02

    def __post_init__(self) -> None:
        for k in ("threshold", "min_on", "min_off", "table_clearance"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"ContactConfig.{k} must be >= 0, got {getattr(self, k)}")


@dataclass(frozen=True, eq=False)
class ContactSegment:
    """One debounced contact of one finger: frames ``start`` .. ``stop - 1``."""

    finger: str
    start: int
    stop: int
    point_obj: np.ndarray  # (3,) mean contact point on the surface, object frame [m]
    normal_obj: np.ndarray  # (3,) outward normal there


@dataclass(frozen=True, eq=False)
class HumanContacts:
    """Contacts of the five human fingertips over the demo's T frames.

    Attributes:
        fingers: ``("thumb", "index", "middle", "ring", "pinky")``.
        times: (T,) [s].
        distance: (T, 5) signed fingertip–surface distance [m] (negative inside).
        closest_obj: (T, 5, 3) closest surface point, object frame [m].
        normal_obj: (T, 5, 3) outward surface normal there.
        raw: (T, 5) distance below threshold; flags: (T, 5) after debouncing.
        points_obj: (5, 3) mean contact point per finger (object frame), NaN if none.
        normals_obj: (5, 3) outward normal at ``points_obj``, NaN if none.
        segments: every debounced contact interval.
        config: the detection settings.
    """

    fingers: tuple[str, ...]
    times: np.ndarray
    distance: np.ndarray
    closest_obj: np.ndarray
    normal_obj: np.ndarray
    raw: np.ndarray
    flags: np.ndarray
    points_obj: np.ndarray
    normals_obj: np.ndarray
    segments: tuple[ContactSegment, ...]
    config: ContactConfig

    def finger_index(self, name: str) -> int:
        if name not in self.fingers:
            raise ConfigError(f"unknown finger {name!r}; valid: {list(self.fingers)}")
        return self.fingers.index(name)

    def summary(self) -> dict:
        """Plain-data summary (JSON-ready): per finger, contact time and point."""
        dt = float(np.median(np.diff(self.times))) if self.times.size > 1 else 0.0
        out = {}
        for i, f in enumerate(self.fingers):
            out[f] = {
                "contact_s": float(self.flags[:, i].sum() * dt),
                "segments": [(int(s.start), int(s.stop)) for s in self.segments if s.finger == f],
                "min_distance_m": float(self.distance[:, i].min()),
                "point_obj_m": None if np.isnan(self.points_obj[i, 0]) else self.points_obj[i].round(5).tolist(),
            }
        return out


def _runs(x: np.ndarray) -> list[tuple[int, int]]:
    """Intervals [start, stop) where the 1-D bool array is True."""
    d = np.diff(np.concatenate([[0], x.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist(), strict=True))


def debounce(raw: np.ndarray, fps: float, min_on: float, min_off: float) -> np.ndarray:
    """Debounced copy of contact flags ``raw`` (T,) or (T, K) on a clock of ``fps`` [Hz].

    First every gap (False run between two True runs) shorter than ``min_off`` [s] is
    filled, then every True run shorter than ``min_on`` [s] is removed.
    """
    raw = np.asarray(raw, dtype=bool)
    if not fps > 0:
        raise ConfigError(f"debounce: fps {fps} must be > 0")
    squeeze = raw.ndim == 1
    r = raw[:, None] if squeeze else raw
    out = r.copy()
    n_off = int(round(min_off * fps))
    n_on = int(round(min_on * fps))
    for k in range(r.shape[1]):
        col = out[:, k]
        runs = _runs(col)
        for (_a0, a1), (b0, _b1) in zip(runs[:-1], runs[1:], strict=True):
            if b0 - a1 < n_off:
                col[a1:b0] = True
        for a0, a1 in _runs(col):
            if a1 - a0 < n_on:
                col[a0:a1] = False
    return out[:, 0] if squeeze else out


def extract_contacts(demo, sdf: MeshSDF | None = None, config: ContactConfig | None = None) -> HumanContacts:
    """Contacts of the demo's five fingertips with its object mesh.

    Args:
        demo: a :class:`spider_deploy.formats.demo.Demo` with a mesh.
        sdf: a prebuilt :class:`MeshSDF` of the demo mesh (built if not given).
    """
    config = ContactConfig() if config is None else config
    if sdf is None:
        if not demo.has_mesh:
            raise FormatError("extract_contacts: the demo has no object mesh (fields 'object_vertices'/'object_faces')")
        sdf = MeshSDF(demo.object_vertices, demo.object_faces)
    T = demo.n_frames
    inv = geo.pose_inverse(demo.object_pose)  # (T, 7)
    tips_obj = geo.pose_apply(inv[:, None], demo.fingertips)  # (T, 5, 3)
    q = sdf.query(tips_obj.reshape(-1, 3))
    dist = q.distance.reshape(T, 5)
    closest = q.closest.reshape(T, 5, 3)
    normal = q.normal.reshape(T, 5, 3)
    raw = dist < config.threshold
    flags = debounce(raw, demo.fps, config.min_on, config.min_off)
    points = np.full((5, 3), np.nan)
    normals = np.full((5, 3), np.nan)
    segs = []
    zmin = float(demo.table_height) + config.table_clearance
    for i, f in enumerate(FINGERS):
        if flags[:, i].any():
            m = flags[:, i]
            p, n = _surface_mean(sdf, closest[m, i])
            points[i], normals[i] = _reachable(sdf, p, n, tips_obj[m, i].mean(0), demo.object_pose[m], zmin)
        for a, b in _runs(flags[:, i]):
            p, n = _surface_mean(sdf, closest[a:b, i])
            p, n = _reachable(sdf, p, n, tips_obj[a:b, i].mean(0), demo.object_pose[a:b], zmin)
            segs.append(ContactSegment(f, a, b, p, n))
    return HumanContacts(FINGERS, demo.times, dist, closest, normal, raw, flags, points, normals,
                         tuple(segs), config)


def _surface_mean(sdf: MeshSDF, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean of surface points projected back onto the surface, and the outward normal."""
    r = sdf.query(pts.mean(axis=0)[None])
    return r.closest[0], r.normal[0]


def _reachable(sdf: MeshSDF, p: np.ndarray, n: np.ndarray, tip_obj: np.ndarray, poses: np.ndarray,
               zmin: float) -> tuple[np.ndarray, np.ndarray]:
    """``p`` (object frame) if it stays above ``zmin`` in the world at every pose of
    ``poses`` (K, 7); else the surface point nearest to the human tip ``tip_obj`` among the
    mesh vertices that do (projected onto the surface), with its normal."""
    if geo.pose_apply(poses, p)[:, 2].min() >= zmin:
        return p, n
    z = geo.pose_apply(poses[:, None], sdf.vertices[None])[..., 2].min(axis=0)  # (V,)
    ok = np.nonzero(z >= zmin)[0]
    if ok.size == 0:
        return p, n
    j = ok[np.argmin(np.linalg.norm(sdf.vertices[ok] - tip_obj, axis=1))]
    r = sdf.query(sdf.vertices[j][None])
    return r.closest[0], r.normal[0]


def flags_on_clock(times: np.ndarray, flags: np.ndarray, new_times: np.ndarray) -> np.ndarray:
    """Contact flags (T, K) on frame ``times`` resampled to ``new_times`` (M,) by nearest frame."""
    times = np.asarray(times, float)
    new_times = np.asarray(new_times, float)
    idx = np.clip(np.searchsorted(times, new_times, side="left"), 1, len(times) - 1)
    left = times[idx - 1]
    right = times[idx]
    idx = np.where(np.abs(new_times - left) <= np.abs(right - new_times), idx - 1, idx)
    return np.asarray(flags)[idx]


def robot_contacts(contacts: HumanContacts, tip_names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Human contacts mapped to the robot fingertips ``tip_names`` (spec order).

    Returns flags (T, n_tips) bool, points_obj (n_tips, 3) and normals_obj (n_tips, 3).
    A fingertip whose finger never touches gets the surface point of its closest approach,
    so the arrays stay finite (its flag is never on, so guidance ignores it).
    """
    from retarget.kinematic import HUMAN_FINGER_OF_TIP

    missing = [t for t in tip_names if t not in HUMAN_FINGER_OF_TIP]
    if missing:
        raise ConfigError(f"robot_contacts: no human finger for tip(s) {missing}; known: {list(HUMAN_FINGER_OF_TIP)}")
    cols = [HUMAN_FINGER_OF_TIP[t] for t in tip_names]
    flags = contacts.flags[:, cols]
    pts = contacts.points_obj[cols].copy()
    nrm = contacts.normals_obj[cols].copy()
    for k, c in enumerate(cols):
        if np.isnan(pts[k, 0]):
            t = int(np.argmin(contacts.distance[:, c]))
            pts[k] = contacts.closest_obj[t, c]
            nrm[k] = contacts.normal_obj[t, c]
    return flags, pts, nrm
