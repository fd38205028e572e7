"""Is an exported joint command deployable? The pre-flight's limits, checked at export.

``spider-deploy check`` (``hardware.safety.preflight``) refuses an episode whose joint
targets, played as the streamer plays them, leave :data:`spider_deploy.margins.DEPLOY_MARGINS`.
The export (:mod:`retarget.pipeline`) builds its command inside those margins (limit
smoothing, table and flange clearance) and then checks it here with the same numbers
and the same interpolation, so that what ``retarget`` writes passes ``check`` by
construction; the command layer still runs the pre-flight itself on the written episode.

The checks (a subset of the pre-flight's; the ones the export's own steps can break):

* ``position``: every target inside its position limits less the margin (arm and
  virtual wrist ``position_margin_rad``, hand ``hand_position_margin_rad``);
* ``velocity`` / ``acceleration`` / ``jerk``: the samples through the streamer's
  smoothing and C² spline (:class:`spider_deploy.trajectory.SplineTrack`, end velocities
  clamped to the episode's), sampled every ``arm_period_s`` (arm) / ``hand_period_s``
  (hand), backward differences, within ``limit_fraction`` of the spec's limits (FR3:
  position-dependent velocity limit);
* ``table_clearance``: fingertip sites and the flange above the table top by their
  clearances (forward kinematics of the scene).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from spider_deploy.margins import DEPLOY_MARGINS, DeployMargins
from spider_deploy.robots.spec import RobotSpec
from spider_deploy.trajectory import SplineTrack

__all__ = ["EXPORT_ARM_ASSIST", "EXPORT_PROJECTION_ROUNDS", "DeployCheck", "check_deployable", "limit_controls", "position_bounds"]


@dataclass(frozen=True)
class DeployCheck:
    """Result of :func:`check_deployable`: ``ok`` when nothing is violated; ``violations``
    one line each (check, joint or site, worst value, limit, time); ``peaks`` the largest
    velocity / acceleration / jerk as a fraction of the limit, per joint."""

    ok: bool
    violations: tuple[str, ...] = ()
    peaks: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"ok": self.ok, "violations": list(self.violations), "peaks": self.peaks}


def position_bounds(robot: RobotSpec, margins: DeployMargins = DEPLOY_MARGINS) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (n_joints,) in the spec's joint order: the position limits less the
    deployment margins (arm and virtual wrist, hand)."""
    lim = robot.limits()
    n, nh = len(robot.joint_names), len(robot.hand.joints)
    margin = np.full(n, margins.position_margin_rad)
    margin[n - nh:] = margins.hand_position_margin_rad
    return lim["lower"] + margin, lim["upper"] - margin


def _groups(robot: RobotSpec, margins: DeployMargins):
    nw, na, nh = len(robot.wrist_joints), len(robot.arm_joints), len(robot.hand.joints)
    out = []
    if na:
        out.append(("arm", slice(nw, nw + na), margins.arm_period_s))
    out.append(("hand", slice(nw + na, nw + na + nh), margins.hand_period_s))
    return out


def check_deployable(q: np.ndarray, dt: float, robot: RobotSpec, *, model: mujoco.MjModel | None = None,
                     table_height: float | None = None, margins: DeployMargins = DEPLOY_MARGINS) -> DeployCheck:
    """Check joint targets ``q`` (N, n_joints) at ``dt`` [s], in ``robot``'s joint order,
    against the deployment margins (module docstring).

    Args:
        model: a MuJoCo model with the robot's joints and sites (the scene) for the
            clearance check; None skips it.
        table_height: table top z [m] in the model's frame (with ``model``).
    """
    q = np.asarray(q, dtype=float)
    names = robot.joint_names
    lim = robot.limits()
    out: list[str] = []
    times = np.arange(q.shape[0]) * dt
    lo, hi = position_bounds(robot, margins)
    bad = (q < lo - 1e-9) | (q > hi + 1e-9)
    for j in np.nonzero(bad.any(axis=0))[0]:
        k = int(np.argmax(np.maximum(lo[j] - q[:, j], q[:, j] - hi[j])))
        lim_j = lo[j] if q[k, j] < lo[j] else hi[j]
        out.append(f"position: joint {names[j]} {q[k, j]:.4f} beyond {lim_j:.4f} at t={times[k]:.3f} s")
    qd = np.gradient(q, dt, axis=0) if q.shape[0] > 1 else np.zeros_like(q)
    f = margins.limit_fraction
    peaks: dict[str, dict[str, float]] = {"velocity": {}, "acceleration": {}, "jerk": {}}
    for _part, sl, period in _groups(robot, margins):
        track = SplineTrack(0.0, dt, q[:, sl], qd[0, sl], qd[-1, sl], smoothing_s=margins.smoothing_s)
        k = int(math.floor(track.duration / period)) + 1
        t = np.arange(k) * period
        P, _, _ = track.sample(t)
        if P.shape[0] < 4:
            continue
        v = np.diff(P, axis=0) / period
        a = np.diff(v, axis=0) / period
        jk = np.diff(a, axis=0) / period
        if robot.arm is not None and _part == "arm" and robot.arm.position_dependent_velocity:
            vlim = robot.arm.velocity_limits(P[1:])
        else:
            vlim = np.broadcast_to(lim["vel"][sl], v.shape)
        for what, x, L in (("velocity", v, vlim), ("acceleration", a, np.broadcast_to(lim["acc"][sl], a.shape)),
                           ("jerk", jk, np.broadcast_to(lim["jerk"][sl], jk.shape))):
            ratio = np.abs(x) / L
            for c, name in enumerate(names[sl]):
                r = int(np.argmax(ratio[:, c]))
                peaks[what][name] = round(float(ratio[r, c]), 4)
                if ratio[r, c] > f:
                    out.append(f"{what}: joint {name} {abs(x[r, c]):.4g} exceeds {f} x {L[r, c]:.4g} "
                               f"at t={t[r]:.3f} s")
    if model is not None and table_height is not None:
        out += _clearance(q, robot, model, float(table_height), margins, times)
    return DeployCheck(not out, tuple(out), peaks)


