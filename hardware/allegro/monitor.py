"""The Allegro driver's fault rules while it runs (:class:`~hardware.allegro.driver.AllegroDriver`).

Each function reads one report or one timing and returns the fault it means (or None),
with the message naming the value, the limit and the time [s, driver clock]; the driver
decides when to ask and enters its fault state with the result (the start-up's rules:
:mod:`hardware.allegro.startup`).

Watchdog and monitoring: a finger without an accepted frame for more than
``watchdog_periods`` periods, status bits joint/palm over-temperature, comm timeout,
servo off (after ``servo_on_grace_s``) or internal comm fault (bit 2 under that
reading), a joint temperature above ``temperature_fault_c``, another host's command
frame, or a CAN error from the bus. :class:`HandHealth` keeps the hand's own reports
(status, temperatures, throttling) and asks the rules about each.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from hardware.allegro import protocol as P
from hardware.allegro.config import AllegroDriverConfig
from hardware.allegro.records import (
    AllegroBusError,
    AllegroFault,
    AllegroTimeout,
    BusOccupiedError,
    FaultReason,
)
from spider_deploy.robots.allegro import FINGERS

__all__ = [
    "EPS",
    "HandHealth",
    "bus_error",
    "other_host_fault",
    "position_timeout",
    "status_fault",
    "temperature_fault",
    "thread_error",
]

log = logging.getLogger("hardware.allegro.driver")  # the driver's records, under its name

EPS = 1e-9  # [s] slack on the driver's timing comparisons


def bus_error(c: AllegroDriverConfig, err: BaseException, now: float) -> AllegroBusError:
    """python-can raised ``err`` at ``now``: the fault, with a hint for a full socketcan queue."""
    hint = ""
    if "No buffer space" in str(err) or "ENOBUFS" in str(err) or getattr(err, "error_code", None) == 105:
        hint = (f" (socketcan transmit queue full: raise it, e.g. "
                f"'ip link set {c.channel} txqueuelen 1000')")
    exc = AllegroBusError(FaultReason.BUS_ERROR, f"CAN bus {c.can_arg} failed at t={now:.4f} s: {err}{hint}", now)
    exc.__cause__ = err
    return exc


def thread_error(err: BaseException, now: float) -> AllegroFault:
    """The driver's real-time thread raised ``err``."""
    exc = AllegroFault(FaultReason.THREAD_ERROR, f"allegro driver thread failed: {err!r}", now)
    exc.__cause__ = err
    return exc


def status_fault(m: P.Status, now: float, servo_grace_over: bool) -> AllegroFault | None:
    """The fault a status report ``m`` means while starting or running, or None.

    ``servo_grace_over``: ``servo_on_grace_s`` has passed since servo on (servo off counts).
    """
    where = f"(status 0x{m.raw:02X} at t={now:.4f} s)"
    if m.joint_over_temperature:
        return AllegroFault(FaultReason.JOINT_OVER_TEMPERATURE, f"hand reports joint over-temperature {where}", now)
    if m.palm_over_temperature:
        return AllegroFault(FaultReason.PALM_OVER_TEMPERATURE, f"hand reports palm over-temperature {where}", now)
    if m.comm_timeout:
        return AllegroFault(FaultReason.COMM_TIMEOUT,
                            f"hand reports a joint communication timeout (torque frames stopped) {where}", now)
    if m.internal_comm_fault:
        return AllegroFault(FaultReason.INTERNAL_COMM_FAULT, f"hand reports an internal comm fault {where}", now)
    if not m.servo_on and servo_grace_over:
        return AllegroFault(FaultReason.SERVO_OFF,
                            f"hand reports servo off while the driver runs {where}: emergency stop or power loss?",
                            now)
    return None


