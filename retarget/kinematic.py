"""Kinematic reference (IK): the robot configuration that follows the human hand, per frame.

This is the nominal control sequence of the physics optimizer and the **IK-only baseline**.
Everything runs on Pinocchio frame Jacobians, on one core (≥ 200 frames/s, see
``benchmarks/ik_speed.py``).

Layers:

* :class:`RobotKinematics` — a Pinocchio model of the robot with its named frames (palm,
  fingertips, flange) and the spec's joint order (names, never indices), limits read from
  :mod:`spider_deploy.robots.spec`.
* :class:`IKSolver` — damped least squares (Levenberg–Marquardt) per frame, warm-started from
  the previous frame: palm pose + fingertip positions, smoothness towards the previous frame,
  a posture term for the arm's redundancy, joint limits (clamp + limit-avoidance term),
  table non-penetration (every joint origin and site above the table + margin), and object
  non-penetration of the hand links (half-space distance to the object's convex pieces).
* :class:`HandGeometry` + :func:`hand_targets` — the human → Allegro mapping. The human
  palm frame is re-expressed so that the human middle-finger MCP lands on the robot's
  middle knuckle with the palm axes aligned; fingertip targets are **relative to each
  finger's knuckle, scaled** by the robot/human finger-length ratio (the Allegro's fingers
  are ~1.7× a human's); the thumb maps to the Allegro thumb and the pinky is dropped. While
  the (debounced) demo contact of a finger is on, its target blends into a point fixed on
  the object surface (the human contact point projected out of the mesh, plus the robot
  fingertip's pad radius), so the reference touches the surface instead of sinking in,
  and the palm's position weight drops so the longer robot fingers can reach.

Units: m, rad; poses ``(x, y, z, qw, qx, qy, qz)``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.spec import RobotSpec

__all__ = [
    "HandGeometry",
    "IKConfig",
    "IKResult",
    "IKTargets",
    "IKSolver",
    "IKReference",
    "ObjectProxy",
    "TargetConfig",
    "build_reference",
    "RobotKinematics",
    "hand_targets",
    "human_finger_lengths",
    "human_hand_frames",
    "human_palm_length",
]

#: Human fingers (Demo order thumb→pinky) feeding each robot fingertip (spec order).
HUMAN_FINGER_OF_TIP = {"index_tip": 1, "middle_tip": 2, "ring_tip": 3, "thumb_tip": 0}
#: MANO-21 index of each human finger's first joint (thumb CMC, finger MCPs).
_HUMAN_KNUCKLE = (1, 5, 9, 13, 17)


# --- the robot ------------------------------------------------------------------------------


class RobotKinematics:
    """A Pinocchio model of ``spec`` with named frames, in the spec's joint order.

    Args:
        spec: the robot.
        model: Pinocchio model with frames named ``spec.palm_site``, ``spec.flange_site``
            (if any) and ``spec.fingertip_sites``; every joint 1-DoF (nq == nv).
        q_index: (n_joints,) Pinocchio q index of each spec joint (``spec.joint_names`` order).
        tip_radius: (n_tips,) distance [m] from each fingertip site to the fingertip's pad
            surface (the collision radius around the site).
        palm_face: (point (3,), outward normal (3,)) of the palm's front face (the side the
            fingers flex to) in the palm frame, or None.
        link_points: ((spec joint name, point (3,) in that joint's frame, radius [m]), ...):
            the ends of the arm links' collision capsules (and the corners' centre of boxes
            and spheres' centres), kept above the table by the IK with their radius added to
            the clearance (the link's surface, not only its joint origin).

    The configuration vector used everywhere here is in **spec joint order**; the class
    scatters it into Pinocchio's q. Not thread-safe (one ``pinocchio.Data``).
    """

    def __init__(self, spec: RobotSpec, model: pin.Model, q_index: np.ndarray,
                 tip_radius: np.ndarray | float = 0.012,
                 palm_face: tuple[np.ndarray, np.ndarray] | None = None,
                 link_points: tuple = ()) -> None:
        self.spec = spec
        self.model = model
        self.data = model.createData()
        if model.nq != model.nv:
            raise ConfigError(f"RobotKinematics: Pinocchio model nq {model.nq} != nv {model.nv}; "
                              "only 1-DoF joints are supported")
        q_index = np.asarray(q_index, dtype=int)
        if q_index.shape != (spec.n_joints,):
            raise ConfigError(f"RobotKinematics: q_index has shape {q_index.shape}, expected ({spec.n_joints},) "
                              f"for joints {list(spec.joint_names)}")
        if q_index.min() < 0 or q_index.max() >= model.nq or len(set(q_index.tolist())) != q_index.size:
            raise ConfigError(f"RobotKinematics: q_index {q_index.tolist()} must be distinct indices in 0..{model.nq - 1}")
        self.q_index = q_index
        lim = spec.limits()
        self.lower, self.upper = lim["lower"], lim["upper"]
        self.names = spec.joint_names
        self.n = spec.n_joints
        self.tip_names = tuple(spec.fingertip_sites)
        self.palm_fid = self._frame(spec.palm_site)
        self.tip_fids = [self._frame(n) for n in self.tip_names]
        self.flange_fid = self._frame(spec.flange_site) if spec.flange_site else -1
        tr = np.broadcast_to(np.asarray(tip_radius, dtype=float), (len(self.tip_names),)).copy()
        self.tip_radius = tr
        self.palm_face = None if palm_face is None else (np.asarray(palm_face[0], float), np.asarray(palm_face[1], float))
        # Pinocchio joint owning each spec joint (a composite joint owns several), for the
        # joint-origin points and the support masks.
        jid_of_q = {}
        for j in range(1, model.njoints):
            for k in range(model.nqs[j]):
                jid_of_q[int(model.idx_qs[j]) + k] = j
        missing = [self.names[i] for i, qi in enumerate(q_index) if int(qi) not in jid_of_q]
        if missing:
            raise ConfigError(f"RobotKinematics: no Pinocchio joint at the q index of {missing}")
        self.joint_ids = [jid_of_q[int(qi)] for qi in q_index]
        self.link_points = []
        for jn, off, rad in link_points:
            if jn not in self.names:
                raise ConfigError(f"RobotKinematics: link point on unknown joint {jn!r}")
            self.link_points.append((self.joint_ids[self.names.index(jn)], np.asarray(off, float), float(rad)))
        self._q = pin.neutral(model)
        # Joints of the model that are not robot joints stay at neutral.

    @classmethod
    def for_robot(cls, robot: str | RobotSpec, **model_kw) -> RobotKinematics:
        """From the project's own model (:mod:`spider_deploy.robots.models`): the Pinocchio
        model of the same MJCF, its q indices, and the fingertip pad radii of the MuJoCo
        model's fingertip geoms. ``model_kw`` go to ``robot_mjspec`` (e.g. ``mount``)."""
        import mujoco

        from spider_deploy.robots import models

        spec = get_robot_spec(robot) if isinstance(robot, str) else robot
        pm = models.pinocchio_model(spec.name, **model_kw)
        qi = models.pinocchio_q_indices(pm, spec.name)
        mj = models.load_model(spec.name, **model_kw)
        radius = []
        for tip in spec.fingertip_sites:
            finger = tip[: -len("_tip")]
            gname = f"{finger}_tip_pad"
            gid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, gname)
            if gid < 0 or mj.geom_type[gid] != mujoco.mjtGeom.mjGEOM_SPHERE:
                raise ConfigError(f"RobotKinematics.for_robot: fingertip geom {gname!r} (a sphere) not in {spec.name}")
            radius.append(float(mj.geom_size[gid, 0]))
        # palm front face: the +x face of the palm box, in the palm frame (= the palm body frame)
        face = None
        gid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "palm_box")
        sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, spec.palm_site)
        if gid >= 0 and mj.geom_type[gid] == mujoco.mjtGeom.mjGEOM_BOX and sid >= 0 and \
                mj.geom_bodyid[gid] == mj.site_bodyid[sid]:
            R9 = np.empty(9)
            mujoco.mju_quat2Mat(R9, mj.geom_quat[gid])
            R = R9.reshape(3, 3)
            p_body = mj.geom_pos[gid] + R[:, 0] * mj.geom_size[gid, 0]
            Rs9 = np.empty(9)
            mujoco.mju_quat2Mat(Rs9, mj.site_quat[sid])
            Rs = Rs9.reshape(3, 3)
            face = (Rs.T @ (p_body - mj.site_pos[sid]), Rs.T @ R[:, 0])
        return cls(spec, pm, qi, np.array(radius), palm_face=face, link_points=_arm_link_points(mj, pm, spec))

    def _frame(self, name: str) -> int:
        ops = [i for i, f in enumerate(self.model.frames) if f.name == name and f.type == pin.FrameType.OP_FRAME]
        if not ops:
            valid = [f.name for f in self.model.frames if f.type == pin.FrameType.OP_FRAME]
            raise ConfigError(f"RobotKinematics: site frame {name!r} not in the Pinocchio model; sites: {valid}")
        return int(ops[0])

    @property
    def arm_mask(self) -> np.ndarray:
        """(n,) True for arm joints (and the floating wrist's virtual joints)."""
        n_hand = len(self.spec.hand.joints)
        m = np.zeros(self.n, dtype=bool)
        m[: self.n - n_hand] = True
        return m

    def index(self, names) -> np.ndarray:
        """Spec-order indices of joint ``names`` (see :meth:`RobotSpec.index`)."""
        return self.spec.index(names)

    def pin_q(self, q: np.ndarray) -> np.ndarray:
        """Pinocchio q (nq,) of a spec-order configuration ``q`` (n,)."""
        self._q[self.q_index] = q
        return self._q

    def forward(self, q: np.ndarray) -> None:
        """Joint and frame placements at ``q`` (spec order) into :attr:`data`."""
        pin.framesForwardKinematics(self.model, self.data, self.pin_q(q))

    def palm_pose(self, q: np.ndarray | None = None) -> np.ndarray:
        """World pose (7,) of the palm frame (after :meth:`forward`, or at ``q``)."""
        if q is not None:
            self.forward(q)
        return _se3_to_pose(self.data.oMf[self.palm_fid])

    def tip_positions(self, q: np.ndarray | None = None) -> np.ndarray:
        """(n_tips, 3) fingertip site positions [m]."""
        if q is not None:
            self.forward(q)
        return np.array([self.data.oMf[f].translation for f in self.tip_fids])

    def frame_pose(self, name: str, q: np.ndarray | None = None) -> np.ndarray:
        if q is not None:
            self.forward(q)
        return _se3_to_pose(self.data.oMf[self._frame(name)])

    def joint_origins(self, q: np.ndarray | None = None) -> np.ndarray:
        """(n, 3) world position of each spec joint's origin."""
        if q is not None:
            self.forward(q)
        return np.array([self.data.oMi[j].translation for j in self.joint_ids])

    def fk_sequence(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Palm poses (N, 7) and fingertip positions (N, n_tips, 3) along ``qs`` (N, n)."""
        palm = np.empty((len(qs), 7))
        tips = np.empty((len(qs), len(self.tip_fids), 3))
        for i, q in enumerate(qs):
            self.forward(q)
            palm[i] = _se3_to_pose(self.data.oMf[self.palm_fid])
            tips[i] = [self.data.oMf[f].translation for f in self.tip_fids]
        palm[:, 3:] = geo.quat_continuous(palm[:, 3:])
        return palm, tips

    def clip(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``q`` clipped to the spec limits shrunk by ``margin`` [rad or m]."""
        return np.clip(q, self.lower + margin, self.upper - margin)


def _arm_link_points(mj, pm: pin.Model, spec: RobotSpec) -> tuple:
    """The arm links' collision geometry as points + radii in their joint's frame (see
    :class:`RobotKinematics`): capsule ends (radius), sphere centres (radius), box centres
    (radius: the half diagonal of the box, conservative). The first arm link (on the mount)
    is left out. Points are in the MuJoCo body frame, mapped into the Pinocchio joint frame
    through the body frame of the same name."""
    import mujoco

    if spec.arm is None:
        return ()
    out = []
    GT = mujoco.mjtGeom
    for jn in [j.name for j in spec.arm.joints][1:]:
        j = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, jn)
        if j < 0:
            continue
        b = int(mj.jnt_bodyid[j])
        bname = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, b)
        fids = [i for i, f in enumerate(pm.frames) if f.name == bname and f.type == pin.FrameType.BODY]
        if not fids:
            continue
        M = pm.frames[fids[0]].placement  # body frame in its parent joint's frame
        for g in range(mj.ngeom):
            if int(mj.geom_bodyid[g]) != b or not (mj.geom_contype[g] or mj.geom_conaffinity[g]):
                continue
            R9 = np.empty(9)
            mujoco.mju_quat2Mat(R9, mj.geom_quat[g])
            R = R9.reshape(3, 3)
            c, sz, t = np.array(mj.geom_pos[g]), mj.geom_size[g], int(mj.geom_type[g])
            if t == GT.mjGEOM_CAPSULE:
                pts, rad = [c + R[:, 2] * sz[1], c - R[:, 2] * sz[1]], float(sz[0])
            elif t == GT.mjGEOM_SPHERE:
                pts, rad = [c], float(sz[0])
            elif t == GT.mjGEOM_BOX:
                pts, rad = [c], float(np.linalg.norm(sz[:3]))
            else:
                continue
            for p_ in pts:
                out.append((jn, M.rotation @ p_ + M.translation, rad))
    return tuple(out)


