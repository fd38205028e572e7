"""Self-test of the leak fixture (tests/conftest.py): a test that leaves a CAN bus or a
thread open fails, including an Allegro driver that is never closed. The project's
conftest is run on deliberately leaking tests in a child pytest session."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import can
import pytest

CONFTEST = pathlib.Path(__file__).with_name("conftest.py")

LEAKY = '''
import threading, time, uuid
import can
import pytest

KEEP = []  # what a careless caller keeps a reference to

def test_leaks_bus():
    KEEP.append(can.Bus(interface="virtual", channel="leak-bus"))

def test_leaks_thread():
    threading.Thread(target=time.sleep, args=(3.0,), name="leaky-thread", daemon=True).start()

def test_leaks_driver():
    from hardware.allegro import AllegroDriver, AllegroDriverConfig
    from hardware.twin.allegro_firmware import HandTwin
    from spider_deploy.clock import WallClock
    name = f"leak-{uuid.uuid4().hex[:6]}"
    clock = WallClock()
    twin = HandTwin(name, clock=clock)
    twin.start_thread()
    drv = AllegroDriver(AllegroDriverConfig(channel=name, watchdog_periods=1000), clock).open()
    drv.start_thread()
    KEEP.append((twin, drv))  # neither closed

def test_clean():
    bus = can.Bus(interface="virtual", channel="clean")
    bus.shutdown()
    t = threading.Thread(target=time.sleep, args=(0.01,))
    t.start()
    t.join()

@pytest.mark.allow_leaks
def test_allowed_leak():
    KEEP.append(can.Bus(interface="virtual", channel="allowed"))

def test_zz_cleanup():
    KEEP[-1].shutdown()  # the allowed leak, so that the child exits cleanly
'''


def test_leak_fixture_fails_leaking_tests(tmp_path):
    (tmp_path / "conftest.py").write_text(CONFTEST.read_text())
    (tmp_path / "test_leaky.py").write_text(LEAKY)
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(tmp_path),
                        str(tmp_path / "test_leaky.py")], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    assert "6 passed, 3 errors" in out, out  # the fixture fails them at teardown
    for name in ("test_leaks_bus", "test_leaks_thread", "test_leaks_driver"):
        assert f"ERROR test_leaky.py::{name}" in out, out
    assert "test left 1 CAN bus(es) open: ['Virtual bus channel leak-bus']" in out
    assert "test leaked thread(s): ['leaky-thread']" in out
    # the unclosed driver and twin: both threads and both buses are reported
    assert "['allegro-twin', 'allegro-driver-leak-" in out and "test left 2 CAN bus(es) open" in out
    assert "Traceback" not in out


@pytest.mark.allow_leaks
def test_bus_tracker_sees_open_buses():
    """In this session too: the fixture's tracker holds every bus opened, until shut down."""
    conftest = sys.modules.get("conftest") or pytest.importorskip("conftest")
    bus = can.Bus(interface="virtual", channel="tracked")
    try:
        assert bus in set(conftest._open_buses) and not bus._is_shutdown
    finally:
        bus.shutdown()
    assert bus._is_shutdown
