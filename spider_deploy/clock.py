"""One clock abstraction: wall clock on the robot, simulated time in a lockstep dry-run.

Every timed component (streamer, Allegro driver watchdog, twin firmware broadcasts) reads
time only through a :class:`Clock`. In lockstep the twin owns a :class:`SimClock` and
advances it as it steps; nothing sleeps, so runs are deterministic and faster than real
time. On the robot, and in a real-time dry-run, :class:`WallClock` is monotonic time.

Threading: ``now()`` may be called from any thread. ``SimClock.advance`` is called only by
the owner of simulated time (the twin).
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "SimClock", "WallClock"]


@runtime_checkable
class Clock(Protocol):
    """Time source [s]. ``realtime`` says whether ``sleep_until`` really waits."""

    realtime: bool

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


class WallClock:
    """Monotonic wall clock, zero at construction."""

    realtime = True

    def __init__(self) -> None:
        self._t0 = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep_until(self, t: float) -> None:
        # Sleep coarsely, then spin the last ~200 µs for a tight 1 kHz period.
        while True:
            dt = t - self.now()
            if dt <= 0:
                return
            if dt > 4e-4:
                time.sleep(dt - 2e-4)


class SimClock:
    """Simulated time, advanced by its owner. ``sleep_until`` returns at once."""

    realtime = False

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def advance(self, dt: float) -> float:
        """Advance by ``dt`` [s] (≥ 0) and return the new time."""
        if dt < 0:
            raise ValueError(f"SimClock.advance: dt {dt} must be >= 0")
        with self._lock:
            self._t += dt
            return self._t

    def sleep_until(self, t: float) -> None:  # lockstep: time moves only when the twin steps
        return None
