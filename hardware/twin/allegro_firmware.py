"""An emulated Allegro Hand v4 firmware on a python-can bus, driving a :class:`HandPlant`.

The twin answers the frames the real hand answers (see :mod:`hardware.allegro.protocol`):
RTR requests for info, serial, position, IMU, temperature and status; set-period in both
the 6- and 8-byte forms; servo on/off; torque frames; config. It broadcasts the position
frames (and temperature, IMU, status when asked) at the configured periods **in the
twin's clock**, applies PWM as joint torque, and models what the host must survive:

* torque: ``tau = pwm / full_scale * max_torque_nm`` (0.7 N·m at full scale), minus gear
  friction ``coulomb * tanh(qd / v_s) + viscous * qd`` [N·m] (always present; default the
  prior of :mod:`hardware.allegro.config`, which the driver compensates by default);
* temperature per joint, first order: ``dT/dt = (heating_c_at_full * u² - (T - ambient)) / tau``
  with ``u`` the applied normalized torque; above ``throttle_c`` the joint's torque is
  multiplied by ``throttle_factor`` and status bit 2 (throttling) is set; above
  ``over_temperature_c`` the joint's torque is zero and bit 1 is set; the palm's
  temperature follows the joints' mean rise times ``palm_coupling`` (bit 4 above
  ``palm_over_temperature_c``);
* comm timeout: with servo on, a finger whose torque frames stop for more than
  ``comm_timeout_s`` gets zero torque and status bit 3 is set (until frames resume).

Fault injection (:class:`FaultInjection`, seeded, active from ``start_at`` on): drop a
fraction of outgoing frames, delay them (fixed + uniform jitter, sim time), corrupt a
fraction (wrong DLC, or for position frames bit 14 of one joint's count flipped, a
1.45 rad jump no finger can make in one period), go silent at a time, inject frames with
unknown ids, emit a CAN error frame. :class:`FaultyBus` wraps any bus and raises
:class:`can.CanOperationError` on send/recv from a given time (a bus that dies under the
driver).

Driving it: call :meth:`AllegroFirmware.step` once per physics step *before* ``mj_step``
with the clock at the step's start (as a device of :class:`hardware.twin.twin.Twin` via
``pre_step``); :class:`HandTwin` does that for a hand-only MuJoCo model, in lockstep (:class:`~spider_deploy.clock.SimClock`, advanced by the twin) or in
real time (a background thread on a :class:`~spider_deploy.clock.WallClock`).
"""

from __future__ import annotations

import heapq
import logging
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import can
import mujoco
import numpy as np

from hardware.allegro import protocol as P
from hardware.allegro.config import (
    GEAR_COULOMB_FRICTION_NM,
    GEAR_FRICTION_SMOOTHING_RAD_S,
    GEAR_VISCOUS_FRICTION_NM_S,
)
from hardware.twin.hand_plant import HandPlant, MujocoHandPlant, build_hand_model
from spider_deploy.clock import Clock, SimClock
from spider_deploy.errors import ConfigError, DriverError
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT

__all__ = [
    "AllegroFirmware",
    "FaultInjection",
    "FaultyBus",
    "FirmwareConfig",
    "FirmwareStats",
    "HandTwin",
    "firmware_for",
    "hand_home",
]

log = logging.getLogger(__name__)
_SPEC = ALLEGRO_V4_RIGHT
_EPS = 1e-9


