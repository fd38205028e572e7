"""Allegro Hand v4 CAN protocol: encode and decode every message of the v4 table.

CAN 2.0A, 11-bit ids, ``arbitration_id = (msg_id << 2) | device_id`` with ``device_id``
in 0..3. Multi-byte fields are little-endian. Requests are RTR frames.

Every message is a small frozen dataclass carrying its ``device_id``; :func:`encode`
turns one into a :class:`can.Message`, :func:`decode` turns a :class:`can.Message` back.
:func:`decode` never raises for what arrives on a bus: an id outside the table gives
:class:`Unknown`, a known id with a wrong DLC / a wrong frame type / bad bytes gives
:class:`Malformed`, and a CAN error frame gives :class:`ErrorFrame`. The codec is
direction-agnostic (the host's and the hand's frames have distinct ids).

Where the sources disagree both readings are handled:

* set periodic report (0x81): the manual's 6 bytes (position, IMU, temperature periods)
  and some drivers' 8 bytes (plus a status period). :class:`SetPeriod` with
  ``status_ms=None`` encodes to 6 bytes; both lengths decode.
* status bit 2: "temperature throttling" (default) or "internal comm fault"; the
  reading is an argument of :func:`decode` and is kept in :class:`Status`.
* IMU payload: the manual's quaternion w, x, y, z or the drivers' raw roll, pitch, yaw;
  :class:`Imu` keeps the four raw int16 and offers both views.

Servo on/off are sent as data frames with DLC 0; RTR frames on those ids are also
accepted on decode. Request (RTR) frames are accepted with any DLC (the table says 0).

Units: positions in encoder counts (``counts * ALLEGRO_V4_RIGHT.counts_to_rad`` = rad),
torques in PWM duty counts (full scale 1200 on v4, 800 on v3), temperatures in °C,
periods in ms.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import can

from spider_deploy.errors import FormatError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT

__all__ = [
    "FINGER_MSG_IDS",
    "REQUESTABLE",
    "Bit2Reading",
    "Config",
    "ErrorFrame",
    "Imu",
    "Info",
    "Malformed",
    "Message",
    "MsgId",
    "Position",
    "Request",
    "Serial",
    "ServoOff",
    "ServoOn",
    "SetPeriod",
    "SetTorque",
    "Status",
    "StatusBit",
    "Temperature",
    "Unknown",
    "can_id",
    "decode",
    "encode",
    "frame_bits",
    "hw_major",
    "pwm_full_scale",
    "split_id",
]

Bit2Reading = Literal["throttling", "internal_comm_fault"]

INT16_MIN, INT16_MAX = -32768, 32767


class MsgId(enum.IntEnum):
    """Allegro v4 message ids (the CAN id is ``msg_id << 2 | device_id``)."""

    STATUS = 0x10
    POSITION_0 = 0x20
    POSITION_1 = 0x21
    POSITION_2 = 0x22
    POSITION_3 = 0x23
    IMU = 0x30
    TEMPERATURE_0 = 0x38
    TEMPERATURE_1 = 0x39
    TEMPERATURE_2 = 0x3A
    TEMPERATURE_3 = 0x3B
    SERVO_ON = 0x40
    SERVO_OFF = 0x41
    TORQUE_0 = 0x60
    TORQUE_1 = 0x61
    TORQUE_2 = 0x62
    TORQUE_3 = 0x63
    CONFIG = 0x68
    INFO = 0x80
    SET_PERIOD = 0x81
    SERIAL = 0x88


class StatusBit(enum.IntFlag):
    """Bits of the status byte (0x10, and byte 6 of the info reply)."""

    SERVO_ON = 0x01
    JOINT_OVER_TEMPERATURE = 0x02
    BIT2 = 0x04  # temperature throttling, or (some drivers) internal comm fault
    COMM_TIMEOUT = 0x08
    PALM_OVER_TEMPERATURE = 0x10


#: message ids that carry a finger index (base id of finger 0)
FINGER_MSG_IDS = {MsgId.POSITION_0: "position", MsgId.TEMPERATURE_0: "temperature", MsgId.TORQUE_0: "torque"}

#: message ids the hand answers with a reply when sent as an RTR request
REQUESTABLE: frozenset[int] = frozenset(
    {MsgId.INFO, MsgId.SERIAL, MsgId.IMU, MsgId.STATUS}
    | {MsgId.POSITION_0 + f for f in range(4)}
    | {MsgId.TEMPERATURE_0 + f for f in range(4)}
)


def can_id(msg_id: int, device_id: int = 0) -> int:
    """11-bit CAN id of message ``msg_id`` for hand ``device_id`` (0..3)."""
    if not 0 <= device_id <= 3:
        raise FormatError(f"device_id {device_id} out of range 0..3")
    if not 0 <= msg_id <= 0x1FF:
        raise FormatError(f"msg_id 0x{msg_id:X} out of range 0..0x1FF")
    return (msg_id << 2) | device_id


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(msg_id, device_id)`` of an 11-bit CAN id."""
    return arbitration_id >> 2, arbitration_id & 0x3


