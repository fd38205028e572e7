"""The Franka arm driver: 1 kHz joint-position streaming on a pylibfranka-shaped robot.

:class:`FrankaArm` runs the same code against the real robot
(:class:`hardware.franka.libfranka_backend.LibfrankaRobot`) and the twin
(:class:`hardware.twin.franka_server.TwinFrankaServer`); both expose pylibfranka's calls
(``read_once``, ``start_joint_position_control`` → ``readOnce``/``writeOnce``,
``set_collision_behavior``, ``set_joint_impedance``, ``automatic_error_recovery``,
``stop``) and raise :class:`~hardware.franka.types.FrankaError`.

Hot loop (status codes, no exceptions): :meth:`FrankaArm.read` waits for the next robot
cycle and stores :attr:`FrankaArm.state`; :meth:`FrankaArm.write` sends the command. Both
return :data:`ARM_OK` or :data:`ARM_ERROR`; on error :attr:`FrankaArm.fault` holds the
exception (with the robot's error flags). The driver does not filter or limit commands:
the caller (the streamer) must send a stream within the robot's limits.

Before the first command the robot holds its pose. :meth:`FrankaArm.start` returns the
state whose ``q_d`` the first command must repeat exactly. Exiting the context stops any
running motion (``robot.stop()``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hardware.franka.types import ControllerMode, FrankaError, JointPositions, RobotState
from spider_deploy.errors import ConfigError, DriverError

__all__ = ["ARM_ERROR", "ARM_OK", "FrankaArm", "FrankaArmConfig"]

ARM_OK, ARM_ERROR = 0, 1


@dataclass(frozen=True)
class FrankaArmConfig:
    """Robot settings applied when the driver opens. Thresholds [N·m] (7,) and [N, N·m] (6,).

    Defaults are libfranka's example values. ``joint_impedance`` [N·m/rad] (7,) is the
    internal controller's stiffness; None leaves the robot's setting.
    """

    lower_torque_thresholds: tuple[float, ...] = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)
    upper_torque_thresholds: tuple[float, ...] = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)
    lower_force_thresholds: tuple[float, ...] = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)
    upper_force_thresholds: tuple[float, ...] = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)
    joint_impedance: tuple[float, ...] | None = None
    recover_on_open: bool = False  # call automatic_error_recovery() when opening

    def __post_init__(self) -> None:
        for name, n in (("lower_torque_thresholds", 7), ("upper_torque_thresholds", 7),
                        ("lower_force_thresholds", 6), ("upper_force_thresholds", 6)):
            v = getattr(self, name)
            if len(v) != n or any(not x > 0 for x in v):
                raise ConfigError(f"FrankaArmConfig.{name}: expected {n} positive values, got {v}")
        if self.joint_impedance is not None and (len(self.joint_impedance) != 7 or min(self.joint_impedance) < 0):
            raise ConfigError(f"FrankaArmConfig.joint_impedance: expected 7 values >= 0, got {self.joint_impedance}")


class FrankaArm:
    """Joint-position streaming on ``robot`` (pylibfranka's ``Robot`` shape).

    Args:
        robot: the backend (real robot wrapper or the twin's server).
        config: collision thresholds and impedance applied on :meth:`open`.

    Threading: one thread (the control loop) calls everything.
    """

    def __init__(self, robot: Any, config: FrankaArmConfig = FrankaArmConfig()) -> None:
        self.robot = robot
        self.config = config
        self.control: Any = None
        self.state: RobotState | None = None
        self.fault: FrankaError | None = None
        self.finished = False
        self.cycles = 0
        self.period_ms = 1  # robot cycles since the previous read (> 1: the robot ran without us)
        self._opened = False

    # --- lifecycle ---------------------------------------------------------------------

    def open(self) -> FrankaArm:
        """Apply the configuration (robot idle). Raises FrankaError."""
        c = self.config
        if c.recover_on_open:
            self.robot.automatic_error_recovery()
        self.robot.set_collision_behavior(list(c.lower_torque_thresholds), list(c.upper_torque_thresholds),
                                          list(c.lower_force_thresholds), list(c.upper_force_thresholds))
        if c.joint_impedance is not None:
            self.robot.set_joint_impedance(list(c.joint_impedance))
        self._opened = True
        return self

    def __enter__(self) -> FrankaArm:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop a running motion (the robot holds its pose). Never raises."""
        if self.control is not None and not self.finished and self.fault is None:
            try:
                self.robot.stop()
            except (FrankaError, DriverError):
                pass
        self.control = None

    @property
    def active(self) -> bool:
        """A motion is running (started, not finished, not aborted)."""
        return self.control is not None and not self.finished and self.fault is None

    def read_idle(self) -> RobotState:
        """State of the idle robot (one cycle). Raises FrankaError."""
        return self.robot.read_once()

    def start(self) -> RobotState:
        """Start joint-position control (joint impedance); return the first state.

        The first command written must equal that state's ``q_d``. Raises FrankaError.
        """
        if not self._opened:
            raise DriverError("FrankaArm.start: open the driver first (use it as a context manager)")
        if self.control is not None:
            raise DriverError("FrankaArm.start: a motion was already started")
        self.control = self.robot.start_joint_position_control(ControllerMode.JointImpedance)
        state, _ = self.control.readOnce()
        self.state = state
        self.finished = False
        self.fault = None
        return state

    # --- hot loop ------------------------------------------------------------------------

    def read(self) -> int:
        """Wait for the next cycle, store :attr:`state` and :attr:`period_ms` (cycles since
        the last read; more than 1 means the robot extrapolated missed commands: continue
        from ``state.q_d``/``dq_d``/``ddq_d``). Returns ARM_OK or ARM_ERROR."""
        try:
            self.state, period = self.control.readOnce()
        except FrankaError as err:
            self.fault = err
            return ARM_ERROR
        self.period_ms = period.to_msec()
        self.cycles += 1
        return ARM_OK

    def write(self, q: np.ndarray, finished: bool = False) -> int:
        """Send joint positions ``q`` [rad] (7,); ``finished`` ends the motion."""
        cmd = JointPositions(q)
        if finished:
            cmd.motion_finished = True
        try:
            self.control.writeOnce(cmd)
        except FrankaError as err:
            self.fault = err
            return ARM_ERROR
        if finished:
            self.finished = True
        return ARM_OK
