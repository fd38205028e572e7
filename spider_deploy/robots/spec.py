"""Robot specs: the types every robot's facts are written in.

A hand (:class:`HandSpec`), an arm (:class:`ArmSpec`) and a whole robot
(:class:`RobotSpec`, an optional arm carrying a hand, or a hand on a virtual wrist) hold
joint names and limits; everything else (MJCF builders, IK, pre-flight checks, drivers,
the twin) reads them, and nothing re-types a limit. Units: rad, rad/s, rad/s², rad/s³,
N·m, m. The robots themselves live one folder each (:mod:`spider_deploy.robots.allegro`,
:mod:`spider_deploy.robots.franka`) and are found by name through
:mod:`spider_deploy.robots.registry`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from spider_deploy.errors import ConfigError

__all__ = [
    "VIRTUAL_WRIST",
    "ArmSpec",
    "HandSpec",
    "JointSpec",
    "MountTransform",
    "RobotSpec",
]


@dataclass(frozen=True)
class JointSpec:
    """Limits of one joint. ``acc``/``jerk`` are the streaming limits used by ruckig."""

    name: str
    lower: float  # [rad]
    upper: float  # [rad]
    vel: float  # [rad/s]
    acc: float  # [rad/s^2]
    jerk: float  # [rad/s^3]
    torque: float  # [N·m]

    def __post_init__(self) -> None:
        if not self.lower < self.upper:
            raise ConfigError(f"joint {self.name}: lower {self.lower} must be < upper {self.upper}")
        for k in ("vel", "acc", "jerk", "torque"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"joint {self.name}: {k} must be > 0")

    @property
    def mid(self) -> float:
        return 0.5 * (self.lower + self.upper)


@dataclass(frozen=True)
class ArmSpec:
    """An arm: its joints (base to flange), Cartesian limits and home pose.

    ``model``: the module that builds its MJCF (see :mod:`spider_deploy.robots.registry`).
    """

    name: str
    joints: tuple[JointSpec, ...]
    torque_rate: float = 1000.0  # [N·m/s]
    # Cartesian limits (Panda datasheet): translation, rotation.
    cart_vel: float = 1.7  # [m/s]
    cart_acc: float = 13.0  # [m/s^2]
    cart_jerk: float = 6500.0  # [m/s^3]
    rot_vel: float = 2.5  # [rad/s]
    rot_acc: float = 25.0  # [rad/s^2]
    rot_jerk: float = 12500.0  # [rad/s^3]
    home: tuple[float, ...] = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
    position_dependent_velocity: bool = False  # FR3: q̇_max depends on q (see velocity_limits)
    source: str = ""
    model: str = ""  # module building the MJCF (registry docs)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def velocity_limits(self, q: np.ndarray | None = None) -> np.ndarray:
        """Per-joint velocity limit [rad/s], shape (7,) or (..., 7) for ``q`` of that shape.

        For FR3 the limit shrinks near the position limits (datasheet form
        ``min(v_max, -0.30 + sqrt(12 (q_max - q)))`` toward the upper limit and the mirror
        toward the lower one). For Panda it is the constant table value.
        """
        vmax, lo, hi = self._vel_arrays
        if q is None or not self.position_dependent_velocity:
            return vmax.copy() if q is None else np.broadcast_to(vmax, np.shape(q)).copy()
        q = np.asarray(q, dtype=float)
        # Datasheet: -0.30 + sqrt(12 (q_max' - q)) with q_max' slightly beyond q_max.
        # 12 = 2 * (FR3 decel budget 6 rad/s^2); 0.30 rad/s is the margin term.
        margin = 0.0064  # q_max' - q_max [rad] (datasheet joint 1: 2.7501 vs 2.7437)
        up = -0.30 + np.sqrt(np.maximum(12.0 * (hi + margin - q), 0.0))
        down = -0.30 + np.sqrt(np.maximum(12.0 * (q - (lo - margin)), 0.0))
        return np.clip(np.minimum(vmax, np.minimum(up, down)), 0.0, None)

    @functools.cached_property
    def _vel_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # built once: velocity_limits runs twice per 1 kHz streamer tick on an FR3
        out = tuple(np.array([getattr(j, k) for j in self.joints], dtype=float) for k in ("vel", "lower", "upper"))
        for a in out:
            a.setflags(write=False)
        return out  # type: ignore[return-value]

    def as_arrays(self) -> dict[str, np.ndarray]:
        return _arrays(self.joints)


def _arrays(joints: tuple[JointSpec, ...]) -> dict[str, np.ndarray]:
    return {
        k: np.array([getattr(j, k) for j in joints], dtype=float)
        for k in ("lower", "upper", "vel", "acc", "jerk", "torque")
    }


@dataclass(frozen=True)
class HandSpec:
    """A hand: its joints (in the order its driver and every array use) and its fingers.

    ``fingers``: finger names, in the order of :attr:`fingertip_sites` (``<finger>_tip``)
    and :attr:`fingertip_geoms` (``<finger>_tip_pad``, the fingertip collision geoms).
    ``model``: the module that builds its MJCF (see :mod:`spider_deploy.robots.registry`).
    A vendor's hand subclasses this with its bus facts (e.g.
    :class:`spider_deploy.robots.allegro.AllegroHandSpec`).
    """

    name: str
    joints: tuple[JointSpec, ...]
    fingers: tuple[str, ...] = ()
    side: str = "right"
    source: str = ""
    model: str = ""

    def __post_init__(self) -> None:
        if not self.fingers:
            raise ConfigError(f"hand {self.name}: needs its finger names")
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            raise ConfigError(f"hand {self.name}: joint names repeat: {names}")

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def fingertip_sites(self) -> tuple[str, ...]:
        return tuple(f"{f}_tip" for f in self.fingers)

    @property
    def fingertip_geoms(self) -> tuple[str, ...]:
        return tuple(f"{f}_tip_pad" for f in self.fingers)

    def open_pose(self) -> np.ndarray:
        """The hand open (n_joints,) [rad]: each joint at 0 moved into its range."""
        return np.array([min(max(0.0, j.lower), j.upper) for j in self.joints])

    def servo_gains(self) -> list[tuple[float, float, float]]:
        """``(kp [N·m/rad], kv [N·m·s/rad], force limit [N·m])`` per joint of the position
        servo that models the hand's own joint loop (its driver's gains)."""
        raise ConfigError(f"hand {self.name}: its spec gives no servo gains")

    def as_arrays(self) -> dict[str, np.ndarray]:
        return _arrays(self.joints)


@dataclass(frozen=True)
class MountTransform:
    """Pose of the hand's base frame in the arm's flange frame.

    ``pos`` [m] and ``quat`` (w, x, y, z). The hand base frame is the one the hand MJCF
    defines at the palm's mounting face: +z out of the palm toward the fingers' bases,
    +x out of the palm front (the flexion side), +y toward index and thumb (see
    :mod:`spider_deploy.robots.models`). Default: a 15 mm adapter plate and the hand turned
    −45° about the flange z axis, the Franka Hand / libfranka end-effector convention, so at
    the arm's home pose the palm faces the robot's +x with the thumb toward −y.
    """

    pos: tuple[float, float, float] = (0.0, 0.0, 0.015)
    quat: tuple[float, float, float, float] = (0.9238795325112867, 0.0, 0.0, -0.3826834323650898)

    def __post_init__(self) -> None:
        n = math.sqrt(sum(c * c for c in self.quat))
        if not abs(n - 1.0) < 1e-6:
            raise ConfigError(f"MountTransform.quat {self.quat} must be a unit quaternion (norm {n:.6f})")


@dataclass(frozen=True)
class RobotSpec:
    """A whole robot: optional arm, the hand, and the names other stages use.

    ``joint_names`` is the canonical order of every joint-space array in episodes and
    logs (arm first, then hand in CAN order; for ``allegro_floating`` the 6 virtual wrist
    joints first). Actuator ``i`` drives joint ``i`` and has the same name.
    """

    name: str
    hand: HandSpec
    arm: ArmSpec | None = None
    wrist_joints: tuple[JointSpec, ...] = ()  # virtual 6-DoF wrist (allegro_floating)
    mount: MountTransform = MountTransform()
    palm_site: str = "palm"
    flange_site: str | None = "flange"

    @property
    def fingertip_sites(self) -> tuple[str, ...]:
        return self.hand.fingertip_sites

    @property
    def arm_joints(self) -> tuple[JointSpec, ...]:
        return self.arm.joints if self.arm else ()

    @property
    def joints(self) -> tuple[JointSpec, ...]:
        return self.wrist_joints + self.arm_joints + self.hand.joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def actuator_names(self) -> tuple[str, ...]:
        return self.joint_names

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    def index(self, names: str | list[str] | tuple[str, ...]) -> np.ndarray:
        """Indices of ``names`` in :attr:`joint_names`; unknown names list the valid ones."""
        if isinstance(names, str):
            names = [names]
        lut = {n: i for i, n in enumerate(self.joint_names)}
        missing = [n for n in names if n not in lut]
        if missing:
            raise ConfigError(f"robot {self.name}: unknown joint(s) {missing}; valid: {list(lut)}")
        return np.array([lut[n] for n in names], dtype=int)

    def limits(self) -> dict[str, np.ndarray]:
        """Arrays (n_joints,) of lower, upper, vel, acc, jerk, torque in joint order."""
        return _arrays(self.joints)

    @property
    def home(self) -> np.ndarray:
        """Home configuration (n_joints,): arm home, hand open (base joints centred)."""
        parts = []
        if self.wrist_joints:
            parts.append(np.zeros(len(self.wrist_joints)))
        if self.arm:
            parts.append(np.array(self.arm.home))
        parts.append(self.hand.open_pose())
        return np.concatenate(parts)


#: Virtual 6-DoF wrist of a floating hand (``allegro_floating``): 3 world-aligned slides,
#: then 3 hinges, each about the palm's axis as rotated by the hinges before it:
#: R_palm = Rx(q3) · Ry(q4) · Rz(q5) (intrinsic x-y-z angles), p_palm = q[0:3].
VIRTUAL_WRIST = (
    JointSpec("wrist_x", -2.0, 2.0, 2.0, 20.0, 2000.0, 200.0),
    JointSpec("wrist_y", -2.0, 2.0, 2.0, 20.0, 2000.0, 200.0),
    JointSpec("wrist_z", -1.0, 2.0, 2.0, 20.0, 2000.0, 200.0),
    JointSpec("wrist_rx", -2 * math.pi, 2 * math.pi, 4.0, 40.0, 4000.0, 20.0),
    JointSpec("wrist_ry", -2 * math.pi, 2 * math.pi, 4.0, 40.0, 4000.0, 20.0),
    JointSpec("wrist_rz", -2 * math.pi, 2 * math.pi, 4.0, 40.0, 4000.0, 20.0),
)
