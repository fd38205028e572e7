"""Every fault the driver must survive or catch, injected by the twin firmware (lockstep):
silence, drops, corruption, delay, unknown ids, error frames, another host, temperatures,
status bits, the hand's comm timeout, a dying bus."""

from __future__ import annotations

import contextlib
import logging
import uuid
from types import SimpleNamespace

import can
import numpy as np
import pytest

from hardware.allegro import (
    AllegroBusError,
    AllegroDriver,
    AllegroDriverConfig,
    AllegroFault,
    AllegroTimeout,
    BusOccupiedError,
    DriverPhase,
    FaultReason,
    SpinStatus,
)
from hardware.allegro import protocol as P
from hardware.twin.allegro_firmware import FaultInjection, FaultyBus, FirmwareConfig, HandTwin
from spider_deploy.clock import SimClock
from spider_deploy.errors import DeviceTimeout, DriverError

PERIOD = 0.003


@contextlib.contextmanager
def rig(*, firmware: FirmwareConfig | None = None, faults: FaultInjection | None = None,
        sniff: bool = False, bus_wrap=None, **cfg):
    name = f"f-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    twin = HandTwin(name, clock=clock, firmware=firmware or FirmwareConfig(), faults=faults or FaultInjection())
    sniffer = can.Bus(interface="virtual", channel=name) if sniff else None
    bus = None
    if bus_wrap is not None:
        bus = bus_wrap(can.Bus(interface="virtual", channel=name), clock)
    drv = AllegroDriver(AllegroDriverConfig(channel=name, **cfg), clock, advance=twin.step, bus=bus)
    try:
        drv.open()
        yield SimpleNamespace(clock=clock, twin=twin, drv=drv, sniffer=sniffer, name=name)
    finally:
        drv.close(raise_fault=False)
        twin.close()
        if sniffer is not None:
            sniffer.shutdown()


def run(r, seconds: float, each=None) -> list[SpinStatus]:
    out = []

    def after() -> None:
        if each is not None:
            each()
        out.append(r.drv.spin_once())
    r.twin.run(seconds, after)
    return out


def drain(bus: can.BusABC) -> list[tuple[float, object]]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(P.decode(m))
    return out


def wiggle(r):
    """A moving target on the index finger, so that the loop has work to do."""
    q0 = r.drv.state().q.copy()
    t0 = r.clock.now()

    def each() -> None:
        q = q0.copy()
        q[1] += 0.3 * (1 - np.cos(2 * np.pi * (r.clock.now() - t0)))
        r.drv.set_target(q)
    return each


# --- silence -------------------------------------------------------------------------------

def test_silence_faults_within_4_periods_and_zeroes_torque():
    silent_at = 0.1005  # between two broadcasts
    with rig(faults=FaultInjection(silent_at=silent_at), sniff=True) as r:
        statuses = []
        t_fault = None
        drain(r.sniffer)
        while r.clock.now() < 0.2:
            r.twin.step()
            statuses.append(r.drv.spin_once())
            if statuses[-1] == SpinStatus.FAULT and t_fault is None:
                t_fault = r.clock.now()
        assert t_fault is not None
        last_broadcast = 0.099  # broadcasts every 3 ms from the set-period time (t = 0.033 s)
        assert t_fault - last_broadcast <= 4 * PERIOD + 1e-9, t_fault
        assert t_fault - silent_at < 4 * PERIOD
        fault = r.drv.fault
        assert isinstance(fault, AllegroTimeout) and isinstance(fault, DeviceTimeout)
        assert fault.reason == FaultReason.POSITION_TIMEOUT and "position frames stopped" in str(fault)
        assert r.drv.phase == DriverPhase.FAULT
        # zero torque then servo off were sent at the fault
        msgs = drain(r.sniffer)
        host = [m for m in msgs if isinstance(m, (P.SetTorque, P.ServoOff, P.SetPeriod))]
        assert [type(m).__name__ for m in host[-6:]] == ["SetTorque"] * 4 + ["SetPeriod", "ServoOff"]
        assert all(m.pwm == (0, 0, 0, 0) for m in host[-6:-2])
        r.twin.step()
        assert not r.twin.firmware.servo_on
        # the caller gets a clear error on the next command
        with pytest.raises(AllegroTimeout, match="finger position frames stopped"):
            r.drv.set_target(r.drv.state().q)
        assert r.drv.spin_once() == SpinStatus.FAULT


