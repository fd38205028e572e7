"""The Allegro driver's start-up (:class:`~hardware.allegro.driver.AllegroDriver`, phases
``LISTENING`` -> ``IDENTIFYING`` -> ``WAIT_POSITIONS``).

:class:`Handshake` listens ``listen_s`` (other hosts' command frames recorded: the bus is
shared), then requests info + serial, again every ``reply_timeout_s`` up to
``request_retries`` times. Once both replies are in, :func:`hand_info` turns them into a
:class:`HandInfo` and :func:`refusal` says why that hand is not started (wrong side,
already over-temperature); the driver then sets the report periods and turns the servo
on. The other functions are the start-up's faults, each message naming the hand, the bus
and the limit.
"""

from __future__ import annotations

from hardware.allegro import protocol as P
from hardware.allegro.bus import FrameLink
from hardware.allegro.config import AllegroDriverConfig
from hardware.allegro.monitor import EPS
from hardware.allegro.records import (
    AllegroFault,
    AllegroTimeout,
    BusOccupiedError,
    DriverPhase,
    FaultReason,
    HandInfo,
)
from spider_deploy.robots.allegro import AllegroHandSpec

__all__ = [
    "Handshake",
    "hand_info",
    "identity_timeout",
    "occupied_fault",
    "position_wait_timeout",
    "refusal",
    "startup_timeout",
]


class Handshake:
    """Listening and identifying: the start-up before the driver commands the hand.

    The driver hands it the info / serial replies (``info_msg``, ``serial_msg``) and the
    other hosts' command frames (``occupied``, described) as they arrive, and calls
    :meth:`tick` at every spin while listening or identifying. Requests go out through the
    driver's :class:`FrameLink` (python-can's errors propagate to the driver).

    Args:
        config: the driver's config (listen time, reply timeout, retries, device id).
        link: the driver's end of the bus.
    """

    def __init__(self, config: AllegroDriverConfig, link: FrameLink) -> None:
        self._config, self._link = config, link
        self.info_msg: P.Info | None = None
        self.serial_msg: P.Serial | None = None
        self.occupied: list[str] = []
        self._t_phase = 0.0
        self._tries = 0

    def begin(self, now: float) -> None:
        """Listening starts at ``now`` [s, driver clock]."""
        self._t_phase = now

    def tick(self, phase: DriverPhase, now: float) -> DriverPhase | AllegroFault | None:
        """One spin at ``now`` [s] in ``phase`` (``LISTENING`` or ``IDENTIFYING``).

        Returns:
            ``IDENTIFYING`` (listening is over, the requests are sent), ``WAIT_POSITIONS``
            (both replies are in: the driver checks the hand and turns the servo on), the
            fault that stops the start-up, or None (stay).
        """
        c = self._config
        if self.occupied:
            return occupied_fault(c, self.occupied, now)
        if phase == DriverPhase.LISTENING:
            if now - self._t_phase + EPS >= c.listen_s:
                self._t_phase, self._tries = now, 1
                self._request()
                return DriverPhase.IDENTIFYING
            return None
        if self.info_msg is not None and self.serial_msg is not None:
            return DriverPhase.WAIT_POSITIONS
        if now - self._t_phase > c.reply_timeout_s:
            if self._tries >= c.request_retries:
                return identity_timeout(c, self.info_msg, self.serial_msg, now)
            self._tries += 1
            self._t_phase = now
            self._request()
        return None

    def _request(self) -> None:
        dev = self._config.device_id
        if self.info_msg is None:
            self._link.send(P.Request(P.MsgId.INFO, dev))
        if self.serial_msg is None:
            self._link.send(P.Request(P.MsgId.SERIAL, dev))


def startup_timeout(c: AllegroDriverConfig, limit: float, phase: DriverPhase, now: float) -> AllegroTimeout:
    """The blocking start-up did not reach running within ``limit`` [s]."""
    return AllegroTimeout(FaultReason.STARTUP_TIMEOUT,
                          f"Allegro start-up on {c.can_arg} did not finish within "
                          f"{limit:.3f} s (stuck in {phase.value})", now)


