"""Real time (WallClock): the twin steps in its own thread, the driver's core runs in a
background thread (start_thread). Short runs: they cost wall time."""

from __future__ import annotations

import time
import uuid

import can
import numpy as np
import pytest

from hardware.allegro import AllegroDriver, AllegroDriverConfig, AllegroTimeout, DriverPhase
from hardware.allegro import protocol as P
from hardware.twin.allegro_firmware import FaultInjection, HandTwin
from spider_deploy.clock import SimClock, WallClock
from spider_deploy.errors import DriverError


def shutdown_tail(bus: can.BusABC) -> list[str]:
    host = []
    while (m := bus.recv(0.0)) is not None:
        d = P.decode(m)
        if isinstance(d, (P.SetTorque, P.SetPeriod, P.ServoOff)):
            host.append(d)
    tail = host[-6:]
    assert all(m.pwm == (0, 0, 0, 0) for m in tail[:4])
    return [type(m).__name__ for m in tail]


def test_realtime_thread_tracks_at_333_hz():
    name = f"rt-{uuid.uuid4().hex[:8]}"
    clock = WallClock()
    with HandTwin(name, clock=clock) as twin:
        twin.start_thread()
        # Watchdog at 30 periods and a loose rate: this checks the threading, not the machine.
        # The twin (Python + MuJoCo at 1 kHz) and the driver share one process; on a loaded
        # 2-core CI machine the twin thread stalls for tens of ms now and then.
        with AllegroDriver(AllegroDriverConfig(channel=name, watchdog_periods=30), clock) as drv:
            with pytest.raises(DriverError, match="start_thread needs a real-time"):
                AllegroDriver(AllegroDriverConfig(channel=name), SimClock()).start_thread()
            drv.start_thread()
            with pytest.raises(DriverError, match="thread is running"):
                drv.spin_once()
            q0 = drv.state().q.copy()
            t0 = clock.now()
            while clock.now() - t0 < 0.5:  # stream a moving target from this thread
                q = q0.copy()
                q[1] = q0[1] + 0.4 * (1 - np.cos(np.pi * (clock.now() - t0)))
                drv.set_target(q)
                time.sleep(0.005)
            q[1] = q0[1] + 0.6
            drv.set_target(q)
            time.sleep(0.4)
            s = drv.stats()
            assert drv.fault is None, drv.fault
            assert 0.5 * 1000 / 3 < s.rate_hz < 1.02 * 1000 / 3
            assert s.cycles > 130
            assert abs(q[1] - twin.q()[1]) < 0.03  # reached the new target
        assert drv.phase == DriverPhase.CLOSED


def test_realtime_thread_fault_reraised_and_shutdown_sent():
    name = f"rt-{uuid.uuid4().hex[:8]}"
    clock = WallClock()
    with HandTwin(name, clock=clock, faults=FaultInjection(silent_at=0.3)) as twin, \
            can.Bus(interface="virtual", channel=name) as sniffer:
        twin.start_thread()
        drv = AllegroDriver(AllegroDriverConfig(channel=name), clock)
        drv.open()
        drv.start_thread()
        deadline = clock.now() + 1.5
        while drv.fault is None and clock.now() < deadline:
            time.sleep(0.005)
        assert isinstance(drv.fault, AllegroTimeout)
        assert drv.fault.t - 0.3 < 0.05  # detected within a few periods (plus scheduling)
        with pytest.raises(AllegroTimeout, match="position frames stopped"):
            drv.set_target(drv.state().q)
        drv.close()  # the fault was raised already: not again
        assert shutdown_tail(sniffer)[-2:] == ["SetPeriod", "ServoOff"]


def test_realtime_unseen_thread_fault_raised_by_close():
    name = f"rt-{uuid.uuid4().hex[:8]}"
    clock = WallClock()
    with HandTwin(name, clock=clock, faults=FaultInjection(silent_at=0.2)) as twin:
        twin.start_thread()
        drv = AllegroDriver(AllegroDriverConfig(channel=name), clock).open()
        drv.start_thread()
        time.sleep(0.35)
        with pytest.raises(AllegroTimeout):
            drv.close()


def test_realtime_ctrl_c_sends_shutdown_frames():
    name = f"rt-{uuid.uuid4().hex[:8]}"
    clock = WallClock()
    with HandTwin(name, clock=clock) as twin, can.Bus(interface="virtual", channel=name) as sniffer:
        twin.start_thread()
        drv = AllegroDriver(AllegroDriverConfig(channel=name), clock)
        with pytest.raises(KeyboardInterrupt):
            with drv:
                drv.start_thread()
                time.sleep(0.1)
                raise KeyboardInterrupt
        assert drv.phase == DriverPhase.CLOSED
        assert shutdown_tail(sniffer) == ["SetTorque"] * 4 + ["SetPeriod", "ServoOff"]
