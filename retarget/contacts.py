"""Contacts in the human demo: per fingertip, when it touches the object and where.

Per frame, the signed distance of each human fingertip to the object mesh (negative
inside; :class:`spider_deploy.mesh.MeshSDF`, exact, sign by pseudo-normals of the closed mesh)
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

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.demo import FINGER_NAMES
from spider_deploy.mesh import MeshSDF

__all__ = [
    "ContactConfig",
    "ContactSegment",
    "GraspConfig",
    "HumanContacts",
    "RobotContacts",
    "debounce",
    "extract_contacts",
    "flags_on_clock",
    "robot_contacts",
    "robot_grasps",
]

FINGERS = FINGER_NAMES  # the human hand's fingers, in the demo format's order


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
        hold_while_lifted: while the object is in the air (its lowest point more than
            ``lift_threshold`` [m] above where it started), something holds it: every
            finger that touches it during such a stretch is flagged for the whole stretch
            (human estimates drift off the surface while carrying).
    """

    threshold: float = 0.006
    min_on: float = 0.2
    min_off: float = 0.15
    table_clearance: float = 0.02
    hold_while_lifted: bool = True
    lift_threshold: float = 0.01

    def __post_init__(self) -> None:
        for k in ("threshold", "min_on", "min_off", "table_clearance", "lift_threshold"):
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
    if config.hold_while_lifted:
        from retarget.evaluate import lowest_point_height

        z = lowest_point_height(demo.object_pose, sdf.vertices)
        lifted = z - z[0] > config.lift_threshold
        for a, b in _runs(lifted):
            for i in range(5):
                if flags[a:b, i].any():
                    flags[a:b, i] = True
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


# --- robot grasps ---------------------------------------------------------------------------


@dataclass(frozen=True)
class GraspConfig:
    """Adaptation of the human contact points into a robot grasp (:func:`robot_grasps`).

    Human fingertip estimates sink into the object and slide over it (DexMV: ~2 cm inside,
    ±2 cm along the surface while carrying), so their nearest surface points can all land on
    one face: a "grasp" that only pushes. For every grasp (a stretch with at least two robot
    fingertips in demo contact) one contact point per fingertip is chosen among the surface
    points within ``radius`` of the human fingertip (mean over the grasp), minimising

    * ``w_opposition`` · |n_thumb + n̂_fingers|²: the thumb pushes against the fingers;
    * ``w_axis`` · (distance of the fingers' centroid from the thumb's force line / ``scale``)²;
    * ``w_com`` · (distance of the object's centre of mass from that grasp axis / ``scale``)²;
    * ``w_align`` · Σ |n_finger − n̂_fingers|²: the fingers press the same way;
    * ``w_data`` · Σ (|p − p_human| / ``radius``)²: stay near the human contact;
    * ``w_spacing`` · Σ over finger pairs of (max(0, spacing − |p_i − p_j|) / spacing)²:
      robot fingers are wider apart than human ones (Allegro: 4.5 cm).

    by coordinate descent (deterministic). Without a thumb in the grasp only the data and
    spacing terms apply. Points must stay ``table_clearance`` above the table throughout.
    """

    enabled: bool = True
    radius: float = 0.04
    spacing: float = 0.03
    scale: float = 0.02
    w_opposition: float = 1.0
    w_axis: float = 0.5
    w_com: float = 0.1
    w_align: float = 0.3
    w_data: float = 0.3
    w_spacing: float = 1.0
    rounds: int = 8
    min_carry_frames: int = 5

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if isinstance(v, float) and not v >= 0:
                raise ConfigError(f"GraspConfig.{k} must be >= 0, got {v}")
        if self.radius <= 0 or self.spacing <= 0 or self.scale <= 0:
            raise ConfigError("GraspConfig.radius, spacing and scale must be > 0")


