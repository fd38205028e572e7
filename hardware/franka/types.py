"""pylibfranka's API shape: the types a joint-position control loop sees.

Both backends speak these types: :mod:`hardware.franka.libfranka_backend` converts the real
``pylibfranka`` objects into them, and the twin's Franka server
(:mod:`hardware.twin.franka_server`) produces them directly. Driver code therefore runs
unchanged against the robot and the twin.

Names follow pylibfranka 0.21 (``JointPositions``, ``ControllerMode.JointImpedance``,
``RealtimeConfig.kEnforce``, ``RobotState.q_d``, ``Errors.joint_reflex`` …). Units: rad,
rad/s, rad/s², N·m, N, s. Arrays are float64 numpy arrays of shape (7,) unless stated.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from spider_deploy.errors import DriverError

__all__ = [
    "ERROR_NAMES",
    "ControllerMode",
    "Duration",
    "Errors",
    "FrankaError",
    "JointPositions",
    "RealtimeConfig",
    "RobotMode",
    "RobotState",
]

# libfranka ``franka::Errors`` flags, in the library's order (37 flags in libfranka 0.21).
ERROR_NAMES: tuple[str, ...] = (
    "joint_position_limits_violation",
    "cartesian_position_limits_violation",
    "self_collision_avoidance_violation",
    "joint_velocity_violation",
    "cartesian_velocity_violation",
    "force_control_safety_violation",
    "joint_reflex",
    "cartesian_reflex",
    "max_goal_pose_deviation_violation",
    "max_path_pose_deviation_violation",
    "cartesian_velocity_profile_safety_violation",
    "joint_position_motion_generator_start_pose_invalid",
    "joint_motion_generator_position_limits_violation",
    "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity",
    "joint_motion_generator_acceleration_discontinuity",
    "cartesian_position_motion_generator_start_pose_invalid",
    "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_velocity_limits_violation",
    "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_acceleration_discontinuity",
    "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_start_elbow_invalid",
    "cartesian_motion_generator_joint_position_limits_violation",
    "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity",
    "cartesian_motion_generator_joint_acceleration_discontinuity",
    "cartesian_position_motion_generator_invalid_frame",
    "force_controller_desired_force_tolerance_violation",
    "controller_torque_discontinuity",
    "start_elbow_sign_inconsistent",
    "communication_constraints_violation",
    "power_limit_violation",
    "joint_p2p_insufficient_torque_for_planning",
    "tau_j_range_violation",
    "instability_detected",
    "joint_move_in_wrong_direction",
)
_ERROR_INDEX = {n: i for i, n in enumerate(ERROR_NAMES)}


class Errors:
    """The robot's error flags (``franka::Errors``): one bool attribute per name.

    ``bool(errors)`` is True when any flag is set; ``str(errors)`` is libfranka's
    ``"[name_a, name_b]"`` form. Construct from flag names or a name → bool mapping.
    """

    __slots__ = ("_flags",)

    def __init__(self, active: Iterable[str] | Mapping[str, bool] = ()) -> None:
        flags = [False] * len(ERROR_NAMES)
        items = active.items() if isinstance(active, Mapping) else ((n, True) for n in active)
        for name, on in items:
            if name not in _ERROR_INDEX:
                raise ValueError(f"unknown Franka error flag {name!r}; valid: {list(ERROR_NAMES)}")
            flags[_ERROR_INDEX[name]] = bool(on)
        self._flags = flags

    def __getattr__(self, name: str) -> bool:
        try:
            return self._flags[_ERROR_INDEX[name]]
        except KeyError:
            raise AttributeError(f"Errors has no flag {name!r}") from None

    def set(self, name: str) -> None:
        """Raise flag ``name`` (used by the twin's server)."""
        if name not in _ERROR_INDEX:
            raise ValueError(f"unknown Franka error flag {name!r}")
        self._flags[_ERROR_INDEX[name]] = True

    def active(self) -> list[str]:
        """Names of the raised flags, in libfranka order."""
        return [n for n, f in zip(ERROR_NAMES, self._flags, strict=True) if f]

    def copy(self) -> Errors:
        e = Errors()
        e._flags = list(self._flags)
        return e

    def __bool__(self) -> bool:
        return any(self._flags)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Errors) and self._flags == other._flags

    def __hash__(self) -> int:
        return hash(tuple(self._flags))

    def __str__(self) -> str:
        return "[" + ", ".join(self.active()) + "]"

    def __repr__(self) -> str:
        return f"Errors({self.active()!r})"


