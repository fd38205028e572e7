"""Configuration of the Allegro v4 driver (frozen, strict; build with ``from_dict``).

Gains and limits default to :data:`spider_deploy.robots.spec.ALLEGRO_V4_RIGHT`; per-joint
tuples are in CAN order (finger 0..3 = index, middle, ring, thumb; joint 0..3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT, as_allegro
from spider_deploy.robots.spec import HandSpec

__all__ = [
    "GEAR_COULOMB_FRICTION_NM",
    "GEAR_FRICTION_SMOOTHING_RAD_S",
    "GEAR_VISCOUS_FRICTION_NM_S",
    "AllegroDriverConfig",
    "parse_can_arg",
]

_SPEC = ALLEGRO_V4_RIGHT

#: Gear-train friction of one Allegro joint, the prior both the twin's firmware emulation
#: (:class:`hardware.twin.allegro_firmware.FirmwareConfig`) and the driver's friction
#: compensation start from: ``tau_f = coulomb * tanh(qd / smoothing) + viscous * qd``
#: opposes the motion, on top of the joint damping of the MuJoCo hand model. Not a vendor
#: figure (HARDWARE.md gives none): a calibration of the real hand replaces it.
GEAR_COULOMB_FRICTION_NM = 0.01  # [N·m]
GEAR_VISCOUS_FRICTION_NM_S = 0.003  # [N·m·s/rad]
GEAR_FRICTION_SMOOTHING_RAD_S = 0.05  # [rad/s]


def parse_can_arg(text: str) -> tuple[str, str]:
    """``"INTERFACE:CHANNEL"`` -> ``(interface, channel)``, e.g. ``"socketcan:can0"``.

    ``"twin"`` alone is returned as ``("twin", "")`` (the caller starts an emulated hand).

    Raises:
        ConfigError: for an empty interface or channel.
    """
    if text == "twin":
        return "twin", ""
    iface, sep, channel = text.partition(":")
    if not sep or not iface or not channel:
        raise ConfigError(f"--can {text!r}: expected INTERFACE:CHANNEL (e.g. socketcan:can0, "
                          f"pcan:PCAN_USBBUS1, virtual:hand) or 'twin'")
    return iface, channel


@dataclass(frozen=True)
class AllegroDriverConfig:
    """Everything the driver needs to know; units in brackets.

    Bus: ``interface``/``channel`` are any python-can interface (``socketcan``, ``pcan``,
    ``kvaser``, ``virtual`` …); ``bitrate`` is passed to every interface but ``virtual``.

    Start-up: listen ``listen_s`` (drain, detect another host), request info + serial
    (``request_retries`` tries of ``reply_timeout_s``), set periods (``set_period_dlc``
    6 = manual, 8 = with a status period), servo on, wait ``position_wait_s`` for the
    first confirmed position cycle. Before the first :meth:`set_target` the driver holds
    the measured pose (``on_start="hold"``) or sends zero torque (``"release"``).

    Loop: ``kp`` [PWM/rad] and ``kd`` [PWM·s/rad] at the v4 scale (1200 PWM = full
    torque): empty = the spec's gain for all joints, one value = all joints, 16 values =
    per joint. First-order low-pass filters on positions and on the finite-difference
    velocity (cutoff [Hz], 0 = off). The PD (+ gravity) PWM is clamped per joint to the
    spec's caps (scaled to the detected full scale) and to ``pwm_global_cap`` if set.

    Friction compensation: the plan's hand is a frictionless position servo (the scene's
    ``kp``/``kd`` through the PWM caps), the hand's gears are not; the driver adds
    ``friction_coulomb_nm * tanh(v / friction_smoothing_rad_s) + friction_viscous_nm_s * v``
    [N·m] with ``v`` its velocity estimate, on top of the capped PD torque (the cap bounds
    the torque the servo delivers to the joint; the compensation is what the gear takes
    before that); the sum stays within the full scale and ``pwm_global_cap``. Zeros turn it
    off. Defaults: the gear-friction prior (:data:`GEAR_COULOMB_FRICTION_NM` …), the twin's;
    a calibration of the real hand replaces it.

    Plausibility (frames that fail are "corrupt", rejected and counted): a position more
    than ``position_limit_margin_rad`` outside the joint's limits, or a change since the
    finger's last accepted frame larger than
    ``jump_velocity_factor * v_max * max(dt, period) + jump_margin_rad``.

    Watchdog: a finger without an accepted position frame for more than
    ``watchdog_periods`` periods faults the driver.

    Encoder zeros: ``joint_offset_rad`` (empty = none, else 16 values in CAN order) is what
    each joint's encoder reads at the joint's true zero (a calibration's
    ``joint_offsets.offsets_rad``); the driver reports and controls
    ``q = encoder - offset``, so limits, targets and the plausibility checks all apply to
    the corrected positions.
    """

    interface: str = "virtual"
    channel: str = "allegro"
    bitrate: int = 1_000_000
    device_id: int = 0
    position_period_ms: int = _SPEC.position_period_ms
    temperature_period_ms: int = 100
    status_period_ms: int = 50
    imu_period_ms: int = 0
    set_period_dlc: Literal[6, 8] = 6
    status_bit2: Literal["throttling", "internal_comm_fault"] = "throttling"
    expected_side: Literal["right", "left", "any"] = "right"
    kp: tuple[float, ...] = ()
    kd: tuple[float, ...] = ()
    position_cutoff_hz: float = 0.0
    velocity_cutoff_hz: float = 60.0
    gravity_compensation: bool = False
    friction_coulomb_nm: float = GEAR_COULOMB_FRICTION_NM
    friction_viscous_nm_s: float = GEAR_VISCOUS_FRICTION_NM_S
    friction_smoothing_rad_s: float = GEAR_FRICTION_SMOOTHING_RAD_S
    pwm_global_cap: int | None = None
    on_start: Literal["hold", "release"] = "hold"
    watchdog_periods: int = 3
    listen_s: float = 0.03
    reply_timeout_s: float = 0.05
    request_retries: int = 3
    position_wait_s: float = 0.1
    startup_timeout_s: float = 2.0
    servo_on_grace_s: float = 0.05
    position_limit_margin_rad: float = 0.3
    jump_velocity_factor: float = 3.0
    jump_margin_rad: float = 0.02
    temperature_fault_c: float = 80.0
    log_path: str | None = None
    jitter_window: int = 4096
    thread_poll_s: float = 0.001
    joint_offset_rad: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not 0 <= self.device_id <= 3:
            raise ConfigError(f"AllegroDriverConfig.device_id {self.device_id} out of range 0..3")
        if not 1 <= self.position_period_ms <= 1000:
            raise ConfigError(f"AllegroDriverConfig.position_period_ms {self.position_period_ms} out of range 1..1000")
        for name in ("temperature_period_ms", "status_period_ms", "imu_period_ms"):
            v = getattr(self, name)
            if not 0 <= v <= 0xFFFF:
                raise ConfigError(f"AllegroDriverConfig.{name} {v} out of range 0..65535")
        for name in ("kp", "kd"):
            v = getattr(self, name)
            if len(v) not in (0, 1, 16):
                raise ConfigError(f"AllegroDriverConfig.{name}: {len(v)} values; give 0 (spec), 1 (all) or 16 (per joint)")
            if any(not math.isfinite(x) or x < 0 for x in v):
                raise ConfigError(f"AllegroDriverConfig.{name} {v}: gains must be finite and >= 0")
        if self.watchdog_periods < 1:
            raise ConfigError(f"AllegroDriverConfig.watchdog_periods {self.watchdog_periods} must be >= 1")
        if self.request_retries < 1:
            raise ConfigError(f"AllegroDriverConfig.request_retries {self.request_retries} must be >= 1")
        for name in ("listen_s", "reply_timeout_s", "position_wait_s", "startup_timeout_s",
                     "servo_on_grace_s", "position_limit_margin_rad", "jump_velocity_factor",
                     "jump_margin_rad", "position_cutoff_hz", "velocity_cutoff_hz", "thread_poll_s",
                     "friction_coulomb_nm", "friction_viscous_nm_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"AllegroDriverConfig.{name} {v} must be finite and >= 0")
        if not (math.isfinite(self.friction_smoothing_rad_s) and self.friction_smoothing_rad_s > 0):
            raise ConfigError(f"AllegroDriverConfig.friction_smoothing_rad_s {self.friction_smoothing_rad_s} "
                              "must be finite and > 0")
        if self.jump_velocity_factor < 1:
            raise ConfigError(f"AllegroDriverConfig.jump_velocity_factor {self.jump_velocity_factor} must be >= 1")
        if self.pwm_global_cap is not None and not 0 < self.pwm_global_cap <= 32767:
            raise ConfigError(f"AllegroDriverConfig.pwm_global_cap {self.pwm_global_cap} out of range 1..32767")
        if len(self.joint_offset_rad) not in (0, 16) or any(not math.isfinite(x) for x in self.joint_offset_rad):
            raise ConfigError(f"AllegroDriverConfig.joint_offset_rad: {len(self.joint_offset_rad)} values "
                              f"{self.joint_offset_rad}; give none or 16 finite values [rad] in CAN order")
        if any(abs(x) > 0.5 for x in self.joint_offset_rad):
            raise ConfigError(f"AllegroDriverConfig.joint_offset_rad {self.joint_offset_rad}: an encoder offset "
                              "beyond 0.5 rad is a wiring or calibration error")
        if self.jitter_window < 16:
            raise ConfigError(f"AllegroDriverConfig.jitter_window {self.jitter_window} must be >= 16")
        if self.log_path is not None and not self.log_path.lower().endswith((".blf", ".log", ".asc", ".csv")):
            raise ConfigError(f"AllegroDriverConfig.log_path {self.log_path!r}: use a .blf, .log, .asc or .csv file")

    @property
    def period_s(self) -> float:
        """Position report period [s]."""
        return self.position_period_ms * 1e-3

    @property
    def can_arg(self) -> str:
        return f"{self.interface}:{self.channel}"

    def gains(self, spec: HandSpec = _SPEC) -> tuple[np.ndarray, np.ndarray]:
        """``(kp, kd)`` arrays (16,) [PWM/rad], [PWM·s/rad] at the v4 scale."""
        n = len(spec.joints)

        def arr(v: tuple[float, ...], default: float) -> np.ndarray:
            if not v:
                return np.full(n, default)
            if len(v) == 1:
                return np.full(n, v[0])
            return np.asarray(v, dtype=float)

        hand = as_allegro(spec, "AllegroConfig.gains")
        return arr(self.kp, hand.kp_pwm_per_rad), arr(self.kd, hand.kd_pwm_s_per_rad)
