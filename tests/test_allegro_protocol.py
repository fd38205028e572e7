"""Allegro v4 CAN codec: golden frames from HARDWARE.md, the id table, both readings of the
disputed fields, bad frames reported (never raised), encode -> decode round trips."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware.allegro import protocol as P
from spider_deploy.errors import FormatError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT


def frame(arb: int, hexdata: str = "", remote: bool = False, extended: bool = False) -> can.Message:
    data = bytes.fromhex(hexdata)
    return can.Message(arbitration_id=arb, data=data, dlc=len(data), is_remote_frame=remote,
                       is_extended_id=extended)


# --- golden frames (real captures, HARDWARE.md) -----------------------------------------

def test_golden_torque_frame():
    m = P.decode(frame(0x180, "02 00 CB 00 42 00 25 00"))
    assert m == P.SetTorque(0, (2, 203, 66, 37), 0)
    out = P.encode(m)
    assert out.arbitration_id == 0x180 and not out.is_extended_id and not out.is_remote_frame
    assert bytes(out.data) == bytes.fromhex("02 00 CB 00 42 00 25 00") and out.dlc == 8


def test_golden_info_reply():
    m = P.decode(frame(0x200, "02 04 06 04 00 3C 05"))
    assert m == P.Info(hw_version=0x0402, fw_version=0x0406, side=0, palm_temperature_c=60, status=0x05, device_id=0)
    assert m.is_right and m.side_name == "right"
    assert P.hw_major(m.hw_version) == 4 and P.pwm_full_scale(m.hw_version) == 1200
    assert bytes(P.encode(m).data) == bytes.fromhex("02 04 06 04 00 3C 05")
    # status 0x05: servo on + bit 2, under both readings of bit 2
    s = P.Status(m.status, "throttling")
    assert s.servo_on and s.throttling and not s.internal_comm_fault and not s.comm_timeout
    s2 = P.Status(m.status, "internal_comm_fault")
    assert s2.servo_on and s2.internal_comm_fault and not s2.throttling
    assert s2.names() == ("servo_on", "internal_comm_fault")


def test_pwm_scale_by_generation():
    assert P.pwm_full_scale(0x0402) == 1200
    assert P.pwm_full_scale(0x0300) == 800
    with pytest.raises(FormatError, match="0x0502"):
        P.pwm_full_scale(0x0502)


def test_position_scale_is_the_drivers():
    assert ALLEGRO_V4_RIGHT.counts_to_rad == pytest.approx(8.876e-5, rel=1e-3)
    assert ALLEGRO_V4_RIGHT.counts_to_rad == pytest.approx(333.3 / 65536 * math.pi / 180)


# --- the id table ------------------------------------------------------------------------

TABLE_DEV0 = {  # message -> CAN id for device 0, from the HARDWARE.md table
    P.ServoOn(): 0x100, P.ServoOff(): 0x104,
    P.SetTorque(0, (0, 0, 0, 0)): 0x180, P.SetTorque(1, (0, 0, 0, 0)): 0x184,
    P.SetTorque(2, (0, 0, 0, 0)): 0x188, P.SetTorque(3, (0, 0, 0, 0)): 0x18C,
    P.SetPeriod(3, 0, 0): 0x204, P.Config(1, 0, 0): 0x1A0,
    P.Info(0x0402, 0x0406, 0, 30, 0): 0x200, P.Serial("ABC"): 0x220,
    P.Position(0, (0, 0, 0, 0)): 0x080, P.Position(1, (0, 0, 0, 0)): 0x084,
    P.Position(2, (0, 0, 0, 0)): 0x088, P.Position(3, (0, 0, 0, 0)): 0x08C,
    P.Imu((0, 0, 0, 0)): 0x0C0, P.Temperature(0, (0, 0, 0, 0)): 0x0E0,
    P.Temperature(3, (0, 0, 0, 0)): 0x0EC, P.Status(0): 0x040,
}


@pytest.mark.parametrize("m,arb", list(TABLE_DEV0.items()), ids=lambda v: type(v).__name__ if not isinstance(v, int) else hex(v))
def test_id_table_device_0(m, arb):
    assert P.encode(m).arbitration_id == arb


@pytest.mark.parametrize("dev", [1, 2, 3])
def test_id_scheme_device_ids(dev):
    for m, arb in TABLE_DEV0.items():
        md = type(m)(**{**{f: getattr(m, f) for f in m.__dataclass_fields__}, "device_id": dev})
        msg = P.encode(md)
        assert msg.arbitration_id == arb | dev
        assert P.split_id(msg.arbitration_id) == (arb >> 2, dev)
        assert P.decode(msg).device_id == dev


def test_dlc_per_table():
    expected = {P.ServoOn: 0, P.ServoOff: 0, P.SetTorque: 8, P.Config: 6, P.Info: 7, P.Serial: 8,
                P.Position: 8, P.Imu: 8, P.Temperature: 4, P.Status: 1}
    for m in TABLE_DEV0:
        if type(m) in expected:
            assert P.encode(m).dlc == expected[type(m)], type(m).__name__


def test_requests_are_rtr_dlc0():
    for mid in P.REQUESTABLE:
        msg = P.encode(P.Request(mid, 2))
        assert msg.is_remote_frame and msg.dlc == 0 and msg.arbitration_id == (mid << 2) | 2
        assert P.decode(msg) == P.Request(mid, 2)
    with pytest.raises(FormatError, match="not requestable"):
        P.encode(P.Request(P.MsgId.TORQUE_0))


# --- both readings of disputed fields -------------------------------------------------------

def test_set_period_6_and_8_bytes():
    m6 = P.decode(frame(0x204, "03 00 00 00 64 00"))
    assert m6 == P.SetPeriod(3, 0, 100, None, 0)
    m8 = P.decode(frame(0x204, "03 00 00 00 64 00 32 00"))
    assert m8 == P.SetPeriod(3, 0, 100, 50, 0)
    assert P.encode(P.SetPeriod(3, 0, 100)).dlc == 6
    assert P.encode(P.SetPeriod(3, 0, 100, 50)).dlc == 8
    bad = P.decode(frame(0x204, "03 00 00 00"))
    assert isinstance(bad, P.Malformed) and "DLC 4" in bad.reason


def test_imu_both_readings():
    m = P.decode(frame(0x0C0, "00 40 00 00 00 00 00 00"))
    assert m == P.Imu((16384, 0, 0, 0))
    assert m.quaternion() == (1.0, 0.0, 0.0, 0.0)
    assert m.rpy_raw() == (16384, 0, 0)


def test_temperature_unsigned():
    m = P.decode(frame(0x0E4, "1E FF 80 00"))
    assert m == P.Temperature(1, (30, 255, 128, 0))


# --- never crash on bus content --------------------------------------------------------------

def test_unknown_ids_reported():
    for arb in (0x7F0, 0x3FC, 0x013, 0x000):
        m = P.decode(frame(arb, "DE AD"))
        assert isinstance(m, P.Unknown) and m.arbitration_id == arb and m.data == b"\xde\xad"
    ext = P.decode(frame(0x180, "00" * 8, extended=True))
    assert isinstance(ext, P.Unknown) and ext.is_extended_id


def test_malformed_reported():
    short = P.decode(frame(0x084, "01 02 03"))
    assert isinstance(short, P.Malformed) and short.finger == 1 and short.device_id == 0
    rtr_torque = P.decode(frame(0x180, remote=True))
    assert isinstance(rtr_torque, P.Malformed) and "remote" in rtr_torque.reason
    bad_serial = P.decode(frame(0x220, "41 42 FF 00 00 00 00 00"))
    assert isinstance(bad_serial, P.Malformed)
    bad_cfg = P.decode(frame(0x1A0, "01 07 00 00 00 00"))
    assert isinstance(bad_cfg, P.Malformed) and "device id 7" in bad_cfg.reason
    assert isinstance(P.decode(can.Message(is_error_frame=True)), P.ErrorFrame)


@settings(max_examples=400, deadline=None)
@given(arb=st.integers(0, 0x7FF), data=st.binary(max_size=8), remote=st.booleans(), ext=st.booleans(),
       bit2=st.sampled_from(["throttling", "internal_comm_fault"]))
def test_decode_never_raises(arb, data, remote, ext, bit2):
    msg = can.Message(arbitration_id=arb, data=b"" if remote else data, dlc=0 if remote else len(data),
                      is_remote_frame=remote, is_extended_id=ext)
    m = P.decode(msg, bit2)
    assert m is not None


def test_encode_validates():
    with pytest.raises(FormatError, match=r"pwm\[2\] 40000"):
        P.encode(P.SetTorque(0, (0, 0, 40000, 0)))
    with pytest.raises(FormatError, match="finger 4"):
        P.encode(P.Position(4, (0, 0, 0, 0)))
    with pytest.raises(FormatError, match="device_id 5"):
        P.encode(P.ServoOn(5))
    with pytest.raises(FormatError, match="ASCII"):
        P.encode(P.Serial("é"))
    with pytest.raises(FormatError, match="at most 8"):
        P.encode(P.Serial("123456789"))


# --- round trips -----------------------------------------------------------------------------

i16 = st.integers(-32768, 32767)
u8 = st.integers(0, 255)
u16 = st.integers(0, 0xFFFF)
dev = st.integers(0, 3)
finger = st.integers(0, 3)
four = lambda s: st.tuples(s, s, s, s)  # noqa: E731

MESSAGES = st.one_of(
    st.builds(P.ServoOn, dev), st.builds(P.ServoOff, dev),
    st.builds(P.SetTorque, finger, four(i16), dev),
    st.builds(P.SetPeriod, u16, u16, u16, st.none() | u16, dev),
    st.builds(P.Config, u8, st.integers(0, 3), st.integers(0, 0xFFFFFFFF), dev),
    st.builds(P.Info, u16, u16, u8, u8, u8, dev),
    st.builds(P.Serial, st.text(st.characters(min_codepoint=1, max_codepoint=127), max_size=8), dev),
    st.builds(P.Position, finger, four(i16), dev),
    st.builds(P.Imu, four(i16), dev),
    st.builds(P.Temperature, finger, four(u8), dev),
    st.builds(P.Status, u8, st.just("throttling"), dev),
    st.builds(P.Request, st.sampled_from(sorted(P.REQUESTABLE)), dev),
)


@settings(max_examples=600, deadline=None)
@given(m=MESSAGES)
def test_round_trip(m):
    msg = P.encode(m)
    assert msg.dlc <= 8 and msg.arbitration_id <= 0x7FF
    assert P.decode(msg) == m


@settings(max_examples=100, deadline=None)
@given(raw=u8, d=dev)
def test_status_round_trip_comm_fault_reading(raw, d):
    m = P.Status(raw, "internal_comm_fault", d)
    assert P.decode(P.encode(m), "internal_comm_fault") == m
    assert m.internal_comm_fault == bool(raw & 0x04) and not m.throttling


# --- bits on the wire --------------------------------------------------------------------------

def test_frame_bits_nominal_and_worst():
    torque = P.encode(P.SetTorque(0, (2, 203, 66, 37)))
    assert P.frame_bits(torque) == 111  # 47 + 64
    assert P.frame_bits(torque, "worst") == 111 + 24
    req = P.encode(P.Request(P.MsgId.INFO))
    assert P.frame_bits(req) == 47
    assert P.frame_bits(can.Message(is_error_frame=True)) == 17


@settings(max_examples=200, deadline=None)
@given(arb=st.integers(0, 0x7FF), data=st.binary(max_size=8))
def test_frame_bits_exact_between_bounds(arb, data):
    msg = can.Message(arbitration_id=arb, data=data, dlc=len(data), is_extended_id=False)
    exact = P.frame_bits(msg, "exact")
    assert P.frame_bits(msg) <= exact <= P.frame_bits(msg, "worst")


@settings(max_examples=200, deadline=None)
@given(bits=st.lists(st.integers(0, 1), min_size=1, max_size=100))
def test_crc15_residue_zero(bits):
    crc = P._crc15(bits)
    assert P._crc15(bits + P._to_bits(crc, 15)) == 0


def test_stuffing_all_zero_frame():
    # id 0, DLC 0 data frame: SOF + 11 zero id bits + RTR/IDE/r0 zeros + DLC zeros = 19 zeros
    # -> a stuff bit after every 5 equal bits
    msg = can.Message(arbitration_id=0, data=b"", dlc=0, is_extended_id=False)
    bits = [0] * 19 + P._to_bits(P._crc15([0] * 19), 15)
    assert P._stuff_count([0] * 19) == 3  # a stuff bit after zeros 5, 10 and 15
    assert P.frame_bits(msg, "exact") == 47 + P._stuff_count(bits)
