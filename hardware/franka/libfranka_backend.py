"""The real Franka through ``pylibfranka`` (optional extra ``spider-deploy[franka]``).

``pylibfranka`` is imported only here, when :class:`LibfrankaRobot` is constructed, so the
rest of the project (and the twin) runs without it. The wrapper exposes the same calls as
:class:`hardware.twin.franka_server.TwinFrankaServer` and converts:

* our :class:`~hardware.franka.types.JointPositions` into ``pylibfranka.JointPositions``;
* ``ControllerMode.JointImpedance`` into pylibfranka's enum;
* every ``pylibfranka`` exception into :class:`~hardware.franka.types.FrankaError`
  (``kind`` from the exception class; for a ``ControlException`` the flags are read from
  the robot's ``last_motion_errors``).

States are pylibfranka's own ``RobotState`` objects (the same attribute names as
:class:`~hardware.franka.types.RobotState`), passed through without copying.
"""

from __future__ import annotations

import importlib
from typing import Any

from hardware.franka.types import ERROR_NAMES, ControllerMode, Errors, FrankaError, JointPositions
from spider_deploy.errors import DriverError

__all__ = ["LibfrankaActiveControl", "LibfrankaRobot", "convert_errors", "import_pylibfranka"]

_KINDS = (
    ("ControlException", "control"),
    ("CommandException", "command"),
    ("NetworkException", "network"),
    ("RealtimeException", "realtime"),
    ("InvalidOperationException", "invalid_operation"),
)


def import_pylibfranka() -> Any:
    """Import ``pylibfranka`` or raise DriverError saying how to install it."""
    try:
        return importlib.import_module("pylibfranka")
    except ImportError as err:
        raise DriverError(
            "the real Franka needs pylibfranka (libfranka 0.21, FR3 system >= 5.9): "
            "pip install 'spider-deploy[franka]'; a Panda (FER) needs libfranka 0.9.x instead"
        ) from err


def convert_errors(plf_errors: Any) -> Errors:
    """``pylibfranka.Errors`` (attribute per flag) → :class:`Errors`; unknown flags skipped."""
    if plf_errors is None:
        return Errors()
    return Errors({n: bool(getattr(plf_errors, n, False)) for n in ERROR_NAMES})


class LibfrankaRobot:
    """``pylibfranka.Robot`` at ``host`` with FrankaError instead of pylibfranka exceptions.

    Args:
        host: robot IP or host name (FCI).
        realtime: ``"enforce"`` (needs a real-time kernel; the default, as libfranka) or
            ``"ignore"``.
    """

    def __init__(self, host: str, realtime: str = "enforce") -> None:
        self.plf = import_pylibfranka()
        cfg = {"enforce": self.plf.RealtimeConfig.kEnforce, "ignore": self.plf.RealtimeConfig.kIgnore}
        if realtime not in cfg:
            raise DriverError(f"LibfrankaRobot: realtime {realtime!r} is not 'enforce' or 'ignore'")
        self.host = host
        self._robot = self._call(lambda: self.plf.Robot(host, cfg[realtime]), f"connect to {host}")

    def _translate(self, err: Exception, what: str) -> FrankaError:
        kind = "control"
        for cls_name, k in _KINDS:
            cls = getattr(self.plf, cls_name, None)
            if cls is not None and isinstance(err, cls):
                kind = k
                break
        errors = Errors()
        if kind == "control" and getattr(self, "_robot", None) is not None:
            try:
                errors = convert_errors(self._robot.read_once().last_motion_errors)
            except Exception:  # the robot may be unreachable right now
                errors = Errors()
        return FrankaError(f"{what}: {err}", errors, kind=kind)

    def _call(self, fn: Any, what: str) -> Any:
        base = getattr(self.plf, "FrankaException", Exception)
        try:
            return fn()
        except base as err:
            raise self._translate(err, what) from err

    # --- pylibfranka Robot API ---------------------------------------------------------

    def read_once(self) -> Any:
        return self._call(self._robot.read_once, "read_once")

    def start_joint_position_control(self, mode: ControllerMode = ControllerMode.JointImpedance) -> LibfrankaActiveControl:
        plf_mode = getattr(self.plf.ControllerMode, mode.value)
        ctrl = self._call(lambda: self._robot.start_joint_position_control(plf_mode),
                          "start_joint_position_control")
        return LibfrankaActiveControl(self, ctrl)

    def set_collision_behavior(self, lower_torque_thresholds, upper_torque_thresholds,
                               lower_force_thresholds, upper_force_thresholds) -> None:
        self._call(lambda: self._robot.set_collision_behavior(
            list(lower_torque_thresholds), list(upper_torque_thresholds),
            list(lower_force_thresholds), list(upper_force_thresholds)), "set_collision_behavior")

    def set_joint_impedance(self, K_theta) -> None:
        self._call(lambda: self._robot.set_joint_impedance(list(K_theta)), "set_joint_impedance")

    def automatic_error_recovery(self) -> None:
        self._call(self._robot.automatic_error_recovery, "automatic_error_recovery")

    def stop(self) -> None:
        self._call(self._robot.stop, "stop")


class LibfrankaActiveControl:
    """pylibfranka's ``ActiveControl`` with our command type and FrankaError."""

    def __init__(self, robot: LibfrankaRobot, ctrl: Any) -> None:
        self._robot = robot
        self._ctrl = ctrl
        self._JP = robot.plf.JointPositions
        self._base = getattr(robot.plf, "FrankaException", Exception)

    def readOnce(self) -> tuple[Any, Any]:
        try:
            return self._ctrl.readOnce()
        except self._base as err:
            raise self._robot._translate(err, "readOnce") from err

    def writeOnce(self, command: JointPositions) -> None:
        cmd = self._JP(list(command.q))
        cmd.motion_finished = bool(command.motion_finished)
        try:
            self._ctrl.writeOnce(cmd)
        except self._base as err:
            raise self._robot._translate(err, "writeOnce") from err
