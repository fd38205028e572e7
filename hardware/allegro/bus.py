"""The Allegro's CAN bus: opening it, the CAN log's channel, the driver's end, the read-only query.

:func:`open_bus` (python-can, named by an :class:`~hardware.allegro.config.AllegroDriverConfig`),
:func:`log_channel` (the channel a CAN log can store), :class:`FrameLink` (the driver's
end of the bus: every frame counted and logged), :func:`read_hand_info` (info, serial,
temperatures and status, changing nothing on the hand). Re-exported by
:mod:`hardware.allegro.driver` (but :class:`FrameLink`).
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from hardware.allegro import protocol as P
from hardware.allegro.config import AllegroDriverConfig
from hardware.allegro.records import AllegroBusError, AllegroTimeout, FaultReason, HandInfo
from spider_deploy.clock import Clock
from spider_deploy.errors import ConfigError

__all__ = ["COMMANDS", "FrameLink", "log_channel", "open_bus", "read_hand_info"]

#: the frames only a host sends: seen from another host, they mean the bus is shared
COMMANDS = (P.SetTorque, P.ServoOn, P.ServoOff, P.SetPeriod, P.Config)


def log_channel(channel: Any) -> Any:
    """The channel to write into a CAN log for frames of ``channel``.

    BLF stores the channel as a 16-bit number taken from the name's trailing digits; a name
    whose digits do not fit (a generated virtual-bus name such as ``t-15a83355``) would make
    the writer raise mid-run, so such frames are logged without a channel instead.
    """
    if isinstance(channel, int):
        return channel if 0 <= channel < 0xFFFF else None
    n = can.util.channel2int(channel) if channel is not None else None
    return channel if n is None or 0 <= n < 0xFFFF else None


def open_bus(config: AllegroDriverConfig) -> can.BusABC:
    """Open the python-can bus named by ``config`` (``bitrate`` for every interface but virtual).

    Raises:
        AllegroBusError: the interface could not be opened (names the interface and channel).
    """
    kwargs: dict[str, Any] = {"interface": config.interface, "channel": config.channel,
                              "receive_own_messages": False}
    if config.interface != "virtual":
        kwargs["bitrate"] = config.bitrate
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as err:
        raise AllegroBusError(FaultReason.BUS_ERROR,
                              f"cannot open CAN bus {config.can_arg}: {err}") from err


log = logging.getLogger("hardware.allegro.driver")  # the driver's records, under its name

_PACK_4H = struct.Struct("<4h").pack_into


class FrameLink:
    """The driver's end of the bus: frames in and out, counted and written to the CAN log.

    Counts frames (``rx``, ``tx``) and bits on the wire (``bits`` without stuff bits,
    ``bits_worst`` with worst-case stuffing) for the bus load; every frame goes to
    ``can.Logger(config.log_path)`` (when set) time-stamped with the driver's clock
    (offset to the epoch at :meth:`open`). Not thread-safe: the driver calls it under its lock.

    Args:
        config: the driver's config (bus, device id, log path).
        clock: the driver's clock.
        bus: an already opened bus (owned: shut down by :meth:`close`), or None to open
            ``config``'s in :meth:`open`.
    """

    def __init__(self, config: AllegroDriverConfig, clock: Clock, bus: can.BusABC | None = None) -> None:
        self.config, self.clock = config, clock
        self.bus: can.BusABC | None = bus
        self._logger: can.io.generic.MessageWriter | None = None
        self._log_channel: Any = None
        self._epoch = 0.0
        self.rx = self.tx = self.bits = self.bits_worst = 0
        self._torque_msgs = [P.encode(P.SetTorque(f, (0, 0, 0, 0), config.device_id)) for f in range(4)]
        for msg in self._torque_msgs:
            msg.data = bytearray(msg.data)

    def open(self) -> float:
        """Open the bus (unless given) and the CAN log.

        Returns:
            the driver clock's time once they are open [s]; the log's epoch is taken then.
        """
        if self.bus is None:
            self.bus = open_bus(self.config)
        if self.config.log_path:
            self._logger = can.Logger(self.config.log_path)
            self._log_channel = log_channel(self.config.channel)
        now = self.clock.now()
        self._epoch = time.time() - now
        return now

    def received(self, msg: can.Message, now: float) -> None:
        """Count and log a received frame (arrived at ``now`` [s, driver clock])."""
        self.rx += 1
        self._count_bits(msg)
        if self._logger is not None:
            msg.timestamp = self._epoch + now
            msg.channel = self._log_channel
            self._logger.on_message_received(msg)

    def _count_bits(self, msg: can.Message) -> None:
        n = 0 if msg.is_remote_frame else len(msg.data)
        region = (54 if msg.is_extended_id else 34) + 8 * n
        self.bits += region + 13
        self.bits_worst += region + 13 + (region - 1) // 4

    def send_torque(self, pwm: np.ndarray) -> None:
        """The 4 torque frames of PWM counts ``pwm`` (16,), CAN order."""
        # Hot path: the 4 torque frames are built once (P.encode) and refilled in place;
        # every python-can interface and the file loggers used here copy or serialize a
        # frame inside send() / on_message_received().
        v = pwm.astype(int).tolist()
        for f in range(4):
            msg = self._torque_msgs[f]
            _PACK_4H(msg.data, 0, v[4 * f], v[4 * f + 1], v[4 * f + 2], v[4 * f + 3])
            self.send_msg(msg)

    def send(self, m: P.Message) -> None:
        """Encode and send one message."""
        self.send_msg(P.encode(m))

    def send_msg(self, msg: can.Message) -> None:
        """Send one frame (the bus is open); python-can's errors propagate."""
        self.bus.send(msg)  # type: ignore[union-attr]
        self.tx += 1
        self._count_bits(msg)
        if self._logger is not None:
            msg.timestamp = self._epoch + self.clock.now()
            msg.is_rx = False
            msg.channel = self._log_channel
            self._logger.on_message_received(msg)

    def send_stop(self) -> None:
        """Zero torque, report period 0, servo off; each frame tried even if the bus fails (logged)."""
        c = self.config
        frames: list[P.Message] = [P.SetTorque(f, (0, 0, 0, 0), c.device_id) for f in range(4)]
        frames.append(P.SetPeriod(0, 0, 0, 0 if c.set_period_dlc == 8 else None, c.device_id))
        frames.append(P.ServoOff(c.device_id))
        for m in frames:
            try:
                self.send(m)
            except (can.CanError, OSError) as err:
                log.error("allegro driver: could not send %s during shutdown: %s", type(m).__name__, err)

    def close(self) -> None:
        """Close the CAN log, then shut the bus down."""
        if self._logger is not None:
            self._logger.stop()
            self._logger = None
        if self.bus is not None:
            self.bus.shutdown()


