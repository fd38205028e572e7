"""The Allegro's CAN bus: opening it, the CAN log's channel, and the read-only query.

:func:`open_bus` (python-can, named by an :class:`~hardware.allegro.config.AllegroDriverConfig`),
:func:`log_channel` (the channel a CAN log can store), :func:`read_hand_info` (info,
serial, temperatures and status, changing nothing on the hand). Re-exported by
:mod:`hardware.allegro.driver`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import can

from hardware.allegro import protocol as P
from hardware.allegro.config import AllegroDriverConfig
from hardware.allegro.records import AllegroBusError, AllegroTimeout, FaultReason, HandInfo
from spider_deploy.clock import Clock
from spider_deploy.errors import ConfigError

__all__ = ["COMMANDS", "log_channel", "open_bus", "read_hand_info"]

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
