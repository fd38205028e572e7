"""Robot specs: the one source of truth for joint names, limits, actuators and CAN order.

Everything else (MJCF builders, IK, pre-flight checks, drivers, the twin) reads these
objects; nothing re-types a limit. Units: rad, rad/s, rad/s², rad/s³, N·m, m.

Sources: ``shared/docs/HARDWARE.md`` (Franka Panda/FR3 datasheet tables, Allegro v4
manual and public drivers). Where the vendors give no figure (Allegro acceleration and
jerk), the value is the project's own streaming limit and says so in ``source``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from spider_deploy.errors import ConfigError

__all__ = [
    "ALLEGRO_V4_RIGHT",
    "FINGERS",
    "FINGERTIP_SITES",
    "FR3",
    "PANDA",
    "ArmSpec",
    "HandSpec",
    "JointSpec",
    "MountTransform",
    "RobotSpec",
    "get_robot_spec",
    "robot_names",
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
    """A 7-DoF Franka arm (Panda / FER or FR3)."""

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


FINGERS: tuple[str, ...] = ("index", "middle", "ring", "thumb")  # CAN finger order 0..3
FINGERTIP_SITES: tuple[str, ...] = tuple(f"{f}_tip" for f in FINGERS)


@dataclass(frozen=True)
class HandSpec:
    """Allegro Hand v4 (right). ``joints`` are in CAN order: finger 0..3, joint 0..3."""

    name: str
    joints: tuple[JointSpec, ...]
    pwm_caps: tuple[int, ...]  # per joint, CAN order [PWM counts]
    pwm_full_scale: dict[str, int] = field(default_factory=lambda: {"v4": 1200, "v3": 800})
    max_joint_torque: float = 0.70  # [N·m] at full PWM scale
    gear_ratio: float = 369.0
    counts_to_rad: float = 333.3 / 65536.0 * math.pi / 180.0  # position scale [rad/count]
    loop_rate_hz: float = 333.0
    position_period_ms: int = 3
    kp_pwm_per_rad: float = 4000.0  # public driver gain [PWM/rad]
    kd_pwm_s_per_rad: float = 200.0  # public driver range 150..300 [PWM·s/rad]
    side: str = "right"
    version: str = "v4"  # selects pwm_full_scale
    source: str = ""

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def pwm_scale(self) -> int:
        """PWM counts at normalized torque 1.0 for this hand's :attr:`version`."""
        return self.pwm_full_scale[self.version]

    def can_index(self, finger: int, joint: int) -> int:
        """Index into :attr:`joints` of joint ``joint`` (0..3) of CAN finger ``finger`` (0..3)."""
        if not (0 <= finger < 4 and 0 <= joint < 4):
            raise ConfigError(f"finger {finger} / joint {joint}: both must be in 0..3")
        return 4 * finger + joint

    def as_arrays(self) -> dict[str, np.ndarray]:
        a = _arrays(self.joints)
        a["pwm_caps"] = np.array(self.pwm_caps, dtype=float)
        return a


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
    fingertip_sites: tuple[str, ...] = FINGERTIP_SITES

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
        parts.append(_hand_open(self.hand))
        return np.concatenate(parts)


def _hand_open(hand: HandSpec) -> np.ndarray:
    q = np.zeros(len(hand.joints))
    for i, j in enumerate(hand.joints):
        q[i] = min(max(0.0, j.lower), j.upper)
    # thumb base must sit inside its range (0.263..1.396): use its lower end plus a margin
    q[hand.can_index(3, 0)] = hand.joints[hand.can_index(3, 0)].lower + 0.2
    return q


# --- Franka ---------------------------------------------------------------------------

_PANDA_Q = [(-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
            (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973)]
_PANDA_V = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]
_PANDA_A = [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]
_PANDA_J = [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]
_TORQUE = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]

PANDA = ArmSpec(
    name="panda",
    joints=tuple(
        JointSpec(f"panda_joint{i + 1}", lo, hi, v, a, j, t)
        for i, ((lo, hi), v, a, j, t) in enumerate(zip(_PANDA_Q, _PANDA_V, _PANDA_A, _PANDA_J, _TORQUE, strict=True))
    ),
    source="Franka Panda (FER) datasheet limits, via shared/docs/HARDWARE.md",
)