def _clearance(q: np.ndarray, robot: RobotSpec, m: mujoco.MjModel, table: float, margins: DeployMargins,
               times: np.ndarray) -> list[str]:
    d = mujoco.MjData(m)
    qadr = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in robot.joint_names])
    sites = [(s, margins.tip_clearance_m) for s in robot.fingertip_sites]
    if robot.flange_site:
        sites.append((robot.flange_site, margins.flange_clearance_m))
    sid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s, _ in sites]
    z = np.empty((q.shape[0], len(sites)))
    for k in range(q.shape[0]):
        d.qpos[qadr] = q[k]
        mujoco.mj_kinematics(m, d)
        z[k] = d.site_xpos[sid, 2] - table
    out = []
    for c, (s, clear) in enumerate(sites):
        k = int(np.argmin(z[:, c]))
        if z[k, c] < clear - 1e-9:
            out.append(f"table_clearance: site {s} {z[k, c]:.4f} m above the table, below {clear} m "
                       f"at t={times[k]:.3f} s")
    return out


#: rounds of (padded clearance, smoothing, exact clearance) after the first, while the exact
#: clearance still lifts rows (see :func:`limit_controls`). 0 (one round, the measured
#: default): on manipnet_cube_med2_a three rounds halved the exported episode's pre-flight
#: violations (35 -> 17; 2026-12-24, 2-core workstation) but it was still refused, and the
#: rest of the development set was not re-measured with them.
EXPORT_PROJECTION_ROUNDS = 0


#: the export's clearance projections lift a finger that its own joints lift poorly with
#: the wrist as well (:class:`retarget.clearance.TableClearance` ``arm_assist``). Opt-in:
#: on manipnet_cube_med2_a the finger-only projection drives ring_j0 / ring_j1 to their
#: joint limits from one 5 ms row to the next (35 rad/s, 2,212 rad/s²) after a smoothing
#: that ended within the limits; with the assist the fingers stay within them but the
#: wrist's lift after the smoothing is an arm acceleration jump (5.8x), so the episode is
#: still refused; DexMV and the default demo export the same either way; the rest of the
#: development set not measured with it (2026-12-25, 2-core workstation).
EXPORT_ARM_ASSIST = False


def limit_controls(ctrl: np.ndarray, dt: float, limits: dict[str, np.ndarray], clearances, rest_s: float,
                   cutoff_hz: float, fraction: float):
    """The optimized controls (rows, nu) for export: table clearance (``clearances[0]``, a
    :class:`retarget.clearance.TableClearance` with a pad), smoothing to within ``fraction``
    of the joint ``limits`` (``lower``, ``upper``, ``vel``, ``acc``, ``jerk``; at rest for
    ``rest_s`` [s] at both ends) with ``cutoff_hz``, clearance again (``clearances[1]``,
    exact); while that last projection still lifts rows, up to ``EXPORT_PROJECTION_ROUNDS``
    more rounds of the three (default none), so that what is exported is both clear of the
    table and smooth (an arm link lifted between smoothed rows asked cube_med2_a's arm for
    86 rad/s²).

    The smoothing may widen its bridges until they span the whole episode (a wrist turn
    too fast for the arm is spread over as long as it needs), so that it ends within the
    limits whenever the positions allow it. Returns (controls, the smoothing's report, rows
    lifted)."""
    from spider_deploy.trajectory import smooth_within_limits

    before, after = clearances

    def smooth(c: np.ndarray):
        return smooth_within_limits(c, dt, lower=limits["lower"], upper=limits["upper"], vel=limits["vel"],
                                    acc=limits["acc"], jerk=limits["jerk"], fraction=fraction, cutoff_hz=cutoff_hz,
                                    rest_s=rest_s, max_rounds=max(25, c.shape[0] // 3 + 10))

    ctrl, lifted = before.project(ctrl)
    x, rep = smooth(ctrl)
    x, n2 = after.project(x)
    lifted += n2
    for _ in range(EXPORT_PROJECTION_ROUNDS):
        if n2 == 0:
            break
        y, n1 = before.project(x)
        x, rep = smooth(y)
        x, n2 = after.project(x)
        lifted += n1 + n2
    return x, rep, lifted