def temperature_fault(m: P.Temperature, limit_c: float, joint_names: tuple[str, ...],
                      now: float) -> AllegroFault | None:
    """A finger's temperature report ``m`` [°C] above ``limit_c`` [°C]: the fault naming the hottest joint."""
    t4 = np.asarray(m.celsius, dtype=float)
    if not np.any(t4 > limit_c):
        return None
    k = int(np.argmax(t4))
    j = 4 * m.finger + k
    return AllegroFault(FaultReason.TEMPERATURE_LIMIT,
                        f"joint {joint_names[j]} temperature {t4[k]:.0f} °C exceeds limit "
                        f"{limit_c:.0f} °C at t={now:.4f} s", now)


def other_host_fault(c: AllegroDriverConfig, desc: str, now: float) -> BusOccupiedError:
    """Another host's command frame (``desc``) while this driver runs."""
    return BusOccupiedError(FaultReason.ANOTHER_DRIVER,
                            f"another host sent {desc} to device {c.device_id} on "
                            f"{c.can_arg} while this driver runs", now)


def position_timeout(c: AllegroDriverConfig, t_ref: list[float], now: float) -> AllegroTimeout | None:
    """The watchdog: a finger whose last accepted frame (``t_ref`` (4,) [s]) is older than
    ``watchdog_periods`` periods at ``now``, or None."""
    limit = c.watchdog_periods * c.period_s + EPS
    t_old = min(t_ref)
    if now - t_old <= limit:
        return None
    f = t_ref.index(t_old)
    ages = [now - t for t in t_ref]
    return AllegroTimeout(
        FaultReason.POSITION_TIMEOUT,
        f"{FINGERS[f]} finger position frames stopped: last accepted {ages[f] * 1e3:.1f} ms ago "
        f"> {c.watchdog_periods} periods x {c.position_period_ms} ms at t={now:.4f} s", now)


class HandHealth:
    """The hand's own reports as the driver last saw them, and the faults they mean.

    Attributes: ``status`` (the last :class:`P.Status`, None before), ``status_t`` [s]
    (nan before), ``temps`` (16,) [°C] (nan until reported), ``throttling``; counters
    ``throttle_events`` (onsets of the throttling bit), ``status_rx``, ``temp_rx``.
    Not thread-safe: the driver calls it under its lock.

    Args:
        config: the driver's config (``temperature_fault_c``).
        joint_names: (16,) in CAN order, for the messages.
    """

    def __init__(self, config: AllegroDriverConfig, joint_names: tuple[str, ...]) -> None:
        self._limit_c = config.temperature_fault_c
        self._names = joint_names
        self.status: P.Status | None = None
        self.status_t = math.nan
        self.temps = np.full(16, np.nan)
        self.throttling = False
        self.throttle_events = self.status_rx = self.temp_rx = 0

    def on_status(self, m: P.Status, now: float, active: bool, servo_grace_over: bool) -> AllegroFault | None:
        """A status report at ``now`` [s]; ``active``: the driver is waiting for positions or
        running (only then are throttling and faults looked at). Returns the fault, or None."""
        self.status, self.status_t = m, now
        self.status_rx += 1
        if not active:
            return None
        if m.throttling and not self.throttling:
            self.throttle_events += 1
            hot = int(np.nanargmax(self.temps)) if np.any(np.isfinite(self.temps)) else None
            log.warning("allegro driver: hand reports temperature throttling (status 0x%02X) at t=%.3f s%s",
                        m.raw, now, "" if hot is None else
                        f"; hottest joint {self._names[hot]} {self.temps[hot]:.0f} °C")
        self.throttling = m.throttling
        return status_fault(m, now, servo_grace_over)

    def on_temperature(self, m: P.Temperature, now: float, active: bool) -> AllegroFault | None:
        """A finger's temperature report at ``now`` [s] (``active`` as in :meth:`on_status`)."""
        self.temp_rx += 1
        sl = slice(4 * m.finger, 4 * m.finger + 4)
        self.temps[sl] = m.celsius
        if not active:
            return None
        return temperature_fault(m, self._limit_c, self._names, now)
