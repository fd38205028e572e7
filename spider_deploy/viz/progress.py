"""One progress helper for every long step (mesh decomposition, IK, optimizer ticks,
kernel compile, homing, playback).

Usage::

    from spider_deploy.viz.progress import progress, track

    with progress("IK reference", total=n_frames, unit="frames") as p:
        for k in range(n_frames):
            ...
            p.advance()

    for tick in track(range(n_ticks), "optimizing", unit="ticks"):
        ...

    with progress("compiling Warp kernels") as p:   # no total: a spinner + elapsed time
        compile()

On a terminal this is a rich progress bar (nested calls share one display, one row
each). Elsewhere (CI, pipes, tests) it prints one line when a step starts and one when
it ends, with the elapsed time, to stderr. ``SPIDER_DEPLOY_PROGRESS=0`` silences it,
``=1`` forces bars.

Threading: call from one thread (the one running the step); ``advance`` is cheap
(rich rate-limits redraws to its own refresh thread, which stops with the outermost step).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

__all__ = ["ProgressTask", "progress", "progress_mode", "track"]

T = TypeVar("T")

_lock = threading.Lock()
_shared: Progress | None = None
_depth = 0


def progress_mode(console: Console | None = None) -> str:
    """``"bar"``, ``"lines"`` or ``"off"`` from ``SPIDER_DEPLOY_PROGRESS`` and the terminal."""
    env = os.environ.get("SPIDER_DEPLOY_PROGRESS", "").strip().lower()
    if env in ("0", "off", "false", "no"):
        return "off"
    if env in ("1", "on", "true", "yes", "bar"):
        return "bar"
    con = console or Console(stderr=True)
    return "bar" if con.is_terminal else "lines"


class ProgressTask:
    """Handle of one step: :meth:`advance`, :meth:`update`; counts ``completed``."""

    def __init__(self, description: str, total: float | None, unit: str,
                 bar: Progress | None, task: TaskID | None) -> None:
        self.description = description
        self.total = total
        self.unit = unit
        self.completed = 0.0
        self._bar, self._task = bar, task
        self.t0 = time.perf_counter()

    def advance(self, n: float = 1.0) -> None:
        self.completed += n
        if self._bar is not None and self._task is not None:
            self._bar.advance(self._task, n)

    def update(self, *, completed: float | None = None, total: float | None = None,
               description: str | None = None) -> None:
        if completed is not None:
            self.completed = completed
        if total is not None:
            self.total = total
        if description is not None:
            self.description = description
        if self._bar is not None and self._task is not None:
            self._bar.update(self._task, completed=completed, total=total, description=description)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0


def _new_bar(console: Console) -> Progress:
    return Progress(
        SpinnerColumn(), TextColumn("[progress.description]{task.description}"), BarColumn(),
        MofNCompleteColumn(), TextColumn("{task.fields[unit]}"), TimeElapsedColumn(),
        TextColumn("eta"), TimeRemainingColumn(), console=console, transient=False,
    )


@contextmanager
def progress(description: str, total: float | None = None, *, unit: str = "",
             console: Console | None = None) -> Iterator[ProgressTask]:
    """A progress display for one step (see the module docstring)."""
    global _shared, _depth
    con = console or Console(stderr=True)
    mode = progress_mode(con)
    if mode == "bar":
        with _lock:
            if _shared is None:
                _shared = _new_bar(con)
                _shared.start()
            _depth += 1
            bar = _shared
        task_id = bar.add_task(description, total=total, unit=unit)
        handle = ProgressTask(description, total, unit, bar, task_id)
        try:
            yield handle
        finally:
            if total is not None:
                bar.update(task_id, completed=max(handle.completed, 0))
            with _lock:
                _depth -= 1
                if _depth == 0:
                    bar.stop()
                    _shared = None
        return
    handle = ProgressTask(description, total, unit, None, None)
    if mode == "lines":
        print(f"{description} ...", file=sys.stderr, flush=True)
    ok = False
    try:
        yield handle
        ok = True
    finally:
        if mode == "lines":
            amount = ""
            if handle.completed:
                amount = f" {handle.completed:g}{'/' + format(handle.total, 'g') if handle.total else ''}" \
                         f"{' ' + unit if unit else ''}"
            print(f"{handle.description}: {'done' if ok else 'stopped'}{amount} in {handle.elapsed:.1f} s",
                  file=sys.stderr, flush=True)


def track(iterable: Iterable[T], description: str, *, total: float | None = None, unit: str = "",
          console: Console | None = None) -> Iterator[T]:
    """Iterate with a progress display; ``total`` defaults to ``len(iterable)`` when known."""
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    with progress(description, total=total, unit=unit, console=console) as p:
        for x in iterable:
            yield x
            p.advance()