def occupied_fault(c: AllegroDriverConfig, occupied: list[str], now: float) -> BusOccupiedError:
    """Command frames from another host (``occupied``, described) seen while listening or identifying."""
    return BusOccupiedError(
        FaultReason.ANOTHER_DRIVER,
        f"another host is driving Allegro device {c.device_id} on {c.can_arg}: saw "
        f"{len(occupied)} command frame(s), first {occupied[0]}; stop it before starting",
        now)


def identity_timeout(c: AllegroDriverConfig, info: P.Info | None, serial: P.Serial | None,
                     now: float) -> AllegroTimeout:
    """The info or serial reply (None: missing) did not come after every request."""
    missing = [n for n, v in (("info", info), ("serial", serial)) if v is None]
    return AllegroTimeout(
        FaultReason.STARTUP_TIMEOUT,
        f"no {' and '.join(missing)} reply from Allegro device {c.device_id} on {c.can_arg} "
        f"after {c.request_retries} request(s) of {c.reply_timeout_s * 1e3:.0f} ms each", now)


def position_wait_timeout(c: AllegroDriverConfig, now: float) -> AllegroTimeout:
    """No confirmed position cycle within ``position_wait_s`` of set-period and servo on."""
    hint = ("; this hand may expect the 8-byte set-period (set_period_dlc=8)" if c.set_period_dlc == 6
            else "; this hand may expect the manual's 6-byte set-period (set_period_dlc=6)")
    return AllegroTimeout(
        FaultReason.STARTUP_TIMEOUT,
        f"no confirmed position cycle from Allegro device {c.device_id} on {c.can_arg} within "
        f"{c.position_wait_s * 1e3:.0f} ms after set-period ({c.set_period_dlc} bytes, "
        f"{c.position_period_ms} ms) and servo on{hint}", now)


def hand_info(c: AllegroDriverConfig, spec: AllegroHandSpec, info: P.Info, serial: P.Serial,
              now: float) -> HandInfo:
    """The hand's info and serial replies as a :class:`HandInfo` (its PWM full scale from the
    hardware version).

    Raises:
        AllegroFault: ``INCOMPATIBLE_HAND`` for an unknown generation.
    """
    try:
        scale = P.pwm_full_scale(info.hw_version, spec.pwm_full_scale)
    except Exception as err:
        raise AllegroFault(FaultReason.INCOMPATIBLE_HAND, f"Allegro device {c.device_id}: {err}", now) from err
    status = P.Status(info.status, c.status_bit2, info.device_id)
    return HandInfo(c.can_arg, c.device_id, info.hw_version, info.fw_version, P.hw_major(info.hw_version),
                    scale, info.side_name, serial.text, info.palm_temperature_c, status)


def refusal(c: AllegroDriverConfig, spec: AllegroHandSpec, info: P.Info, hand: HandInfo,
            now: float) -> AllegroFault | None:
    """Why the identified hand is not started, or None: the wrong side (``expected_side``,
    ``INCOMPATIBLE_HAND``) or already over-temperature (``JOINT_OVER_TEMPERATURE``)."""
    if c.expected_side != "any" and info.side_name != c.expected_side:
        return AllegroFault(FaultReason.INCOMPATIBLE_HAND,
                            f"Allegro device {c.device_id} is a {info.side_name} hand (side byte {info.side}); "
                            f"expected_side is {c.expected_side} (the spec {spec.name} is a "
                            f"{spec.side} hand)", now)
    status = hand.status
    if status.joint_over_temperature or status.palm_over_temperature:
        return AllegroFault(FaultReason.JOINT_OVER_TEMPERATURE,
                            f"Allegro device {c.device_id} already reports over-temperature "
                            f"(status 0x{info.status:02X} [{', '.join(status.names())}]); not starting", now)
    return None
