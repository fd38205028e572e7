"""Evaluation: how well a simulated object trajectory reproduces the demo's.

Both trajectories are compared **on the demo's clock** (its frame times): the simulated
one is resampled there (positions linearly, rotations by slerp). Errors:

* position error [m]: ``|p_sim(t) − p_demo(t)|``; orientation error [rad]: the geodesic
  angle between the two rotations; each as mean, final and max over the demo frames.
* **lift**: the largest rise of the object above its start, measured on the lowest point
  of its mesh (or its origin without a mesh); ``lift_ratio`` = achieved lift / demo lift
  (NaN when the demo does not lift, i.e. lifts less than ``min_demo_lift``).

Success rules (object tracking):

* ``success_spider`` (SPIDER's evaluation): mean position error < 0.1 m and mean
  orientation error < 0.5 rad.
* ``success_strict``: mean position error < 3 cm, mean orientation error < 0.3 rad and
  final position error < 5 cm.

Object tracking alone is not success: a demo whose hand never reaches the object, or a
robot that never touches it, leaves a resting object resting, with zero error. So both
rules also require the **contact check** (:func:`check_contacts`, :class:`ContactCheck`)
when it is given: the demo's hand touches the object (its contact phases last at least
``min_demo_contact_s``), and the robot touches the object during at least ``min_share``
of the demo's contact time. ``TrackingMetrics.contact_check`` records the check and its reason;
``tracking_spider`` / ``tracking_strict`` keep the tracking-only verdicts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError

__all__ = [
    "ContactCheck",
    "SPIDER_RULE",
    "STRICT_RULE",
    "SuccessRule",
    "TrackingMetrics",
    "check_contacts",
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
class ContactCheck:
    """Did the robot do what the demo's contact phases imply? (:func:`check_contacts`)

    Attributes:
        ok: the demo has contact and the robot touched the object for at least
            ``min_share`` of it.
        reason: why not (empty when ok).
        demo_contact_s: time [s] during which the demo has a fingertip on the object.
        robot_contact_s: of that time, how long the robot touched the object [s].
        share: robot_contact_s / demo_contact_s (NaN without demo contact).
        min_share, min_demo_contact_s: the thresholds.
    """

    ok: bool
    reason: str
    demo_contact_s: float
    robot_contact_s: float
    share: float
    min_share: float
    min_demo_contact_s: float


def check_contacts(demo_flags: np.ndarray | None, robot_contact: np.ndarray, dt: float, *, min_share: float = 0.5,
                   min_demo_contact_s: float = 0.1) -> ContactCheck:
    """Compare the demo's contact phases with the robot's contacts, on one clock.

    Args:
        demo_flags: (N, K) bool, the demo's (debounced) contact of each fingertip per
            row, or None (the demo has no contact).
        robot_contact: (N,) bool, any robot link touches the object at that row.
        dt: row period [s].
        min_share: share of the demo's contact time in which the robot must touch the
            object (its fingers need not be the demo's: an Allegro grasp is not a human one).
        min_demo_contact_s: less demo contact than this [s] means the demo manipulates
            nothing.
    """
    rc = np.asarray(robot_contact, dtype=bool).reshape(-1)
    if not (0 < min_share <= 1) or min_demo_contact_s < 0 or not dt > 0:
        raise ConfigError(f"check_contacts: need 0 < min_share <= 1, min_demo_contact_s >= 0, dt > 0; got "
                          f"{min_share}, {min_demo_contact_s}, {dt}")
    if demo_flags is None:
        demo_any = np.zeros(rc.size, dtype=bool)
    else:
        f = np.asarray(demo_flags, dtype=bool)
        if f.ndim != 2 or f.shape[0] != rc.size:
            raise ConfigError(f"check_contacts: demo_flags {f.shape} and robot_contact {rc.shape} need the same rows")
        demo_any = np.asarray(f.any(axis=1), dtype=bool)
    demo_s = float(demo_any.sum() * dt)
    robot_s = float((demo_any & rc).sum() * dt)
    share = robot_s / demo_s if demo_s > 0 else float("nan")
    if demo_s < min_demo_contact_s:
        reason = (f"the demo's hand touches the object for {demo_s:.3f} s (< {min_demo_contact_s} s) in the "
                  "retargeted stretch: nothing is manipulated, an object left alone tracks perfectly")
        return ContactCheck(False, reason, demo_s, robot_s, share, min_share, min_demo_contact_s)
    if share < min_share:
        reason = (f"the robot touches the object during {share:.0%} of the demo's {demo_s:.2f} s of contact "
                  f"(needs {min_share:.0%})")
        return ContactCheck(False, reason, demo_s, robot_s, share, min_share, min_demo_contact_s)
    return ContactCheck(True, "", demo_s, robot_s, share, min_share, min_demo_contact_s)


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return None if isinstance(v, float) and not math.isfinite(v) else v


@dataclass(frozen=True)
class TrackingMetrics:
    """Object tracking of one trajectory against the demo (units in the names).

    ``success_spider`` / ``success_strict``: the rule on the object's tracking AND the
    contact check (when ``contact_check`` is given); ``tracking_spider`` / ``tracking_strict``:
    the rules on the tracking alone.
    """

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
    tracking_spider: bool = False
    tracking_strict: bool = False
    contact_check: ContactCheck | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (NaN becomes None)."""
        return _clean(asdict(self))

    def with_contacts(self, check: ContactCheck) -> TrackingMetrics:
        """These metrics with the contact check applied to both success rules."""
        return replace(self, contact_check=check, success_spider=self.tracking_spider and check.ok,
                       success_strict=self.tracking_strict and check.ok)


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
                               False, False, False, False)
    s_on_demo = geo.interpolate_poses(st, sp, dt_, extrapolate="clamp")
    pe = np.linalg.norm(s_on_demo[:, :3] - dp[:, :3], axis=1)
    re = geo.quat_angle(s_on_demo[:, 3:], dp[:, 3:])
    z_demo = lowest_point_height(dp, vertices)
    z_sim = lowest_point_height(s_on_demo, vertices)
    demo_lift = float(z_demo.max() - z_demo[0])
    lift = float(max(z_sim.max() - z_sim[0], 0.0))
    ratio = lift / demo_lift if demo_lift >= min_demo_lift else float("nan")
    pm, rm, pf = float(pe.mean()), float(re.mean()), float(pe[-1])
    ok_spider, ok_strict = SPIDER_RULE.passes(pm, rm, pf), STRICT_RULE.passes(pm, rm, pf)
    return TrackingMetrics(
        object_pos_err_mean_m=pm, object_pos_err_final_m=pf, object_pos_err_max_m=float(pe.max()),
        object_rot_err_mean_rad=rm, object_rot_err_final_rad=float(re[-1]), object_rot_err_max_rad=float(re.max()),
        lift_m=lift, demo_lift_m=demo_lift, lift_ratio=float(ratio),
        success_spider=ok_spider, success_strict=ok_strict, tracking_spider=ok_spider, tracking_strict=ok_strict,
    )
