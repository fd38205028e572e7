"""Evaluation: how well a simulated object trajectory reproduces the demo's.

Both trajectories are compared **on the demo's clock** (its frame times): the simulated
one is resampled there (positions linearly, rotations by slerp). Errors:

* position error [m]: ``|p_sim(t) − p_demo(t)|``; orientation error [rad]: the geodesic
  angle between the two rotations; each as mean, final and max over the demo frames.
* **lift**: the largest rise of the object above its start, measured on the lowest point
  of its mesh (or its origin without a mesh); ``lift_ratio`` = achieved lift / demo lift
  (NaN when the demo does not lift, i.e. lifts less than ``min_demo_lift``).

Success rules:

* ``success_spider`` (SPIDER's evaluation): mean position error < 0.1 m and mean
  orientation error < 0.5 rad.
* ``success_strict``: mean position error < 3 cm, mean orientation error < 0.3 rad and
  final position error < 5 cm.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError

__all__ = [
    "SPIDER_RULE",
    "STRICT_RULE",
    "SuccessRule",
    "TrackingMetrics",
    "evaluate_tracking",
    "lowest_point_height",
]


@dataclass(frozen=True)
class SuccessRule:
    """Thresholds of a success rule (None = not part of the rule)."""

    name: str
    pos_mean_m: float
    rot_mean_rad: float
    pos_final_m: float | None = None

    def passes(self, pos_mean: float, rot_mean: float, pos_final: float) -> bool:
        ok = pos_mean < self.pos_mean_m and rot_mean < self.rot_mean_rad
        if self.pos_final_m is not None:
            ok = ok and pos_final < self.pos_final_m
        return bool(ok and math.isfinite(pos_mean) and math.isfinite(rot_mean))


SPIDER_RULE = SuccessRule("spider", pos_mean_m=0.1, rot_mean_rad=0.5)
STRICT_RULE = SuccessRule("strict", pos_mean_m=0.03, rot_mean_rad=0.3, pos_final_m=0.05)


@dataclass(frozen=True)
class TrackingMetrics:
    """Object tracking of one trajectory against the demo (units in the names)."""

    object_pos_err_mean_m: float
    object_pos_err_final_m: float
    object_pos_err_max_m: float
    object_rot_err_mean_rad: float
    object_rot_err_final_rad: float
    object_rot_err_max_rad: float
    lift_m: float
    demo_lift_m: float
    lift_ratio: float
    success_spider: bool
    success_strict: bool

    def to_dict(self) -> dict:
        """JSON-ready dict (NaN becomes None)."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def lowest_point_height(poses: np.ndarray, vertices: np.ndarray | None) -> np.ndarray:
    """z [m] of the lowest mesh vertex (object frame ``vertices`` (V, 3)) at each pose (T, 7);
    the pose's own z without a mesh."""
    poses = np.asarray(poses, float)
    if vertices is None:
        return poses[:, 2].copy()
    v = np.asarray(vertices, float)
    # z of R v + p: third row of R times v
    R = geo.quat_to_matrix(poses[:, 3:])  # (T, 3, 3)
    return (v @ R[:, 2, :].T).min(axis=0) + poses[:, 2]


def evaluate_tracking(sim_times: np.ndarray, sim_pose: np.ndarray, demo_times: np.ndarray,
                      demo_pose: np.ndarray, *, vertices: np.ndarray | None = None,
                      min_demo_lift: float = 0.02) -> TrackingMetrics:
    """Metrics of the simulated object poses ``sim_pose`` (M, 7) at ``sim_times`` (M,) against
    ``demo_pose`` (T, 7) at ``demo_times`` (T,), on the demo's clock.

    Demo frames past the end of the simulation hold the last simulated pose. ``vertices``
    (object frame) measure the lift on the lowest point. A simulation with non-finite poses
    (diverged) gets NaN errors and fails both rules.
    """
    st = np.asarray(sim_times, float)
    dt_ = np.asarray(demo_times, float)
    sp = np.asarray(sim_pose, float)
    dp = np.asarray(demo_pose, float)
    if sp.shape != (st.size, 7) or dp.shape != (dt_.size, 7):
        raise ConfigError(f"evaluate_tracking: poses {sp.shape}, {dp.shape} do not match times "
                          f"({st.size},), ({dt_.size},) with 7 columns")
    if not np.all(np.isfinite(sp)):
        # a diverged simulation has no meaningful error: NaN metrics, never a success
        nan = float("nan")
        z_demo = lowest_point_height(dp, vertices)
        return TrackingMetrics(nan, nan, nan, nan, nan, nan, nan, float(z_demo.max() - z_demo[0]), nan,
                               False, False)
    s_on_demo = geo.interpolate_poses(st, sp, dt_, extrapolate="clamp")
    pe = np.linalg.norm(s_on_demo[:, :3] - dp[:, :3], axis=1)
    re = geo.quat_angle(s_on_demo[:, 3:], dp[:, 3:])
    z_demo = lowest_point_height(dp, vertices)
    z_sim = lowest_point_height(s_on_demo, vertices)
    demo_lift = float(z_demo.max() - z_demo[0])
    lift = float(max(z_sim.max() - z_sim[0], 0.0))
    ratio = lift / demo_lift if demo_lift >= min_demo_lift else float("nan")
    pm, rm, pf = float(pe.mean()), float(re.mean()), float(pe[-1])
    return TrackingMetrics(
        object_pos_err_mean_m=pm, object_pos_err_final_m=pf, object_pos_err_max_m=float(pe.max()),
        object_rot_err_mean_rad=rm, object_rot_err_final_rad=float(re[-1]), object_rot_err_max_rad=float(re.max()),
        lift_m=lift, demo_lift_m=demo_lift, lift_ratio=float(ratio),
        success_spider=SPIDER_RULE.passes(pm, rm, pf), success_strict=STRICT_RULE.passes(pm, rm, pf),
    )