def test_one_finger_silent_faults_naming_the_finger():
    # from t = 0.1 s the thumb's encoders read an impossible 2.66 rad on joint 0: every
    # thumb frame is rejected, the other fingers flow; the watchdog names the thumb
    class BrokenThumb:
        def __init__(self, plant, clock):
            self.plant, self.clock, self.joint_names = plant, clock, plant.joint_names

        def q(self):
            q = self.plant.q()
            if self.clock.now() > 0.1:
                q[12] = 30000 * 8.876e-5
            return q

        def qd(self):
            return self.plant.qd()

        def apply_torque(self, tau):
            self.plant.apply_torque(tau)

    with rig() as r:
        r.twin.firmware.plant = BrokenThumb(r.twin.plant, r.clock)
        run(r, 0.2)
        assert isinstance(r.drv.fault, AllegroTimeout) and "thumb finger" in str(r.drv.fault)
        assert r.drv.stats().implausible >= 3


# --- drops, corruption, delay ------------------------------------------------------------------

def test_one_percent_drops_do_not_fault_and_are_counted():
    with rig(faults=FaultInjection(seed=7, drop_fraction=0.01, start_at=0.1)) as r:
        statuses = run(r, 3.0, wiggle(r))
        assert SpinStatus.FAULT not in statuses and r.drv.fault is None
        s, fw = r.drv.stats(), r.twin.firmware.stats
        assert fw.dropped_position > 20  # ~1 % of 4000 frames
        assert s.dropped_frames == fw.dropped_position
        assert 0 < s.incomplete_cycles <= fw.dropped_position
        assert s.cycles >= 1000 - s.incomplete_cycles - 20


def test_corrupt_frames_rejected_and_counted():
    with rig(faults=FaultInjection(seed=11, corrupt_fraction=0.02, start_at=0.1)) as r:
        statuses = run(r, 1.5, wiggle(r))
        assert SpinStatus.FAULT not in statuses, r.drv.fault
        s, fw = r.drv.stats(), r.twin.firmware.stats
        assert fw.corrupted > 20
        assert s.corrupt == fw.corrupted  # every corrupted frame detected, nothing else flagged
        assert s.malformed > 0 and s.implausible > 0  # both kinds: wrong DLC, impossible jump
        assert s.dropped_frames == 0  # a rejected frame is not counted as missing
        # the loop never used a corrupt position: the hand stayed on its trajectory
        assert np.abs(r.drv.state().q - r.twin.q()).max() < 0.02


def test_delay_and_jitter_measured_without_fault():
    # frames delayed by 1..3 ms (delivered on the twin's 1 ms steps)
    with rig(faults=FaultInjection(seed=2, delay_s=0.001, delay_jitter_s=0.002, start_at=0.1)) as r:
        run(r, 1.0, wiggle(r))
        s = r.drv.stats()
        assert r.drv.fault is None
        # a cycle completes with its latest frame: cycle delay 2 or 3 ms -> intervals 2..4 ms
        assert s.jitter_p99 == pytest.approx(0.001, abs=1e-6)
        assert s.jitter_max <= 0.003 + 1e-6  # one 6 ms interval at the onset of the delay (t = 0.1 s)
        assert s.interval_p50 == pytest.approx(PERIOD, abs=1e-6)
        assert s.rate_hz == pytest.approx(333.3, rel=0.01)
        assert np.abs(r.drv.state().q - r.twin.q()).max() < 0.02


# --- unknown ids, error frames ------------------------------------------------------------------

def test_unknown_ids_logged_and_counted(caplog):
    with caplog.at_level(logging.WARNING, logger="hardware.allegro.driver"):
        with rig(faults=FaultInjection(unknown_id_period_s=0.01, start_at=0.05)) as r:
            run(r, 0.3)
            s = r.drv.stats()
            assert r.drv.fault is None
            assert set(s.unknown_ids) == {0x7F0, 0x3FC, 0x013}
            assert s.unknown_frames == r.twin.firmware.stats.unknown_injected > 20
    warnings = [rec.getMessage() for rec in caplog.records if "unknown CAN id" in rec.getMessage()]
    assert len(warnings) == 3  # once per id, then only counted
    assert any("0x7F0" in w for w in warnings)


