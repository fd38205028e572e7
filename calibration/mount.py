"""Hand mount: the flange → palm transform, its default, and its check / fit from touch points.

The model places the hand base frame (site ``palm``) at ``flange ∘ mount``; the default is
the robot spec's mount adapter (:attr:`~spider_deploy.robots.spec.RobotSpec.mount`).
Every model build that takes ``mount=`` (the twin, retargeting, the probe's kinematics)
should take the calibration file's (:attr:`HandMountCalibration.transform`).

A **touch** is a fingertip pad touching a point: which fingertip, the arm and hand joints
at the touch [rad], the point's name and, when known, its base-frame position [m] (a mark
of a registered table). A fingertip's pad bottom (touching from above) is
``p = p_F + R_F (t_m + R_m v) − r ẑ`` with the flange pose ``(p_F, R_F)`` from the arm
joints, the mount ``(t_m, R_m)`` and ``v`` the pad centre in the palm frame from the hand
joints. :func:`check_mount` gives each touch's residual for a mount (against the known
point, or the spread of the touches of one unknown point about their mean); :func:`fit_mount`
fits the mount (and the unknown points) by least squares with :func:`mujoco.minimize.least_squares`,
with 1-σ standard errors from its Jacobian. One fingertip in one hand pose fixes only
``t_m + R_m v``: the fit needs pads at three or more non-collinear places in the palm frame
(several fingers, or the thumb and one finger in two poses) and refuses otherwise, naming
what to add.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.formats.calibration import HandMountCalibration, MountPoint, utc_now
from spider_deploy.geometry import matrix_to_quat, quat_exp, quat_to_matrix
from spider_deploy.robots import MountTransform, RobotSpec

__all__ = ["MountFit", "MountTouch", "TouchKinematics", "check_mount", "default_mount", "fit_mount",
           "mount_calibration", "rotation_deg"]


@dataclass(frozen=True)
class MountTouch:
    """A fingertip ``site``'s pad touching point ``point`` at arm joints ``arm_q`` [rad] (7,)
    and hand joints ``hand_q`` [rad] (16,); ``base_xyz`` [m] when the point is known."""

    site: str
    arm_q: tuple[float, ...]
    hand_q: tuple[float, ...]
    point: str
    base_xyz: tuple[float, float, float] | None = None


def default_mount(robot: RobotSpec) -> HandMountCalibration:
    """The calibration file's ``hand_mount`` section for the spec's mount adapter (no touches)."""
    if robot.arm is None:
        raise ConfigError(f"robot {robot.name} has no arm: no mount")
    return HandMountCalibration(tuple(robot.mount.pos), tuple(robot.mount.quat), "default",  # type: ignore[arg-type]
                                created_utc=utc_now())


class TouchKinematics:
    """Flange pose and pad centre in the palm frame for a touch, on the robot's own model."""

    def __init__(self, robot: RobotSpec) -> None:
        from spider_deploy.robots import load_model

        self.robot = robot
        self.model = load_model(robot.name)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm = np.array([m.jnt_qposadr[m.joint(n).id] for n in robot.arm.joint_names])  # type: ignore[union-attr]
        self._hand = np.array([m.jnt_qposadr[m.joint(n).id] for n in robot.hand.joint_names])
        self._flange = m.site(robot.flange_site).id
        self._palm = m.site(robot.palm_site).id
        pads = robot.hand.fingertip_geoms
        self.radius = {s: float(m.geom(pads[i]).size[0]) for i, s in enumerate(robot.fingertip_sites)}

    def touch(self, t: MountTouch) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(p_F, R_F, v, r)``: flange position [m] and rotation, the pad centre in the palm
        frame [m], the pad radius [m]."""
        if t.site not in self.radius:
            raise ConfigError(f"touch site {t.site!r}: expected one of {sorted(self.radius)}")
        d = self.data
        d.qpos[self._arm] = t.arm_q
        d.qpos[self._hand] = t.hand_q
        mujoco.mj_kinematics(self.model, d)
        s = self.model.site(t.site).id
        Rp = d.site_xmat[self._palm].reshape(3, 3)
        v = Rp.T @ (d.site_xpos[s] - d.site_xpos[self._palm])
        return d.site_xpos[self._flange].copy(), d.site_xmat[self._flange].reshape(3, 3).copy(), v, self.radius[t.site]


def _predict(parts: list, t_m: np.ndarray, R_m: np.ndarray) -> np.ndarray:
    out = np.empty((len(parts), 3))
    for i, (pF, RF, v, r) in enumerate(parts):
        out[i] = pF + RF @ (t_m + R_m @ v)
        out[i, 2] -= r
    return out


def _groups(touches: Sequence[MountTouch]) -> dict[str, list[int]]:
    g: dict[str, list[int]] = {}
    for i, t in enumerate(touches):
        g.setdefault(t.point, []).append(i)
    for name, idx in g.items():
        known = {touches[i].base_xyz for i in idx}
        if len(known) > 1:
            raise ConfigError(f"touches of point {name!r} give different base_xyz: {sorted(map(str, known))}")
    return g


def check_mount(robot: RobotSpec, mount: MountTransform, touches: Sequence[MountTouch],
                kin: TouchKinematics | None = None) -> np.ndarray:
    """Each touch's residual [m] (len(touches),) with ``mount``: the distance of the predicted
    pad from the known point, or, for an unknown point, from the mean of its touches."""
    kin = kin or TouchKinematics(robot)
    parts = [kin.touch(t) for t in touches]
    p = _predict(parts, np.asarray(mount.pos), quat_to_matrix(np.asarray(mount.quat)))
    res = np.empty(len(touches))
    for _name, idx in _groups(touches).items():
        known = touches[idx[0]].base_xyz
        ref = np.asarray(known) if known is not None else p[idx].mean(axis=0)
        res[idx] = np.linalg.norm(p[idx] - ref, axis=1)
    return res


@dataclass(frozen=True)
class MountFit:
    """Result of :func:`fit_mount`: the mount, residuals [m] per touch (before and after), the
    fitted unknown points [m], 1-σ standard errors of the mount's translation [m] and
    rotation [rad]."""

    mount: MountTransform
    residuals_m: np.ndarray
    residuals_before_m: np.ndarray
    points: dict[str, np.ndarray]
    std_translation_m: np.ndarray
    std_rotation_rad: np.ndarray


def fit_mount(robot: RobotSpec, touches: Sequence[MountTouch], start: MountTransform | None = None,
              *, max_residual_m: float = 0.003) -> MountFit:
    """Fit the mount (and the unknown points) to ``touches`` (see the module docstring).

    Raises:
        ConfigError: pads at fewer than 3 non-collinear palm-frame places, too few touches for
            the unknowns, or a residual above ``max_residual_m`` after the fit (naming the touch).
    """
    from mujoco import minimize

    start = start or robot.mount
    kin = TouchKinematics(robot)
    parts = [kin.touch(t) for t in touches]
    vs = np.array([p[2] for p in parts])
    c = vs - vs.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False) if len(vs) >= 2 else np.zeros(3)
    if len(vs) < 3 or sv[1] < 0.01:
        raise ConfigError(f"the touches put the pads at {len(vs)} place(s) in the palm frame within "
                          f"{(sv[1] if len(sv) > 1 else 0.0) * 1e3:.1f} mm of one line: one fingertip in one pose fixes "
                          "only where that pad sits, not the mount; touch with other fingers (the thumb and index) too")
    groups = _groups(touches)
    unknown = [n for n, idx in groups.items() if touches[idx[0]].base_xyz is None]
    n_par = 6 + 3 * len(unknown)
    if 3 * len(touches) <= n_par:
        raise ConfigError(f"{len(touches)} touches give {3 * len(touches)} equations for {n_par} unknowns "
                          f"(the mount and {len(unknown)} unknown point(s)); add touches")
    R0 = quat_to_matrix(np.asarray(start.quat))
    t0 = np.asarray(start.pos, float)
    before = check_mount(robot, start, touches, kin)
    col = {n: i for i, n in enumerate(unknown)}
    targets = [np.asarray(touches[i].base_xyz) if touches[i].base_xyz is not None else None for i in range(len(touches))]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R = quat_to_matrix(quat_exp(x[:3])) @ R0
        return x[3:6], R, x[6:].reshape(-1, 3)

    def residual(X: np.ndarray) -> np.ndarray:
        X = X.reshape(n_par, -1)
        out = np.empty((3 * len(touches), X.shape[1]))
        for k in range(X.shape[1]):
            t_m, R_m, pts = unpack(X[:, k])
            p = _predict(parts, t_m, R_m)
            for i, t in enumerate(touches):
                ref = targets[i] if targets[i] is not None else pts[col[t.point]]
                out[3 * i:3 * i + 3, k] = p[i] - ref
        return out

    p_start = _predict(parts, t0, R0)
    x0 = np.concatenate([np.zeros(3), t0] + [p_start[groups[n]].mean(axis=0) for n in unknown])
    x, _ = minimize.least_squares(x0, residual, verbose=0, max_iter=50)
    r = residual(x[:, None])
    J, _ = minimize.jacobian_fd(residual, x[:, None], r, np.float64(1e-7), 0)
    dof = J.shape[0] - n_par
    sigma2 = float(np.sum(r ** 2)) / dof
    JtJ = J.T @ J
    if np.linalg.cond(JtJ) > 1e12:
        raise ConfigError("the touches do not fix the mount (the fit's Jacobian is singular): vary the hand's "
                          "orientation and touch with other fingers")
    sd = np.sqrt(np.maximum(np.diag(np.linalg.inv(JtJ)) * sigma2, 0.0))
    t_m, R_m, pts = unpack(x)
    mount = MountTransform(pos=tuple(float(v) for v in t_m),  # type: ignore[arg-type]
                           quat=tuple(float(v) for v in matrix_to_quat(R_m)))  # type: ignore[arg-type]
    after = check_mount(robot, mount, [t if t.base_xyz is not None else
                                       MountTouch(t.site, t.arm_q, t.hand_q, t.point,
                                                  tuple(float(v) for v in pts[col[t.point]]))  # type: ignore[arg-type]
                                       for t in touches], kin)
    worst = int(np.argmax(after))
    if after[worst] > max_residual_m:
        raise ConfigError(f"touch {worst} ({touches[worst].site} on {touches[worst].point}) is "
                          f"{after[worst] * 1e3:.1f} mm off the fitted mount (limit {max_residual_m * 1e3:.1f} mm): "
                          "was the pad really on the point?")
    return MountFit(mount, after, before, {n: pts[col[n]].copy() for n in unknown}, sd[3:6], sd[:3])


def mount_calibration(touches: Sequence[MountTouch], mount: MountTransform, residuals_m: np.ndarray,
                      points: dict[str, np.ndarray] | None = None) -> HandMountCalibration:
    """The calibration file's ``hand_mount`` section for ``mount`` checked (or fitted) by ``touches``."""
    pts = points or {}
    out = []
    for t in touches:
        b = t.base_xyz if t.base_xyz is not None else tuple(float(v) for v in pts[t.point])
        out.append(MountPoint(t.site, tuple(t.arm_q), tuple(t.hand_q), b))  # type: ignore[arg-type]
    return HandMountCalibration(tuple(mount.pos), tuple(mount.quat), "touch",  # type: ignore[arg-type]
                                tuple(float(r) for r in residuals_m), tuple(out), utc_now())


def rotation_deg(a: MountTransform, b: MountTransform) -> float:
    """Angle [deg] between two mounts' rotations."""
    Ra, Rb = quat_to_matrix(np.asarray(a.quat)), quat_to_matrix(np.asarray(b.quat))
    return math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(Ra.T @ Rb) - 1.0) / 2.0))))
