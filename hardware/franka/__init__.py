"""Franka arm driver on pylibfranka's API shape.

The driver (:class:`FrankaArm`) talks to a robot object with pylibfranka's calls: the real
robot through :mod:`hardware.franka.libfranka_backend` (imports ``pylibfranka``, an
optional extra) or the twin through :class:`hardware.twin.franka_server.TwinFrankaServer`.
"""

from hardware.franka.driver import ARM_ERROR, ARM_OK, FrankaArm, FrankaArmConfig
from hardware.franka.limits import JointMotionChecker
from hardware.franka.types import (
    ERROR_NAMES,
    ControllerMode,
    Duration,
    Errors,
    FrankaError,
    JointPositions,
    RealtimeConfig,
    RobotMode,
    RobotState,
)

__all__ = [
    "ARM_ERROR",
    "ARM_OK",
    "ERROR_NAMES",
    "ControllerMode",
    "Duration",
    "Errors",
    "FrankaArm",
    "FrankaArmConfig",
    "FrankaError",
    "JointMotionChecker",
    "JointPositions",
    "RealtimeConfig",
    "RobotMode",
    "RobotState",
]