def test_error_frame_counted_not_fatal():
    with rig(faults=FaultInjection(error_frame_at=0.1)) as r:
        run(r, 0.2)
        assert r.drv.fault is None and r.drv.stats().error_frames == 1


def test_other_device_ids_ignored():
    with rig() as r:
        with can.Bus(interface="virtual", channel=r.name) as other:
            for f in range(4):  # another hand (device 2) broadcasting on the same bus
                other.send(P.encode(P.Position(f, (30000, 0, 0, 0), device_id=2)))
            other.send(P.encode(P.SetTorque(0, (100, 0, 0, 0), device_id=2)))
            run(r, 0.02)
        assert r.drv.fault is None and r.drv.stats().foreign_device_frames == 5


# --- another driver ---------------------------------------------------------------------------------

def test_another_driver_detected_at_startup():
    with rig() as a:
        clock = a.clock
        b = AllegroDriver(AllegroDriverConfig(channel=a.name), clock,
                          advance=lambda: (a.twin.step(), a.drv.spin_once()))
        with pytest.raises(BusOccupiedError, match="another host is driving Allegro device 0") as ei:
            b.open()
        assert ei.value.reason == FaultReason.ANOTHER_DRIVER and "SetTorque" in str(ei.value)
        assert b.phase == DriverPhase.CLOSED
        # the refused driver sent nothing to the hand: the first driver runs on
        run(a, 0.1)
        assert a.drv.fault is None and a.twin.firmware.servo_on


def test_another_host_appearing_while_running_faults():
    with rig() as r:
        with can.Bus(interface="virtual", channel=r.name) as rogue:
            run(r, 0.03)
            rogue.send(P.encode(P.SetTorque(2, (500, 0, 0, 0))))
            run(r, 0.01)
        assert isinstance(r.drv.fault, BusOccupiedError) and "while this driver runs" in str(r.drv.fault)


# --- temperatures and status bits -------------------------------------------------------------------

def test_temperature_throttling_surfaced(caplog):
    fw_cfg = FirmwareConfig(initial_temperature_c=62.0)  # above the 60 °C throttle threshold
    with caplog.at_level(logging.WARNING, logger="hardware.allegro.driver"):
        with rig(firmware=fw_cfg) as r:
            q = r.drv.state().q.copy()
            q[1] = 1.2
            r.drv.set_target(q)
            run(r, 0.2)
            st, s = r.drv.state(), r.drv.stats()
            assert r.drv.fault is None
            assert st.throttling and st.status.throttling and s.throttle_events == 1
            assert np.nanmin(st.temperatures_c) >= 60
            fw = r.twin.firmware
            assert fw.applied_torque[1] == pytest.approx(0.5 * st.pwm[1] / 1200 * 0.7, rel=1e-6)  # torque halved
    assert any("throttling" in rec.getMessage() for rec in caplog.records)


def test_heating_leads_to_throttling_bit():
    """The thermal model: joints holding the fingers against gravity heat up; the hand throttles."""
    fw_cfg = FirmwareConfig(ambient_c=55.0, thermal_time_constant_s=0.5, heating_c_at_full=2000.0)
    with rig(firmware=fw_cfg, temperature_fault_c=120.0) as r:
        assert not r.drv.state().throttling
        for _ in range(20):
            run(r, 0.1)
            if r.drv.state().throttling:
                break
        assert r.drv.state().throttling and r.drv.fault is None
        fw = r.twin.firmware
        hot = fw.temperature > fw.config.throttle_c
        assert hot.any() and not hot.all()  # only the loaded joints
        assert np.all(fw.temperature[~hot] < 60)


def test_driver_temperature_limit_faults():
    with rig(firmware=FirmwareConfig(initial_temperature_c=50.0), temperature_fault_c=45.0) as r:
        run(r, 0.2)
        assert isinstance(r.drv.fault, AllegroFault) and r.drv.fault.reason == FaultReason.TEMPERATURE_LIMIT
        assert "exceeds limit 45" in str(r.drv.fault)


