"""The streamer's per-tick monitors and its clamp report (:class:`~hardware.streamer.Streamer`).

:class:`Streak`: a value watched against a bound every tick (the arm's and the hand's
tracking errors [rad], the tick's compute time [s]): the largest value seen, the ticks
over the bound, and whether a streak over it has grown long enough to be a fault.
:func:`clamped_joints`: the joints whose targets the filters clamped, for the result.
:func:`hand_q`, :func:`max_abs_diff`: what the tick reads from the hand and compares.
Plain Python on small arrays: the 1 kHz tick calls them.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any

import numpy as np

from hardware.filters import JointFilter

__all__ = ["Streak", "clamped_joints", "hand_q", "max_abs_diff"]


class Streak:
    """A value against ``bound`` every tick; a fault once it stays over it for ``ticks`` ticks.

    Attributes: ``max`` (the largest value seen), ``n`` (the current streak over the bound,
    in ticks), ``over`` (updates over the bound, in all).
    """

    __slots__ = ("bound", "max", "n", "over", "ticks")

    def __init__(self, bound: float, ticks: int) -> None:
        self.bound, self.ticks = bound, ticks
        self.max = 0.0
        self.n = self.over = 0

    def update(self, value: float, ticks: int = 1) -> bool:
        """``value`` held for ``ticks`` ticks; True when the streak over the bound has reached ``self.ticks``."""
        if value > self.max:
            self.max = value
        if value > self.bound:
            self.over += 1
            self.n += ticks
            return self.n >= self.ticks
        self.n = 0
        return False


def clamped_joints(parts: Sequence[tuple[JointFilter, Sequence[str]]]) -> dict[str, dict[str, float]]:
    """Joints whose target was clamped, over ``parts`` (a filter and its columns' names):
    {joint: {"ticks": updates clamped, "max_excess_rad": the largest excess [rad]}}."""
    out: dict[str, dict[str, float]] = {}
    for f, names in parts:
        for i, n in enumerate(names):
            if f.clamp_ticks[i]:
                out[n] = {"ticks": int(f.clamp_ticks[i]), "max_excess_rad": float(f.clamp_excess[i])}
    return out


def hand_q(state: Any) -> np.ndarray:
    """Measured hand positions from a driver state (an object with ``.q`` or a tuple)."""
    return np.asarray(state.q if hasattr(state, "q") else state[0], dtype=float)


def max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| of two small arrays (cheaper on floats than three numpy calls)."""
    return max(map(abs, map(operator.sub, a.tolist(), b.tolist())))