@dataclass(frozen=True, eq=False)
class RobotContacts:
    """Demo contacts mapped to the robot fingertips (demo frames, T rows).

    Attributes:
        tip_names: robot fingertip sites (spec order).
        flags: (T, n_tips) debounced demo contact of each robot fingertip.
        points_obj: (T, n_tips, 3) the contact point (object frame) each fingertip should
            hold at each frame; constant within a grasp.
        normals_obj: (T, n_tips, 3) outward surface normal there.
        point_obj, normal_obj: (n_tips, 3) the points of the longest grasp (fingertips
            outside it: their own longest contact), for the physics problem.
        grasps: per grasp: ``start``, ``stop`` (frames), ``tips``, ``energy`` before/after.
    """

    tip_names: tuple[str, ...]
    flags: np.ndarray
    points_obj: np.ndarray
    normals_obj: np.ndarray
    point_obj: np.ndarray
    normal_obj: np.ndarray
    grasps: tuple[dict, ...]


def _grasp_energy(P: np.ndarray, N: np.ndarray, H: np.ndarray, thumb: int | None, com: np.ndarray,
                  cfg: GraspConfig) -> np.ndarray:
    """Energies (C,) of C candidate grasps P, N (C, K, 3) with human points H (K, 3)."""
    K = P.shape[1]
    fingers = [k for k in range(K) if k != thumb]
    e = cfg.w_data * (np.sum((P - H[None]) ** 2, axis=(1, 2)) / cfg.radius ** 2)
    if len(fingers) >= 2:
        for i in range(len(fingers)):
            for j in range(i + 1, len(fingers)):
                dd = np.linalg.norm(P[:, fingers[i]] - P[:, fingers[j]], axis=1)
                e += cfg.w_spacing * (np.maximum(0.0, cfg.spacing - dd) / cfg.spacing) ** 2
    if thumb is not None and fingers:
        nf = N[:, fingers].mean(axis=1)
        nf = nf / np.maximum(np.linalg.norm(nf, axis=1, keepdims=True), 1e-9)
        nt = N[:, thumb]
        e += cfg.w_opposition * np.sum((nt + nf) ** 2, axis=1)
        if len(fingers) > 1:
            e += cfg.w_align * np.sum((N[:, fingers] - nf[:, None]) ** 2, axis=(1, 2))
        pf = P[:, fingers].mean(axis=1)
        pt = P[:, thumb]
        d_axis = np.linalg.norm(np.cross(pf - pt, nt), axis=1)
        e += cfg.w_axis * (d_axis / cfg.scale) ** 2
        ax = pf - pt
        ax = ax / np.maximum(np.linalg.norm(ax, axis=1, keepdims=True), 1e-9)
        d_com = np.linalg.norm(np.cross(com[None] - pt, ax), axis=1)
        e += cfg.w_com * (d_com / cfg.scale) ** 2
    return e


