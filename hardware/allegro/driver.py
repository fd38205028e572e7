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

Start-up (``begin()``/``open()``, :mod:`hardware.allegro.startup`): open the bus, listen
``listen_s`` (stale frames drained; command frames for this device id from someone else
mean another host drives the hand: :class:`BusOccupiedError`), request info + serial
(hardware version -> PWM full scale 1200 for v4, 800 for v3; the side must match
``expected_side``; a hand already reporting over-temperature is refused), set the report
periods, servo on, wait for the first confirmed position cycle. Before the first :meth:`set_target` the driver holds the
measured pose (``on_start="hold"``) or sends zero torque (``"release"``).

Loop, per complete cycle (all 4 finger frames): positions low-pass filtered, velocity
from filtered finite differences, then the PD + gravity + friction PWM
(:mod:`hardware.allegro.position`: :class:`PositionPipeline`, :class:`TorqueLaw`, the
formula and the plausibility rules). Targets are clamped to the joint limits (reported).
Corrupt frames (a known id with a wrong DLC / frame type, an implausible position) are
rejected and counted.

Watchdog and monitoring (:mod:`hardware.allegro.monitor`, the fault rules): a silent
finger, the status report's fault bits, a joint over its temperature limit, another host's
command frame, or a CAN error from the bus: the driver enters the fault state (zero
torque, report period 0, servo off). Temperature throttling (bit 2, default reading) is
surfaced in :meth:`state` and :meth:`stats` and logged, not a fault.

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
time-stamped with the driver's clock (offset to the epoch at ``begin()``; ``bus.FrameLink``).

Shutdown (``close()``, ``__exit__`` on any exception including KeyboardInterrupt): zero
torque, report period 0, servo off, then the log and the bus are closed.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from hardware.allegro import monitor as M
from hardware.allegro import protocol as P
from hardware.allegro.bus import COMMANDS, FrameLink, log_channel, open_bus, read_hand_info
from hardware.allegro.config import AllegroDriverConfig
from hardware.allegro.gravity import GravityModel
from hardware.allegro.position import PositionPipeline, TorqueLaw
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
from hardware.allegro.startup import (
    Handshake,
    hand_info,
    position_wait_timeout,
    refusal,
    startup_timeout,
)
from spider_deploy.clock import Clock
from spider_deploy.errors import ConfigError, DriverError, SafetyError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT, as_allegro
from spider_deploy.robots.spec import HandSpec

__all__ = ["AllegroBusError", "AllegroDriver", "AllegroFault", "AllegroTimeout", "BusOccupiedError", "DriverPhase",
           "DriverStats", "FaultReason", "HandInfo", "HandState", "SpinStatus", "log_channel", "open_bus",
           "read_hand_info"]

