"""Allegro Hand v4 driver on python-can: start-up, host position loop, monitoring, watchdog.

The core is :meth:`AllegroDriver.spin_once`, non-blocking with ``timeout=0``: it reads
every pending frame, runs the position loop when the four finger frames of a cycle have
arrived (then sends the four torque frames at once), advances the start-up sequence and
runs the watchdog against ``clock.now()``. It returns a :class:`SpinStatus`, never
raises for a fault: the fault is kept in :attr:`AllegroDriver.fault` and raised by the
next :meth:`set_target` / :meth:`hold` / :meth:`release` / :meth:`raise_if_fault`, or by
:meth:`close` if nobody has seen it yet.

* Lockstep (``SimClock``): one thread steps the twin every 1 ms and calls ``spin_once()``.
  ``open()`` needs ``advance`` (a callable that steps the twin) to wait for replies, or
  the caller calls ``begin()`` and then ``spin_once()`` from its own loop until
  :attr:`running`.
* Real time (``WallClock``): ``open()`` then :meth:`start_thread` runs the same core in a
  background thread (``spin_once(timeout=thread_poll_s)``); a fault in that thread
  re-raises on the next call or on ``close()``.

Start-up (``begin()``/``open()``): open the bus, listen ``listen_s`` (stale frames are
drained; command frames for this device id from someone else mean another host drives the
hand: :class:`BusOccupiedError`), request info + serial (hardware version -> PWM full
scale 1200 for v4, 800 for v3; the side must match ``expected_side``; a hand already
reporting over-temperature is refused), set the report periods, servo on, wait for the
first confirmed position cycle. Before the first :meth:`set_target` the driver holds the
measured pose (``on_start="hold"``) or sends zero torque (``"release"``).

Loop, per complete cycle (all 4 finger frames): positions low-pass filtered, velocity
from filtered finite differences over the cycle's period (``dt = n * period``, ``n`` the
number of periods since the previous cycle), then
``pwm = clip(clip((kp (q* - q) + kd (qd* - qd)) / 1200 * full_scale + tau_g / 0.7 * full_scale, ±cap)
+ tau_f / 0.7 * full_scale, ±limit)`` with ``tau_g`` the optional gravity torques [N·m],
``cap`` the spec's per-joint PWM caps scaled to the full scale (and ``pwm_global_cap``),
``limit`` the full scale or ``pwm_global_cap`` (the supply's bound on the sum) and
``tau_f = c tanh(qd / v_s) + b qd`` [N·m] the gear-friction compensation (config
``friction_*``; the hand's gears take it before the servo's torque reaches the joint, so
the joint sees the capped PD torque of the plan's servo). Targets are clamped to the joint
limits (reported).

Plausibility (corrupt frames, rejected and counted): a known id with a wrong DLC / frame
type; a position further than ``position_limit_margin_rad`` outside the joint limits; a
jump since the finger's last accepted frame beyond
``jump_velocity_factor * 7 rad/s * max(dt, period) + jump_margin_rad``. A finger's first
frame is only accepted once a second frame confirms it.

Watchdog and monitoring: a finger without an accepted frame for more than
``watchdog_periods`` periods, status bits joint/palm over-temperature, comm timeout,
servo off (after ``servo_on_grace_s``) or internal comm fault (bit 2 under that
reading), a joint temperature above ``temperature_fault_c``, another host's command
frame, or a CAN error from the bus: the driver enters the fault state (zero torque, report
period 0, servo off). Temperature throttling (bit 2, default reading) is surfaced in
:meth:`state` and :meth:`stats` and logged, not a fault.

Usage, lockstep (one thread, the twin's SimClock)::

    twin = HandTwin("hand", clock=SimClock())            # or a firmware device in Twin
    drv = AllegroDriver(AllegroDriverConfig(channel="hand"), twin.clock, advance=twin.step)
    with twin, drv:                                      # open(): start-up, then running
        for k in range(n):
            drv.set_target(q_ref[k], qd_ref[k])          # (16,) rad, rad/s, CAN order
            twin.step()                                  # 1 ms of physics + firmware
            if drv.spin_once() == SpinStatus.FAULT:      # non-blocking
                drv.raise_if_fault()

Real time::

    with AllegroDriver(AllegroDriverConfig(interface="socketcan", channel="can0"), WallClock()) as drv:
        drv.start_thread()
        drv.set_target(q)                                # raises the thread's fault, if any

Every frame sent and received goes to ``can.Logger(config.log_path)`` (.blf/.log/.asc),
time-stamped with the driver's clock (offset to the epoch at ``begin()``).

Shutdown (``close()``, ``__exit__`` on any exception including KeyboardInterrupt): zero
torque, report period 0, servo off, then the log and the bus are closed.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from hardware.allegro import protocol as P
from hardware.allegro.bus import COMMANDS, log_channel, open_bus, read_hand_info
from hardware.allegro.config import AllegroDriverConfig
from hardware.allegro.gravity import GravityModel
from hardware.allegro.records import (
    AllegroBusError,
    AllegroFault,
    AllegroTimeout,
    BusOccupiedError,
    DriverPhase,
    DriverStats,
    FaultReason,
    HandInfo,
    HandState,
    SpinStatus,
)
from spider_deploy.clock import Clock
from spider_deploy.errors import ConfigError, DriverError, SafetyError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT, FINGERS, as_allegro
from spider_deploy.robots.spec import HandSpec

__all__ = [
    "AllegroBusError",
    "AllegroDriver",
    "AllegroFault",
    "AllegroTimeout",
    "BusOccupiedError",
    "DriverPhase",
    "DriverStats",
    "FaultReason",
    "HandInfo",
    "HandState",
    "SpinStatus",
    "log_channel",
    "open_bus",
    "read_hand_info",
]

log = logging.getLogger(__name__)

V4_SCALE = float(ALLEGRO_V4_RIGHT.pwm_full_scale["v4"])  # gains and PWM caps are given at the v4 scale
_PACK_4H = struct.Struct("<4h").pack_into
_EPS = 1e-9


def _alpha(cutoff_hz: float, dt: float) -> float:
    return 1.0 if cutoff_hz <= 0 else 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class AllegroDriver:
    """The Allegro v4 host driver. A context manager (``with AllegroDriver(cfg, clock) as hand:``).

    Args:
        config: :class:`AllegroDriverConfig`.
        clock: time source (SimClock in lockstep, WallClock in real time).
        bus: an already opened bus to use instead of opening ``config``'s (owned: shut
            down on close), e.g. a :class:`hardware.twin.allegro_firmware.FaultyBus`.
        advance: lockstep only: called while :meth:`open` waits; must advance the clock
            (e.g. ``HandTwin.step``).
        gravity: gravity torque model, required when ``config.gravity_compensation``.
        spec: hand spec (names, limits, caps, scale, gains).

    Threading: without :meth:`start_thread`, call everything from one thread. With it,
    ``set_target``, ``hold``, ``release``, ``set_orientation``, ``state``, ``stats`` and
    ``close`` are safe from other threads; ``spin_once`` belongs to the driver's thread.
    """

    def __init__(self, config: AllegroDriverConfig, clock: Clock, *, bus: can.BusABC | None = None,
                 advance: Callable[[], Any] | None = None, gravity: GravityModel | None = None,
                 spec: HandSpec = ALLEGRO_V4_RIGHT) -> None:
        if config.gravity_compensation and gravity is None:
            raise ConfigError("AllegroDriverConfig.gravity_compensation is on but no gravity model was given")
        self.config, self.clock = config, clock
        self.spec = as_allegro(spec, "AllegroDriver.spec")
        self._bus: can.BusABC | None = bus
        self._advance = advance
        self._gravity = gravity if config.gravity_compensation else None
        a = spec.as_arrays()
        self.joint_names = spec.joint_names
        self._lo, self._hi, self._vmax = a["lower"], a["upper"], a["vel"]
        self._caps_v4 = a["pwm_caps"]
        self._kp, self._kd = config.gains(spec)
        m = config.position_limit_margin_rad
        lo_m, hi_m = self._lo - m, self._hi + m
        self._lo_f = [lo_m[4 * f: 4 * f + 4].tolist() for f in range(4)]
        self._hi_f = [hi_m[4 * f: 4 * f + 4].tolist() for f in range(4)]
        jv = self._vmax * config.jump_velocity_factor
        self._jump_v = [jv[4 * f: 4 * f + 4].tolist() for f in range(4)]
        self._c2r = self.spec.counts_to_rad
        off = np.asarray(config.joint_offset_rad, dtype=float) if config.joint_offset_rad else np.zeros(16)
        self._off_f = [off[4 * f: 4 * f + 4].tolist() for f in range(4)]  # encoder zero offsets [rad]
        self._period = config.period_s
        self._tau_max = self.spec.max_joint_torque
        self._fric_c = config.friction_coulomb_nm / self._tau_max  # normalized torque
        self._fric_b = config.friction_viscous_nm_s / self._tau_max
        self._fric_vs = config.friction_smoothing_rad_s
        self._lock = threading.RLock()
        self._close_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._logger: can.io.generic.MessageWriter | None = None
        self._log_channel: Any = None
        self.phase = DriverPhase.NEW
        self._fault: DriverError | None = None
        self._fault_raised = False
        self._commanded = False
        self.info: HandInfo | None = None
        self.pwm_full_scale = 0
        self._caps = self._caps_v4.copy()
        self._pwm_limit = V4_SCALE  # |PWM| bound of the sum: full scale or the global (supply) cap
        self._torque_msgs = [P.encode(P.SetTorque(f, (0, 0, 0, 0), config.device_id)) for f in range(4)]
        for msg in self._torque_msgs:
            msg.data = bytearray(msg.data)
        # frame bookkeeping
        self._rx = self._tx = self._bits = self._bits_worst = 0
        self._malformed = self._implausible = self._unknown = self._foreign = self._errors = 0
        self._unknown_set: dict[int, float] = {}
        self._dropped = self._incomplete = self._cycles = 0
        self._clamped = self._throttle_events = self._status_rx = self._temp_rx = 0
        self._occupied: list[str] = []
        # position pipeline
        self._t_seen: list[float | None] = [None] * 4
        self._q_ref: list[list[float] | None] = [None] * 4
        self._t_ref = [-math.inf] * 4
        self._confirmed = [False] * 4
        self._mask = 0
        self._t_cycle0 = 0.0
        self._q_meas = np.zeros(16)
        self._q_f = np.zeros(16)
        self._v_f = np.zeros(16)
        self._t_last_cycle: float | None = None
        self._intervals = np.full(config.jitter_window, np.nan)
        self._n_intervals = 0
        self._a_p = _alpha(config.position_cutoff_hz, self._period)
        self._a_v = _alpha(config.velocity_cutoff_hz, self._period)
        # command
        self._target = np.zeros(16)
        self._qd_target = np.zeros(16)
        self._mode = "release"
        self._pwm = np.zeros(16)
        self._tau_g = np.zeros(16)
        # monitoring
        self._status: P.Status | None = None
        self._status_t = math.nan
        self._temps = np.full(16, np.nan)
        self._throttling = False
        self._info_msg: P.Info | None = None
        self._serial_msg: P.Serial | None = None
        self._t_phase = 0.0
        self._tries = 0
        self._t_servo = 0.0
        self._t_run0 = 0.0
        self._bits_run0 = 0
        self._next_status = 0.0
        self._epoch = 0.0

    # --- properties ------------------------------------------------------------------------

    @property
    def fault(self) -> DriverError | None:
        """The fault that stopped the driver, or None."""
        return self._fault

    @property
    def running(self) -> bool:
        return self.phase == DriverPhase.RUNNING

    # --- start-up --------------------------------------------------------------------------

    def begin(self) -> None:
        """Open the bus and start the start-up sequence (non-blocking; see :meth:`spin_once`)."""
        if self.phase != DriverPhase.NEW:
            raise DriverError(f"AllegroDriver.begin: driver is {self.phase.value}, expected new")
        if self._bus is None:
            self._bus = open_bus(self.config)
        if self.config.log_path:
            self._logger = can.Logger(self.config.log_path)
            self._log_channel = log_channel(self.config.channel)
        now = self.clock.now()
        self._epoch = time.time() - now
        self.phase = DriverPhase.LISTENING
        self._t_phase = now
        log.info("allegro driver: listening on %s for %.3f s", self.config.can_arg, self.config.listen_s)

    def open(self, timeout: float | None = None) -> AllegroDriver:
        """Blocking start-up: :meth:`begin`, then spin until running.

        In lockstep (``clock.realtime`` false) the constructor's ``advance`` is called
        between spins to move the twin's time.

        Raises:
            BusOccupiedError, AllegroTimeout, AllegroFault, AllegroBusError, ConfigError.
            The bus is closed before the error propagates.
        """
        if not self.clock.realtime and self._advance is None:
            raise ConfigError("AllegroDriver.open in lockstep needs advance= (a callable stepping the twin); "
                              "or call begin() and spin_once() from your own loop until .running")
        self.begin()
        limit = self.config.startup_timeout_s if timeout is None else timeout
        deadline = self.clock.now() + limit
        try:
            while True:
                self._spin(0.001 if self.clock.realtime else 0.0)
                if self._fault is not None:
                    self._fault_raised = True
                    raise self._fault
                if self.phase == DriverPhase.RUNNING:
                    return self
                now = self.clock.now()
                if now > deadline:
                    raise AllegroTimeout(FaultReason.STARTUP_TIMEOUT,
                                         f"Allegro start-up on {self.config.can_arg} did not finish within "
                                         f"{limit:.3f} s (stuck in {self.phase.value})", now)
                if not self.clock.realtime:
                    self._advance()  # type: ignore[misc]
        except BaseException:
            self.close(raise_fault=False)
            raise

    def __enter__(self) -> AllegroDriver:
        if self.phase == DriverPhase.NEW:
            self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        if exc is not None and self._fault is not None and exc is not self._fault:
            exc.add_note(f"allegro driver fault: {self._fault}")
        self.close(raise_fault=exc is None)

    # --- the core ---------------------------------------------------------------------------

    def spin_once(self, timeout: float = 0.0) -> SpinStatus:
        """Process every pending frame, run the loop / start-up / watchdog. Non-blocking for 0.

        Args:
            timeout: how long to wait for the first frame [s, wall time of the bus].

        Returns:
            :class:`SpinStatus` (``FAULT``: see :attr:`fault`; nothing is raised here).
        """
        if self._thread is not None and threading.current_thread() is not self._thread:
            raise DriverError("AllegroDriver.spin_once: the driver's thread is running; do not spin from outside")
        return self._spin(timeout)

    def _spin(self, timeout: float) -> SpinStatus:
        if self.phase in (DriverPhase.NEW, DriverPhase.CLOSED):
            return SpinStatus.CLOSED
        if self.phase == DriverPhase.FAULT:
            return SpinStatus.FAULT
        bus = self._bus
        assert bus is not None  # phase > NEW
        try:
            msg = bus.recv(timeout)
            with self._lock:
                if self.phase == DriverPhase.FAULT:
                    return SpinStatus.FAULT
                ran = False
                while msg is not None:
                    ran |= self._on_frame(msg)
                    if self._fault is not None:
                        return SpinStatus.FAULT
                    msg = bus.recv(0.0)
                self._tick(self.clock.now())
        except can.CanError as err:
            hint = ""
            if "No buffer space" in str(err) or "ENOBUFS" in str(err) or getattr(err, "error_code", None) == 105:
                hint = (f" (socketcan transmit queue full: raise it, e.g. "
                        f"'ip link set {self.config.channel} txqueuelen 1000')")
            with self._lock:
                exc = AllegroBusError(FaultReason.BUS_ERROR,
                                      f"CAN bus {self.config.can_arg} failed at t={self.clock.now():.4f} s: {err}{hint}",
                                      self.clock.now())
                exc.__cause__ = err
                self._fail(exc)
            return SpinStatus.FAULT
        if self._fault is not None:
            return SpinStatus.FAULT
        if self.phase != DriverPhase.RUNNING:
            return SpinStatus.STARTING
        return SpinStatus.CYCLE if ran else SpinStatus.IDLE

    def _on_frame(self, msg: can.Message) -> bool:
        now = self.clock.now()
        self._rx += 1
        self._count_bits(msg)
        if self._logger is not None:
            msg.timestamp = self._epoch + now
            msg.channel = self._log_channel
            self._logger.on_message_received(msg)
        m = P.decode(msg, self.config.status_bit2)
        cls = type(m)
        if cls is P.Position:
            return self._on_position(m, now)  # type: ignore[arg-type]
        if cls is P.ErrorFrame:
            self._errors += 1
            log.warning("allegro driver: CAN error frame on %s at t=%.4f s", self.config.can_arg, now)
            return False
        if cls is P.Unknown:
            self._unknown += 1
            aid = m.arbitration_id  # type: ignore[union-attr]
            if aid not in self._unknown_set:
                self._unknown_set[aid] = now
                log.warning("allegro driver: unknown CAN id 0x%03X (data %s) on %s at t=%.4f s; "
                            "further frames with this id are only counted",
                            aid, m.data.hex(" "), self.config.can_arg, now)  # type: ignore[union-attr]
            return False
        if m.device_id != self.config.device_id:
            self._foreign += 1
            return False
        if cls is P.Malformed:
            self._malformed += 1
            log.debug("allegro driver: malformed frame 0x%03X: %s", msg.arbitration_id, m.reason)  # type: ignore[union-attr]
            if P.MsgId.POSITION_0 <= m.msg_id <= P.MsgId.POSITION_3:  # type: ignore[union-attr]
                self._seen(m.msg_id - P.MsgId.POSITION_0, now)  # type: ignore[union-attr]
            return False
        if cls is P.Status:
            self._on_status(m, now)  # type: ignore[arg-type]
        elif cls is P.Temperature:
            self._on_temperature(m, now)  # type: ignore[arg-type]
        elif cls is P.Info:
            self._info_msg = m  # type: ignore[assignment]
        elif cls is P.Serial:
            self._serial_msg = m  # type: ignore[assignment]
        elif cls in COMMANDS:
            self._on_foreign_command(m, msg, now)
        return False

    def _count_bits(self, msg: can.Message) -> None:
        n = 0 if msg.is_remote_frame else len(msg.data)
        region = (54 if msg.is_extended_id else 34) + 8 * n
        self._bits += region + 13
        self._bits_worst += region + 13 + (region - 1) // 4

    def _seen(self, f: int, now: float) -> None:
        ts = self._t_seen[f]
        if ts is not None:
            gap = int(round((now - ts) / self._period)) - 1
            if gap > 0:
                self._dropped += gap
        self._t_seen[f] = now

    def _on_position(self, m: P.Position, now: float) -> bool:
        # Plain Python on the finger's 4 values: numpy's per-call overhead dominates at n = 4.
        f = m.finger
        if m.device_id != self.config.device_id:
            self._foreign += 1
            return False
        self._seen(f, now)
        c2r = self._c2r
        c = m.counts
        o = self._off_f[f]
        q4 = [c[0] * c2r - o[0], c[1] * c2r - o[1], c[2] * c2r - o[2], c[3] * c2r - o[3]]
        lo, hi = self._lo_f[f], self._hi_f[f]
        for j in range(4):
            if q4[j] < lo[j] or q4[j] > hi[j]:
                self._implausible += 1
                log.debug("allegro driver: rejected %s position %.3f rad beyond limits [%.3f, %.3f] + margin",
                          self.joint_names[4 * f + j], q4[j], self._lo[4 * f + j], self._hi[4 * f + j])
                return False
        ref = self._q_ref[f]
        if ref is None:  # first frame of this finger: provisional until confirmed
            self._q_ref[f], self._t_ref[f] = q4, now
            return False
        dt = now - self._t_ref[f]
        if dt < self._period:
            dt = self._period
        vj = self._jump_v[f]
        for j in range(4):
            thr = vj[j] * dt + self.config.jump_margin_rad
            if abs(q4[j] - ref[j]) > thr:
                self._implausible += 1
                log.debug("allegro driver: rejected %s jump %.3f rad in %.4f s (limit %.3f rad)",
                          self.joint_names[4 * f + j], q4[j] - ref[j], dt, thr)
                if not self._confirmed[f]:
                    self._q_ref[f], self._t_ref[f] = q4, now
                return False
        self._confirmed[f] = True
        self._q_ref[f], self._t_ref[f] = q4, now
        sl = slice(4 * f, 4 * f + 4)
        self._q_meas[sl] = q4
        bit = 1 << f
        if self._mask & bit or (self._mask and now - self._t_cycle0 > 0.5 * self._period):
            self._incomplete += 1
            self._mask = 0
        if self._mask == 0:
            self._t_cycle0 = now
        self._mask |= bit
        if self._mask == 0xF:
            self._mask = 0
            return self._cycle(now)
        return False

    def _cycle(self, now: float) -> bool:
        period = self._period
        if self._t_last_cycle is None:
            dt = period
        else:
            interval = now - self._t_last_cycle
            self._intervals[self._n_intervals % len(self._intervals)] = interval
            self._n_intervals += 1
            dt = max(1, int(round(interval / period))) * period
        self._t_last_cycle = now
        if self._cycles == 0:
            self._q_f[:] = self._q_meas
            self._v_f[:] = 0.0
        else:
            a_p = self._a_p if dt == period else _alpha(self.config.position_cutoff_hz, dt)
            a_v = self._a_v if dt == period else _alpha(self.config.velocity_cutoff_hz, dt)
            q_new = self._q_f + a_p * (self._q_meas - self._q_f)
            self._v_f += a_v * ((q_new - self._q_f) / dt - self._v_f)
            self._q_f = q_new
        self._cycles += 1
        if self.phase == DriverPhase.WAIT_POSITIONS:
            self.phase = DriverPhase.RUNNING
            self._t_run0, self._bits_run0 = now, self._bits
            self._target[:] = self._q_f
            self._qd_target[:] = 0.0
            self._mode = "control" if self.config.on_start == "hold" else "release"
            log.info("allegro driver: running on %s (%s at t=%.4f s)", self.config.can_arg,
                     "holding the measured pose" if self._mode == "control" else "zero torque", now)
        if self.phase != DriverPhase.RUNNING:
            return False
        if self._mode == "release":
            self._pwm[:] = 0.0
            self._tau_g[:] = 0.0
        else:
            u = (self._kp * (self._target - self._q_f) + self._kd * (self._qd_target - self._v_f)) / V4_SCALE
            if self._gravity is not None:
                self._tau_g = np.asarray(self._gravity.torques(self._q_f), dtype=float)
                u = u + self._tau_g / self._tau_max
            pwm = np.minimum(np.maximum(u * self.pwm_full_scale, -self._caps), self._caps)
            if self._fric_c or self._fric_b:
                v = self._v_f
                uf = self._fric_c * np.tanh(v * (1.0 / self._fric_vs)) + self._fric_b * v
                lim = self._pwm_limit
                pwm = np.minimum(np.maximum(pwm + uf * float(self.pwm_full_scale), -lim), lim)
            self._pwm = np.rint(pwm)
        self._send_torque(self._pwm)
        return True

    def _send_torque(self, pwm: np.ndarray) -> None:
        # Hot path: the 4 torque frames are built once (P.encode) and refilled in place;
        # every python-can interface and the file loggers used here copy or serialize a
        # frame inside send() / on_message_received().
        v = pwm.astype(int).tolist()
        for f in range(4):
            msg = self._torque_msgs[f]
            _PACK_4H(msg.data, 0, v[4 * f], v[4 * f + 1], v[4 * f + 2], v[4 * f + 3])
            self._send_msg(msg)

    def _send(self, m: P.Message) -> None:
        self._send_msg(P.encode(m))

    def _send_msg(self, msg: can.Message) -> None:
        self._bus.send(msg)  # type: ignore[union-attr]
        self._tx += 1
        self._count_bits(msg)
        if self._logger is not None:
            msg.timestamp = self._epoch + self.clock.now()
            msg.is_rx = False
            msg.channel = self._log_channel
            self._logger.on_message_received(msg)

    def _on_status(self, m: P.Status, now: float) -> None:
        self._status, self._status_t = m, now
        self._status_rx += 1
        if self.phase not in (DriverPhase.WAIT_POSITIONS, DriverPhase.RUNNING):
            return
        if m.throttling and not self._throttling:
            self._throttle_events += 1
            hot = int(np.nanargmax(self._temps)) if np.any(np.isfinite(self._temps)) else None
            log.warning("allegro driver: hand reports temperature throttling (status 0x%02X) at t=%.3f s%s",
                        m.raw, now, "" if hot is None else
                        f"; hottest joint {self.joint_names[hot]} {self._temps[hot]:.0f} °C")
        self._throttling = m.throttling
        where = f"(status 0x{m.raw:02X} at t={now:.4f} s)"
        if m.joint_over_temperature:
            self._fail(AllegroFault(FaultReason.JOINT_OVER_TEMPERATURE, f"hand reports joint over-temperature {where}", now))
        elif m.palm_over_temperature:
            self._fail(AllegroFault(FaultReason.PALM_OVER_TEMPERATURE, f"hand reports palm over-temperature {where}", now))
        elif m.comm_timeout:
            self._fail(AllegroFault(FaultReason.COMM_TIMEOUT,
                                    f"hand reports a joint communication timeout (torque frames stopped) {where}", now))
        elif m.internal_comm_fault:
            self._fail(AllegroFault(FaultReason.INTERNAL_COMM_FAULT, f"hand reports an internal comm fault {where}", now))
        elif not m.servo_on and now > self._t_servo + self.config.servo_on_grace_s:
            self._fail(AllegroFault(FaultReason.SERVO_OFF,
                                    f"hand reports servo off while the driver runs {where}: emergency stop or power loss?",
                                    now))

    def _on_temperature(self, m: P.Temperature, now: float) -> None:
        self._temp_rx += 1
        sl = slice(4 * m.finger, 4 * m.finger + 4)
        self._temps[sl] = m.celsius
        if self.phase not in (DriverPhase.WAIT_POSITIONS, DriverPhase.RUNNING):
            return
        lim = self.config.temperature_fault_c
        t4 = np.asarray(m.celsius, dtype=float)
        if np.any(t4 > lim):
            j = 4 * m.finger + int(np.argmax(t4))
            self._fail(AllegroFault(FaultReason.TEMPERATURE_LIMIT,
                                    f"joint {self.joint_names[j]} temperature {self._temps[j]:.0f} °C exceeds limit "
                                    f"{lim:.0f} °C at t={now:.4f} s", now))

    def _on_foreign_command(self, m: P.Message, msg: can.Message, now: float) -> None:
        desc = f"{type(m).__name__} (CAN id 0x{msg.arbitration_id:03X}) at t={now:.4f} s"
        if self.phase in (DriverPhase.LISTENING, DriverPhase.IDENTIFYING):
            self._occupied.append(desc)
        else:
            self._fail(BusOccupiedError(FaultReason.ANOTHER_DRIVER,
                                        f"another host sent {desc} to device {self.config.device_id} on "
                                        f"{self.config.can_arg} while this driver runs", now))

    def _tick(self, now: float) -> None:
        c = self.config
        ph = self.phase
        if ph == DriverPhase.RUNNING:
            limit = c.watchdog_periods * self._period + _EPS
            t_old = min(self._t_ref)
            if now - t_old > limit:
                f = self._t_ref.index(t_old)
                ages = [now - t for t in self._t_ref]
                self._fail(AllegroTimeout(
                    FaultReason.POSITION_TIMEOUT,
                    f"{FINGERS[f]} finger position frames stopped: last accepted {ages[f] * 1e3:.1f} ms ago "
                    f"> {c.watchdog_periods} periods x {c.position_period_ms} ms at t={now:.4f} s", now))
                return
            if c.set_period_dlc == 6 and c.status_period_ms > 0 and now + _EPS >= self._next_status:
                self._next_status = now + c.status_period_ms * 1e-3
                self._send(P.Request(P.MsgId.STATUS, c.device_id))
            return
        if ph in (DriverPhase.LISTENING, DriverPhase.IDENTIFYING) and self._occupied:
            self._fail(BusOccupiedError(
                FaultReason.ANOTHER_DRIVER,
                f"another host is driving Allegro device {c.device_id} on {c.can_arg}: saw "
                f"{len(self._occupied)} command frame(s), first {self._occupied[0]}; stop it before starting",
                now))
            return
        if ph == DriverPhase.LISTENING:
            if now - self._t_phase + _EPS >= c.listen_s:
                self.phase, self._t_phase, self._tries = DriverPhase.IDENTIFYING, now, 1
                self._request_identity()
        elif ph == DriverPhase.IDENTIFYING:
            if self._info_msg is not None and self._serial_msg is not None:
                self._identified(now)
            elif now - self._t_phase > c.reply_timeout_s:
                if self._tries >= c.request_retries:
                    missing = [n for n, v in (("info", self._info_msg), ("serial", self._serial_msg)) if v is None]
                    self._fail(AllegroTimeout(
                        FaultReason.STARTUP_TIMEOUT,
                        f"no {' and '.join(missing)} reply from Allegro device {c.device_id} on {c.can_arg} "
                        f"after {c.request_retries} request(s) of {c.reply_timeout_s * 1e3:.0f} ms each", now))
                    return
                self._tries += 1
                self._t_phase = now
                self._request_identity()
        elif ph == DriverPhase.WAIT_POSITIONS:
            if now - self._t_servo > c.position_wait_s:
                hint = ("; this hand may expect the 8-byte set-period (set_period_dlc=8)" if c.set_period_dlc == 6
                        else "; this hand may expect the manual's 6-byte set-period (set_period_dlc=6)")
                self._fail(AllegroTimeout(
                    FaultReason.STARTUP_TIMEOUT,
                    f"no confirmed position cycle from Allegro device {c.device_id} on {c.can_arg} within "
                    f"{c.position_wait_s * 1e3:.0f} ms after set-period ({c.set_period_dlc} bytes, "
                    f"{c.position_period_ms} ms) and servo on{hint}", now))

    def _request_identity(self) -> None:
        dev = self.config.device_id
        if self._info_msg is None:
            self._send(P.Request(P.MsgId.INFO, dev))
        if self._serial_msg is None:
            self._send(P.Request(P.MsgId.SERIAL, dev))

    def _identified(self, now: float) -> None:
        c = self.config
        info, serial = self._info_msg, self._serial_msg
        assert info is not None and serial is not None
        try:
            scale = P.pwm_full_scale(info.hw_version, self.spec.pwm_full_scale)
        except Exception as err:
            exc = AllegroFault(FaultReason.INCOMPATIBLE_HAND, f"Allegro device {c.device_id}: {err}", now)
            exc.__cause__ = err
            self._fail(exc)
            return
        status = P.Status(info.status, c.status_bit2, info.device_id)
        self.info = HandInfo(c.can_arg, c.device_id, info.hw_version, info.fw_version, P.hw_major(info.hw_version),
                             scale, info.side_name, serial.text, info.palm_temperature_c, status)
        if c.expected_side != "any" and info.side_name != c.expected_side:
            self._fail(AllegroFault(FaultReason.INCOMPATIBLE_HAND,
                                    f"Allegro device {c.device_id} is a {info.side_name} hand (side byte {info.side}); "
                                    f"expected_side is {c.expected_side} (the spec {self.spec.name} is a "
                                    f"{self.spec.side} hand)", now))
            return
        if status.joint_over_temperature or status.palm_over_temperature:
            self._fail(AllegroFault(FaultReason.JOINT_OVER_TEMPERATURE,
                                    f"Allegro device {c.device_id} already reports over-temperature "
                                    f"(status 0x{info.status:02X} [{', '.join(status.names())}]); not starting", now))
            return
        self.pwm_full_scale = scale
        self._caps = np.round(self._caps_v4 * scale / V4_SCALE)
        self._pwm_limit = float(scale)
        if c.pwm_global_cap is not None:
            self._caps = np.minimum(self._caps, c.pwm_global_cap)
            self._pwm_limit = float(min(scale, c.pwm_global_cap))
        log.info("allegro driver: %s hand v%d hw 0x%04X fw 0x%04X serial %s, PWM full scale %d",
                 info.side_name, P.hw_major(info.hw_version), info.hw_version, info.fw_version, serial.text, scale)
        self._commanded = True
        self._send(P.SetPeriod(c.position_period_ms, c.imu_period_ms, c.temperature_period_ms,
                               c.status_period_ms if c.set_period_dlc == 8 else None, c.device_id))
        self._send(P.ServoOn(c.device_id))
        self.phase, self._t_servo = DriverPhase.WAIT_POSITIONS, now
        self._next_status = now + c.status_period_ms * 1e-3

    # --- faults and shutdown -----------------------------------------------------------------

    def _fail(self, exc: DriverError) -> None:
        if self._fault is not None:
            return
        self._fault = exc
        self.phase = DriverPhase.FAULT
        log.error("allegro driver fault: %s", exc)
        self._safe_stop()

    def _safe_stop(self) -> None:
        """Zero torque, report period 0, servo off; each frame tried even if the bus fails."""
        if not self._commanded or self._bus is None:
            return
        c = self.config
        self._pwm[:] = 0.0
        frames: list[P.Message] = [P.SetTorque(f, (0, 0, 0, 0), c.device_id) for f in range(4)]
        frames.append(P.SetPeriod(0, 0, 0, 0 if c.set_period_dlc == 8 else None, c.device_id))
        frames.append(P.ServoOff(c.device_id))
        for m in frames:
            try:
                self._send(m)
            except (can.CanError, OSError) as err:
                log.error("allegro driver: could not send %s during shutdown: %s", type(m).__name__, err)

    def raise_if_fault(self) -> None:
        """Raise the fault, if any (marks it as seen by the caller)."""
        if self._fault is not None:
            self._fault_raised = True
            raise self._fault

    def close(self, raise_fault: bool = True) -> None:
        """Stop the thread, send zero torque / period 0 / servo off, close the log and the bus.

        Idempotent. Re-raises a fault nobody has seen yet (``raise_fault``).
        """
        with self._close_lock:
            if self.phase != DriverPhase.CLOSED:
                thread = self._thread
                if thread is not None:
                    self._stop.set()
                    thread.join(timeout=2.0)
                    self._thread = None
                with self._lock:
                    try:
                        self._safe_stop()
                    finally:
                        self._commanded = False
                        if self._logger is not None:
                            self._logger.stop()
                            self._logger = None
                        if self._bus is not None:
                            self._bus.shutdown()
                        self.phase = DriverPhase.CLOSED
                log.info("allegro driver: closed %s", self.config.can_arg)
        if raise_fault and self._fault is not None and not self._fault_raised:
            self._fault_raised = True
            raise self._fault

    # --- real-time thread --------------------------------------------------------------------

    def start_thread(self) -> None:
        """Run :meth:`spin_once` in a background thread (real time, after :meth:`open`)."""
        if not self.clock.realtime:
            raise DriverError("AllegroDriver.start_thread needs a real-time clock; in lockstep call spin_once()")
        if self.phase != DriverPhase.RUNNING:
            raise DriverError(f"AllegroDriver.start_thread: driver is {self.phase.value}, expected running (open() first)")
        if self._thread is not None:
            raise DriverError("AllegroDriver.start_thread: already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._thread_main, name=f"allegro-driver-{self.config.channel}",
                                        daemon=True)
        self._thread.start()

    def _thread_main(self) -> None:
        try:
            while not self._stop.is_set():
                if self._spin(self.config.thread_poll_s) == SpinStatus.FAULT:
                    return
        except BaseException as err:  # surfaced on the next call / close()
            with self._lock:
                exc = AllegroFault(FaultReason.THREAD_ERROR, f"allegro driver thread failed: {err!r}", self.clock.now())
                exc.__cause__ = err
                self._fail(exc)

    # --- commands ----------------------------------------------------------------------------

    def _require_running(self, what: str) -> None:
        self.raise_if_fault()
        if self.phase != DriverPhase.RUNNING:
            raise DriverError(f"AllegroDriver.{what}: driver is {self.phase.value}, expected running")

    def set_target(self, q: np.ndarray, qd_ff: np.ndarray | None = None) -> tuple[str, ...]:
        """Position targets ``q`` (16,) [rad], optional velocity feed-forward ``qd_ff`` (16,) [rad/s].

        Targets are clamped to the joint limits, ``qd_ff`` to ±v_max. Takes effect at the
        next position cycle.

        Returns:
            Names of the joints whose target or feed-forward was clamped (empty if none).

        Raises:
            the driver's fault; DriverError if not running; ConfigError for a wrong shape;
            SafetyError for a non-finite value (names the joint).
        """
        q = self._check16("q", q)
        qd = np.zeros(16) if qd_ff is None else self._check16("qd_ff", qd_ff)
        qc = np.clip(q, self._lo, self._hi)
        qdc = np.clip(qd, -self._vmax, self._vmax)
        hit = np.flatnonzero((qc != q) | (qdc != qd))
        names = tuple(self.joint_names[i] for i in hit)
        with self._lock:
            self._require_running("set_target")
            self._target[:] = qc
            self._qd_target[:] = qdc
            self._mode = "control"
            self._clamped += len(names)
        if names:
            log.debug("allegro driver: clamped targets of %s", names)
        return names

    def _check16(self, what: str, v: np.ndarray) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        if a.shape != (16,):
            raise ConfigError(f"AllegroDriver.set_target: {what} has shape {a.shape}, expected (16,) in CAN order "
                              f"{list(self.joint_names)}")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise SafetyError(f"AllegroDriver.set_target: {what} of joint {self.joint_names[bad[0]]} is {a[bad[0]]}")
        return a

    def hold(self) -> None:
        """Hold the current (filtered) position."""
        with self._lock:
            self._require_running("hold")
            self._target[:] = np.clip(self._q_f, self._lo, self._hi)
            self._qd_target[:] = 0.0
            self._mode = "control"

    def release(self) -> None:
        """Zero torque (torque frames of zeros keep flowing every cycle)."""
        with self._lock:
            self._require_running("release")
            self._mode = "release"

    def set_orientation(self, quat_world_hand: np.ndarray | None) -> None:
        """Hand base orientation in the world (w, x, y, z) for gravity compensation."""
        if self._gravity is None:
            raise ConfigError("AllegroDriver.set_orientation: gravity compensation is off")
        with self._lock:
            self._gravity.set_orientation(quat_world_hand)

    # --- views -------------------------------------------------------------------------------

    def state(self) -> HandState:
        """A consistent snapshot (copies). Never raises for a fault."""
        with self._lock:
            return HandState(
                t=self._t_last_cycle if self._t_last_cycle is not None else math.nan,
                cycle=self._cycles, q=self._q_f.copy(), q_raw=self._q_meas.copy(), qd=self._v_f.copy(),
                target=self._target.copy(), qd_target=self._qd_target.copy(), pwm=self._pwm.copy(),
                tau_gravity=self._tau_g.copy(), mode=self._mode, status=self._status, status_t=self._status_t,
                temperatures_c=self._temps.copy(), throttling=self._throttling, phase=self.phase,
                fault=self._fault, joint_names=self.joint_names)

    def stats(self) -> DriverStats:
        with self._lock:
            n = min(self._n_intervals, len(self._intervals))
            iv = self._intervals[:n] if self._n_intervals <= len(self._intervals) else self._intervals
            if n:
                p50, p99 = (float(x) for x in np.percentile(iv, [50, 99]))
                jit = np.abs(iv - self._period)
                j50, j99 = (float(x) for x in np.percentile(jit, [50, 99]))
                jmax = float(jit.max())
            else:
                p50 = p99 = j50 = j99 = jmax = math.nan
            now = self.clock.now()
            span = now - self._t_run0 if self._cycles else 0.0
            bits = self._bits - self._bits_run0
            bitrate = float(self.config.bitrate)
            if span > 0 and self._cycles:
                load = bits / (span * bitrate)
                worst = load * (self._bits_worst / max(self._bits, 1))
                per_period = bits / (span / self._period)
                rate = (self._cycles - 1) / span if self._cycles > 1 else math.nan
            else:
                load = worst = per_period = rate = math.nan
            return DriverStats(
                frames_rx=self._rx, frames_tx=self._tx, cycles=self._cycles, incomplete_cycles=self._incomplete,
                dropped_frames=self._dropped, corrupt=self._malformed + self._implausible,
                malformed=self._malformed, implausible=self._implausible, unknown_frames=self._unknown,
                unknown_ids=tuple(sorted(self._unknown_set)), foreign_device_frames=self._foreign,
                error_frames=self._errors, targets_clamped=self._clamped, throttle_events=self._throttle_events,
                status_rx=self._status_rx, temperature_rx=self._temp_rx, interval_p50=p50, interval_p99=p99,
                jitter_p50=j50, jitter_p99=j99, jitter_max=jmax, rate_hz=rate, bits=self._bits, bus_load=load,
                bus_load_worst=worst, bits_per_period=per_period)