@dataclass(frozen=True)
class FirmwareConfig:
    """The emulated hand. Temperatures [°C], times [s], torques [N·m]."""

    device_id: int = 0
    hw_version: int = 0x0402
    fw_version: int = 0x0406
    side: Literal["right", "left"] = "right"
    serial: str = "SAH040R1"
    max_torque_nm: float = _SPEC.max_joint_torque
    coulomb_friction_nm: float = GEAR_COULOMB_FRICTION_NM
    viscous_friction_nm_s: float = GEAR_VISCOUS_FRICTION_NM_S
    friction_smoothing_rad_s: float = GEAR_FRICTION_SMOOTHING_RAD_S
    comm_timeout_s: float = 0.05
    ambient_c: float = 30.0
    initial_temperature_c: float | None = None
    heating_c_at_full: float = 80.0
    thermal_time_constant_s: float = 120.0
    throttle_c: float = 60.0
    throttle_factor: float = 0.5
    over_temperature_c: float = 75.0
    palm_coupling: float = 0.5
    palm_over_temperature_c: float = 70.0
    imu_scale: float = 16384.0  # int16 per unit quaternion component (Q14, the twin's choice)
    accept_set_period_dlc: tuple[int, ...] = (6, 8)
    encoder_offset_rad: tuple[float, ...] = ()  # (16,) CAN order: the encoders read q + offset

    def __post_init__(self) -> None:
        if not 0 <= self.device_id <= 3:
            raise ConfigError(f"FirmwareConfig.device_id {self.device_id} out of range 0..3")
        P.pwm_full_scale(self.hw_version)  # raises for an unknown generation
        if not set(self.accept_set_period_dlc) <= {6, 8} or not self.accept_set_period_dlc:
            raise ConfigError(f"FirmwareConfig.accept_set_period_dlc {self.accept_set_period_dlc}: subset of (6, 8)")
        if not 0.0 <= self.throttle_factor <= 1.0:
            raise ConfigError(f"FirmwareConfig.throttle_factor {self.throttle_factor} out of range 0..1")
        if len(self.encoder_offset_rad) not in (0, 16):
            raise ConfigError(f"FirmwareConfig.encoder_offset_rad: {len(self.encoder_offset_rad)} values, give 0 or 16")
        if self.thermal_time_constant_s <= 0 or self.comm_timeout_s <= 0:
            raise ConfigError("FirmwareConfig: thermal_time_constant_s and comm_timeout_s must be > 0")

    @property
    def full_scale(self) -> int:
        return P.pwm_full_scale(self.hw_version)


