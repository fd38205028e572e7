"""Kinematic reference (IK): the robot configuration that follows the human hand, per frame.

This is the nominal control sequence of the physics optimizer and the **IK-only baseline**.
Everything runs on Pinocchio frame Jacobians, on one core (≥ 200 frames/s, see
``benchmarks/ik_speed.py``).

Layers (each in its module; every name is re-exported here):

* :class:`RobotKinematics` (:mod:`retarget.kinematics_model`) — a Pinocchio model of the
  robot with its named frames (palm, fingertips, flange) and the spec's joint order (names,
  never indices), limits read from :mod:`spider_deploy.robots.spec`.
* :class:`IKSolver` (:mod:`retarget.ik`) — damped least squares (Levenberg–Marquardt) per
  frame, warm-started from the previous frame: palm pose + fingertip positions, smoothness
  towards the previous frame, a posture term for the arm's redundancy, joint limits (clamp +
  limit-avoidance term), table non-penetration (every joint origin and site above the table
  + margin), and object non-penetration of the hand links (half-space distance to the
  object's convex pieces).
* :class:`HandGeometry` + :func:`hand_targets` (:mod:`retarget.hand_mapping`) — the human →
  Allegro mapping. The human palm frame is re-expressed so that the human middle-finger MCP
  lands on the robot's middle knuckle with the palm axes aligned; fingertip targets are
  **relative to each finger's knuckle, scaled** by the robot/human finger-length ratio (the
  Allegro's fingers are ~1.7× a human's); the thumb maps to the Allegro thumb and the pinky
  is dropped.
* :func:`build_reference` (here) — the targets on the sim clock and their solution, an
  :class:`IKReference`. While the (debounced) demo contact of a finger is on, its target
  blends into a point fixed on the object surface (the human contact point projected out of
  the mesh, plus the robot fingertip's pad radius), so the reference touches the surface
  instead of sinking in, and the palm's position weight drops so the longer robot fingers
  can reach.

Units: m, rad; poses ``(x, y, z, qw, qx, qy, qz)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from retarget.hand_mapping import (
    _HUMAN_KNUCKLE,
    HUMAN_FINGER_OF_TIP,
    HandGeometry,
    TargetConfig,
    hand_targets,
    human_finger_lengths,
    human_hand_frames,
    human_palm_length,
)
from retarget.ik import IKConfig, IKResult, IKSolver, IKTargets, ObjectProxy
from retarget.kinematics_model import RobotKinematics
from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError

__all__ = [
    "HUMAN_FINGER_OF_TIP",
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
        if ik_config.velocity_fraction > 0 or ik_config.hand_velocity_fraction > 0:
            vel = np.asarray(kin.spec.limits()["vel"], float)
            frac = np.full(kin.n, ik_config.velocity_fraction if ik_config.velocity_fraction > 0 else np.inf)
            if ik_config.hand_velocity_fraction > 0:
                frac[kin.index([j.name for j in kin.spec.hand.joints])] = ik_config.hand_velocity_fraction
            bound = vel * frac * float(dt)
        res = solver.solve(targets, q_init=q_init, step_bound=bound)
        if ik_config.limit_fraction > 0:
            # what the robot can follow: human motion (and mocap jitter) asks joints for
            # several times their velocity / acceleration limits; smooth within the limits
            # and re-evaluate the diagnostics of the smoothed solution
            from spider_deploy.trajectory import smooth_within_limits

            lim = kin.spec.limits()  # spec joint order, as q
            def smooth(q):
                return smooth_within_limits(
                    q, dt, lower=lim["lower"], upper=lim["upper"], vel=lim["vel"], acc=lim["acc"], jerk=lim["jerk"],
                    fraction=ik_config.limit_fraction, cutoff_hz=ik_config.limit_cutoff_hz,
                    rest_s=ik_config.limit_rest_s)

            qs, rep = smooth(res.q)
            repair: list[dict] = []
            if ik_config.limit_repair_rounds > 0:
                fixer = IKSolver(kin, dataclasses.replace(ik_config, smooth_weight=ik_config.limit_repair_weight),
                                 q_nominal=q_nominal, object_proxy=object_proxy)
                pad = max(1, int(round(0.1 / dt)))
                for _round in range(ik_config.limit_repair_rounds):
                    short = fixer.table_shortfall(kin.clip(qs), table)
                    bad = short > ik_config.limit_repair_tolerance
                    repair.append({"rows": int(bad.sum()), "max_shortfall_m": round(float(short.max()), 4)})
                    if not bad.any():
                        break
                    grow = np.convolve(bad.astype(float), np.ones(2 * pad + 1), mode="same") > 0
                    qs, rep = smooth(fixer.repair(kin.clip(qs), targets, np.nonzero(grow)[0]))
                else:
                    short = fixer.table_shortfall(kin.clip(qs), table)
                    repair.append({"rows": int((short > ik_config.limit_repair_tolerance).sum()),
                                   "max_shortfall_m": round(float(short.max()), 4)})
            if repair:
                # the shifts of the reference from the per-frame solution, over every round
                shift = np.abs(kin.clip(qs) - res.q)
                rep = dataclasses.replace(rep, max_shift=shift.max(0), mean_shift=shift.mean(0),
                                          max_shift_time=shift.argmax(0) * float(dt))
            ev = solver.evaluate(kin.clip(qs), targets, res.iterations, res.wall_s)
            stats = dict(res.stats, limits=rep.to_dict(kin.names))
            if repair:
                stats["limit_repair"] = repair
            res = dataclasses.replace(ev, stats=stats)
    return IKReference(times=times, dt=float(dt), joint_names=kin.names, q=res.q, palm=res.palm,
                              tips=res.tips, palm_target=palm_t, tip_target=tip_t, object_pose=obj,
                              contact_flags=flags.astype(bool), contact_blend=blend,
                              contact_points_obj=pts, contact_normals_obj=nrm,
                              tip_names=kin.tip_names, ik=res)
