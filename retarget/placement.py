"""Placement: where the demo's world frame goes in the robot base frame.

A demo lives in its own world frame (z up, table at ``demo.table_height``). A
:class:`Placement` maps it into the robot base frame by a yaw about +z and a translation,
so that the table lands at ``table_height`` (robot base frame; 0 = the robot stands on the
table)::

    p_robot = Rz(yaw) @ (p_demo - [0, 0, demo_table_height]) + [x, y, table_height]

It comes from a placement file (JSON, :func:`load_placement`) or from
:func:`auto_placement`, a deterministic search over the object's start position on the
table in front of the robot (distance and bearing from the base) and the demo's yaw. Each
candidate is scored by solving the arm IK along the palm path (subsampled): the worst
palm residual, the smallest joint-limit margin, the smallest manipulability and the
fastest joint motion the path asks for (the arm IK warm-started along the path at
``velocity_fps``; a placement whose path passes near a singularity or flips an IK branch
asks a joint for several times its velocity limit, which the reference can then only
follow by leaving the hand). The best grid point is refined by a local search.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from spider_deploy.formats.placement import Placement

__all__ = ["PlacementConfig", "auto_placement", "transform_demo"]


def transform_demo(demo, placement: Placement):
    """The demo (:class:`spider_deploy.formats.demo.Demo`) expressed in the robot base frame."""
    kp = None if demo.right_keypoints is None else placement.apply_points(demo.right_keypoints)
    return dataclasses.replace(
        demo,
        wrist_pose=placement.apply_poses(demo.wrist_pose),
        fingertips=placement.apply_points(demo.fingertips),
        object_pose=placement.apply_poses(demo.object_pose),
        right_keypoints=kp,
        table_height=placement.table_height + (demo.table_height - placement.demo_table_height),
    )


# --- automatic placement --------------------------------------------------------------------


@dataclass(frozen=True)
class PlacementConfig:
    """Search space and score of :func:`auto_placement`.

    Attributes:
        table_height: table top in the robot base frame [m].
        distance: (min, max) distance of the object's start from the base axis [m].
        bearing: (min, max) bearing of the object's start, from the base's +x [rad].
        n_distance, n_bearing, n_yaw: grid sizes (yaw covers the full circle).
        n_frames: palm-path frames scored per candidate in the refinement (evenly
            subsampled); ``n_frames_coarse`` on the grid.
        margin_target: joint-limit margin [rad] below which a candidate is penalised.
        w_pos [1/m], w_rot [1/rad], w_margin [1/rad], w_manip: score weights.
        w_center: tie-breaker toward the object straight in front of the robot at
            ``nominal_distance`` [m] (many placements are equally reachable).
        refine_steps: rounds of local refinement (each halves the steps).
        velocity_fps: rate [frames/s] of the path on which the joint speeds are scored (the
            IK warm-started frame to frame; 0: not scored); ``velocity_target``: the share
            of the velocity limits above which a candidate is penalised, by ``w_vel`` per
            unit of the peak ratio over it.
    """

    table_height: float = 0.0
    distance: tuple[float, float] = (0.40, 0.70)
    bearing: tuple[float, float] = (-0.8, 0.8)
    n_distance: int = 3
    n_bearing: int = 3
    n_yaw: int = 8
    n_frames: int = 10
    n_frames_coarse: int = 5
    margin_target: float = 0.3
    w_pos: float = 20.0
    w_rot: float = 2.0
    w_margin: float = 3.0
    w_manip: float = 5.0
    w_center: float = 0.05
    nominal_distance: float = 0.55
    refine_steps: int = 2
    velocity_fps: float = 0.0
    velocity_target: float = 0.8
    w_vel: float = 2.0


def _candidate_placement(demo, r: float, phi: float, yaw: float, cfg: PlacementConfig) -> Placement:
    o = np.asarray(demo.object_pose[0, :3], float)
    c, s = math.cos(yaw), math.sin(yaw)
    rot_o = np.array([c * o[0] - s * o[1], s * o[0] + c * o[1]])
    target = np.array([r * math.cos(phi), r * math.sin(phi)])
    off = target - rot_o
    return Placement(yaw=yaw, x=float(off[0]), y=float(off[1]), table_height=cfg.table_height,
                     demo_table_height=float(demo.table_height), source="auto")


def auto_placement(demo, kin, palm_targets_demo: np.ndarray, config: PlacementConfig = PlacementConfig(),
                   ik_config=None) -> Placement:
    """Search the placement that makes the palm path reachable with margin.

    Args:
        demo: the demo (its object start pose and table height are used).
        kin: :class:`retarget.kinematic.RobotKinematics` of the robot (with an arm).
        palm_targets_demo: (T, 7) robot palm-frame targets in the **demo** frame (from
            :func:`retarget.kinematic.hand_targets`).
        config: search space and score.

    Returns the best :class:`Placement` with its ``score`` diagnostics. Deterministic.
    """
    from retarget.kinematic import IKConfig, IKSolver, IKTargets

    if kin.spec.arm is None:
        # A floating hand reaches everywhere: keep the demo where it is, table matched.
        return Placement(yaw=0.0, x=0.0, y=0.0, table_height=config.table_height,
                         demo_table_height=float(demo.table_height), source="auto",
                         score={"note": "floating hand: identity placement"})
    T = palm_targets_demo.shape[0]
    full = np.asarray(palm_targets_demo, float)

    def frames(n: int) -> np.ndarray:
        return full[np.unique(np.linspace(0, T - 1, min(n, T)).round().astype(int))]

    coarse_path, fine_path = frames(config.n_frames_coarse), frames(config.n_frames)
    vel_path, vel_dt = None, None
    if config.velocity_fps > 0 and T > 2:
        t_demo = np.asarray(demo.times, float)
        if t_demo.shape == (T,):
            n_v = max(3, int(round((t_demo[-1] - t_demo[0]) * config.velocity_fps)) + 1)
            iv = np.unique(np.linspace(0, T - 1, min(n_v, T)).round().astype(int))
            vel_path, vel_dt = full[iv], np.diff(t_demo[iv])
    icfg = ik_config or IKConfig(tip_weight=0.0, tip_weight_contact=0.0, smooth_weight=0.0,
                                 iterations=12, first_iterations=40, first_starts=2, object_weight=0.0,
                                 tolerance=1e-4, body_points="arm")
    solver = IKSolver(kin, icfg)
    arm = kin.arm_mask
    lo, hi = kin.lower[arm], kin.upper[arm]
    vlim = np.asarray(kin.spec.limits()["vel"], float)[arm]
    pfid = kin.palm_fid
    import pinocchio as pin

    def score(pl: Placement, path: np.ndarray | None = None, r: float = 0.0, phi: float = 0.0) -> tuple[float, dict]:
        path = fine_path if path is None else path
        palm = pl.apply_poses(path)
        tips = np.repeat(palm[:, None, :3], len(kin.tip_fids), axis=1)
        tg = IKTargets(palm=palm, tips=tips, contact=np.zeros((len(path), len(kin.tip_fids))),
                       table_height=pl.table_height)
        res = solver.solve(tg)
        margin = float(np.min(np.minimum(res.q[:, arm] - lo, hi - res.q[:, arm])))
        manip = np.inf
        for q in res.q:
            pin.computeJointJacobians(kin.model, kin.data, kin.pin_q(q))
            J = pin.getFrameJacobian(kin.model, kin.data, pfid, pin.LOCAL_WORLD_ALIGNED)[:, kin.q_index[arm]]
            manip = min(manip, float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0))))
        pe, re = float(res.palm_pos_err.max()), float(res.palm_rot_err.max())
        c = config
        vel_ratio = 0.0
        if vel_path is not None:
            # the whole path at velocity_fps, warm-started frame to frame: the joint speeds it asks
            vpalm = pl.apply_poses(vel_path)
            vt = IKTargets(palm=vpalm, tips=np.repeat(vpalm[:, None, :3], len(kin.tip_fids), axis=1),
                           contact=np.zeros((len(vel_path), len(kin.tip_fids))), table_height=pl.table_height)
            vq = solver.solve(vt).q[:, arm]
            assert vel_dt is not None
            vel_ratio = float(np.max(np.abs(np.diff(vq, axis=0)) / (vel_dt[:, None] * vlim)))
        s = (c.w_pos * pe + c.w_rot * re + c.w_margin * max(0.0, c.margin_target - margin)
             + c.w_vel * max(0.0, vel_ratio - c.velocity_target)
             - c.w_manip * min(manip, 0.1)
             + c.w_center * (((r - c.nominal_distance) / 0.1) ** 2 + (phi / max(abs(c.bearing[0]), abs(c.bearing[1]), 1e-3)) ** 2))
        return s, {"palm_pos_err_max_m": pe, "palm_rot_err_max_rad": re, "min_limit_margin_rad": margin,
                   "min_manipulability": manip, "peak_velocity_of_limit": vel_ratio, "score": s}

    c = config
    rs = np.linspace(*c.distance, c.n_distance)
    ps = np.linspace(*c.bearing, c.n_bearing)
    ys = np.arange(c.n_yaw) * (2 * math.pi / c.n_yaw)
    best: tuple[float, tuple[float, float, float], dict] | None = None
    evaluated = 0
    for r in rs:
        for p in ps:
            for y in ys:
                pl = _candidate_placement(demo, float(r), float(p), float(y), c)
                s, info = score(pl, coarse_path, float(r), float(p))
                evaluated += 1
                if best is None or s < best[0] - 1e-12:
                    best = (s, (float(r), float(p), float(y)), info)
    # the grid winner, rescored on the finer path, starts the local refinement
    assert best is not None
    r0, p0, y0 = best[1]
    s, info = score(_candidate_placement(demo, r0, p0, y0, c), None, r0, p0)
    best = (s, best[1], info)
    steps = np.array([
        (rs[1] - rs[0]) / 2 if len(rs) > 1 else 0.05,
        (ps[1] - ps[0]) / 2 if len(ps) > 1 else 0.1,
        (2 * math.pi / c.n_yaw) / 2,
    ])
    for _ in range(c.refine_steps):
        improved = True
        while improved:
            improved = False
            center = np.array(best[1])
            for d in range(3):
                for sgn in (-1.0, 1.0):
                    cand = center.copy()
                    cand[d] += sgn * steps[d]
                    cand[0] = float(np.clip(cand[0], *c.distance))
                    cand[1] = float(np.clip(cand[1], *c.bearing))
                    pl = _candidate_placement(demo, float(cand[0]), float(cand[1]), float(cand[2]), c)
                    s, info = score(pl, None, float(cand[0]), float(cand[1]))
                    evaluated += 1
                    if s < best[0] - 1e-9:
                        best = (s, (float(cand[0]), float(cand[1]), float(cand[2])), info)
                        improved = True
        steps = steps / 2
    s, (r, p, y), info = best
    pl = _candidate_placement(demo, r, p, y % (2 * math.pi), c)
    info = dict(info, object_distance_m=r, object_bearing_rad=p, candidates=evaluated)
    return dataclasses.replace(pl, score=info)