class ControllerMode(enum.Enum):
    """Internal controller the robot runs under an external motion generator."""

    JointImpedance = "JointImpedance"
    CartesianImpedance = "CartesianImpedance"


class RealtimeConfig(enum.Enum):
    kEnforce = "kEnforce"
    kIgnore = "kIgnore"


class RobotMode(enum.Enum):
    kOther = "kOther"
    kIdle = "kIdle"
    kMove = "kMove"
    kGuiding = "kGuiding"
    kReflex = "kReflex"
    kUserStopped = "kUserStopped"
    kAutomaticErrorRecovery = "kAutomaticErrorRecovery"


class Duration:
    """A time span with pylibfranka's accessors; stored in integer milliseconds."""

    __slots__ = ("_ms",)

    def __init__(self, ms: int = 0) -> None:
        self._ms = int(ms)

    def to_sec(self) -> float:
        return self._ms * 1e-3

    def to_msec(self) -> int:
        return self._ms

    def __repr__(self) -> str:
        return f"Duration({self._ms} ms)"


class JointPositions:
    """Joint-position command ``q`` [rad] (7,); set ``motion_finished`` on the last one."""

    __slots__ = ("motion_finished", "q")

    def __init__(self, q: Iterable[float] | np.ndarray) -> None:
        self.q = np.asarray(q, dtype=float)
        self.motion_finished = False

    def __repr__(self) -> str:
        return f"JointPositions(q={np.array2string(self.q, precision=4)}, motion_finished={self.motion_finished})"


def _z7() -> np.ndarray:
    return np.zeros(7)


@dataclass
class RobotState:
    """Subset of ``franka::RobotState`` a joint-position streamer and its monitors use.

    ``q``/``dq`` measured [rad, rad/s]; ``q_d``/``dq_d``/``ddq_d`` the commanded (desired)
    motion the robot is executing; ``tau_J`` measured joint torque and
    ``tau_ext_hat_filtered`` the estimated external torque [N·m]; ``O_F_ext_hat_K`` the
    estimated external wrench at the end effector in the base frame [N, N·m] (6,);
    ``O_T_EE`` the end-effector pose, a column-major 4×4 matrix flattened to (16,);
    ``time`` robot time.
    """

    q: np.ndarray = field(default_factory=_z7)
    dq: np.ndarray = field(default_factory=_z7)
    q_d: np.ndarray = field(default_factory=_z7)
    dq_d: np.ndarray = field(default_factory=_z7)
    ddq_d: np.ndarray = field(default_factory=_z7)
    tau_J: np.ndarray = field(default_factory=_z7)
    tau_J_d: np.ndarray = field(default_factory=_z7)
    tau_ext_hat_filtered: np.ndarray = field(default_factory=_z7)
    O_F_ext_hat_K: np.ndarray = field(default_factory=lambda: np.zeros(6))
    O_T_EE: np.ndarray = field(default_factory=lambda: np.eye(4).flatten(order="F"))
    joint_contact: np.ndarray = field(default_factory=_z7)
    joint_collision: np.ndarray = field(default_factory=_z7)
    current_errors: Errors = field(default_factory=Errors)
    last_motion_errors: Errors = field(default_factory=Errors)
    control_command_success_rate: float = 1.0
    robot_mode: RobotMode = RobotMode.kIdle
    time: Duration = field(default_factory=Duration)


class FrankaError(DriverError):
    """An error of the arm, shaped like pylibfranka's exceptions.

    ``kind`` is the pylibfranka exception family: ``"control"`` (ControlException: a motion
    was aborted, ``errors`` tells why), ``"command"``, ``"network"``, ``"realtime"`` or
    ``"invalid_operation"``. ``errors`` holds the robot's flags (empty for non-control
    errors).
    """

    def __init__(self, message: str, errors: Errors | None = None, kind: str = "control") -> None:
        self.errors = errors.copy() if errors is not None else Errors()
        self.kind = kind
        super().__init__(message)