_FR3_Q = [(-2.7437, 2.7437), (-1.7837, 1.7837), (-2.9007, 2.9007), (-3.0421, -0.1518),
          (-2.8065, 2.8065), (0.5445, 4.5169), (-3.0159, 3.0159)]
_FR3_V = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]

FR3 = ArmSpec(
    name="fr3",
    joints=tuple(
        JointSpec(f"fr3_joint{i + 1}", lo, hi, v, 10.0, 5000.0, t)
        for i, ((lo, hi), v, t) in enumerate(zip(_FR3_Q, _FR3_V, _TORQUE, strict=True))
    ),
    home=(0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398),
    position_dependent_velocity=True,
    source="Franka Research 3 datasheet limits, via shared/docs/HARDWARE.md",
)

# --- Allegro v4 right -----------------------------------------------------------------

_ALLEGRO_Q = {
    "index": [(-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618)],
    "thumb": [(0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719)],
}
_ALLEGRO_PWM = {"index": (375, 675, 450, 285), "thumb": (525, 405, 270, 270)}
# Allegro: the vendor gives 7 rad/s; acceleration and jerk are this project's streaming
# limits (a finger closes 1.5 rad in ~0.3 s at these figures), not vendor figures.
_ALLEGRO_VEL, _ALLEGRO_ACC, _ALLEGRO_JERK = 7.0, 100.0, 5000.0


def _allegro_joints() -> tuple[JointSpec, ...]:
    out = []
    for f in FINGERS:
        table = _ALLEGRO_Q["thumb" if f == "thumb" else "index"]
        for j, (lo, hi) in enumerate(table):
            out.append(JointSpec(f"{f}_j{j}", lo, hi, _ALLEGRO_VEL, _ALLEGRO_ACC, _ALLEGRO_JERK, 0.70))
    return tuple(out)


ALLEGRO_V4_RIGHT = HandSpec(
    name="allegro_v4_right",
    joints=_allegro_joints(),
    pwm_caps=tuple(c for f in FINGERS for c in _ALLEGRO_PWM["thumb" if f == "thumb" else "index"]),
    source="Allegro Hand v4 manual and public drivers, via shared/docs/HARDWARE.md; "
    "acc/jerk are project streaming limits",
)

# Virtual wrist of allegro_floating: 3 world-aligned slides, then 3 hinges, each about the
# palm's axis as rotated by the hinges before it: R_palm = Rx(q3) · Ry(q4) · Rz(q5)
# (intrinsic x-y-z angles), p_palm = q[0:3].
_WRIST = (
    JointSpec("wrist_x", -2.0, 2.0, 2.0, 20.0, 2000.0, 200.0),
    JointSpec("wrist_y", -2.0, 2.0, 2.0, 20.0, 2000.0, 200.0),
    JointSpec("wrist_z", -1.0, 2.0, 2.0, 20.0, 2000.0, 200.0),
    JointSpec("wrist_rx", -2 * math.pi, 2 * math.pi, 4.0, 40.0, 4000.0, 20.0),
    JointSpec("wrist_ry", -2 * math.pi, 2 * math.pi, 4.0, 40.0, 4000.0, 20.0),
    JointSpec("wrist_rz", -2 * math.pi, 2 * math.pi, 4.0, 40.0, 4000.0, 20.0),
)

_ROBOTS = {
    "franka_allegro": RobotSpec(name="franka_allegro", arm=PANDA, hand=ALLEGRO_V4_RIGHT),
    "fr3_allegro": RobotSpec(name="fr3_allegro", arm=FR3, hand=ALLEGRO_V4_RIGHT),
    "allegro_floating": RobotSpec(
        name="allegro_floating", hand=ALLEGRO_V4_RIGHT, wrist_joints=_WRIST, flange_site=None
    ),
}


def robot_names() -> tuple[str, ...]:
    return tuple(_ROBOTS)


def get_robot_spec(name: str) -> RobotSpec:
    """The spec of robot ``name``; unknown names list the valid ones."""
    try:
        return _ROBOTS[name]
    except KeyError:
        raise ConfigError(f"unknown robot {name!r}; valid: {list(_ROBOTS)}") from None