def hw_major(hw_version: int) -> int:
    """Hand generation from the info reply's hardware version (high byte: 0x0402 -> 4)."""
    return (hw_version >> 8) & 0xFF


def pwm_full_scale(hw_version: int, table: Mapping[str, int] = ALLEGRO_V4_RIGHT.pwm_full_scale) -> int:
    """PWM counts for normalized torque 1.0 of the hand generation in ``hw_version``.

    ``table`` maps ``"v<generation>"`` to the full scale (the spec's: v4 1200, v3 800).

    Raises:
        FormatError: for a generation not in ``table``.
    """
    major = hw_major(hw_version)
    try:
        return int(table[f"v{major}"])
    except KeyError:
        known = ", ".join(f"{k} (0x0{k[1:]}xx) -> {v} PWM" for k, v in sorted(table.items()))
        raise FormatError(f"hardware version 0x{hw_version:04X} (generation {major}) is unknown; known: {known}") from None


# --- messages ---------------------------------------------------------------------------


def _check_finger(finger: int) -> None:
    if not 0 <= finger <= 3:
        raise FormatError(f"finger {finger} out of range 0..3")


def _check_int(name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise FormatError(f"{name} {value!r} out of range {lo}..{hi}")


def _check_4(name: str, values: tuple[int, ...], lo: int, hi: int) -> None:
    if len(values) != 4:
        raise FormatError(f"{name}: expected 4 values, got {len(values)}")
    if all(type(v) is int for v in values) and lo <= min(values) and max(values) <= hi:
        return  # the common case, checked cheaply
    for j, v in enumerate(values):
        _check_int(f"{name}[{j}]", v, lo, hi)


@dataclass(frozen=True, slots=True)
class ServoOn:
    """Host -> hand: enable the joint servos (0x40, DLC 0)."""

    device_id: int = 0


@dataclass(frozen=True, slots=True)
class ServoOff:
    """Host -> hand: disable the joint servos (0x41, DLC 0)."""

    device_id: int = 0


@dataclass(frozen=True, slots=True)
class SetTorque:
    """Host -> hand: PWM duty of joints 0..3 of ``finger`` (0x60 + finger, 4 x int16)."""

    finger: int
    pwm: tuple[int, int, int, int]
    device_id: int = 0


@dataclass(frozen=True, slots=True)
class SetPeriod:
    """Host -> hand: periodic report periods [ms], 0 = off (0x81).

    ``status_ms=None`` is the manual's 6-byte form; an int gives the 8-byte form.
    """

    position_ms: int
    imu_ms: int = 0
    temperature_ms: int = 0
    status_ms: int | None = None
    device_id: int = 0


@dataclass(frozen=True, slots=True)
class Config:
    """Host -> hand: configuration (0x68, 6 bytes).

    ``flags`` byte 0 (which fields to set), ``new_device_id`` byte 1, ``baud`` bytes
    2..5 (RS-485 baud rate, uint32).
    """

    flags: int
    new_device_id: int
    baud: int
    device_id: int = 0


@dataclass(frozen=True, slots=True)
class Info:
    """Hand -> host: reply to the info request (0x80, 7 bytes)."""

    hw_version: int
    fw_version: int
    side: int  # 0 = right
    palm_temperature_c: int
    status: int
    device_id: int = 0

    @property
    def is_right(self) -> bool:
        return self.side == 0

    @property
    def side_name(self) -> str:
        return "right" if self.side == 0 else "left"


@dataclass(frozen=True, slots=True)
class Serial:
    """Hand -> host: serial number, up to 8 ASCII characters (0x88)."""

    text: str
    device_id: int = 0


@dataclass(frozen=True, slots=True)
class Position:
    """Hand -> host: encoder counts of joints 0..3 of ``finger`` (0x20 + finger)."""

    finger: int
    counts: tuple[int, int, int, int]
    device_id: int = 0


@dataclass(frozen=True, slots=True)
class Imu:
    """Hand -> host: IMU (0x30), four raw int16.

    Manual reading: quaternion ``w, x, y, z``; drivers' reading: raw roll, pitch, yaw in
    the first three. The scale is not documented; :meth:`quaternion` normalizes.
    """

    raw: tuple[int, int, int, int]
    device_id: int = 0

    def quaternion(self) -> tuple[float, float, float, float]:
        """Unit quaternion (w, x, y, z) under the manual's reading (identity if all zero)."""
        n = sum(v * v for v in self.raw) ** 0.5
        if n == 0:
            return (1.0, 0.0, 0.0, 0.0)
        w, x, y, z = (v / n for v in self.raw)
        return (w, x, y, z)

    def rpy_raw(self) -> tuple[int, int, int]:
        """Raw roll, pitch, yaw under the public drivers' reading."""
        return (self.raw[0], self.raw[1], self.raw[2])


@dataclass(frozen=True, slots=True)
class Temperature:
    """Hand -> host: temperatures [°C] of joints 0..3 of ``finger`` (0x38 + finger)."""

    finger: int
    celsius: tuple[int, int, int, int]
    device_id: int = 0


@dataclass(frozen=True, slots=True)
class Status:
    """Hand -> host: status byte (0x10) read under ``bit2`` ("throttling" or comm fault)."""

    raw: int
    bit2: Bit2Reading = "throttling"
    device_id: int = 0

    @property
    def servo_on(self) -> bool:
        return bool(self.raw & StatusBit.SERVO_ON)

    @property
    def joint_over_temperature(self) -> bool:
        return bool(self.raw & StatusBit.JOINT_OVER_TEMPERATURE)

    @property
    def throttling(self) -> bool:
        return self.bit2 == "throttling" and bool(self.raw & StatusBit.BIT2)

    @property
    def internal_comm_fault(self) -> bool:
        return self.bit2 == "internal_comm_fault" and bool(self.raw & StatusBit.BIT2)

    @property
    def comm_timeout(self) -> bool:
        return bool(self.raw & StatusBit.COMM_TIMEOUT)

    @property
    def palm_over_temperature(self) -> bool:
        return bool(self.raw & StatusBit.PALM_OVER_TEMPERATURE)

    def names(self) -> tuple[str, ...]:
        """Names of the bits that are set, under this reading of bit 2."""
        out = []
        for name in ("servo_on", "joint_over_temperature", "throttling", "internal_comm_fault",
                     "comm_timeout", "palm_over_temperature"):
            if getattr(self, name):
                out.append(name)
        return tuple(out)


@dataclass(frozen=True, slots=True)
class Request:
    """RTR request for message ``msg_id`` (a member of :data:`REQUESTABLE`)."""

    msg_id: int
    device_id: int = 0


@dataclass(frozen=True, slots=True)
class Unknown:
    """A frame whose id is not in the v4 table (or an extended-id frame)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_remote_frame: bool = False

    @property
    def device_id(self) -> int | None:
        return None


@dataclass(frozen=True, slots=True)
class Malformed:
    """A frame with a known id whose DLC, frame type or bytes do not fit the table."""

    msg_id: int
    device_id: int
    data: bytes
    reason: str

    @property
    def finger(self) -> int | None:
        for base in FINGER_MSG_IDS:
            if base <= self.msg_id <= base + 3:
                return self.msg_id - base
        return None


@dataclass(frozen=True, slots=True)
class ErrorFrame:
    """A CAN error frame seen on the bus."""

    @property
    def device_id(self) -> int | None:
        return None


Message = (ServoOn | ServoOff | SetTorque | SetPeriod | Config | Info | Serial | Position | Imu
           | Temperature | Status | Request | Unknown | Malformed | ErrorFrame)

_S4H = struct.Struct("<4h")
_S3H = struct.Struct("<3H")
_S4HU = struct.Struct("<4H")
_SINFO = struct.Struct("<HHBBB")
_SCONF = struct.Struct("<BBI")


def _msg(arb: int, data: bytes = b"", remote: bool = False) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, is_remote_frame=remote,
                       dlc=len(data), data=data)


def encode(m: Message) -> can.Message:
    """The :class:`can.Message` for host or hand message ``m``.

    Raises:
        FormatError: a field is out of range (names the field, the value and the range).
    """
    dev = getattr(m, "device_id", 0)
    if isinstance(m, SetTorque):
        _check_finger(m.finger)
        _check_4("SetTorque.pwm", m.pwm, INT16_MIN, INT16_MAX)
        return _msg(can_id(MsgId.TORQUE_0 + m.finger, dev), _S4H.pack(*m.pwm))
    if isinstance(m, Position):
        _check_finger(m.finger)
        _check_4("Position.counts", m.counts, INT16_MIN, INT16_MAX)
        return _msg(can_id(MsgId.POSITION_0 + m.finger, dev), _S4H.pack(*m.counts))
    if isinstance(m, Temperature):
        _check_finger(m.finger)
        _check_4("Temperature.celsius", m.celsius, 0, 255)
        return _msg(can_id(MsgId.TEMPERATURE_0 + m.finger, dev), bytes(m.celsius))
    if isinstance(m, Status):
        _check_int("Status.raw", m.raw, 0, 255)
        return _msg(can_id(MsgId.STATUS, dev), bytes([m.raw]))
    if isinstance(m, Request):
        if m.msg_id not in REQUESTABLE:
            raise FormatError(f"Request.msg_id 0x{m.msg_id:X} is not requestable; "
                              f"requestable: {sorted(hex(i) for i in REQUESTABLE)}")
        return _msg(can_id(m.msg_id, dev), b"", remote=True)
    if isinstance(m, ServoOn):
        return _msg(can_id(MsgId.SERVO_ON, dev))
    if isinstance(m, ServoOff):
        return _msg(can_id(MsgId.SERVO_OFF, dev))
    if isinstance(m, SetPeriod):
        names = ("position_ms", "imu_ms", "temperature_ms")
        vals = [m.position_ms, m.imu_ms, m.temperature_ms]
        for n, v in zip(names, vals, strict=True):
            _check_int(f"SetPeriod.{n}", v, 0, 0xFFFF)
        if m.status_ms is None:
            return _msg(can_id(MsgId.SET_PERIOD, dev), _S3H.pack(*vals))
        _check_int("SetPeriod.status_ms", m.status_ms, 0, 0xFFFF)
        return _msg(can_id(MsgId.SET_PERIOD, dev), _S4HU.pack(*vals, m.status_ms))
    if isinstance(m, Config):
        _check_int("Config.flags", m.flags, 0, 255)
        _check_int("Config.new_device_id", m.new_device_id, 0, 3)
        _check_int("Config.baud", m.baud, 0, 0xFFFFFFFF)
        return _msg(can_id(MsgId.CONFIG, dev), _SCONF.pack(m.flags, m.new_device_id, m.baud))
    if isinstance(m, Info):
        _check_int("Info.hw_version", m.hw_version, 0, 0xFFFF)
        _check_int("Info.fw_version", m.fw_version, 0, 0xFFFF)
        _check_int("Info.side", m.side, 0, 255)
        _check_int("Info.palm_temperature_c", m.palm_temperature_c, 0, 255)
        _check_int("Info.status", m.status, 0, 255)
        return _msg(can_id(MsgId.INFO, dev),
                    _SINFO.pack(m.hw_version, m.fw_version, m.side, m.palm_temperature_c, m.status))
    if isinstance(m, Serial):
        try:
            raw = m.text.encode("ascii")
        except UnicodeEncodeError as err:
            raise FormatError(f"Serial.text {m.text!r} is not ASCII") from err
        if len(raw) > 8 or b"\x00" in raw:
            raise FormatError(f"Serial.text {m.text!r}: at most 8 ASCII characters, no NUL")
        return _msg(can_id(MsgId.SERIAL, dev), raw.ljust(8, b"\x00"))
    if isinstance(m, Imu):
        _check_4("Imu.raw", m.raw, INT16_MIN, INT16_MAX)
        return _msg(can_id(MsgId.IMU, dev), _S4H.pack(*m.raw))
    if isinstance(m, Unknown):
        return can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                           is_remote_frame=m.is_remote_frame, dlc=len(m.data), data=m.data)
    if isinstance(m, Malformed):
        return _msg(can_id(m.msg_id, m.device_id), m.data)
    if isinstance(m, ErrorFrame):
        return can.Message(is_error_frame=True)
    raise FormatError(f"cannot encode {type(m).__name__}")


# --- decode -------------------------------------------------------------------------------

# msg id -> (expected data lengths, kind)
_DLC: dict[int, tuple[frozenset[int], str]] = {
    MsgId.STATUS: (frozenset({1}), "status"),
    MsgId.IMU: (frozenset({8}), "imu"),
    MsgId.SERVO_ON: (frozenset({0}), "servo_on"),
    MsgId.SERVO_OFF: (frozenset({0}), "servo_off"),
    MsgId.CONFIG: (frozenset({6}), "config"),
    MsgId.INFO: (frozenset({7}), "info"),
    MsgId.SET_PERIOD: (frozenset({6, 8}), "set_period"),
    MsgId.SERIAL: (frozenset({8}), "serial"),
}
for _f in range(4):
    _DLC[MsgId.POSITION_0 + _f] = (frozenset({8}), "position")
    _DLC[MsgId.TEMPERATURE_0 + _f] = (frozenset({4}), "temperature")
    _DLC[MsgId.TORQUE_0 + _f] = (frozenset({8}), "torque")
del _f


def decode(msg: can.Message, bit2: Bit2Reading = "throttling") -> Message:
    """Decode one received frame. Never raises for bus content.

    Args:
        msg: the frame.
        bit2: reading of status bit 2 ("throttling" or "internal_comm_fault").

    Returns:
        A message dataclass, :class:`Unknown` for an id outside the table,
        :class:`Malformed` for a known id with a wrong DLC / frame type / bytes,
        :class:`ErrorFrame` for a CAN error frame.
    """
    if msg.is_error_frame:
        return ErrorFrame()
    data = bytes(msg.data) if msg.data is not None else b""
    if msg.is_extended_id or msg.arbitration_id > 0x7FF:
        return Unknown(msg.arbitration_id, data, msg.is_extended_id, msg.is_remote_frame)
    mid, dev = msg.arbitration_id >> 2, msg.arbitration_id & 0x3
    entry = _DLC.get(mid)
    if entry is None:
        return Unknown(msg.arbitration_id, data, False, msg.is_remote_frame)
    lengths, kind = entry
    if msg.is_remote_frame:
        if mid in REQUESTABLE:
            return Request(mid, dev)
        if kind == "servo_on":
            return ServoOn(dev)
        if kind == "servo_off":
            return ServoOff(dev)
        return Malformed(mid, dev, data, f"remote frame on non-requestable message 0x{mid:X} ({kind})")
    n = len(data)
    if n not in lengths:
        return Malformed(mid, dev, data, f"{kind}: DLC {n}, expected {'/'.join(map(str, sorted(lengths)))}")
    if kind == "position":
        return Position(mid - MsgId.POSITION_0, _S4H.unpack(data), dev)
    if kind == "torque":
        return SetTorque(mid - MsgId.TORQUE_0, _S4H.unpack(data), dev)
    if kind == "temperature":
        return Temperature(mid - MsgId.TEMPERATURE_0, (data[0], data[1], data[2], data[3]), dev)
    if kind == "status":
        return Status(data[0], bit2, dev)
    if kind == "servo_on":
        return ServoOn(dev)
    if kind == "servo_off":
        return ServoOff(dev)
    if kind == "set_period":
        if n == 6:
            p, i, t = _S3H.unpack(data)
            return SetPeriod(p, i, t, None, dev)
        p, i, t, s = _S4HU.unpack(data)
        return SetPeriod(p, i, t, s, dev)
    if kind == "config":
        flags, new_id, baud = _SCONF.unpack(data)
        if new_id > 3:
            return Malformed(mid, dev, data, f"config: new device id {new_id} out of range 0..3")
        return Config(flags, new_id, baud, dev)
    if kind == "info":
        hw, fw, side, temp, status = _SINFO.unpack(data)
        return Info(hw, fw, side, temp, status, dev)
    if kind == "serial":
        raw = data.rstrip(b"\x00")
        if any(b > 0x7F or b == 0 for b in raw):
            return Malformed(mid, dev, data, "serial: non-ASCII or embedded NUL bytes")
        return Serial(raw.decode("ascii"), dev)
    # kind == "imu"
    return Imu(_S4H.unpack(data), dev)


# --- bits on the wire -------------------------------------------------------------------

def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _to_bits(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def _stuff_count(bits: list[int]) -> int:
    count, run, last = 0, 0, -1
    for b in bits:
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            count += 1
            last, run = 1 - b, 1  # the stuff bit starts a new run of the opposite level
    return count


def frame_bits(msg: can.Message, stuffing: Literal["none", "worst", "exact"] = "none") -> int:
    """Bits a frame occupies on the wire, including 3 bits of interframe space.

    Standard (11-bit) data frame: ``47 + 8 n`` bits without stuffing (SOF, id, RTR, IDE,
    r0, DLC, data, CRC 15, CRC/ACK delimiters, ACK slot, EOF 7, IFS 3). Stuff bits are
    inserted after 5 equal bits in SOF..CRC: ``"worst"`` adds the maximum
    ``(34 + 8 n - 1) // 4``, ``"exact"`` builds the bit stream with its CRC-15 and
    counts them. Extended frames: ``67 + 8 n`` (stuffed region ``54 + 8 n``). Error
    frames: 17 bits (flag, delimiter, IFS). Remote frames carry no data bits.
    """
    if msg.is_error_frame:
        return 17
    n = 0 if msg.is_remote_frame else len(msg.data)
    if msg.is_extended_id:
        region, tail = 54 + 8 * n, 13
    else:
        region, tail = 34 + 8 * n, 13
    if stuffing == "none":
        return region + tail
    if stuffing == "worst":
        return region + tail + (region - 1) // 4
    dlc = msg.dlc if msg.is_remote_frame else n
    rtr = 1 if msg.is_remote_frame else 0
    if msg.is_extended_id:
        aid = msg.arbitration_id
        head = [0] + _to_bits(aid >> 18, 11) + [1, 1] + _to_bits(aid & 0x3FFFF, 18) + [rtr, 0, 0]
    else:
        head = [0] + _to_bits(msg.arbitration_id, 11) + [rtr, 0, 0]
    bits = head + _to_bits(dlc & 0xF, 4)
    if n:
        for byte in bytes(msg.data):
            bits += _to_bits(byte, 8)
    bits += _to_bits(_crc15(bits), 15)
    return region + tail + _stuff_count(bits)
