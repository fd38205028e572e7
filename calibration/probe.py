"""A tool point on the arm, read and jogged through the Franka driver.

:class:`ToolKinematics` places a tool point (the flange, a fingertip, a point fixed in a
site's frame) in the robot base frame from the arm's joint positions, with the robot's own
MJCF (:func:`spider_deploy.robots.models.load_model`, the hand mount of the calibration)
and the hand's joint positions. A fingertip touches a mark with its pad: the recorded point
is the pad sphere's lowest point (the centre moved one radius along base −z), i.e. touches
are from above.

:class:`ArmProbe` uses :class:`hardware.franka.driver.FrankaArm`, the same driver against the
real arm and the twin's server:

* :meth:`ArmProbe.measure` averages the tool point over ``measure_cycles`` idle reads
  (the arm held by the robot, or hand-guided and let go);
* :meth:`ArmProbe.jog` moves the tool point by a Cartesian step [m] with the orientation
  held: damped least-squares IK on the model, then one joint-space quintic (at rest at
  both ends) streamed at 1 kHz, its duration chosen so that the tool moves no faster than
  ``tool_speed_m_s`` and every joint stays within ``limit_fraction`` of its velocity,
  acceleration and jerk limits; steps longer than ``max_step_m`` are refused. A fault of
  the robot during the move (a collision reflex at a touch, say) raises
  :class:`~spider_deploy.errors.DriverError` with the robot's flags; :meth:`recover`
  clears it.

``on_cycle`` is called after every robot cycle: in lockstep on the twin it spins the
hand driver (the arm's reads step the twin); on the robot the hand driver runs in its own
thread and it stays None.

Threading: one thread calls everything (the arm's control thread).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from hardware.franka.driver import ARM_OK, FrankaArm
from spider_deploy.errors import ConfigError, DriverError, SafetyError
from spider_deploy.robots import MountTransform, RobotSpec

__all__ = ["ArmProbe", "JogConfig", "Tool", "ToolKinematics", "quintic_duration", "tool_for"]


@dataclass(frozen=True)
class Tool:
    """The point that touches the marks: ``site``'s origin plus ``offset`` [m] in the site's
    frame, moved ``probe_radius_m`` along base −z (a sphere touching from above)."""

    site: str = "flange"
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    probe_radius_m: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.probe_radius_m) and self.probe_radius_m >= 0):
            raise ConfigError(f"Tool.probe_radius_m {self.probe_radius_m} must be finite and >= 0")

    @property
    def label(self) -> str:
        off = "" if not any(self.offset) else f"+[{self.offset[0]:g}, {self.offset[1]:g}, {self.offset[2]:g}]"
        rad = f" (pad r={self.probe_radius_m * 1e3:.1f} mm)" if self.probe_radius_m else ""
        return f"{self.site}{off}{rad}"


@dataclass(frozen=True)
class JogConfig:
    """Jog motion limits. ``tool_speed_m_s`` [m/s]; ``limit_fraction`` of the joint limits."""

    max_step_m: float = 0.05
    tool_speed_m_s: float = 0.03
    limit_fraction: float = 0.2
    min_duration_s: float = 0.3
    settle_s: float = 0.2  # held still after a move before measuring
    measure_cycles: int = 100  # idle reads averaged by measure()
    ik_tolerance_m: float = 1e-5
    ik_iterations: int = 50

    def __post_init__(self) -> None:
        for k in ("max_step_m", "tool_speed_m_s", "min_duration_s", "ik_tolerance_m"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"JogConfig.{k} {v} must be finite and > 0")
        if not 0 < self.limit_fraction <= 1:
            raise ConfigError(f"JogConfig.limit_fraction {self.limit_fraction} must be in (0, 1]")
        if self.measure_cycles < 1 or self.ik_iterations < 1:
            raise ConfigError("JogConfig.measure_cycles and ik_iterations must be >= 1")


def tool_for(robot: RobotSpec, name: str) -> Tool:
    """The tool named ``name``: ``"flange"`` or a fingertip site (its pad radius from the model)."""
    if name == "flange":
        if robot.flange_site is None:
            raise ConfigError(f"robot {robot.name} has no flange")
        return Tool(robot.flange_site)
    if name in robot.fingertip_sites:
        from spider_deploy.robots.models import load_model

        m = load_model(robot.name)
        pad = robot.hand.fingertip_geoms[robot.fingertip_sites.index(name)]
        return Tool(name, probe_radius_m=float(m.geom(pad).size[0]))
    raise ConfigError(f"unknown tool {name!r}; valid: ['flange', {', '.join(repr(s) for s in robot.fingertip_sites)}]")


class ToolKinematics:
    """Tool point and its Jacobian from arm joints [rad] (7,), on the robot's own model.

    Args:
        robot: the robot spec (arm + hand names).
        tool: the tool point.
        mount: the hand mount (None: the spec's default).
        hand_q: hand joints [rad] (16,) in CAN order, or a callable returning them (read
            at every evaluation), or None for the spec's open hand.
    """

    def __init__(self, robot: RobotSpec, tool: Tool, *, mount: MountTransform | None = None,
                 hand_q: np.ndarray | Callable[[], np.ndarray] | None = None) -> None:
        from spider_deploy.robots.models import load_model

        if robot.arm is None:
            raise ConfigError(f"robot {robot.name} has no arm to probe with")
        self.robot, self.tool = robot, tool
        self.model = load_model(robot.name, mount=mount)
        self.data = mujoco.MjData(self.model)
        m = self.model
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, tool.site)
        if sid < 0:
            valid = [m.site(i).name for i in range(m.nsite)]
            raise ConfigError(f"tool site {tool.site!r} is not in the {robot.name} model; valid: {valid}")
        self.site = sid
        self._arm_q = np.array([m.jnt_qposadr[m.joint(n).id] for n in robot.arm.joint_names])
        self._arm_v = np.array([m.jnt_dofadr[m.joint(n).id] for n in robot.arm.joint_names])
        self._hand_q = np.array([m.jnt_qposadr[m.joint(n).id] for n in robot.hand.joint_names])
        n_arm = len(robot.arm.joints)
        self._hand_src = hand_q if hand_q is not None else robot.home[n_arm:]
        self._offset = np.asarray(tool.offset, float)
        lim = robot.arm.as_arrays()
        self.lower, self.upper = lim["lower"], lim["upper"]
        self._jp = np.zeros((3, m.nv))
        self._jr = np.zeros((3, m.nv))

    def hand_q(self) -> np.ndarray:
        src = self._hand_src
        q = np.asarray(src() if callable(src) else src, float)
        if q.shape != (len(self._hand_q),):
            raise ConfigError(f"ToolKinematics: hand_q has shape {q.shape}, expected ({len(self._hand_q)},)")
        return q

    def _fk(self, q: np.ndarray) -> None:
        d = self.data
        d.qpos[self._arm_q] = q
        d.qpos[self._hand_q] = self.hand_q()
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)

    def frame(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool point before the pad shift [m] (3,) and the site's rotation (3, 3)."""
        self._fk(np.asarray(q, float))
        R = self.data.site_xmat[self.site].reshape(3, 3).copy()
        return self.data.site_xpos[self.site] + R @ self._offset, R

    def point(self, q: np.ndarray) -> np.ndarray:
        """The touching point [m] (3,) in the base frame at arm joints ``q``."""
        p, _ = self.frame(q)
        p[2] -= self.tool.probe_radius_m
        return p

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 7): linear (tool point) and angular velocity per arm joint velocity."""
        p, _ = self.frame(q)
        mujoco.mj_jac(self.model, self.data, self._jp, self._jr, p, self.model.site_bodyid[self.site])
        return np.vstack((self._jp[:, self._arm_v], self._jr[:, self._arm_v]))

    def ik(self, q0: np.ndarray, target: np.ndarray, R_target: np.ndarray, *, tol: float = 1e-5,
           iterations: int = 50, damping: float = 1e-3) -> np.ndarray:
        """Arm joints putting the touching point at ``target`` [m] with the site rotation
        ``R_target``, from ``q0`` (damped least squares). Raises SafetyError when the
        target is not reached within ``tol`` or a joint would leave its limits."""
        q = np.asarray(q0, float).copy()
        target = np.asarray(target, float)
        err = np.inf
        for _ in range(iterations):
            p = self.point(q)
            R = self.data.site_xmat[self.site].reshape(3, 3)
            e_rot = 0.5 * (np.cross(R[:, 0], R_target[:, 0]) + np.cross(R[:, 1], R_target[:, 1])
                           + np.cross(R[:, 2], R_target[:, 2]))
            e = np.concatenate((target - p, e_rot))
            err = float(np.linalg.norm(e[:3]))
            if err < tol and np.linalg.norm(e_rot) < 1e-4:
                break
            J = self.jacobian(q)
            dq = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), e)
            q = np.clip(q + dq, self.lower, self.upper)
        if err >= tol:
            raise SafetyError(f"jog target ({target[0]:.4f}, {target[1]:.4f}, {target[2]:.4f}) m not reachable "
                              f"with the orientation held: {err * 1e3:.2f} mm left after {iterations} IK steps")
        return q


def quintic_duration(dq: np.ndarray, vel: np.ndarray, acc: np.ndarray, jerk: np.ndarray) -> float:
    """Shortest duration [s] of a rest-to-rest quintic moving the joints by ``dq`` within the
    given velocity, acceleration and jerk bounds (peaks 1.875, 5.774 and 60 × Δ/Tⁿ)."""
    a = np.abs(np.asarray(dq, float))
    t_v = np.max(1.875 * a / vel)
    t_a = np.max(np.sqrt(5.7735 * a / acc))
    t_j = np.max(np.cbrt(60.0 * a / jerk))
    return float(max(t_v, t_a, t_j))


def _quintic(s: np.ndarray) -> np.ndarray:
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


class ArmProbe:
    """Measure and jog a tool point through :class:`FrankaArm` (see the module docstring)."""

    def __init__(self, arm: FrankaArm, kinematics: ToolKinematics, config: JogConfig = JogConfig(), *,
                 on_cycle: Callable[[], Any] | None = None) -> None:
        self.arm, self.kin, self.config = arm, kinematics, config
        self.on_cycle = on_cycle
        lim = kinematics.robot.arm.as_arrays()  # type: ignore[union-attr]
        f = config.limit_fraction
        self._vel, self._acc, self._jerk = f * lim["vel"], f * lim["acc"], f * lim["jerk"]

    def _idle(self) -> Any:
        st = self.arm.read_idle()
        if self.on_cycle is not None:
            self.on_cycle()
        return st

    def q(self) -> np.ndarray:
        """Measured arm joints [rad] (7,), one idle read."""
        return np.asarray(self._idle().q, float)

    def hold(self, seconds: float) -> None:
        """Let ``seconds`` of robot cycles pass (idle reads)."""
        for _ in range(max(0, int(round(seconds * 1000)))):
            self._idle()

    def measure(self, cycles: int | None = None) -> tuple[np.ndarray, float]:
        """The touching point [m] (3,) averaged over ``cycles`` idle reads (default the
        config's), and its RMS spread over them [m]."""
        n = cycles or self.config.measure_cycles
        pts = np.array([self.kin.point(self.q()) for _ in range(n)])
        mean = pts.mean(axis=0)
        spread = float(np.sqrt(np.mean(np.sum((pts - mean) ** 2, axis=1))))
        return mean, spread

    def recover(self) -> None:
        """Clear the robot's errors (after a reflex), as the robot's own recovery does."""
        self.arm.robot.automatic_error_recovery()
        self.arm.close()

    def joints(self, cycles: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Arm joints [rad] (7,) averaged over ``cycles`` idle reads, and the hand joints [rad]
        (16,) the kinematics uses (the hand driver's, when it reads them)."""
        n = cycles or self.config.measure_cycles
        q = np.mean([self.q() for _ in range(n)], axis=0)
        return q, self.kin.hand_q()

    def jog(self, delta: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
        """Move the touching point by ``delta`` [m] (3,) in the base frame, orientation held,
        or turned by ``rotation`` (a rotation vector [rad] (3,) in the base frame, about
        the touching point).

        Returns the measured touching point after the move and ``settle_s``. Raises
        ConfigError for a step beyond ``max_step_m``, SafetyError for an unreachable
        target, DriverError when the robot aborts the motion (its flags in the message).
        """
        delta = np.asarray(delta, float)
        if delta.shape != (3,) or not np.all(np.isfinite(delta)):
            raise ConfigError(f"jog step {delta!r}: expected 3 finite numbers [m]")
        dist = float(np.linalg.norm(delta))
        rot = np.zeros(3) if rotation is None else np.asarray(rotation, float)
        if rot.shape != (3,) or not np.all(np.isfinite(rot)):
            raise ConfigError(f"jog rotation {rotation!r}: expected a rotation vector of 3 finite numbers [rad]")
        if np.linalg.norm(rot) > 0.35:
            raise ConfigError(f"jog rotation {math.degrees(float(np.linalg.norm(rot))):.1f} deg exceeds 20 deg; "
                              "turn in smaller steps")
        if dist > self.config.max_step_m + 1e-12:
            raise ConfigError(f"jog step {dist * 1e3:.1f} mm exceeds the {self.config.max_step_m * 1e3:.0f} mm "
                              "limit of one move; jog in smaller steps")
        if dist == 0.0 and not rot.any():
            return self.measure(1)[0]
        kin = self.kin
        arm = self.arm
        q0 = np.asarray(self._idle().q_d, float)  # the robot holds its commanded pose
        p0, R0 = kin.frame(q0)
        p0[2] -= kin.tool.probe_radius_m
        if rot.any():
            from spider_deploy.geometry import quat_exp, quat_to_matrix

            R0 = quat_to_matrix(quat_exp(rot)) @ R0
            dist = max(dist, float(np.linalg.norm(rot)) * 0.1)  # as if a point 10 cm out moved
        q1 = kin.ik(q0, p0 + delta, R0, tol=self.config.ik_tolerance_m, iterations=self.config.ik_iterations)
        T = max(quintic_duration(q1 - q0, self._vel, self._acc, self._jerk), dist / self.config.tool_speed_m_s,
                self.config.min_duration_s)
        n = int(math.ceil(T * 1000.0))
        s = _quintic(np.arange(1, n + 1) / n)
        st = arm.start()
        q0 = np.asarray(st.q_d, float)
        try:
            if arm.write(q0) != ARM_OK:
                self._raise_fault()
            for k in range(n):
                if arm.read() != ARM_OK:
                    self._raise_fault()
                if self.on_cycle is not None:
                    self.on_cycle()
                if arm.write(q0 + s[k] * (q1 - q0), finished=k == n - 1) != ARM_OK:
                    self._raise_fault()
        finally:
            arm.close()  # the motion is over (finished, or stopped): the robot holds its pose
        self.hold(self.config.settle_s)
        return self.measure(1)[0]

    def _raise_fault(self) -> None:
        err = self.arm.fault
        raise DriverError(f"the arm stopped during the jog: {err}") from err