def _skew(p: np.ndarray) -> np.ndarray:
    """Cross-product matrices (K, 3, 3) of vectors (K, 3): ``_skew(p) @ v == p × v``."""
    S = np.zeros((p.shape[0], 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -p[:, 2], p[:, 1]
    S[:, 1, 0], S[:, 1, 2] = p[:, 2], -p[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -p[:, 1], p[:, 0]
    return S


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` over the last axis (…, 3) without numpy.cross's overhead."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _point_jacobians(Jlin: np.ndarray, Jang: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(K, 3, n) linear Jacobians ``Jlin − [p]× Jang`` of world points P (K, 3) from the
    world-frame spatial Jacobian rows ``Jlin``, ``Jang`` (3, n) (unmasked)."""
    px, py, pz = P[:, 0, None], P[:, 1, None], P[:, 2, None]
    out = np.empty((P.shape[0], 3, Jlin.shape[1]))
    out[:, 0] = Jlin[0] - (py * Jang[2] - pz * Jang[1])
    out[:, 1] = Jlin[1] - (pz * Jang[0] - px * Jang[2])
    out[:, 2] = Jlin[2] - (px * Jang[1] - py * Jang[0])
    return out


def _se3_to_pose(m: pin.SE3) -> np.ndarray:
    return np.concatenate([m.translation, geo.matrix_to_quat(m.rotation)])


def _pose_to_se3(p: np.ndarray) -> pin.SE3:
    return pin.SE3(geo.quat_to_matrix(p[3:]), np.asarray(p[:3], dtype=float))


# --- the object as seen by the IK ---------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ObjectProxy:
    """Convex pieces of the object as half-spaces, for hand-object non-penetration.

    ``normals`` (P, F, 3) outward unit normals and ``offsets`` (P, F) of each piece's face
    planes in the object frame, padded with repeats. The signed distance of a point to a
    piece is approximated by ``max_f (n_f · p − d_f)``: exact inside, a lower bound outside.
    """

    normals: np.ndarray
    offsets: np.ndarray

    @staticmethod
    def from_pieces(pieces) -> ObjectProxy:
        """From :class:`spider_deploy.mesh.ConvexPiece` hulls (vertices, faces)."""
        ns, ds = [], []
        for pc in pieces:
            v, f = np.asarray(pc.vertices, float), np.asarray(pc.faces, int)
            a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
            n = np.cross(b - a, c - a)
            ln = np.linalg.norm(n, axis=1)
            keep = ln > 1e-12
            n = n[keep] / ln[keep, None]
            cen = v.mean(0)
            d = np.einsum("ij,ij->i", n, a[keep])
            flip = np.einsum("ij,j->i", n, cen) > d  # make normals point away from the centroid
            n[flip] *= -1
            d[flip] *= -1
            ns.append(n)
            ds.append(d)
        m = max(len(n) for n in ns)
        normals = np.stack([np.concatenate([n, np.repeat(n[:1], m - len(n), 0)]) for n in ns])
        offsets = np.stack([np.concatenate([d, np.repeat(d[:1], m - len(d), 0)]) for d in ds])
        return ObjectProxy(normals, offsets)

    def distance(self, points_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Approximate signed distance (K,) of points (K, 3) (object frame) to the union of
        the pieces, and the outward normal (K, 3) of the closest piece's binding plane."""
        P, F = self.offsets.shape
        s = (points_obj @ self.normals.reshape(-1, 3).T - self.offsets.reshape(-1)).reshape(-1, P, F)
        j = np.argmax(s, axis=2)  # binding plane per piece
        sp = np.take_along_axis(s, j[..., None], axis=2)[..., 0]  # (K, P)
        p = np.argmin(sp, axis=1)
        k = np.arange(points_obj.shape[0])
        return sp[k, p], self.normals[p, j[k, p]]


# --- IK -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IKConfig:
    """Weights and limits of the per-frame IK (all weights multiply residuals, not squares).

    Attributes:
        palm_pos_weight, palm_rot_weight: palm position [1/m] and rotation [1/rad] weights
            outside contact; ``*_contact``: while a finger is in contact.
        tip_weight, tip_weight_contact: fingertip position weight free / in contact.
        smooth_weight: pull towards the previous frame's configuration [1/rad].
        posture_weight: pull of the arm (or floating wrist) towards the nominal posture;
            ``hand_posture_weight`` of the fingers towards the open hand.
        limit_margin_arm, limit_margin_hand: soft-limit band [rad] inside each limit where
            the limit-avoidance term (``limit_weight``) pushes back.
        hard_margin: the solution is clamped this far inside every limit [rad].
        table_margin: clearance [m] of every joint origin above the table; tips get their
            pad radius on top, the palm ``palm_table_margin``.
        object_margin: clearance [m] of the hand's joint origins from the object's convex
            pieces (fingertips excepted: their targets handle contact).
        damping: Levenberg–Marquardt damping added to the normal equations.
        iterations: iterations per frame (warm-started); ``first_iterations`` for frame 0
            (per phase and start, see :meth:`IKSolver.solve_first`); ``first_starts``
            starts for frame 0 (1: only the given one).
        tolerance: stop when the step norm falls below this [rad].
        body_points: which body points the table/object terms watch: ``"all"`` (every
            joint origin and finger-link midpoint) or ``"arm"`` (arm joint origins only;
            for the placement search, which ignores the fingers).
        limit_fraction, limit_cutoff_hz, limit_rest_s: the solution, smoothed to within
            this fraction of the joints' velocity / acceleration / jerk limits
            (:func:`spider_deploy.trajectory.smooth_within_limits`: smoothing spline with
            this cutoff [Hz], starting and ending at rest for ``limit_rest_s`` [s]), is the
            reference; 0 keeps the per-frame solution as solved (human motion and mocap
            jitter then ask the robot for several times its limits).
        link_table_clearance: keep the arm links' collision capsules (their ends plus radius,
            :attr:`RobotKinematics.link_points`) ``table_margin`` above the table, besides
            the joint origins (episodes whose wrist housing, panda_link6, sat 1–6 cm inside
            the table passed the joint-origin term).
        velocity_fraction: each frame's solution moves every joint at most this fraction
            of its velocity limit times the frame period from the previous frame's (the
            solver's box constraint; 0: unbounded). Where the human hand moves faster than
            the arm can follow, the reference lags it by what the limits allow and
            catches up, instead of asking for a jump that the limit smoothing then cuts
            through (on manipnet_teapot2_a the arm joints asked for up to 10 rad/s, and
            smoothing that reference put the fingertips 10 cm under the table).
    """

    palm_pos_weight: float = 1.0
    palm_rot_weight: float = 0.3
    palm_pos_weight_contact: float = 0.3
    palm_rot_weight_contact: float = 0.15
    tip_weight: float = 0.3
    tip_weight_contact: float = 1.5
    smooth_weight: float = 0.02
    posture_weight: float = 0.01
    hand_posture_weight: float = 0.002
    limit_margin_arm: float = 0.2
    limit_margin_hand: float = 0.05
    limit_weight: float = 0.5
    hard_margin: float = 0.01
    table_margin: float = 0.01
    palm_table_margin: float = 0.03
    table_weight: float = 30.0
    object_margin: float = 0.012
    object_weight: float = 3.0
    damping: float = 1e-4
    iterations: int = 6
    first_iterations: int = 300
    first_starts: int = 4
    tolerance: float = 1e-5
    body_points: str = "all"
    limit_fraction: float = 0.8
    limit_cutoff_hz: float = 5.0
    limit_rest_s: float = 0.1
    velocity_fraction: float = 0.0
    link_table_clearance: bool = True

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if isinstance(v, float) and not v >= 0:
                raise ConfigError(f"IKConfig.{k} must be >= 0, got {v}")
        for k in ("limit_fraction", "velocity_fraction"):
            if getattr(self, k) > 1:
                raise ConfigError(f"IKConfig.{k} must be <= 1, got {getattr(self, k)}")
        if self.limit_fraction > 0 and not self.limit_cutoff_hz > 0:
            raise ConfigError(f"IKConfig.limit_cutoff_hz must be > 0, got {self.limit_cutoff_hz}")
        if self.iterations < 1 or self.first_iterations < 1:
            raise ConfigError("IKConfig.iterations and first_iterations must be >= 1")
        if self.body_points not in ("all", "arm"):
            raise ConfigError(f"IKConfig.body_points {self.body_points!r} must be 'all' or 'arm'")


@dataclass(frozen=True, eq=False)
class IKTargets:
    """Per-frame IK targets on one clock (N frames, n_tips fingertips).

    Attributes:
        palm: (N, 7) palm-frame target poses (world).
        tips: (N, n_tips, 3) fingertip targets [m].
        contact: (N, n_tips) in [0, 1]: blend of each fingertip into contact (sets weights).
        table_height: z of the table [m] (non-penetration plane).
        object_pose: (N, 7) object pose, for hand-object non-penetration (optional).
    """

    palm: np.ndarray
    tips: np.ndarray
    contact: np.ndarray
    table_height: float
    object_pose: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return int(self.palm.shape[0])


@dataclass(frozen=True, eq=False)
class IKResult:
    """Solution of a sequence: ``q`` (N, n) in spec joint order and its diagnostics.

    ``palm`` (N, 7), ``tips`` (N, n_tips, 3) achieved by ``q``; ``palm_pos_err`` (N,) [m],
    ``palm_rot_err`` (N,) [rad], ``tip_err`` (N, n_tips) [m] against the targets;
    ``iterations`` (N,); ``min_limit_margin`` (N,) [rad] smallest distance to a limit;
    ``wall_s`` solve time; ``frames_per_s``.
    """

    q: np.ndarray
    palm: np.ndarray
    tips: np.ndarray
    palm_pos_err: np.ndarray
    palm_rot_err: np.ndarray
    tip_err: np.ndarray
    iterations: np.ndarray
    min_limit_margin: np.ndarray
    wall_s: float
    stats: dict = field(default_factory=dict)

    @property
    def frames_per_s(self) -> float:
        return float(len(self.q) / max(self.wall_s, 1e-9))


class IKSolver:
    """Per-frame damped-least-squares IK on a :class:`RobotKinematics`.

    ``q_nominal`` (n,) is the posture the redundant arm is pulled towards (default: the
    spec's home). ``object_proxy`` enables hand-object non-penetration. Not thread-safe.
    """

    def __init__(self, kin: RobotKinematics, config: IKConfig | None = None, *,
                 q_nominal: np.ndarray | None = None, object_proxy: ObjectProxy | None = None) -> None:
        config = IKConfig() if config is None else config
        self.kin = kin
        self.cfg = config
        n = kin.n
        self.q_nominal = kin.clip(np.asarray(kin.spec.home if q_nominal is None else q_nominal, float),
                                  config.hard_margin)
        arm = kin.arm_mask
        self.posture_w = np.where(arm, config.posture_weight, config.hand_posture_weight) ** 2
        self.margin = np.where(arm, config.limit_margin_arm, config.limit_margin_hand)
        span = kin.upper - kin.lower
        self.margin = np.minimum(self.margin, 0.25 * span)
        self.lo_hard = kin.lower + config.hard_margin
        self.hi_hard = kin.upper - config.hard_margin
        self.object_proxy = object_proxy
        hand = ~arm
        self._vcols = kin.q_index  # nq == nv
        # Support masks (spec joint order): which joints move each point.
        def support(joint_id: int) -> np.ndarray:
            m = np.zeros(n)
            sup = set(int(j) for j in kin.model.supports[joint_id])
            for i, jid in enumerate(kin.joint_ids):
                if jid in sup:
                    m[i] = 1.0
            return m
        fr = kin.model.frames
        self._pt_mask = np.stack([support(fr[kin.palm_fid].parentJoint)]
                                 + [support(fr[f].parentJoint) for f in kin.tip_fids])
        # Body points kept above the table and (hand) out of the object: every joint origin,
        # and the middle of every finger link (between consecutive joint origins, and
        # between the last joint and the fingertip centre). (pin joint, local offset).
        model = kin.model
        pts: list[tuple[int, np.ndarray, bool]] = []
        seen = set()
        for i, jid in enumerate(kin.joint_ids):
            if jid in seen or (config.body_points == "arm" and hand[i]):
                continue  # a composite joint (floating wrist) owns several spec joints
            seen.add(jid)
            pts.append((jid, np.zeros(3), bool(hand[i])))
        hand_jids = {kin.joint_ids[i] for i in np.nonzero(hand)[0]} if config.body_points == "all" else set()
        for k in range(1, model.njoints):
            par = int(model.parents[k])
            if k in hand_jids and par in hand_jids:
                pts.append((par, 0.5 * np.array(model.jointPlacements[k].translation), True))
        for f in kin.tip_fids:
            fr_ = model.frames[f]
            if fr_.parentJoint in hand_jids:
                pts.append((int(fr_.parentJoint), 0.5 * np.array(fr_.placement.translation), True))
        # the arm links' surface: their collision capsules' ends, the radius on top of the margin
        extra = np.zeros(len(pts))
        if config.link_table_clearance:
            for jid, off, _rad in kin.link_points:
                pts.append((jid, off, False))
            extra = np.concatenate([extra, [rad for _j, _o, rad in kin.link_points]])
        self._bp_joint = [p_[0] for p_ in pts]
        self._bp_offset = np.array([p_[1] for p_ in pts])
        self._bp_hand = np.array([p_[2] for p_ in pts])
        self._jo_mask = np.stack([support(j) for j in self._bp_joint])
        self.max_step = 0.3  # [rad] trust region of one iteration
        self.jo_table_margin = np.where(self._bp_hand, config.table_margin, 3.0 * config.table_margin)
        if config.link_table_clearance and kin.link_points:
            # link surface points: radius + table_margin (joint origins keep their 3 x margin)
            k0 = len(pts) - len(kin.link_points)
            self.jo_table_margin[k0:] = extra[k0:] + config.table_margin
        self.obj_joint_idx = np.nonzero(self._bp_hand)[0]
        max_rows = 6 + 4 * len(kin.tip_fids) + 1 + len(self._bp_joint) + len(self.obj_joint_idx)
        self._Jbuf = np.zeros((max_rows, n))
        self._rbuf = np.zeros(max_rows)
        self._P = np.zeros((1 + len(kin.tip_fids), 3))

    # --- one frame ---------------------------------------------------------------------

    def solve_frame(self, q0: np.ndarray, palm: np.ndarray, tips: np.ndarray, w_palm_pos: float,
                    w_palm_rot: float, w_tips: np.ndarray, table: float, q_prev: np.ndarray | None,
                    obj_pose: np.ndarray | None, iterations: int,
                    step_bound: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        """Solve one frame from ``q0``; returns (q, iterations used).

        ``step_bound`` (n,) [rad]: with ``q_prev``, the solution stays within
        ``q_prev ± step_bound`` (a box constraint, projected at every iteration).

        Point Jacobians come from Pinocchio's world Jacobian ``data.J`` (one call per
        iteration) masked by each point's supporting joints. Joint-origin positions (table
        and object terms) are read exactly once per frame and predicted linearly during the
        frame's iterations.
        """
        kin, cfg = self.kin, self.cfg
        model, data = kin.model, kin.data
        cols = self._vcols
        n = kin.n
        lo_box, hi_box = self.lo_hard, self.hi_hard
        if step_bound is not None and q_prev is not None:
            lo_box = np.maximum(lo_box, q_prev - step_bound)
            hi_box = np.minimum(hi_box, q_prev + step_bound)
            hi_box = np.maximum(hi_box, lo_box)
        q = np.clip(q0, lo_box, hi_box)
        R_t = geo.quat_to_matrix(palm[3:])
        p_t = palm[:3]
        smooth = cfg.smooth_weight ** 2 if q_prev is not None else 0.0
        qp = q_prev if q_prev is not None else q0
        proxy = self.object_proxy
        use_obj = obj_pose is not None and proxy is not None and cfg.object_weight > 0
        if use_obj:
            assert obj_pose is not None and proxy is not None
            R_o = geo.quat_to_matrix(obj_pose[3:])
            p_o = obj_pose[:3]
        tip_fids = kin.tip_fids
        nt = len(tip_fids)
        zmin_tip = table + kin.tip_radius + cfg.table_margin
        zmin_palm = table + cfg.palm_table_margin
        zmin_jo = table + self.jo_table_margin
        wt = cfg.table_weight
        lo_soft = kin.lower + self.margin
        hi_soft = kin.upper - self.margin
        wl = cfg.limit_weight ** 2
        diag0 = smooth + self.posture_w + cfg.damping
        w_tips = np.asarray(w_tips, float)
        active_tips = np.nonzero(w_tips > 0)[0]
        di = np.diag_indices(n)
        jo = None
        it = 0
        Jbuf = self._Jbuf
        rbuf = self._rbuf
        for it in range(1, iterations + 1):  # noqa: B007
            pin.computeJointJacobians(model, data, kin.pin_q(q))
            pin.updateFramePlacements(model, data)
            Jw = data.J[:, cols]  # (6, n) world-frame spatial Jacobian
            Jlin, Jang = Jw[:3], Jw[3:]
            oM = data.oMf[kin.palm_fid]
            P = self._P
            P[0] = oM.translation
            for k in range(nt):
                P[1 + k] = data.oMf[tip_fids[k]].translation
            # linear Jacobians of palm + tips: v_p = v_O + ω × p = Jlin − [p]× Jang, masked
            JP = _point_jacobians(Jlin, Jang, P) * self._pt_mask[:, None, :]  # (1 + nt, 3, n)
            m = 0
            Jbuf[0:3] = w_palm_pos * JP[0]
            rbuf[0:3] = w_palm_pos * (P[0] - p_t)
            Jbuf[3:6] = w_palm_rot * (Jang * self._pt_mask[0])
            rbuf[3:6] = w_palm_rot * pin.log3(oM.rotation @ R_t.T)
            m = 6
            for kt in active_tips:
                Jbuf[m:m + 3] = w_tips[kt] * JP[1 + kt]
                rbuf[m:m + 3] = w_tips[kt] * (P[1 + kt] - tips[kt])
                m += 3
            # joint origins and link points: exact once per frame, then linear prediction
            if jo is None:
                jo = np.empty((len(self._bp_joint), 3))
                for i, (j, off) in enumerate(zip(self._bp_joint, self._bp_offset, strict=True)):
                    M = data.oMi[j]
                    jo[i] = M.rotation @ off + M.translation
                if use_obj:
                    ji = self.obj_joint_idx
                    jo0 = jo[ji].copy()
                    d0, nrm = proxy.distance((jo0 - p_o) @ R_o)  # type: ignore[union-attr]
                    nw = nrm @ R_o.T  # world-frame normals
            if use_obj:
                d = d0 + np.einsum("ij,ij->i", nw, jo[ji] - jo0)  # linearised half-space distance
                act = np.nonzero(d < cfg.object_margin)[0]
                if act.size:
                    ia = ji[act]
                    nv_ = nw[act]
                    k_ = act.size
                    # nᵀ (Jlin − [p]× Jang) = nᵀ Jlin − (n × p)ᵀ Jang
                    Jbuf[m:m + k_] = cfg.object_weight * (nv_ @ Jlin - _cross(nv_, jo[ia]) @ Jang) * self._jo_mask[ia]
                    rbuf[m:m + k_] = cfg.object_weight * (d[act] - cfg.object_margin)
                    m += k_
            J = Jbuf[:m]
            r = rbuf[:m]
            H = J.T @ J
            g = J.T @ r
            # regularisation: smoothness, posture, limit avoidance, damping
            g += smooth * (q - qp) + self.posture_w * (q - self.q_nominal)
            below = q < lo_soft
            above = q > hi_soft
            H[di] += diag0 + wl * (below | above)
            g += wl * (np.minimum(q - lo_soft, 0.0) + np.maximum(q - hi_soft, 0.0))
            # table: every watched point above its limit (palm, pads, joint origins, links).
            # Active set: rows for the points below their limit, then for those the step
            # would push below it, re-solving until the linearised step respects all.
            Z = np.concatenate([P[:, 2], jo[:, 2]])
            zlim = np.concatenate([[zmin_palm], zmin_tip, zmin_jo])
            Jz = np.concatenate([JP[:, 2], (Jlin[2][None] + jo[:, 1, None] * Jang[0][None]
                                            - jo[:, 0, None] * Jang[1][None]) * self._jo_mask])
            active = Z < zlim
            Ht, gt = H, g
            for _pass in range(3):
                if active.any():
                    A = wt * Jz[active]
                    Ht = H + A.T @ A
                    gt = g + A.T @ (wt * (Z[active] - zlim[active]))
                dq = np.linalg.solve(Ht, -gt)
                new = (Z + Jz @ dq < zlim - 1e-4) & ~active
                if not new.any():
                    break
                active |= new
            smax_ = float(np.abs(dq).max())
            if smax_ > self.max_step:  # trust region
                dq *= self.max_step / smax_
            q_new = np.clip(q + dq, lo_box, hi_box)
            step = q_new - q
            q = q_new
            smax = float(np.abs(step).max())
            if smax < cfg.tolerance:
                break
            if smax > 0.05:
                jo = None  # large step: read the body points exactly next iteration
            else:
                # predicted body-point motion: v = Jlin s_m + (Jang s_m) × p, s_m = mask ∘ step
                S = self._jo_mask * step  # (n_points, n)
                jo = jo + (S @ Jlin.T) - _cross(jo, S @ Jang.T)
        return q, it

    def solve_first(self, q0: np.ndarray, palm: np.ndarray, tips: np.ndarray, w_palm_pos: float,
                    w_palm_rot: float, w_tips: np.ndarray, table: float,
                    obj_pose: np.ndarray | None) -> tuple[np.ndarray, int]:
        """Frame 0 from a cold start: deterministic multi-start, two phases each.

        Phase 1 ignores the table and the object (reach the target's basin), phase 2 adds
        them. Starts: ``q0``, and for an arm ``q0`` with the base joint turned toward the
        palm target (and ±0.6 rad around it). The start with the lowest weighted residual
        wins.
        """
        cfg = self.cfg
        starts = [q0]
        if self.kin.spec.arm is not None:
            base = int(np.nonzero(self.kin.arm_mask)[0][0])
            az = float(np.arctan2(palm[1], palm[0]))
            for d in (0.0, -0.6, 0.6)[: max(cfg.first_starts - 1, 0)]:
                qs = q0.copy()
                qs[base] = az + d
                starts.append(self.kin.clip(qs, cfg.hard_margin))
        best: tuple[float, np.ndarray] | None = None
        total = 0
        for qs in starts:
            q1, i1 = self.solve_frame(qs, palm, tips, w_palm_pos, w_palm_rot, w_tips, -np.inf, None, None,
                                      cfg.first_iterations)
            q2, i2 = self.solve_frame(q1, palm, tips, w_palm_pos, w_palm_rot, w_tips, table, None, obj_pose,
                                      cfg.first_iterations)
            total += i1 + i2
            cost = self.frame_cost(q2, palm, tips, w_palm_pos, w_palm_rot, w_tips)
            if best is None or cost < best[0] - 1e-12:
                best = (cost, q2)
        assert best is not None
        return best[1], total

    def frame_cost(self, q: np.ndarray, palm: np.ndarray, tips: np.ndarray, w_palm_pos: float,
                   w_palm_rot: float, w_tips: np.ndarray) -> float:
        """Weighted squared target residual of ``q`` (palm + tips, no regularisation)."""
        kin = self.kin
        kin.forward(q)
        oM = kin.data.oMf[kin.palm_fid]
        c = (w_palm_pos ** 2) * float(np.sum((oM.translation - palm[:3]) ** 2))
        c += (w_palm_rot ** 2) * float(np.sum(pin.log3(oM.rotation @ geo.quat_to_matrix(palm[3:]).T) ** 2))
        for k, f in enumerate(kin.tip_fids):
            c += (w_tips[k] ** 2) * float(np.sum((kin.data.oMf[f].translation - tips[k]) ** 2))
        return c

    # --- a sequence ----------------------------------------------------------------------

    def weights(self, contact: np.ndarray) -> tuple[float, float, np.ndarray]:
        """Palm position/rotation weights and fingertip weights (n_tips,) for a contact blend."""
        c = self.cfg
        a = float(np.max(contact)) if contact.size else 0.0
        wpp = (1 - a) * c.palm_pos_weight + a * c.palm_pos_weight_contact
        wpr = (1 - a) * c.palm_rot_weight + a * c.palm_rot_weight_contact
        wt = (1 - contact) * c.tip_weight + contact * c.tip_weight_contact
        return wpp, wpr, wt

    def solve(self, targets: IKTargets, q_init: np.ndarray | None = None,
              step_bound: np.ndarray | None = None) -> IKResult:
        """Solve every frame in order, each warm-started from the previous solution.

        ``q_init`` (n,) starts frame 0 (default: the nominal posture); frame 0 gets
        ``first_iterations`` iterations without the smoothness term. ``step_bound`` (n,)
        [rad]: how far each joint may move from one frame to the next (velocity limit x
        frame period; None: unbounded).
        """
        kin, cfg = self.kin, self.cfg
        N = targets.n_frames
        if targets.tips.shape != (N, len(kin.tip_fids), 3):
            raise ConfigError(f"IKTargets.tips: shape {targets.tips.shape}, expected ({N}, {len(kin.tip_fids)}, 3)")
        q = kin.clip(np.asarray(self.q_nominal if q_init is None else q_init, float), cfg.hard_margin)
        out = np.empty((N, kin.n))
        iters = np.empty(N, dtype=int)
        t0 = time.perf_counter()
        q_prev = None
        for t in range(N):
            wpp, wpr, wt = self.weights(targets.contact[t])
            obj = None if targets.object_pose is None else targets.object_pose[t]
            if t == 0:
                q, iters[t] = self.solve_first(q, targets.palm[0], targets.tips[0], wpp, wpr, wt,
                                               targets.table_height, obj)
            else:
                q, iters[t] = self.solve_frame(q, targets.palm[t], targets.tips[t], wpp, wpr, wt,
                                               targets.table_height, q_prev, obj, cfg.iterations,
                                               step_bound)
            out[t] = q
            q_prev = q
        wall = time.perf_counter() - t0
        return self.evaluate(out, targets, iters, wall)

    def evaluate(self, qs: np.ndarray, targets: IKTargets, iters: np.ndarray | None = None,
                 wall: float = 0.0) -> IKResult:
        """Diagnostics of a configuration sequence ``qs`` (N, n) against ``targets``."""
        kin = self.kin
        palm, tips = kin.fk_sequence(qs)
        pe = np.linalg.norm(palm[:, :3] - targets.palm[:, :3], axis=1)
        re = geo.quat_angle(palm[:, 3:], targets.palm[:, 3:])
        te = np.linalg.norm(tips - targets.tips, axis=2)
        margin = np.minimum(qs - kin.lower, kin.upper - qs).min(axis=1)
        return IKResult(q=qs, palm=palm, tips=tips, palm_pos_err=pe, palm_rot_err=re, tip_err=te,
                        iterations=np.zeros(len(qs), int) if iters is None else iters,
                        min_limit_margin=margin, wall_s=wall)


# --- human → robot hand mapping --------------------------------------------------------------

# Demo palm frame (x → fingers, y → pinky, z out of the palm) → the hand frame used here
# (x out of the palm, y → index, z → fingers): columns are the demo axes' images.
_DEMO_TO_HAND = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]).T  # R_demo^hand


@dataclass(frozen=True, eq=False)
class HandGeometry:
    """The robot hand's frame and finger geometry, from forward kinematics at an open hand.

    The *hand frame* (robot and human alike): origin at the middle finger's knuckle, +x out
    of the palm (the side fingers flex to), +y toward the index finger, +z along the
    straight fingers.

    Attributes:
        palm_in_hand: (7,) pose of the robot's palm frame in the robot hand frame.
        knuckles: (n_tips, 3) each robot finger's knuckle in the hand frame (index, middle,
            ring: the proximal flexion joint; thumb: its second joint).
        finger_length: (n_tips,) knuckle → fingertip site chain length [m].
        tip_names: the fingertip sites, spec order.
    """

    palm_in_hand: np.ndarray
    knuckles: np.ndarray
    finger_length: np.ndarray
    tip_names: tuple[str, ...]

    @staticmethod
    def from_kinematics(kin: RobotKinematics) -> HandGeometry:
        spec = kin.spec
        q = kin.clip(np.asarray(spec.home, float).copy())
        hand_idx = kin.index(list(spec.hand.joint_names))
        qh = np.zeros(len(hand_idx))
        q[hand_idx] = np.clip(qh, kin.lower[hand_idx], kin.upper[hand_idx])
        kin.forward(q)
        jo = {n: kin.data.oMi[int(j)].translation.copy() for n, j in zip(kin.names, kin.joint_ids, strict=True)}
        knuck_joint = {"index_tip": "index_j1", "middle_tip": "middle_j1", "ring_tip": "ring_j1",
                       "thumb_tip": "thumb_j1"}
        tips = {n: kin.data.oMf[int(f)].translation.copy() for n, f in zip(kin.tip_names, kin.tip_fids, strict=True)}
        for t in kin.tip_names:
            if t not in knuck_joint or knuck_joint[t] not in jo:
                raise ConfigError(f"HandGeometry: no knuckle joint known for fingertip {t!r}")
        y = jo["index_j1"] - jo["ring_j1"]
        z = tips["middle_tip"] - jo["middle_j1"]
        x = np.cross(y, z)
        x /= np.linalg.norm(x)
        y /= np.linalg.norm(y)
        z = np.cross(x, y)
        R = np.stack([x, y, z], axis=1)
        o = jo["middle_j1"]
        hand_pose = np.concatenate([o, geo.matrix_to_quat(R)])
        inv = geo.pose_inverse(hand_pose)
        palm_world = _se3_to_pose(kin.data.oMf[kin.palm_fid])
        palm_in_hand = geo.pose_multiply(inv, palm_world)
        knuckles = np.array([geo.pose_apply(inv, jo[knuck_joint[t]]) for t in kin.tip_names])
        # Chain length knuckle → tip: joint origins of the finger after the knuckle, then the site.
        lengths = []
        for t in kin.tip_names:
            f = t[: -len("_tip")]
            chain = [jo[f"{f}_j{i}"] for i in (1, 2, 3) if f"{f}_j{i}" in jo] + [tips[t]]
            lengths.append(sum(np.linalg.norm(b - a) for a, b in zip(chain[:-1], chain[1:], strict=True)))
        return HandGeometry(palm_in_hand, knuckles, np.array(lengths), tuple(kin.tip_names))


def human_hand_frames(wrist_pose: np.ndarray, palm_length: np.ndarray | float) -> np.ndarray:
    """Human hand-frame poses (N, 7) from demo palm-frame wrist poses (N, 7).

    The origin moves from the wrist to the middle MCP (``palm_length`` [m] along the demo
    palm frame's +x) and the axes are re-labelled to the hand-frame convention of
    :class:`HandGeometry`.
    """
    wp = np.asarray(wrist_pose, float)
    R = geo.quat_to_matrix(wp[:, 3:]) @ _DEMO_TO_HAND
    o = wp[:, :3] + geo.quat_rotate(wp[:, 3:], np.stack([np.broadcast_to(palm_length, len(wp)),
                                                           np.zeros(len(wp)), np.zeros(len(wp))], 1))
    return np.concatenate([o, geo.quat_continuous(geo.matrix_to_quat(R))], axis=1)


def hand_targets(hand_frames: np.ndarray, fingertips: np.ndarray, geom: HandGeometry, *,
                 knuckles_h: np.ndarray | None = None, finger_length_h: np.ndarray | None = None,
                 contact: np.ndarray | None = None, contact_targets: np.ndarray | None = None,
                 scale: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Palm and fingertip targets for the robot from the human hand (one clock, N frames).

    Args:
        hand_frames: (N, 7) human hand-frame poses (:func:`human_hand_frames`).
        fingertips: (N, 5, 3) human fingertips, thumb→pinky.
        geom: the robot's :class:`HandGeometry`.
        knuckles_h: (N, 5, 3) human knuckles (thumb CMC, finger MCPs) in the world; without
            them every finger is scaled about the hand-frame origin.
        finger_length_h: (5,) human knuckle → tip chain lengths [m] (for the scale).
        contact: (N, n_tips) blend in [0, 1] into ``contact_targets`` (N, n_tips, 3).
        scale: (n_tips,) override of the robot/human finger-length ratios.

    Returns:
        palm (N, 7) robot palm-frame targets, tips (N, n_tips, 3).
    """
    hf = np.asarray(hand_frames, float)
    N = hf.shape[0]
    palm = geo.pose_multiply(hf, np.broadcast_to(geom.palm_in_hand, (N, 7)))
    palm[:, 3:] = geo.quat_continuous(palm[:, 3:])
    inv = geo.pose_inverse(hf)
    hum = [HUMAN_FINGER_OF_TIP[t] for t in geom.tip_names]
    tips_h = geo.pose_apply(inv[:, None], fingertips[:, hum])  # (N, n_tips, 3) in the hand frame
    if scale is None:
        if finger_length_h is None:
            raise ConfigError("hand_targets: give finger_length_h (human finger lengths) or scale")
        scale = geom.finger_length / np.asarray(finger_length_h, float)[hum]
    scale = np.asarray(scale, float)
    if knuckles_h is not None:
        k_h = geo.pose_apply(inv[:, None], np.asarray(knuckles_h, float)[:, hum])
        local = geom.knuckles[None] + scale[None, :, None] * (tips_h - k_h)
    else:
        local = scale[None, :, None] * tips_h
    tips = geo.pose_apply(hf[:, None], local)
    if contact is not None and contact_targets is not None:
        a = np.clip(np.asarray(contact, float), 0.0, 1.0)[..., None]
        tips = (1.0 - a) * tips + a * np.asarray(contact_targets, float)
    return palm, tips


@dataclass(frozen=True)
class TargetConfig:
    """How the human hand becomes robot targets (see the module docstring).

    Attributes:
        grip_depth: contact targets sit this far inside the object surface [m] (0 = the
            fingertip pad just touches; > 0 squeezes through the position servos).
        contact_ramp: blend time into / out of a contact [s] (centred on the onset).
        tip_clearance: free fingertip targets keep this clearance [m] from the object
            (on top of the pad radius).
        palm_contact_distance: during a grasp (at least two fingertips in demo contact), a
            palm whose front face is closer than this to the object [m] is moved onto it
            (power grasp: the palm is the opposing contact); farther palms are left alone.
        palm_press: the palm face target sits this far inside the surface [m].
        palm_clearance: outside grasps, the palm face keeps this distance from the object [m].
        table_clearance: every target keeps this height above the table [m] (tips: on
            top of the pad radius; palm: ``IKConfig.palm_table_margin`` + this).
        finger_scale: override of the robot/human finger-length ratio (None: per finger
            from the demo's bone lengths).
    """

    grip_depth: float = 0.02
    contact_ramp: float = 0.2
    tip_clearance: float = 0.003
    palm_contact_distance: float = 0.05
    palm_press: float = 0.0
    palm_clearance: float = 0.01
    table_clearance: float = 0.002
    finger_scale: float | None = None

    def __post_init__(self) -> None:
        for k in ("grip_depth", "contact_ramp", "tip_clearance", "palm_contact_distance", "palm_press",
                  "palm_clearance", "table_clearance"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"TargetConfig.{k} must be >= 0, got {getattr(self, k)}")
        if self.finger_scale is not None and not self.finger_scale > 0:
            raise ConfigError(f"TargetConfig.finger_scale must be > 0, got {self.finger_scale}")


@dataclass(frozen=True, eq=False)
class IKReference:
    """The kinematic reference on the sim clock (N rows at ``dt``), robot base frame.

    Attributes:
        times: (N,) [s];  dt [s].
        joint_names: spec joint order of ``q``.
        q: (N, n) IK solution [rad / m].
        palm: (N, 7), tips: (N, n_tips, 3): achieved by ``q`` (forward kinematics).
        palm_target: (N, 7), tip_target: (N, n_tips, 3): what the IK was asked for.
        object_pose: (N, 7) demo object pose (slerped onto the clock).
        contact_flags: (N, n_tips) debounced demo contacts of each robot fingertip.
        contact_blend: (N, n_tips) in [0, 1], the target blend into contact.
        contact_points_obj, contact_normals_obj: (n_tips, 3) object-frame contact point
            (human contact projected on the surface) and outward normal.
        tip_names: robot fingertip sites.
        ik: the :class:`IKResult` (errors, iterations, speed).
    """

    times: np.ndarray
    dt: float
    joint_names: tuple[str, ...]
    q: np.ndarray
    palm: np.ndarray
    tips: np.ndarray
    palm_target: np.ndarray
    tip_target: np.ndarray
    object_pose: np.ndarray
    contact_flags: np.ndarray
    contact_blend: np.ndarray
    contact_points_obj: np.ndarray
    contact_normals_obj: np.ndarray
    tip_names: tuple[str, ...]
    ik: IKResult

    @property
    def n_rows(self) -> int:
        return int(self.q.shape[0])


def _nearest_rows(times: np.ndarray, new_times: np.ndarray) -> np.ndarray:
    """Index of the nearest frame of ``times`` for each of ``new_times``."""
    idx = np.clip(np.searchsorted(times, new_times, side="left"), 1, len(times) - 1)
    return np.where(np.abs(new_times - times[idx - 1]) <= np.abs(times[idx] - new_times), idx - 1, idx)


def _hold_points(flags: np.ndarray, pts: np.ndarray, nrm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column, rows outside contact take the point of the nearest contact row (so the
    blend ramps move toward the point that is about to be / was just touched)."""
    pts = pts.copy()
    nrm = nrm.copy()
    N = flags.shape[0]
    for k in range(flags.shape[1]):
        on = np.nonzero(flags[:, k])[0]
        if on.size == 0:
            continue
        j = np.clip(np.searchsorted(on, np.arange(N)), 0, on.size - 1)
        jl = np.clip(j - 1, 0, on.size - 1)
        pick = np.where(np.abs(on[jl] - np.arange(N)) < np.abs(on[j] - np.arange(N)), on[jl], on[j])
        off = ~flags[:, k]
        pts[off, k] = pts[pick[off], k]
        nrm[off, k] = nrm[pick[off], k]
    return pts, nrm


def _squeeze_gate(flags: np.ndarray) -> np.ndarray:
    """(N, n_tips) 0/1: fingertip k squeezes where it is in contact and every fingertip of
    its grasp (the stretch with >= 2 fingertips in contact) already touches."""
    f = np.asarray(flags, bool)
    out = np.zeros(f.shape)
    for a, b in _runs_bool(f.sum(axis=1) >= 2):
        tips = np.nonzero(f[a:b].any(axis=0))[0]
        all_in = f[a:b][:, tips].all(axis=1)
        for k in tips:
            out[a:b, k] = (all_in & f[a:b, k]).astype(float)
    return out


def _ramp(flags: np.ndarray, width: int, causal: bool = False) -> np.ndarray:
    """Moving average (per column) of 0/1 flags over ``width`` rows: a linear ramp of
    ``width`` rows around each onset/offset (``causal``: starting at the onset)."""
    f = np.asarray(flags, float)
    if width <= 1:
        return f
    if causal:
        f = np.concatenate([np.repeat(f[:1], width // 2, axis=0), f[: len(f) - width // 2]], axis=0)
    k = np.ones(width) / width
    pad = width // 2
    out = np.empty_like(f)
    for j in range(f.shape[1]):
        x = np.concatenate([np.full(pad, f[0, j]), f[:, j], np.full(width - 1 - pad, f[-1, j])])
        out[:, j] = np.convolve(x, k, mode="valid")
    return out


def _palm_onto_object(palm_t: np.ndarray, obj: np.ndarray, inv: np.ndarray, sdf, palm_face, flags: np.ndarray,
                      dt: float, tc: TargetConfig) -> np.ndarray:
    """Palm targets moved so the palm's front face touches the object during grasps (when
    it is within ``palm_contact_distance``) and clears it by ``palm_clearance`` otherwise.

    The shift is along the object's surface normal at the face's closest point, ramped in
    and out with the contact blend, so the fingers wrap around an object pressed to the palm
    (a power grasp) instead of pushing it away from a palm that floats next to it.
    """
    face_p, _face_n = palm_face
    out = palm_t.copy()
    w = geo.pose_apply(palm_t, np.broadcast_to(face_p, (len(palm_t), 3)))  # face centre, world
    loc = geo.pose_apply(inv, w)
    r = sdf.query(loc)
    n_w = geo.quat_rotate(obj[:, 3:], r.normal)  # outward object normal, world
    grasp = (np.asarray(flags).sum(axis=1) >= 2).astype(float)
    near = np.zeros(len(palm_t))
    # a grasp pulls the palm on only if its face comes near the object during that grasp
    for a, b in _runs_bool(grasp > 0):
        if r.distance[a:b].min() < tc.palm_contact_distance:
            near[a:b] = 1.0
    beta = _ramp(near[:, None], int(round(tc.contact_ramp / dt)))[:, 0]
    # inside a grasp: bring the face to -palm_press; elsewhere: push out to +palm_clearance
    target = beta * (-tc.palm_press) + (1.0 - beta) * tc.palm_clearance
    shift = np.where(beta > 0, r.distance - target, np.minimum(r.distance - target, 0.0))
    out[:, :3] = palm_t[:, :3] - n_w * shift[:, None]
    return out


def _runs_bool(x: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.concatenate([[0], x.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist(), strict=True))


def human_palm_length(demo) -> np.ndarray | float:
    """Wrist → middle MCP distance per frame (T,) [m] (keypoints), else a mean adult 0.093."""
    if demo.right_keypoints is not None:
        return np.linalg.norm(demo.right_keypoints[:, 9] - demo.right_keypoints[:, 0], axis=1)
    return 0.093


def human_finger_lengths(demo) -> np.ndarray:
    """(5,) knuckle → tip chain length of each human finger [m] (thumb from the CMC)."""
    if demo.right_keypoints is None:
        return np.array([0.090, 0.079, 0.079, 0.079, 0.058])  # mean adult, DexMV-like
    kp = demo.right_keypoints
    out = np.zeros(5)
    for f in range(5):
        ch = [4 * f + 1, 4 * f + 2, 4 * f + 3, 4 * f + 4]
        out[f] = np.mean(sum(np.linalg.norm(kp[:, b] - kp[:, a], axis=1) for a, b in zip(ch[:-1], ch[1:], strict=True)))
    return out


def build_reference(demo, kin: RobotKinematics, *, dt: float, contacts=None, sdf=None,
                    object_proxy: ObjectProxy | None = None, ik_config: IKConfig | None = None,
                    target_config: TargetConfig | None = None, q_nominal: np.ndarray | None = None,
                    q_init: np.ndarray | None = None, q_override: np.ndarray | None = None) -> IKReference:
    """The kinematic reference of ``demo`` (already in the robot base frame) on the sim clock.

    Args:
        demo: :class:`spider_deploy.formats.demo.Demo` in the robot base frame
            (:func:`retarget.placement.transform_demo`), palm-frame wrist poses.
        kin: the robot's :class:`RobotKinematics`.
        dt: sim step [s]; the reference has a row every ``dt`` from 0 to the last frame.
        contacts: :class:`retarget.contacts.RobotContacts` of the demo for this robot's
            fingertips (:func:`retarget.contacts.robot_grasps`; None: no contacts).
        sdf: :class:`spider_deploy.mesh.MeshSDF` of the object (projects targets out of it).
        object_proxy: convex pieces for the IK's hand-object non-penetration.
        q_override: (N, n) a cached solution (a kinematic-reference file) used instead of
            solving; the targets are still built, the diagnostics are of this solution.
    """
    ik_config = IKConfig() if ik_config is None else ik_config
    tc = TargetConfig() if target_config is None else target_config
    if demo.wrist_frame != "palm":
        raise ConfigError(f"build_reference: demo wrist_frame {demo.wrist_frame!r} is not supported; "
                          "the hand mapping needs the 'palm' convention (HOI-npz demos)")
    if not dt > 0:
        raise ConfigError(f"build_reference: dt {dt} must be > 0")
    geom = HandGeometry.from_kinematics(kin)
    t_demo = demo.times
    times = geo.resample_times(0.0, float(t_demo[-1]), dt)
    N = times.size
    wrist = geo.interpolate_poses(t_demo, demo.wrist_pose, times)
    tips_h = geo.interpolate_linear(t_demo, demo.fingertips, times)
    obj = geo.interpolate_poses(t_demo, demo.object_pose, times)
    L = human_palm_length(demo)
    L = geo.interpolate_linear(t_demo, np.asarray(L), times) if np.ndim(L) else L
    hf = human_hand_frames(wrist, L)
    knuck = None
    if demo.right_keypoints is not None:
        knuck = geo.interpolate_linear(t_demo, demo.right_keypoints[:, list(_HUMAN_KNUCKLE)], times)
    nt = len(kin.tip_names)
    grip = np.zeros((N, nt))
    if contacts is not None:
        if tuple(contacts.tip_names) != tuple(kin.tip_names):
            raise ConfigError(f"build_reference: contacts are for tips {list(contacts.tip_names)}, the robot has "
                              f"{list(kin.tip_names)}")
        idx = _nearest_rows(t_demo, times)
        flags = contacts.flags[idx]
        blend = _ramp(flags, int(round(tc.contact_ramp / dt)))
        pts_t = contacts.points_obj[idx]
        nrm_t = contacts.normals_obj[idx]
        # hold each contact point through the ramps around its contact
        pts_t, nrm_t = _hold_points(flags, pts_t, nrm_t)
        # squeeze only once every fingertip of the grasp touches (no finger pushes alone)
        grip = _ramp(_squeeze_gate(flags), int(round(tc.contact_ramp / dt)), causal=True) * tc.grip_depth
        off = (kin.tip_radius[None, :] - grip)[..., None] * nrm_t
        contact_tgt = geo.pose_apply(obj[:, None], pts_t + off)
        pts, nrm = contacts.point_obj, contacts.normal_obj
    else:
        flags = np.zeros((N, nt), bool)
        blend = np.zeros((N, nt))
        contact_tgt = None
        pts = np.zeros((nt, 3))
        nrm = np.zeros((nt, 3))
    scale = None if tc.finger_scale is None else np.full(nt, tc.finger_scale)
    palm_t, tip_t = hand_targets(hf, tips_h, geom, knuckles_h=knuck, finger_length_h=human_finger_lengths(demo),
                                 contact=blend, contact_targets=contact_tgt, scale=scale)
    if sdf is not None:
        inv = geo.pose_inverse(obj)
        # fingertips: out of the object by the pad radius (+ clearance when free)
        loc = geo.pose_apply(inv[:, None], tip_t).reshape(-1, 3)
        need = (kin.tip_radius[None, :] + (1.0 - blend) * tc.tip_clearance - grip).reshape(-1)
        r = sdf.query(loc)
        m = r.distance < need
        loc[m] = r.closest[m] + r.normal[m] * need[m, None]
        tip_t = geo.pose_apply(obj[:, None], loc.reshape(N, nt, 3))
        if kin.palm_face is not None:
            palm_t = _palm_onto_object(palm_t, obj, inv, sdf, kin.palm_face, flags, dt, tc)
    table = float(demo.table_height)
    tip_t[..., 2] = np.maximum(tip_t[..., 2], table + kin.tip_radius[None, :] + ik_config.table_margin + tc.table_clearance)
    palm_t[:, 2] = np.maximum(palm_t[:, 2], table + ik_config.palm_table_margin + tc.table_clearance)
    targets = IKTargets(palm=palm_t, tips=tip_t, contact=blend, table_height=table, object_pose=obj)
    solver = IKSolver(kin, ik_config, q_nominal=q_nominal, object_proxy=object_proxy)
    if q_init is None and kin.spec.wrist_joints:
        # floating hand: the virtual wrist coordinates of the first palm target, analytically
        from spider_deploy.robots.models import palm_pose_to_wrist_qpos

        q_init = kin.clip(np.asarray(kin.spec.home, float))
        wi = kin.index([j.name for j in kin.spec.wrist_joints])
        q_init[wi] = palm_pose_to_wrist_qpos(palm_t[0, :3], palm_t[0, 3:], reference=q_init[wi])
        q_init = kin.clip(q_init, ik_config.hard_margin)
    if q_override is not None:
        if q_override.shape != (N, kin.n):
            raise ConfigError(f"build_reference: q_override has shape {q_override.shape}, expected ({N}, {kin.n})")
        res = solver.evaluate(q_override, targets)
    else:
        bound = None
        if ik_config.velocity_fraction > 0:
            bound = np.asarray(kin.spec.limits()["vel"], float) * ik_config.velocity_fraction * float(dt)
        res = solver.solve(targets, q_init=q_init, step_bound=bound)
        if ik_config.limit_fraction > 0:
            # what the robot can follow: human motion (and mocap jitter) asks joints for
            # several times their velocity / acceleration limits; smooth within the limits
            # and re-evaluate the diagnostics of the smoothed solution
            from spider_deploy.trajectory import smooth_within_limits

            lim = kin.spec.limits()  # spec joint order, as q
            qs, rep = smooth_within_limits(
                res.q, dt, lower=lim["lower"], upper=lim["upper"], vel=lim["vel"], acc=lim["acc"], jerk=lim["jerk"],
                fraction=ik_config.limit_fraction, cutoff_hz=ik_config.limit_cutoff_hz, rest_s=ik_config.limit_rest_s)
            ev = solver.evaluate(kin.clip(qs), targets, res.iterations, res.wall_s)
            res = dataclasses.replace(ev, stats=dict(res.stats, limits=rep.to_dict(kin.names)))
    return IKReference(times=times, dt=float(dt), joint_names=kin.names, q=res.q, palm=res.palm,
                              tips=res.tips, palm_target=palm_t, tip_target=tip_t, object_pose=obj,
                              contact_flags=flags.astype(bool), contact_blend=blend,
                              contact_points_obj=pts, contact_normals_obj=nrm,
                              tip_names=kin.tip_names, ik=res)