@pytest.mark.parametrize("raw,reason,bit2", [
    (0x01 | 0x02, FaultReason.JOINT_OVER_TEMPERATURE, "throttling"),
    (0x01 | 0x08, FaultReason.COMM_TIMEOUT, "throttling"),
    (0x01 | 0x10, FaultReason.PALM_OVER_TEMPERATURE, "throttling"),
    (0x00, FaultReason.SERVO_OFF, "throttling"),
    (0x01 | 0x04, FaultReason.INTERNAL_COMM_FAULT, "internal_comm_fault"),
])
def test_status_bits_fault(raw, reason, bit2):
    with rig(status_bit2=bit2) as r:
        run(r, 0.1)
        assert r.drv.fault is None
        with can.Bus(interface="virtual", channel=r.name) as hand_side:
            hand_side.send(P.encode(P.Status(raw)))  # as if the hand reported it
            run(r, 0.005)
        assert isinstance(r.drv.fault, AllegroFault) and r.drv.fault.reason == reason


def test_hand_comm_timeout_when_torque_frames_stop():
    """Firmware: no torque frames for > comm_timeout_s -> zero torque and status bit 3;
    the driver, once it spins again, sees the bit and faults."""
    with rig(set_period_dlc=8, status_period_ms=5, firmware=FirmwareConfig(comm_timeout_s=0.02)) as r:
        run(r, 0.05)
        r.twin.step(40)  # the host stalls for 40 ms: no spin, no torque frames
        fw = r.twin.firmware
        assert fw.stats.comm_timeouts == 4 and np.all(fw.applied_torque == 0.0)
        assert fw.status_byte() & P.StatusBit.COMM_TIMEOUT
        r.drv.spin_once()
        assert isinstance(r.drv.fault, AllegroFault) and r.drv.fault.reason == FaultReason.COMM_TIMEOUT


# --- a dying bus ------------------------------------------------------------------------------------

@pytest.mark.parametrize("ops", [("send",), ("recv",)])
def test_bus_error_faults(ops):
    wrap = lambda inner, clock: FaultyBus(inner, clock, fail_at=0.1, ops=ops)  # noqa: E731
    with rig(bus_wrap=wrap) as r:
        statuses = run(r, 0.15)
        assert SpinStatus.FAULT in statuses
        assert isinstance(r.drv.fault, AllegroBusError) and "injected bus error" in str(r.drv.fault)
        assert isinstance(r.drv.fault.__cause__, can.CanError)
        with pytest.raises(AllegroBusError):
            r.drv.hold()
        r.drv.close(raise_fault=False)  # shutdown frames fail on a dead bus: logged, no hang
        assert r.drv.phase == DriverPhase.CLOSED


def test_startup_over_lossy_bus_retries_requests():
    # 60 % of the hand's frames lost from the start: info/serial requests are retried
    with rig(faults=FaultInjection(seed=5, drop_fraction=0.6), request_retries=10, position_wait_s=0.5,
             watchdog_periods=50) as r:
        assert r.drv.running and r.drv.info is not None


def test_fault_is_a_driver_error_with_reason_and_time():
    with rig(faults=FaultInjection(silent_at=0.1)) as r:
        run(r, 0.2)
        f = r.drv.fault
        assert isinstance(f, DriverError) and f.reason == FaultReason.POSITION_TIMEOUT
        assert 0.1 < f.t < 0.1 + 4 * PERIOD


def test_enobufs_fault_gives_the_txqueuelen_hint():
    class FullQueue(FaultyBus):
        def send(self, msg, timeout=None):
            if self._failing("send"):
                raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available", 105)
            self.inner.send(msg, timeout)

    wrap = lambda inner, clock: FullQueue(inner, clock, fail_at=0.1, ops=("send",))  # noqa: E731
    with rig(bus_wrap=wrap) as r:
        run(r, 0.12)
        assert isinstance(r.drv.fault, AllegroBusError) and "txqueuelen" in str(r.drv.fault)