@dataclass(frozen=True)
class FaultInjection:
    """Faults the twin injects into its outgoing traffic (all times in the twin's clock)."""

    seed: int = 0
    start_at: float = 0.0
    drop_fraction: float = 0.0
    corrupt_fraction: float = 0.0
    delay_s: float = 0.0
    delay_jitter_s: float = 0.0
    silent_at: float | None = None
    unknown_id_period_s: float = 0.0
    unknown_ids: tuple[int, ...] = (0x7F0, 0x3FC, 0x013)
    error_frame_at: float | None = None

    def __post_init__(self) -> None:
        for name in ("drop_fraction", "corrupt_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"FaultInjection.{name} {v} out of range 0..1")
        for name in ("delay_s", "delay_jitter_s", "unknown_id_period_s"):
            if getattr(self, name) < 0:
                raise ConfigError(f"FaultInjection.{name} {getattr(self, name)} must be >= 0")
        for aid in self.unknown_ids:
            m = can.Message(arbitration_id=aid, is_extended_id=False, data=b"\x00")
            if not isinstance(P.decode(m), P.Unknown):
                raise ConfigError(f"FaultInjection.unknown_ids: 0x{aid:03X} is a known Allegro id")


@dataclass
class FirmwareStats:
    """Counters of the emulated firmware (outgoing faults are counted per kind)."""

    frames_rx: int = 0
    frames_tx: int = 0
    torque_frames: int = 0
    requests: int = 0
    unknown_rx: int = 0
    malformed_rx: int = 0
    ignored_set_period: int = 0
    position_broadcasts: int = 0
    dropped: int = 0
    dropped_position: int = 0
    corrupted: int = 0
    corrupted_position: int = 0
    delayed: int = 0
    silenced: int = 0
    unknown_injected: int = 0
    error_frames: int = 0
    comm_timeouts: int = 0
    by_kind: dict[str, int] = field(default_factory=dict)


def hand_home() -> np.ndarray:
    """The spec's open-hand pose (16,) [rad] in CAN order (from ``allegro_floating``'s home)."""
    robot = get_robot_spec("allegro_floating")
    return robot.home[robot.index(list(_SPEC.joint_names))]


class AllegroFirmware:
    """The emulated hand firmware on ``bus``, driving ``plant``.

    Args:
        bus: its own python-can bus (e.g. ``can.Bus(interface="virtual", channel=...)``).
        plant: the hand joints (:class:`HandPlant`).
        clock: the twin's clock (broadcast periods, timeouts and faults are in its time).
        config, faults: the hand and the faults to inject.

    Threading: all methods from the one thread that steps the twin.
    """

    def __init__(self, bus: can.BusABC, plant: HandPlant, clock: Clock,
                 config: FirmwareConfig = FirmwareConfig(), faults: FaultInjection = FaultInjection()) -> None:
        self.bus, self.plant, self.clock = bus, plant, clock
        self.config, self.faults = config, faults
        self.device_id = config.device_id
        self.baud = 0
        self.stats = FirmwareStats()
        self._rng = np.random.default_rng(faults.seed)
        self._scale = config.full_scale
        self._counts_per_rad = 1.0 / _SPEC.counts_to_rad
        n = len(plant.joint_names)
        if n != 16:
            raise ConfigError(f"firmware: plant has {n} joints, expected 16")
        t0 = config.ambient_c if config.initial_temperature_c is None else config.initial_temperature_c
        self.temperature = np.full(16, float(t0))  # [°C]
        self.pwm = np.zeros(16)  # last commanded PWM per joint
        self.servo_on = False
        self.periods_ms = {"position": 0, "imu": 0, "temperature": 0, "status": 0}
        self._due: dict[str, float] = {}
        self._t_torque = np.zeros(4)
        self._timed_out = np.zeros(4, dtype=bool)
        self._queue: list[tuple[float, int, can.Message, str]] = []
        self._seq = 0
        self._next_unknown = faults.start_at
        self._unknown_i = 0
        self._error_sent = False
        self.applied_torque = np.zeros(16)  # motor torque actually applied last step [N·m]

    # --- status --------------------------------------------------------------------------

    @property
    def throttled(self) -> np.ndarray:
        """(16,) bool: joints whose torque is reduced for temperature."""
        return self.temperature > self.config.throttle_c

    @property
    def palm_temperature(self) -> float:
        c = self.config
        return c.ambient_c + c.palm_coupling * float(np.mean(self.temperature - c.ambient_c))

    def status_byte(self) -> int:
        c = self.config
        b = 0
        if self.servo_on:
            b |= P.StatusBit.SERVO_ON
        if np.any(self.temperature > c.over_temperature_c):
            b |= P.StatusBit.JOINT_OVER_TEMPERATURE
        if np.any(self.throttled):
            b |= P.StatusBit.BIT2
        if self.servo_on and np.any(self._timed_out):
            b |= P.StatusBit.COMM_TIMEOUT
        if self.palm_temperature > c.palm_over_temperature_c:
            b |= P.StatusBit.PALM_OVER_TEMPERATURE
        return int(b)

    # --- outgoing with faults ------------------------------------------------------------

    def _faults_active(self, now: float) -> bool:
        return now + _EPS >= self.faults.start_at

    def _send(self, m: P.Message, now: float, kind: str) -> None:
        f = self.faults
        msg = P.encode(m)
        if f.silent_at is not None and now + _EPS >= f.silent_at:
            self.stats.silenced += 1
            return
        if self._faults_active(now):
            if f.drop_fraction and self._rng.random() < f.drop_fraction:
                self.stats.dropped += 1
                if kind == "position":
                    self.stats.dropped_position += 1
                return
            if f.corrupt_fraction and self._rng.random() < f.corrupt_fraction:
                msg = self._corrupt(msg, kind)
                self.stats.corrupted += 1
                if kind == "position":
                    self.stats.corrupted_position += 1
            delay = f.delay_s + (self._rng.uniform(0.0, f.delay_jitter_s) if f.delay_jitter_s else 0.0)
            if delay > 0:
                self.stats.delayed += 1
                heapq.heappush(self._queue, (now + delay, self._seq, msg, kind))
                self._seq += 1
                return
        self._tx(msg, kind)

    def _corrupt(self, msg: can.Message, kind: str) -> can.Message:
        data = bytearray(msg.data)
        if kind == "position" and self._rng.random() < 0.5:
            j = int(self._rng.integers(0, 4))
            data[2 * j + 1] ^= 0x40  # bit 14 of joint j's int16 count: a 16384-count jump
            return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=bytes(data))
        n = int(self._rng.integers(0, len(data))) if len(data) > 0 else 1
        return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=n, data=bytes(data[:n]))

    def _tx(self, msg: can.Message, kind: str) -> None:
        self.bus.send(msg)
        self.stats.frames_tx += 1
        self.stats.by_kind[kind] = self.stats.by_kind.get(kind, 0) + 1

    def _flush_delayed(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now + _EPS:
            _, _, msg, kind = heapq.heappop(self._queue)
            if self.faults.silent_at is not None and now + _EPS >= self.faults.silent_at:
                self.stats.silenced += 1
                continue
            self._tx(msg, kind)

    # --- incoming -----------------------------------------------------------------------

    def poll(self) -> int:
        """Handle every frame waiting on the bus; returns how many were read."""
        n = 0
        now = self.clock.now()
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return n
            n += 1
            self.stats.frames_rx += 1
            self._handle(P.decode(msg), msg, now)

    def _handle(self, m: P.Message, raw: can.Message, now: float) -> None:
        if isinstance(m, (P.Unknown, P.ErrorFrame)):
            self.stats.unknown_rx += 1
            return
        if m.device_id != self.device_id:
            return
        if isinstance(m, P.Malformed):
            if m.msg_id == P.MsgId.SET_PERIOD:
                self.stats.ignored_set_period += 1
            self.stats.malformed_rx += 1
            return
        if isinstance(m, P.SetTorque):
            self.stats.torque_frames += 1
            if self.servo_on:
                self.pwm[4 * m.finger: 4 * m.finger + 4] = m.pwm
                self._t_torque[m.finger] = now
                self._timed_out[m.finger] = False
        elif isinstance(m, P.Request):
            self.stats.requests += 1
            self._reply(m.msg_id, now)
        elif isinstance(m, P.SetPeriod):
            dlc = 6 if m.status_ms is None else 8
            if dlc not in self.config.accept_set_period_dlc:
                self.stats.ignored_set_period += 1
                return
            self.periods_ms = {"position": m.position_ms, "imu": m.imu_ms, "temperature": m.temperature_ms,
                               "status": m.status_ms or 0}
            self._due = {k: now + v * 1e-3 for k, v in self.periods_ms.items() if v > 0}
        elif isinstance(m, P.ServoOn):
            self.servo_on = True
            self.pwm[:] = 0.0
            self._t_torque[:] = now
            self._timed_out[:] = False
        elif isinstance(m, P.ServoOff):
            self.servo_on = False
            self.pwm[:] = 0.0
            self._timed_out[:] = False
        elif isinstance(m, P.Config):
            if m.flags & 0x01:
                self.device_id = m.new_device_id
            if m.flags & 0x02:
                self.baud = m.baud
        # frames a hand sends (info, position, ...) from another hand on the bus: ignored

    def _reply(self, msg_id: int, now: float) -> None:
        if P.MsgId.POSITION_0 <= msg_id <= P.MsgId.POSITION_3:
            self._send(self._position(msg_id - P.MsgId.POSITION_0), now, "position")
        elif P.MsgId.TEMPERATURE_0 <= msg_id <= P.MsgId.TEMPERATURE_3:
            self._send(self._temperature(msg_id - P.MsgId.TEMPERATURE_0), now, "temperature")
        elif msg_id == P.MsgId.INFO:
            c = self.config
            palm = int(np.clip(round(self.palm_temperature), 0, 255))
            self._send(P.Info(c.hw_version, c.fw_version, 0 if c.side == "right" else 1, palm,
                              self.status_byte(), self.device_id), now, "info")
        elif msg_id == P.MsgId.SERIAL:
            self._send(P.Serial(self.config.serial, self.device_id), now, "serial")
        elif msg_id == P.MsgId.IMU:
            self._send(self._imu(), now, "imu")
        elif msg_id == P.MsgId.STATUS:
            self._send(P.Status(self.status_byte(), device_id=self.device_id), now, "status")

    def _counts(self) -> list[int]:
        q = self.plant.q()
        if self.config.encoder_offset_rad:  # a planted zero error of the encoders (calibration tests)
            q = q + np.asarray(self.config.encoder_offset_rad)
        q = q * self._counts_per_rad
        return np.minimum(np.maximum(np.rint(q), P.INT16_MIN), P.INT16_MAX).astype(int).tolist()

    def _position(self, finger: int, counts: list[int] | None = None) -> P.Position:
        c = self._counts() if counts is None else counts
        k = 4 * finger
        return P.Position(finger, (c[k], c[k + 1], c[k + 2], c[k + 3]), self.device_id)

    def _temperature(self, finger: int) -> P.Temperature:
        t = np.clip(np.rint(self.temperature[4 * finger: 4 * finger + 4]), 0, 255).astype(int)
        return P.Temperature(finger, (int(t[0]), int(t[1]), int(t[2]), int(t[3])), self.device_id)

    def _imu(self) -> P.Imu:
        orient = getattr(self.plant, "orientation", None)
        quat = np.asarray(orient()) if callable(orient) else np.array([1.0, 0.0, 0.0, 0.0])
        raw = np.clip(np.rint(quat * self.config.imu_scale), P.INT16_MIN, P.INT16_MAX).astype(int)
        return P.Imu((int(raw[0]), int(raw[1]), int(raw[2]), int(raw[3])), self.device_id)

    # --- time ----------------------------------------------------------------------------

    def _emit_due(self, now: float) -> None:
        for kind, period_ms in self.periods_ms.items():
            if period_ms <= 0 or now + _EPS < self._due.get(kind, math.inf):
                continue
            period = period_ms * 1e-3
            due = self._due[kind] + period
            self._due[kind] = due if due > now + _EPS else now + period
            if kind == "position":
                self.stats.position_broadcasts += 1
                counts = self._counts()
                for finger in range(4):
                    self._send(self._position(finger, counts), now, "position")
            elif kind == "temperature":
                for finger in range(4):
                    self._send(self._temperature(finger), now, "temperature")
            elif kind == "imu":
                self._send(self._imu(), now, "imu")
            else:
                self._send(P.Status(self.status_byte(), device_id=self.device_id), now, "status")
        f = self.faults
        if f.unknown_id_period_s > 0 and self._faults_active(now) and now + _EPS >= self._next_unknown:
            aid = f.unknown_ids[self._unknown_i % len(f.unknown_ids)]
            self._unknown_i += 1
            self._next_unknown = now + f.unknown_id_period_s
            self.stats.unknown_injected += 1
            self._send(P.Unknown(aid, bytes([0xDE, 0xAD, self._unknown_i & 0xFF])), now, "unknown")
        if f.error_frame_at is not None and not self._error_sent and now + _EPS >= f.error_frame_at:
            self._error_sent = True
            self.stats.error_frames += 1
            self._tx(can.Message(is_error_frame=True), "error")

    def step(self, dt: float) -> None:
        """One firmware tick of ``dt`` [s] at the clock's current time.

        Reads pending frames, sends due broadcasts and delayed frames, updates the comm
        timeouts and the thermal model, and applies the joint torques to the plant (held
        by the plant for the coming physics step).
        """
        now = self.clock.now()
        self.poll()
        self._emit_due(now)
        self._flush_delayed(now)
        c = self.config
        if self.servo_on:
            late = now - self._t_torque > c.comm_timeout_s
            new = late & ~self._timed_out
            if new.any():
                self.stats.comm_timeouts += int(np.sum(new))
                log.debug("twin firmware: comm timeout on fingers %s at t=%.4f", np.flatnonzero(new), now)
            self._timed_out |= late
        if not self.servo_on:
            u = np.zeros(16)
        else:
            u = np.minimum(np.maximum(self.pwm * (1.0 / self._scale), -1.0), 1.0)
            if self._timed_out.any():
                u = u * ~np.repeat(self._timed_out, 4)
        if self.temperature.max() > c.throttle_c:
            u = u * np.where(self.temperature > c.over_temperature_c, 0.0,
                             np.where(self.throttled, c.throttle_factor, 1.0))
        tau_motor = u * c.max_torque_nm
        qd = self.plant.qd()
        tau_fric = -c.coulomb_friction_nm * np.tanh(qd / c.friction_smoothing_rad_s) - c.viscous_friction_nm_s * qd
        self.applied_torque = tau_motor
        self.plant.apply_torque(tau_motor + tau_fric)
        a = dt / c.thermal_time_constant_s
        self.temperature += a * (c.heating_c_at_full * u * u - (self.temperature - c.ambient_c))


    # --- hardware.twin.twin.Twin device protocol -------------------------------------------

    def pre_step(self, twin: Any) -> None:
        """:class:`hardware.twin.twin.Twin` device hook: :meth:`step` with the twin's ``dt``.

        Use a plant built with ``MujocoHandPlant(twin.model, twin.data, accumulate=True)``
        (the twin zeroes ``qfrc_applied`` before its devices run).
        """
        self.step(twin.dt)

    def post_step(self, twin: Any) -> None:
        """:class:`hardware.twin.twin.Twin` device hook (nothing to do after the step)."""


class FaultyBus(can.BusABC):
    """A bus that forwards to ``inner`` and raises on send/recv once ``clock.now() >= fail_at``.

    Shutting it down shuts ``inner`` down.
    """

    def __init__(self, inner: can.BusABC, clock: Clock, fail_at: float,
                 ops: Sequence[Literal["send", "recv"]] = ("send", "recv"), **kwargs: Any) -> None:
        self.inner, self.clock, self.fail_at, self.ops = inner, clock, fail_at, tuple(ops)
        super().__init__(channel=getattr(inner, "channel_info", "faulty"), **kwargs)
        self.channel_info = f"faulty({inner.channel_info})"

    def _failing(self, op: str) -> bool:
        return op in self.ops and self.clock.now() + _EPS >= self.fail_at

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._failing("send"):
            raise can.CanOperationError(f"injected bus error on send at t={self.clock.now():.4f} s")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._failing("recv"):
            raise can.CanOperationError(f"injected bus error on recv at t={self.clock.now():.4f} s")
        return self.inner.recv(timeout), True

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


class HandTwin:
    """A hand-only twin: MuJoCo physics + :class:`AllegroFirmware` on a virtual CAN channel.

    Args:
        channel: python-can virtual channel name (the driver opens its own bus on it).
        clock: :class:`SimClock` (lockstep: :meth:`step` advances it) or :class:`WallClock`
            (real time: :meth:`start_thread`). Default a new SimClock.
        model: MjModel with the 16 hand joints (default :func:`build_hand_model`).
        q0: initial hand pose (16,) [rad]; default :func:`hand_home`.
        bus: use this bus instead of opening a virtual one (owned: shut down on close).

    The physics step is ``model.opt.timestep``; each step: firmware ``step(dt)``, then
    ``mj_step``, then (lockstep) the clock advances by ``dt``.
    """

    def __init__(self, channel: str, *, clock: Clock | None = None, model: mujoco.MjModel | None = None,
                 firmware: FirmwareConfig = FirmwareConfig(), faults: FaultInjection = FaultInjection(),
                 q0: np.ndarray | None = None, bus: can.BusABC | None = None,
                 joint_names: Sequence[str] = _SPEC.joint_names) -> None:
        self.clock: Clock = clock if clock is not None else SimClock()
        self.model = model if model is not None else build_hand_model()
        self.data = mujoco.MjData(self.model)
        self.plant = MujocoHandPlant(self.model, self.data, joint_names)
        self.plant.set_q(hand_home() if q0 is None else np.asarray(q0, dtype=float))
        mujoco.mj_forward(self.model, self.data)
        self.dt = float(self.model.opt.timestep)
        self.bus = bus if bus is not None else can.Bus(interface="virtual", channel=channel,
                                                       receive_own_messages=False)
        self.firmware = AllegroFirmware(self.bus, self.plant, self.clock, firmware, faults)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self.steps = 0
        self.overruns = 0

    def step(self, n: int = 1) -> None:
        """``n`` physics steps (lockstep: advances the SimClock by ``n * dt``)."""
        for _ in range(n):
            with self._lock:
                self.firmware.step(self.dt)
                mujoco.mj_step(self.model, self.data)
                self.steps += 1
            if isinstance(self.clock, SimClock):
                self.clock.advance(self.dt)

    def run(self, seconds: float, after_step: Callable[[], Any] | None = None) -> None:
        """Lockstep: ``seconds`` of twin time, calling ``after_step()`` after every step."""
        if not isinstance(self.clock, SimClock):
            raise DriverError("HandTwin.run is for lockstep (SimClock); use start_thread() in real time")
        for _ in range(int(round(seconds / self.dt))):
            self.step()
            if after_step is not None:
                after_step()

    def q(self) -> np.ndarray:
        with self._lock:
            return self.plant.q()

    def start_thread(self) -> None:
        """Real time: step the twin at wall-clock pace in a background thread."""
        if not self.clock.realtime:
            raise DriverError("HandTwin.start_thread needs a real-time clock (WallClock)")
        if self._thread is not None:
            raise DriverError("HandTwin thread already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="allegro-twin", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            t_next = self.clock.now()
            while not self._stop.is_set():
                self.step()
                t_next += self.dt
                now = self.clock.now()
                if now - t_next > 10 * self.dt:  # fell behind: resynchronize, count it
                    self.overruns += 1
                    t_next = now
                self.clock.sleep_until(t_next)
        except BaseException as err:  # re-raised on close()
            self._error = err

    def close(self) -> None:
        """Stop the thread (re-raising its error) and shut the bus down. Idempotent."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None
        self.bus.shutdown()
        if self._error is not None:
            err, self._error = self._error, None
            raise DriverError(f"twin thread failed: {err}") from err

    def __enter__(self) -> HandTwin:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()



def firmware_for(dynamics: Any, config: FirmwareConfig | None = None,
                 faults: FaultInjection | None = None) -> tuple[FirmwareConfig, FaultInjection]:
    """The emulated hand's settings for a twin's dynamics (:class:`~spider_deploy.formats.twin_dynamics.TwinDynamics`):
    ``hand_torque_scale`` scales the torque at full PWM (the spec's 0.7 N·m), the gear
    friction replaces the prior, ``hand_latency_s`` delays every frame the hand sends. Fields
    left None keep ``config``'s / ``faults``' values."""
    import dataclasses

    cfg = config or FirmwareConfig()
    flt = faults or FaultInjection()
    if dynamics is None:
        return cfg, flt
    ch: dict[str, Any] = {}  # FirmwareConfig fields (floats here)
    if getattr(dynamics, "hand_torque_scale", None) is not None:
        ch["max_torque_nm"] = _SPEC.max_joint_torque * dynamics.hand_torque_scale
    if getattr(dynamics, "hand_gear_coulomb_nm", None) is not None:
        ch["coulomb_friction_nm"] = dynamics.hand_gear_coulomb_nm
    if getattr(dynamics, "hand_gear_viscous_nm_s", None) is not None:
        ch["viscous_friction_nm_s"] = dynamics.hand_gear_viscous_nm_s
    if ch:
        cfg = dataclasses.replace(cfg, **ch)
    if getattr(dynamics, "hand_latency_s", None):
        flt = dataclasses.replace(flt, delay_s=float(dynamics.hand_latency_s))
    return cfg, flt
