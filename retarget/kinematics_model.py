"""The robot for the IK: a Pinocchio model with its named frames, in the spec's joint order.

:class:`RobotKinematics` holds the Pinocchio model of the robot (from the project's own MJCF,
:mod:`spider_deploy.robots.models`), its named frames (palm, fingertips, flange), the spec's
joint order (names, never indices) and limits (:mod:`spider_deploy.robots.spec`), the
fingertip pad radii, the palm's front face and the arm links' collision points. The IK
(:mod:`retarget.ik`), the hand mapping (:mod:`retarget.hand_mapping`) and the reference
builder (:mod:`retarget.kinematic`) work on it.

Units: m, rad; poses ``(x, y, z, qw, qx, qy, qz)``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.spec import RobotSpec

__all__ = ["RobotKinematics"]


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
        hand_boxes: ((Pinocchio body frame name, centre (3,), axes (3, 3) as columns,
            half sizes (3,)), ...) in that body's frame: the hand's collision boxes (the
            last arm link's, the palm's and the phalanges'), whose corners the IK keeps out of the object and above the
            table (:attr:`IKConfig.link_object_margin`).

    The configuration vector used everywhere here is in **spec joint order**; the class
    scatters it into Pinocchio's q. Not thread-safe (one ``pinocchio.Data``).
    """

    def __init__(self, spec: RobotSpec, model: pin.Model, q_index: np.ndarray,
                 tip_radius: np.ndarray | float = 0.012,
                 palm_face: tuple[np.ndarray, np.ndarray] | None = None,
                 link_points: tuple = (), hand_boxes: tuple = ()) -> None:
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
        # hand boxes as (Pinocchio joint id, the 8 corners (8, 3) in that joint's frame)
        self.hand_boxes: list[tuple[int, np.ndarray]] = []
        for bname, c, axes, half in hand_boxes:
            fids = [i for i, f in enumerate(model.frames) if f.name == bname and f.type == pin.FrameType.BODY]
            if not fids:
                raise ConfigError(f"RobotKinematics: hand box on unknown body {bname!r}")
            half = np.asarray(half, float)
            if half.shape != (3,) or not np.all(half > 0):
                raise ConfigError(f"RobotKinematics: hand box on {bname!r}: half sizes {half.tolist()} must be 3 values > 0")
            M = model.frames[fids[0]].placement
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
            corners = np.asarray(c, float) + (signs * half) @ np.asarray(axes, float).T
            self.hand_boxes.append((int(model.frames[fids[0]].parentJoint), corners @ M.rotation.T + M.translation))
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
        return cls(spec, pm, qi, np.array(radius), palm_face=face, link_points=_arm_link_points(mj, pm, spec),
                   hand_boxes=_hand_boxes(mj, spec))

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


def _hand_boxes(mj, spec: RobotSpec) -> tuple:
    """The hand's collision boxes (see :class:`RobotKinematics`): every colliding box geom
    of the last arm link's body (the flange and the hand's mount) or, without an arm, of the
    palm site's body, and of the bodies below it, in its body's frame."""
    import mujoco

    sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, spec.palm_site)
    if sid < 0:
        return ()
    root = int(mj.site_bodyid[sid])
    if spec.arm is not None:
        j = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, spec.arm.joints[-1].name)
        if j >= 0:
            root = int(mj.jnt_bodyid[j])

    def below(b: int) -> bool:
        while b > 0:
            if b == root:
                return True
            b = int(mj.body_parentid[b])
        return False

    out = []
    for g in range(mj.ngeom):
        b = int(mj.geom_bodyid[g])
        if mj.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX or not (mj.geom_contype[g] or mj.geom_conaffinity[g]) \
                or not below(b):
            continue
        R9 = np.empty(9)
        mujoco.mju_quat2Mat(R9, mj.geom_quat[g])
        out.append((mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, b), np.array(mj.geom_pos[g]),
                    R9.reshape(3, 3), np.array(mj.geom_size[g, :3])))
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