log = logging.getLogger(__name__)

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
        self._link = FrameLink(config, clock, bus)  # frames in and out, counted and logged
        self._advance = advance
        self._gravity = gravity if config.gravity_compensation else None
        a = spec.as_arrays()
        self.joint_names = spec.joint_names
        self._lo, self._hi, self._vmax = a["lower"], a["upper"], a["vel"]
        self._pos = PositionPipeline(config, self.spec)  # frames -> plausible, filtered positions
        self._law = TorqueLaw(config, self.spec)  # one cycle's PWM
        self._period = config.period_s
        self._lock = threading.RLock()
        self._close_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.phase = DriverPhase.NEW
        self._fault: DriverError | None = None
        self._fault_raised = False
        self._commanded = False
        self.info: HandInfo | None = None
        self.pwm_full_scale = 0
        self._malformed = self._unknown = self._foreign = self._errors = 0  # frame bookkeeping
        self._unknown_set: dict[int, float] = {}
        self._clamped = 0
        # command
        self._target = np.zeros(16)
        self._qd_target = np.zeros(16)
        self._mode = "release"
        self._pwm = np.zeros(16)
        self._tau_g = np.zeros(16)
        self._health = M.HandHealth(config, self.joint_names)  # status, temperatures, throttling
        self._startup = Handshake(config, self._link)  # listening, identifying
        self._t_servo = 0.0
        self._t_run0 = 0.0
        self._bits_run0 = 0
        self._next_status = 0.0

    # --- properties ------------------------------------------------------------------------

    @property
    def fault(self) -> DriverError | None:
        """The fault that stopped the driver, or None."""
        return self._fault

    @property
    def running(self) -> bool:
        return self.phase == DriverPhase.RUNNING

    @property
    def _bus(self) -> can.BusABC | None:
        """The bus (``hardware.safety``'s ``canbus`` fault swaps in a failing one)."""
        return self._link.bus

    @_bus.setter
    def _bus(self, bus: can.BusABC | None) -> None:
        self._link.bus = bus

    # --- start-up --------------------------------------------------------------------------

    def begin(self) -> None:
        """Open the bus and start the start-up sequence (non-blocking; see :meth:`spin_once`)."""
        if self.phase != DriverPhase.NEW:
            raise DriverError(f"AllegroDriver.begin: driver is {self.phase.value}, expected new")
        now = self._link.open()
        self.phase = DriverPhase.LISTENING
        self._startup.begin(now)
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
                    raise startup_timeout(self.config, limit, self.phase, now)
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
        bus = self._link.bus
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
            with self._lock:
                self._fail(M.bus_error(self.config, err, self.clock.now()))
            return SpinStatus.FAULT
        if self._fault is not None:
            return SpinStatus.FAULT
        if self.phase != DriverPhase.RUNNING:
            return SpinStatus.STARTING
        return SpinStatus.CYCLE if ran else SpinStatus.IDLE

    def _on_frame(self, msg: can.Message) -> bool:
        now = self.clock.now()
        self._link.received(msg, now)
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
                self._pos.seen(m.msg_id - P.MsgId.POSITION_0, now)  # type: ignore[union-attr]
            return False
        if cls is P.Status or cls is P.Temperature:
            active = self.phase in (DriverPhase.WAIT_POSITIONS, DriverPhase.RUNNING)
            if cls is P.Status:
                grace_over = now > self._t_servo + self.config.servo_on_grace_s
                fault = self._health.on_status(m, now, active, grace_over)  # type: ignore[arg-type]
            else:
                fault = self._health.on_temperature(m, now, active)  # type: ignore[arg-type]
            if fault is not None:
                self._fail(fault)
        elif cls is P.Info:
            self._startup.info_msg = m  # type: ignore[assignment]
        elif cls is P.Serial:
            self._startup.serial_msg = m  # type: ignore[assignment]
        elif cls in COMMANDS:
            self._on_foreign_command(m, msg, now)
        return False

    def _on_position(self, m: P.Position, now: float) -> bool:
        if m.device_id != self.config.device_id:
            self._foreign += 1
            return False
        if self._pos.accept(m.finger, m.counts, now):
            return self._cycle(now)
        return False

    def _cycle(self, now: float) -> bool:
        pos = self._pos
        pos.filter(now)
        if self.phase == DriverPhase.WAIT_POSITIONS:
            self.phase = DriverPhase.RUNNING
            self._t_run0, self._bits_run0 = now, self._link.bits
            self._target[:] = pos.q_f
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
            if self._gravity is not None:
                self._tau_g = np.asarray(self._gravity.torques(pos.q_f), dtype=float)
            self._pwm = self._law.pwm(self._target, self._qd_target, pos.q_f, pos.v_f,
                                      self._tau_g if self._gravity is not None else None)
        self._link.send_torque(self._pwm)
        return True

    def _on_foreign_command(self, m: P.Message, msg: can.Message, now: float) -> None:
        desc = f"{type(m).__name__} (CAN id 0x{msg.arbitration_id:03X}) at t={now:.4f} s"
        if self.phase in (DriverPhase.LISTENING, DriverPhase.IDENTIFYING):
            self._startup.occupied.append(desc)
        else:
            self._fail(M.other_host_fault(self.config, desc, now))

    def _tick(self, now: float) -> None:
        c = self.config
        ph = self.phase
        if ph == DriverPhase.RUNNING:
            timeout = M.position_timeout(c, self._pos.t_ref, now)
            if timeout is not None:
                self._fail(timeout)
                return
            if c.set_period_dlc == 6 and c.status_period_ms > 0 and now + M.EPS >= self._next_status:
                self._next_status = now + c.status_period_ms * 1e-3
                self._link.send(P.Request(P.MsgId.STATUS, c.device_id))
            return
        if ph in (DriverPhase.LISTENING, DriverPhase.IDENTIFYING):
            step = self._startup.tick(ph, now)
            if isinstance(step, AllegroFault):
                self._fail(step)
            elif step == DriverPhase.IDENTIFYING:
                self.phase = step
            elif step == DriverPhase.WAIT_POSITIONS:
                self._identified(now)
        elif ph == DriverPhase.WAIT_POSITIONS:
            if now - self._t_servo > c.position_wait_s:
                self._fail(position_wait_timeout(c, now))

    def _identified(self, now: float) -> None:
        c = self.config
        info, serial = self._startup.info_msg, self._startup.serial_msg
        assert info is not None and serial is not None
        try:
            self.info = hand_info(c, self.spec, info, serial, now)
        except AllegroFault as exc:
            self._fail(exc)
            return
        refused = refusal(c, self.spec, info, self.info, now)
        if refused is not None:
            self._fail(refused)
            return
        scale = self.info.pwm_full_scale
        self.pwm_full_scale = scale
        self._law.set_full_scale(scale)
        log.info("allegro driver: %s hand v%d hw 0x%04X fw 0x%04X serial %s, PWM full scale %d",
                 info.side_name, P.hw_major(info.hw_version), info.hw_version, info.fw_version, serial.text, scale)
        self._commanded = True
        self._link.send(P.SetPeriod(c.position_period_ms, c.imu_period_ms, c.temperature_period_ms,
                                    c.status_period_ms if c.set_period_dlc == 8 else None, c.device_id))
        self._link.send(P.ServoOn(c.device_id))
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
        if not self._commanded or self._link.bus is None:
            return
        self._pwm[:] = 0.0
        self._link.send_stop()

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
                        self._link.close()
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
                self._fail(M.thread_error(err, self.clock.now()))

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
            self._target[:] = np.clip(self._pos.q_f, self._lo, self._hi)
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
            pos, health = self._pos, self._health
            return HandState(
                t=pos.t_last_cycle if pos.t_last_cycle is not None else math.nan,
                cycle=pos.cycles, q=pos.q_f.copy(), q_raw=pos.q_meas.copy(), qd=pos.v_f.copy(),
                target=self._target.copy(), qd_target=self._qd_target.copy(), pwm=self._pwm.copy(),
                tau_gravity=self._tau_g.copy(), mode=self._mode, status=health.status, status_t=health.status_t,
                temperatures_c=health.temps.copy(), throttling=health.throttling, phase=self.phase,
                fault=self._fault, joint_names=self.joint_names)

    def stats(self) -> DriverStats:
        with self._lock:
            pos = self._pos
            p50, p99, j50, j99, jmax = pos.jitter()
            cycles = pos.cycles
            now = self.clock.now()
            span = now - self._t_run0 if cycles else 0.0
            link = self._link
            bits = link.bits - self._bits_run0
            bitrate = float(self.config.bitrate)
            if span > 0 and cycles:
                load = bits / (span * bitrate)
                worst = load * (link.bits_worst / max(link.bits, 1))
                per_period = bits / (span / self._period)
                rate = (cycles - 1) / span if cycles > 1 else math.nan
            else:
                load = worst = per_period = rate = math.nan
            return DriverStats(
                frames_rx=link.rx, frames_tx=link.tx, cycles=cycles, incomplete_cycles=pos.incomplete,
                dropped_frames=pos.dropped, corrupt=self._malformed + pos.implausible,
                malformed=self._malformed, implausible=pos.implausible, unknown_frames=self._unknown,
                unknown_ids=tuple(sorted(self._unknown_set)), foreign_device_frames=self._foreign,
                error_frames=self._errors, targets_clamped=self._clamped, throttle_events=self._health.throttle_events,
                status_rx=self._health.status_rx, temperature_rx=self._health.temp_rx, interval_p50=p50, interval_p99=p99,
                jitter_p50=j50, jitter_p99=j99, jitter_max=jmax, rate_hz=rate, bits=link.bits, bus_load=load,
                bus_load_worst=worst, bits_per_period=per_period)
