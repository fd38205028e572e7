"""Shared fixtures. Every test fails if it leaks a thread or leaves a python-can bus open."""

from __future__ import annotations

import os
import pathlib
import threading
import time
import weakref

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = (REPO.parent / "shared").resolve()
SHARED_DEMOS = SHARED / "demos"
DEXMV = SHARED_DEMOS / "dexmv_mustard.npz"


def _menagerie_root() -> pathlib.Path | None:
    env = os.environ.get("MENAGERIE_ROOT")
    if env and pathlib.Path(env).is_dir():
        return pathlib.Path(env)
    cand = SHARED / "menagerie"
    return cand if cand.is_dir() else None


@pytest.fixture(scope="session")
def menagerie_root() -> pathlib.Path:
    root = _menagerie_root()
    if root is None:
        pytest.skip("Menagerie reference models not found: set MENAGERIE_ROOT or provide ../shared/menagerie")
    os.environ["MENAGERIE_ROOT"] = str(root)
    return root


@pytest.fixture(scope="session")
def dexmv_path() -> pathlib.Path:
    if not DEXMV.is_file():
        pytest.skip(f"shared demo not found at {DEXMV}")
    return DEXMV


# --- leak detection ---------------------------------------------------------------------

_open_buses: weakref.WeakSet = weakref.WeakSet()


def _install_bus_tracker() -> None:
    try:
        import can
    except ImportError:  # pragma: no cover
        return
    if getattr(can.BusABC, "_spider_tracked", False):
        return
    orig_init = can.BusABC.__init__

    def tracked_init(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        orig_init(self, *args, **kwargs)
        _open_buses.add(self)

    can.BusABC.__init__ = tracked_init  # type: ignore[method-assign]
    can.BusABC._spider_tracked = True  # type: ignore[attr-defined]


_install_bus_tracker()


@pytest.fixture(autouse=True)
def no_leaks(request):
    """Fail the test if it leaves a thread running or a CAN bus not shut down."""
    before = set(threading.enumerate())
    buses_before = set(_open_buses)
    yield
    if request.node.get_closest_marker("allow_leaks"):
        return
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    open_buses = [b for b in list(_open_buses) if b not in buses_before and not getattr(b, "_is_shutdown", True)]
    for b in open_buses:
        try:
            b.shutdown()
        except Exception:
            pass
    msgs = []
    if leaked:
        msgs.append(f"test leaked thread(s): {[t.name for t in leaked]}")
    if open_buses:
        msgs.append(f"test left {len(open_buses)} CAN bus(es) open: {[getattr(b, 'channel_info', b) for b in open_buses]}")
    if msgs:
        pytest.fail("; ".join(msgs))


def pytest_configure(config):
    config.addinivalue_line("markers", "allow_leaks: the test deliberately leaks (leak fixture self-test only)")
