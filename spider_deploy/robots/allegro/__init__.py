"""Wonik Allegro Hand v4 (right): its facts, in one place.

Joints are in CAN order: finger 0..3 = index, middle, ring, thumb, joint 0..3 each.
Sources: the Allegro v4 manual and the public drivers (via the project's hardware notes);
where the vendor gives no figure (acceleration, jerk) the value is the project's own
streaming limit and says so in ``source``. The MJCF builder is
:mod:`spider_deploy.robots.allegro.model` (link data: ``allegro_v4_right.json`` here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.robots.spec import HandSpec, JointSpec, _arrays

__all__ = ["ALLEGRO_V4_RIGHT", "FINGERS", "FINGERTIP_SITES", "AllegroHandSpec", "as_allegro"]

FINGERS: tuple[str, ...] = ("index", "middle", "ring", "thumb")  # CAN finger order 0..3
FINGERTIP_SITES: tuple[str, ...] = tuple(f"{f}_tip" for f in FINGERS)


@dataclass(frozen=True)
class AllegroHandSpec(HandSpec):
    """An Allegro hand: a :class:`HandSpec` plus the CAN bus and servo-loop facts its driver,
    firmware twin and position servo model use. ``joints`` are in CAN order."""

    fingers: tuple[str, ...] = FINGERS
    pwm_caps: tuple[int, ...] = ()  # per joint, CAN order [PWM counts]
    pwm_full_scale: dict[str, int] = field(default_factory=lambda: {"v4": 1200, "v3": 800})
    max_joint_torque: float = 0.70  # [N·m] at full PWM scale
    gear_ratio: float = 369.0
    counts_to_rad: float = 333.3 / 65536.0 * math.pi / 180.0  # position scale [rad/count]
    loop_rate_hz: float = 333.0
    position_period_ms: int = 3
    kp_pwm_per_rad: float = 4000.0  # public driver gain [PWM/rad]
    kd_pwm_s_per_rad: float = 200.0  # public driver range 150..300 [PWM·s/rad]
    version: str = "v4"  # selects pwm_full_scale

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.joints) != 16 or len(self.fingers) != 4:
            raise ConfigError(f"Allegro hand {self.name}: 4 fingers x 4 joints, got "
                              f"{len(self.fingers)} fingers, {len(self.joints)} joints")
        if len(self.pwm_caps) != len(self.joints):
            raise ConfigError(f"Allegro hand {self.name}: {len(self.pwm_caps)} PWM caps for "
                              f"{len(self.joints)} joints")
        if self.version not in self.pwm_full_scale:
            raise ConfigError(f"Allegro hand {self.name}: version {self.version!r}; valid: "
                              f"{list(self.pwm_full_scale)}")

    @property
    def pwm_scale(self) -> int:
        """PWM counts at normalized torque 1.0 for this hand's :attr:`version`."""
        return self.pwm_full_scale[self.version]

    def can_index(self, finger: int, joint: int) -> int:
        """Index into :attr:`joints` of joint ``joint`` (0..3) of CAN finger ``finger`` (0..3)."""
        if not (0 <= finger < 4 and 0 <= joint < 4):
            raise ConfigError(f"finger {finger} / joint {joint}: both must be in 0..3")
        return 4 * finger + joint

    def open_pose(self) -> np.ndarray:
        q = super().open_pose()
        # the thumb base must sit inside its range (0.263..1.396): its lower end plus a margin
        q[self.can_index(3, 0)] = self.joints[self.can_index(3, 0)].lower + 0.2
        return q

    def servo_gains(self) -> list[tuple[float, float, float]]:
        """The public driver's PD gains in N·m (0.70 N·m per full-scale PWM), force-limited
        per joint to its PWM cap."""
        nm_per_pwm = self.max_joint_torque / self.pwm_scale
        return [(self.kp_pwm_per_rad * nm_per_pwm, self.kd_pwm_s_per_rad * nm_per_pwm,
                 min(js.torque, cap * nm_per_pwm)) for js, cap in zip(self.joints, self.pwm_caps, strict=True)]

    def as_arrays(self) -> dict[str, np.ndarray]:
        a = _arrays(self.joints)
        a["pwm_caps"] = np.array(self.pwm_caps, dtype=float)
        return a


def as_allegro(hand: HandSpec, where: str = "hand") -> AllegroHandSpec:
    """``hand`` as an :class:`AllegroHandSpec`, for code that needs its CAN and servo facts.

    Raises :class:`ConfigError` naming ``where`` and the hand when it is another kind.
    """
    if not isinstance(hand, AllegroHandSpec):
        raise ConfigError(f"{where}: {hand.name!r} is a {type(hand).__name__}, not an Allegro hand "
                          "(this code needs its CAN order and PWM facts)")
    return hand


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


ALLEGRO_V4_RIGHT = AllegroHandSpec(
    name="allegro_v4_right",
    joints=_allegro_joints(),
    pwm_caps=tuple(c for f in FINGERS for c in _ALLEGRO_PWM["thumb" if f == "thumb" else "index"]),
    source="Allegro Hand v4 manual and public drivers, via shared/docs/HARDWARE.md; "
    "acc/jerk are project streaming limits",
    model="spider_deploy.robots.allegro.model",
)
