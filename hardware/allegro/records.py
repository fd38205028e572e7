"""The Allegro driver's status codes, faults and records (:mod:`hardware.allegro.driver`).

:class:`SpinStatus` (what one :meth:`~hardware.allegro.driver.AllegroDriver.spin_once`
did), :class:`DriverPhase`, :class:`FaultReason` and the fault tree under
:class:`AllegroFault`; :class:`HandInfo` (what :func:`~hardware.allegro.bus.read_hand_info`
reads), :class:`HandState` (one snapshot of the host loop, units in each field) and
:class:`DriverStats` (counters). Re-exported by :mod:`hardware.allegro.driver`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from hardware.allegro import protocol as P
from spider_deploy.errors import DeviceTimeout, DriverError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT, FINGERS

__all__ = ["AllegroBusError", "AllegroFault", "AllegroTimeout", "BusOccupiedError", "DriverPhase", "DriverStats",
           "FaultReason", "HandInfo", "HandState", "SpinStatus"]


class SpinStatus(enum.IntEnum):
    """What one :meth:`AllegroDriver.spin_once` did."""

    IDLE = 0  # frames (if any) processed, no control cycle completed
    CYCLE = 1  # at least one control cycle ran and its torque frames were sent
    STARTING = 2  # start-up in progress
    FAULT = 3  # the driver is in the fault state (see AllegroDriver.fault)
    CLOSED = 4


class DriverPhase(enum.Enum):
    NEW = "new"
    LISTENING = "listening"
    IDENTIFYING = "identifying"
    WAIT_POSITIONS = "wait_positions"
    RUNNING = "running"
    FAULT = "fault"
    CLOSED = "closed"


class FaultReason(enum.StrEnum):
    POSITION_TIMEOUT = "position_timeout"
    STARTUP_TIMEOUT = "startup_timeout"
    ANOTHER_DRIVER = "another_driver"
    BUS_ERROR = "bus_error"
    JOINT_OVER_TEMPERATURE = "joint_over_temperature"
    PALM_OVER_TEMPERATURE = "palm_over_temperature"
    TEMPERATURE_LIMIT = "temperature_limit"
    COMM_TIMEOUT = "comm_timeout"
    INTERNAL_COMM_FAULT = "internal_comm_fault"
    SERVO_OFF = "servo_off"
    INCOMPATIBLE_HAND = "incompatible_hand"
    THREAD_ERROR = "thread_error"


class AllegroFault(DriverError):
    """The driver faulted (or refused to start). ``reason``, ``t`` [s, driver clock]."""

    def __init__(self, reason: FaultReason, message: str, t: float | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.t = t


class AllegroTimeout(AllegroFault, DeviceTimeout):
    """Position frames stopped, or a start-up reply did not come."""


class BusOccupiedError(AllegroFault):
    """Another host sends commands to this hand."""


class AllegroBusError(AllegroFault):
    """The CAN interface failed (python-can raised)."""


@dataclass(frozen=True)
class HandInfo:
    """What the hand says about itself."""

    can: str
    device_id: int
    hw_version: int
    fw_version: int
    generation: int
    pwm_full_scale: int
    side: str
    serial: str
    palm_temperature_c: int
    status: P.Status
    temperatures_c: tuple[int, ...] | None = None  # (16,) CAN order, when read
    other_host: tuple[str, ...] = ()  # command frames from another host seen while listening

    def lines(self, joint_names: tuple[str, ...] = ALLEGRO_V4_RIGHT.joint_names) -> list[str]:
        """Human-readable summary."""
        out = [
            f"hand        Allegro v{self.generation} ({self.side}), device id {self.device_id} on {self.can}",
            f"serial      {self.serial}",
            f"hardware    0x{self.hw_version:04X}   firmware 0x{self.fw_version:04X}   "
            f"PWM full scale {self.pwm_full_scale}",
            f"palm        {self.palm_temperature_c} °C",
            f"status      0x{self.status.raw:02X} [{', '.join(self.status.names()) or 'no bits set'}]"
            f" (bit 2 read as {self.status.bit2})",
        ]
        if self.temperatures_c is not None:
            for f, finger in enumerate(FINGERS):
                temps = self.temperatures_c[4 * f: 4 * f + 4]
                names = joint_names[4 * f: 4 * f + 4]
                out.append(f"temp {finger:<6} " + "  ".join(f"{n} {t:3d} °C" for n, t in zip(names, temps, strict=True)))
        if self.other_host:
            out.append(f"WARNING     another host is commanding this hand: {', '.join(self.other_host)}")
        return out


@dataclass(frozen=True)
class HandState:
    """Snapshot of the driver's view of the hand. Arrays (16,) in CAN order."""

    t: float  # driver clock time of the last complete position cycle [s] (nan before)
    cycle: int
    q: np.ndarray  # filtered positions [rad]
    q_raw: np.ndarray  # last accepted positions [rad]
    qd: np.ndarray  # filtered velocities [rad/s]
    target: np.ndarray  # position targets after clamping [rad]
    qd_target: np.ndarray  # velocity feed-forward [rad/s]
    pwm: np.ndarray  # last PWM sent [counts]
    tau_gravity: np.ndarray  # gravity feed-forward in the last cycle [N·m]
    mode: str  # "control" or "release"
    status: P.Status | None  # last status report
    status_t: float  # when it arrived [s] (nan before)
    temperatures_c: np.ndarray  # [°C] (nan until reported)
    throttling: bool
    phase: DriverPhase
    fault: DriverError | None
    joint_names: tuple[str, ...]


@dataclass(frozen=True)
class DriverStats:
    """Counters and timing. Intervals and jitter [s]; bus load as a fraction of the bitrate."""

    frames_rx: int
    frames_tx: int
    cycles: int
    incomplete_cycles: int  # cycles closed without all 4 finger frames
    dropped_frames: int  # position frames missing (gaps in a finger's sequence)
    corrupt: int  # malformed + implausible
    malformed: int
    implausible: int
    unknown_frames: int
    unknown_ids: tuple[int, ...]
    foreign_device_frames: int  # frames of other device ids (another hand on the bus)
    error_frames: int
    targets_clamped: int  # joint targets clamped to limits, summed over calls
    throttle_events: int  # onsets of the throttling status bit
    status_rx: int
    temperature_rx: int
    interval_p50: float  # cycle interval percentiles over the last jitter_window cycles
    interval_p99: float
    jitter_p50: float  # |interval - period|
    jitter_p99: float
    jitter_max: float
    rate_hz: float  # cycles per second of the driver clock since running
    bits: int  # bits on the wire seen by the driver (rx + tx), no stuffing
    bus_load: float  # since running: nominal (no stuff bits)
    bus_load_worst: float  # with worst-case stuffing
    bits_per_period: float  # nominal bits per position period since running