def _optimise_grasp(sdf: MeshSDF, H: np.ndarray, thumb: int | None, com: np.ndarray, allowed: np.ndarray,
                    cfg: GraspConfig) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Coordinate descent over surface vertices near each human point ``H`` (K, 3)."""
    V = sdf.vertices
    VN = sdf._vn  # angle-weighted vertex normals (outward)
    K = H.shape[0]
    cands = []
    for k in range(K):
        d = np.linalg.norm(V - H[k], axis=1)
        idx = np.nonzero((d <= cfg.radius) & allowed)[0]
        if idx.size == 0:  # nothing near: the allowed vertex nearest to the human point
            ok = np.nonzero(allowed)[0] if allowed.any() else np.arange(len(V))
            idx = ok[np.argsort(d[ok])[:1]]
        cands.append(idx)
    r0 = sdf.query(H)
    P = r0.closest.copy()
    N = r0.normal.copy()
    e0 = float(_grasp_energy(P[None], N[None], H, thumb, com, cfg)[0])
    e = e0
    for _ in range(cfg.rounds):
        changed = False
        for k in range(K):
            idx = cands[k]
            Pc = np.repeat(P[None], len(idx), axis=0)
            Nc = np.repeat(N[None], len(idx), axis=0)
            Pc[:, k] = V[idx]
            Nc[:, k] = VN[idx]
            ec = _grasp_energy(Pc, Nc, H, thumb, com, cfg)
            j = int(np.argmin(ec))
            if ec[j] < e - 1e-12:
                P[k], N[k], e = V[idx[j]], VN[idx[j]], float(ec[j])
                changed = True
        if not changed:
            break
    return P, N, e0, e


def robot_grasps(demo, contacts: HumanContacts, tip_names: tuple[str, ...], sdf: MeshSDF,
                 config: GraspConfig | None = None, com: np.ndarray | None = None) -> RobotContacts:
    """Robot fingertip contact points from the demo's contacts (see :class:`GraspConfig`).

    Args:
        demo: the demo (object poses, fingertips, table height).
        contacts: :func:`extract_contacts` of it.
        tip_names: robot fingertip sites; the human finger of each from
            :data:`retarget.kinematic.HUMAN_FINGER_OF_TIP`.
        sdf: the object's :class:`MeshSDF`.
        com: (3,) object centre of mass, object frame (default: the mesh vertices' mean).
    """
    from retarget.kinematic import HUMAN_FINGER_OF_TIP

    cfg = GraspConfig() if config is None else config
    flags, pts, nrm = robot_contacts(contacts, tip_names)
    T, K = flags.shape
    cols = [HUMAN_FINGER_OF_TIP[t] for t in tip_names]
    thumb = tip_names.index("thumb_tip") if "thumb_tip" in tip_names else None
    com = sdf.vertices.mean(axis=0) if com is None else np.asarray(com, float)
    inv = geo.pose_inverse(demo.object_pose)
    tips_obj = geo.pose_apply(inv[:, None], demo.fingertips[:, cols])  # (T, K, 3)
    P = np.repeat(pts[None], T, axis=0)
    N = np.repeat(nrm[None], T, axis=0)
    # single-finger contact segments first (their own points), grasps override below
    seg_len = np.zeros(K)
    for s in contacts.segments:
        for k, c in enumerate(cols):
            if contacts.fingers[c] == s.finger:
                P[s.start:s.stop, k] = s.point_obj
                N[s.start:s.stop, k] = s.normal_obj
    point = pts.copy()
    normal = nrm.copy()
    grasps = []
    moved = np.linalg.norm(demo.object_pose[:, :3] - demo.object_pose[0, :3], axis=1) > 0.01
    zmin = float(demo.table_height) + contacts.config.table_clearance
    for a, b in _runs(flags.sum(axis=1) >= 2):
        tips_in = [k for k in range(K) if flags[a:b, k].any()]
        H = np.empty((len(tips_in), 3))
        for i, k in enumerate(tips_in):
            on = flags[a:b, k].copy()
            carry = on & moved[a:b]
            use = carry if carry.sum() >= cfg.min_carry_frames else on
            H[i] = tips_obj[a:b][use, k].mean(axis=0)
        z = geo.pose_apply(demo.object_pose[a:b][:, None], sdf.vertices[None])[..., 2].min(axis=0)
        allowed = z >= zmin
        th = tips_in.index(thumb) if thumb in tips_in else None
        if cfg.enabled:
            Pg, Ng, e0, e1 = _optimise_grasp(sdf, H, th, com, allowed, cfg)
        else:
            r = sdf.query(H)
            Pg, Ng, e0, e1 = r.closest, r.normal, float("nan"), float("nan")
        for i, k in enumerate(tips_in):
            P[a:b, k] = Pg[i]
            N[a:b, k] = Ng[i]
            if flags[a:b, k].sum() > seg_len[k]:
                seg_len[k] = flags[a:b, k].sum()
                point[k], normal[k] = Pg[i], Ng[i]
        grasps.append({"start": int(a), "stop": int(b), "tips": [tip_names[k] for k in tips_in],
                       "energy_human": e0, "energy": e1,
                       "points_obj": {tip_names[k]: Pg[i].round(5).tolist() for i, k in enumerate(tips_in)}})
    return RobotContacts(tip_names=tuple(tip_names), flags=flags, points_obj=P, normals_obj=N, point_obj=point,
                         normal_obj=normal, grasps=tuple(grasps))