def read_hand_info(config: AllegroDriverConfig, clock: Clock, *, bus: can.BusABC | None = None,
                   advance: Callable[[], Any] | None = None) -> HandInfo:
    """Ask the hand for info, serial, temperatures and status; change nothing (no servo, no periods).

    Listens ``config.listen_s`` first; command frames from another host are reported in
    :attr:`HandInfo.other_host` (the query itself only sends RTR requests).

    Raises:
        AllegroTimeout: a reply did not come after ``request_retries`` tries (names which).
        AllegroBusError: the bus could not be opened or failed.
        ConfigError: lockstep clock without ``advance``.
    """
    if not clock.realtime and advance is None:
        raise ConfigError("read_hand_info in lockstep needs advance= (a callable stepping the twin)")
    c = config
    bus = open_bus(c) if bus is None else bus
    logger = can.Logger(c.log_path) if c.log_path else None
    chan = log_channel(c.channel)
    epoch = time.time() - clock.now()
    dev = c.device_id
    wanted = [P.MsgId.INFO, P.MsgId.SERIAL, P.MsgId.STATUS] + [P.MsgId.TEMPERATURE_0 + f for f in range(4)]
    got: dict[int, P.Message] = {}
    other: list[str] = []

    def pump(until: float) -> None:
        while True:
            msg = bus.recv(0.001 if clock.realtime else 0.0)
            now = clock.now()
            if msg is not None:
                if logger is not None:
                    msg.timestamp = epoch + now
                    msg.channel = chan
                    logger.on_message_received(msg)
                m = P.decode(msg, c.status_bit2)
                if getattr(m, "device_id", None) == dev:
                    if isinstance(m, COMMANDS):
                        other.append(f"{type(m).__name__} (CAN id 0x{msg.arbitration_id:03X})")
                    elif isinstance(m, P.Temperature):
                        got[P.MsgId.TEMPERATURE_0 + m.finger] = m
                    elif isinstance(m, (P.Info, P.Serial, P.Status)):
                        got[{P.Info: P.MsgId.INFO, P.Serial: P.MsgId.SERIAL, P.Status: P.MsgId.STATUS}[type(m)]] = m
                continue
            if now >= until or all(w in got for w in wanted):
                return
            if not clock.realtime:
                advance()  # type: ignore[misc]

    try:
        pump(clock.now() + c.listen_s)
        got.clear()
        for _ in range(c.request_retries):
            for w in wanted:
                if w not in got:
                    out = P.encode(P.Request(w, dev))
                    bus.send(out)
                    if logger is not None:
                        out.timestamp = epoch + clock.now()
                        out.is_rx = False
                        out.channel = chan
                        logger.on_message_received(out)
            pump(clock.now() + c.reply_timeout_s)
            if all(w in got for w in wanted):
                break
        missing = [P.MsgId(w).name.lower() for w in wanted if w not in got]
        if missing:
            raise AllegroTimeout(FaultReason.STARTUP_TIMEOUT,
                                 f"no {', '.join(missing)} reply from Allegro device {dev} on {c.can_arg} after "
                                 f"{c.request_retries} request(s) of {c.reply_timeout_s * 1e3:.0f} ms each", clock.now())
        info: P.Info = got[P.MsgId.INFO]  # type: ignore[assignment]
        serial: P.Serial = got[P.MsgId.SERIAL]  # type: ignore[assignment]
        status: P.Status = got[P.MsgId.STATUS]  # type: ignore[assignment]
        temps: list[int] = []
        for f in range(4):
            temps.extend(got[P.MsgId.TEMPERATURE_0 + f].celsius)  # type: ignore[union-attr]
        try:
            scale = P.pwm_full_scale(info.hw_version)
        except Exception:
            scale = 0
        return HandInfo(c.can_arg, dev, info.hw_version, info.fw_version, P.hw_major(info.hw_version), scale,
                        info.side_name, serial.text, info.palm_temperature_c, status, tuple(temps), tuple(other))
    except can.CanError as err:
        raise AllegroBusError(FaultReason.BUS_ERROR, f"CAN bus {c.can_arg} failed: {err}") from err
    finally:
        if logger is not None:
            logger.stop()
        bus.shutdown()  # a bus passed in is owned too
