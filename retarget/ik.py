"""Per-frame IK on a :class:`~retarget.kinematics_model.RobotKinematics`.

:class:`IKSolver` — damped least squares (Levenberg–Marquardt) per frame, warm-started from
the previous frame: palm pose + fingertip positions, smoothness towards the previous frame,
a posture term for the arm's redundancy, joint limits (clamp + limit-avoidance term), table
non-penetration (every joint origin and site above the table + margin), and object
non-penetration of the hand links (half-space distance to the object's convex pieces,
:class:`ObjectProxy`). :class:`IKConfig` holds its weights and limits, :class:`IKTargets`
the per-frame targets, :class:`IKResult` the solution and its diagnostics. Everything runs
on Pinocchio frame Jacobians, on one core (≥ 200 frames/s, with the opt-in hand boxes too, see
``benchmarks/ik_speed.py``).

Units: m, rad; poses ``(x, y, z, qw, qx, qy, qz)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from retarget.kinematics_model import RobotKinematics, _cross, _point_jacobians
from retarget.object_proxy import ObjectProxy
from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError

__all__ = ["IKConfig", "IKResult", "IKSolver", "IKTargets", "ObjectProxy"]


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
        link_object_margin: clearance [m] of the hand's collision boxes (palm and
            phalanges, :attr:`RobotKinematics.hand_boxes`) from the object and above the
            table: each box against each convex piece by the piece's face planes (the box's
            deepest corner per plane, so a box face straddling an object edge counts, not
            only its corners), besides the joint origins' ``object_margin``. Negative: off
            (the joint origins and link midpoints alone, as before). The joint-origin term
            misses a finger link's sides: its boxes are 0.98 x 1.38 cm half thick (1.69 cm to
            an edge) against the 1.2 cm margin, and on manipnet_wineglass3_a the reference's
            index links sat 0.2-0.4 cm inside the glass before the grasp.
        arm_object_margin: clearance [m] of the arm links' collision capsules (their ends
            plus radius, as for the table) from the object; negative: off (the arm is kept
            out of the table only). With the hand's boxes kept out, the IK may take an arm
            configuration whose forearm passes through the object (manipnet_mug3_a:
            panda_link5 8 cm inside the mug).
        limit_repair_rounds: after the limit smoothing, this many rounds (0: none) of: find
            the rows where a watched body point (palm, pads, joint origins, link and box
            points) is more than ``limit_repair_tolerance`` [m] under its table clearance,
            re-solve them (and 0.1 s around them) starting from the smoothed rows, pulled
            towards them by ``limit_repair_weight`` [1/rad] instead of the smoothness term,
            with the table and object terms on, and smooth the result again. The smoothing
            cuts through joint space where the per-frame solution is faster than the
            joints: on manipnet_cube_med2_a and teapot2_a it put the palm box 9.5 cm and
            panda_link6 8.7 cm into the table where the per-frame solution had them above it.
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
        hand_velocity_fraction: the same bound for the hand's joints only (0: as
            ``velocity_fraction``). The per-frame IK of a finger whose tip is far from its
            target can jump to another solution in one frame (ring_j3 1.57 -> 0.08 rad in
            two 5 ms frames on manipnet_wineglass3_b); bounding the fingers alone keeps the
            finger in its basin without making the arm lag the palm target.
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
    hand_velocity_fraction: float = 0.0
    link_table_clearance: bool = True
    link_object_margin: float = -1.0
    arm_object_margin: float = -1.0
    limit_repair_rounds: int = 0
    limit_repair_weight: float = 1.0
    limit_repair_tolerance: float = 0.005

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if k in ("link_object_margin", "arm_object_margin"):
                if not np.isfinite(v):
                    raise ConfigError(f"IKConfig.{k} must be finite, got {v}")
                continue
            if isinstance(v, float) and not v >= 0:
                raise ConfigError(f"IKConfig.{k} must be >= 0, got {v}")
        for k in ("limit_fraction", "velocity_fraction", "hand_velocity_fraction"):
            if getattr(self, k) > 1:
                raise ConfigError(f"IKConfig.{k} must be <= 1, got {getattr(self, k)}")
        if self.limit_fraction > 0 and not self.limit_cutoff_hz > 0:
            raise ConfigError(f"IKConfig.limit_cutoff_hz must be > 0, got {self.limit_cutoff_hz}")
        if self.iterations < 1 or self.first_iterations < 1:
            raise ConfigError("IKConfig.iterations and first_iterations must be >= 1")
        if self.limit_repair_rounds < 0:
            raise ConfigError(f"IKConfig.limit_repair_rounds must be >= 0, got {self.limit_repair_rounds}")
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
        k_link = len(pts)
        if config.link_table_clearance:
            for jid, off, _rad in kin.link_points:
                pts.append((jid, off, False))
            extra = np.concatenate([extra, [rad for _j, _o, rad in kin.link_points]])
        # the hand's collision boxes: their corners (table term, and the object term per box)
        n_box = 0
        k_box = len(pts)
        if config.link_object_margin >= 0 and config.body_points == "all" and kin.hand_boxes:
            for jid, corners in kin.hand_boxes:
                for c in corners:
                    pts.append((jid, c, True))
            n_box = len(kin.hand_boxes)
            extra = np.concatenate([extra, np.zeros(8 * n_box)])
        self._bp_joint = [p_[0] for p_ in pts]
        self._bp_offset = np.array([p_[1] for p_ in pts]).reshape(-1, 3)
        # the distinct joints carrying body points, and each point's index among them
        self._bp_joints = sorted(set(self._bp_joint))
        self._bp_slot = np.array([self._bp_joints.index(j) for j in self._bp_joint], int)
        self._bp_hand = np.array([p_[2] for p_ in pts])
        self._jo_mask = np.stack([support(j) for j in self._bp_joint])
        self.max_step = 0.3  # [rad] trust region of one iteration
        self.jo_table_margin = np.where(self._bp_hand, config.table_margin, 3.0 * config.table_margin)
        if config.link_table_clearance and kin.link_points:
            # link surface points: radius + table_margin (joint origins keep their 3 x margin)
            k1 = k_link + len(kin.link_points)
            self.jo_table_margin[k_link:k1] = extra[k_link:k1] + config.table_margin
        if n_box:
            k1 = k_box + 8 * n_box
            self.jo_table_margin[k_box:k1] = config.link_object_margin
            self._bp_hand[k_box:k1] = False  # the object term of the boxes is per box, below
        # (n_box, 8) indices of each box's corners among the body points
        self.box_corners = k_box + np.arange(8 * n_box).reshape(n_box, 8)
        obj_pts = self._bp_hand.copy()
        obj_margin = np.full(len(pts), config.object_margin)
        if config.arm_object_margin >= 0 and config.link_table_clearance and kin.link_points:
            k1 = k_link + len(kin.link_points)
            obj_pts[k_link:k1] = True
            obj_margin[k_link:k1] = extra[k_link:k1] + config.arm_object_margin
        self.obj_joint_idx = np.nonzero(obj_pts)[0]
        self.obj_margin = obj_margin[self.obj_joint_idx]
        max_rows = 6 + 4 * len(kin.tip_fids) + 1 + len(self._bp_joint) + len(self.obj_joint_idx) + n_box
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
        use_box = use_obj and self.box_corners.size > 0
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
                jo = self._body_points(data)
                if use_obj:
                    ji = self.obj_joint_idx
                    d0, nrm = proxy.distance((jo[ji] - p_o) @ R_o)  # type: ignore[union-attr]
                    omargin = self.obj_margin
                    if use_box:
                        C = jo[self.box_corners]  # (B, 8, 3); corner k at centre + sum ±e_i (bits of k)
                        cen = C.mean(axis=1)
                        E = 0.5 * (C[:, [4, 2, 1]] - C[:, [0, 0, 0]])  # half-edge vectors
                        kb, bc, bd0, bn = proxy.box_distance(  # type: ignore[union-attr]
                            (cen - p_o) @ R_o, E @ R_o, reach=cfg.link_object_margin + 0.02)
                        # each box near the object by its binding corner
                        ji = np.concatenate([ji, self.box_corners[kb, bc]])
                        d0 = np.concatenate([d0, bd0])
                        nrm = np.concatenate([nrm, bn])
                        omargin = np.concatenate([omargin, np.full(len(kb), cfg.link_object_margin)])
                    jo0 = jo[ji].copy()
                    nw = nrm @ R_o.T  # world-frame normals
            if use_obj:
                # watched points (joint origins, link midpoints, arm capsule ends) and each box's
                # binding corner: linearised half-space distance to the binding plane
                d = d0 + np.einsum("ij,ij->i", nw, jo[ji] - jo0) - omargin
                act = np.nonzero(d < 0)[0]
                if act.size:
                    ia = ji[act]
                    nv_ = nw[act]
                    k_ = act.size
                    # nᵀ (Jlin − [p]× Jang) = nᵀ Jlin − (n × p)ᵀ Jang
                    Jbuf[m:m + k_] = cfg.object_weight * (nv_ @ Jlin - _cross(nv_, jo[ia]) @ Jang) * self._jo_mask[ia]
                    rbuf[m:m + k_] = cfg.object_weight * d[act]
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

    def table_shortfall(self, qs: np.ndarray, table: float) -> np.ndarray:
        """(N,) how far [m] the deepest watched point of each row of ``qs`` (N, n) is under
        its table clearance (palm ``palm_table_margin``, pads their radius + ``table_margin``,
        body points their margins; 0 where every point is above its limit)."""
        kin, cfg = self.kin, self.cfg
        out = np.zeros(len(qs))
        zmin_tip = table + kin.tip_radius + cfg.table_margin
        zmin_palm = table + cfg.palm_table_margin
        zmin_jo = table + self.jo_table_margin
        for t, q in enumerate(qs):
            pin.framesForwardKinematics(kin.model, kin.data, kin.pin_q(q))
            short = zmin_palm - kin.data.oMf[kin.palm_fid].translation[2]
            for k, f in enumerate(kin.tip_fids):
                short = max(short, zmin_tip[k] - kin.data.oMf[f].translation[2])
            if len(self._bp_joint):
                short = max(short, float(np.max(zmin_jo - self._body_points(kin.data)[:, 2])))
            out[t] = max(short, 0.0)
        return out

    def _body_points(self, data) -> np.ndarray:
        """(K, 3) world positions of the watched body points from ``data.oMi`` (placements
        up to date), one read per carrying joint."""
        if not self._bp_joints:
            return np.zeros((0, 3))
        R = np.stack([data.oMi[j].rotation for j in self._bp_joints])
        p = np.stack([data.oMi[j].translation for j in self._bp_joints])
        s = self._bp_slot
        return np.einsum("kij,kj->ki", R[s], self._bp_offset) + p[s]

    def repair(self, qs: np.ndarray, targets: IKTargets, rows: np.ndarray) -> np.ndarray:
        """``qs`` (N, n) with ``rows`` re-solved from themselves: each row starts at and is
        pulled towards its own configuration (this solver's ``smooth_weight``), with the
        targets, the table and the object terms of ``targets``."""
        cfg = self.cfg
        out = qs.copy()
        for t in rows:
            wpp, wpr, wt = self.weights(targets.contact[t])
            obj = None if targets.object_pose is None else targets.object_pose[t]
            out[t], _ = self.solve_frame(qs[t], targets.palm[t], targets.tips[t], wpp, wpr, wt,
                                         targets.table_height, qs[t], obj, 3 * cfg.iterations)
        return out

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
