"""Ruckig online filters with position limits: what the streamer sends goes through them.

:class:`JointFilter` runs ruckig over ``n`` joints at one period (the arm's 1 ms; the
hand's 3 ms) within the robot's velocity / acceleration / jerk limits times a fraction
(FR3: the position-dependent velocity limit). Ruckig's community edition has no position
limits, so the filter clamps targets to the joint range minus a margin and retargets a
joint whose braking distance would cross it. :class:`GroupedFilter` splits one joint
vector (the hand's 16 joints) into groups updated on different ticks.

Status codes, not exceptions (the 1 kHz tick): :data:`FILTER_WORKING`,
:data:`FILTER_FINISHED`, :data:`FILTER_ERROR`, :data:`FILTER_LIMIT`.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from typing import Any

import numpy as np
import ruckig

from spider_deploy.errors import ConfigError

__all__ = [
    "FILTER_ERROR",
    "FILTER_FINISHED",
    "FILTER_LIMIT",
    "FILTER_WORKING",
    "GroupedFilter",
    "JointFilter",
]

FILTER_WORKING, FILTER_FINISHED, FILTER_ERROR, FILTER_LIMIT = 0, 1, -1, -2
_WORKING, _FINISHED = ruckig.Result.Working, ruckig.Result.Finished
_le = operator.le


#: Round-off allowed on the filter's output range [rad]: ruckig lands on a target at the
#: limit within ~1e-9 (seen: a thumb target on its 1.396 rad stop came out 1.5e-9 above);
#: 1 µrad is far below any joint's resolution.
_RANGE_TOL = 1e-6

#: How close a target must be to the filter's constant-jerk prediction to be passed
#: through without ruckig (:meth:`JointFilter._reachable`): position [rad], velocity
#: [rad/s]. A target on one cubic piece of the spline matches to ~1e-15; 1e-9 rad is
#: ruckig's own landing accuracy on a target.
_DIRECT_POS_TOL = 1e-9
_DIRECT_VEL_TOL = 1e-7


class JointFilter:
    """Ruckig online filter over ``n`` joints at period ``dt``, positions kept in range.

    Targets are clamped to ``[lower + margin, upper - margin]`` (velocity zero where
    clamped); a joint whose braking distance at its current velocity would pass that
    range is retargeted to the range's edge. An output outside ``[lower, upper]`` returns
    :data:`FILTER_LIMIT` (the caller stops). ``velocity_fn(q)`` (optional) gives
    position-dependent velocity limits (FR3), applied each update times ``fraction``.

    Status codes: :data:`FILTER_WORKING`, :data:`FILTER_FINISHED`, :data:`FILTER_ERROR`
    (ruckig refused the input), :data:`FILTER_LIMIT`.

    Clamps are counted: :attr:`clamp_ticks` (n,) the updates in which joint i's target
    position lay outside ``[lower + margin, upper - margin]`` and was clamped to it,
    :attr:`clamp_excess` (n,) [rad] the largest distance such a target lay beyond it,
    :attr:`clamps` their total (an int the caller can compare cheaply each tick).

    Tracking (``set_fraction(..., synchronized=False)``, the playback): every update asks
    ruckig for a profile that reaches the target state (the reference at the time of the
    output) in no less than one period, all joints arriving together
    (``minimum_duration = dt``, time synchronization). A reference within the limits is
    then reproduced exactly: from a state on the reference, the reference's own next
    period is such a profile. Ruckig's default (each joint on its own, as fast as it can)
    reaches a close target before the period ends and extrapolates past it, so the filter
    runs ahead of the reference; and from that state, where the reference's acceleration
    changes sign, the time-optimal profile to its (p, v, a) can be a long detour (a blocked
    interval of durations): on the default demo's episode it left a reference well within
    the limits by 20 mrad (arm, panda_joint2) and 0.22 rad (hand), which moved the grasped
    box off the plan. Synchronized moves (homing, holds) keep the straight-line (phase)
    synchronization without a minimum duration.

    The per-update work on targets is done on Python floats (ruckig takes and returns
    lists): for 7 or 16 joints one pass over floats costs a fraction of the dozens of
    small-array numpy calls it replaces. The state is kept as lists (:attr:`q_list`);
    :attr:`q`, :attr:`dq`, :attr:`ddq` are numpy copies of it, made on access.
    """

    def __init__(self, n: int, dt: float, lower: np.ndarray, upper: np.ndarray, vel: np.ndarray,
                 acc: np.ndarray, jerk: np.ndarray, *, margin: float = 0.0,
                 velocity_fn: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.n, self.dt = n, dt
        self.otg = ruckig.Ruckig(n, dt)
        self.inp = ruckig.InputParameter(n)
        self.out = ruckig.OutputParameter(n)
        self.lower = np.asarray(lower, dtype=float).copy()
        self.upper = np.asarray(upper, dtype=float).copy()
        self.lo = self.lower + margin
        self.hi = self.upper - margin
        if (self.lo > self.hi).any():
            raise ConfigError(f"JointFilter: position margin {margin} leaves no range for some joints")
        self._vel0 = np.asarray(vel, dtype=float).copy()
        self._acc0 = np.asarray(acc, dtype=float).copy()
        self._jerk0 = np.asarray(jerk, dtype=float).copy()
        self.velocity_fn = velocity_fn
        self.fraction = 1.0
        self.vel = self._vel0.copy()
        self.acc = self._acc0.copy()
        self.jerk = self._jerk0.copy()
        self._lo, self._hi = self.lo.tolist(), self.hi.tolist()
        # hard range of the output, with round-off allowed (_RANGE_TOL)
        self._lower, self._upper = (self.lower - _RANGE_TOL).tolist(), (self.upper + _RANGE_TOL).tolist()
        self._ql, self._dql, self._ddql = [0.0] * n, [0.0] * n, [0.0] * n
        self._ddq_out = False  # the acceleration is out.new_acceleration (read when asked)
        self._mode = ""
        self.error = ""
        self.clamp_ticks = [0] * n
        self.clamp_excess = [0.0] * n
        self.clamps = 0
        self.set_fraction(1.0, synchronized=False)

    def set_fraction(self, fraction: float, synchronized: bool) -> None:
        """Use ``fraction`` of the limits; ``synchronized``: straight-line (phase) moves."""
        self.fraction = float(fraction)
        np.multiply(self._vel0, fraction, out=self.vel)
        np.multiply(self._acc0, fraction, out=self.acc)
        np.multiply(self._jerk0, fraction, out=self.jerk)
        self._vl, self._al = self.vel.tolist(), self.acc.tolist()
        self._nvl, self._nal = (-self.vel).tolist(), (-self.acc).tolist()
        self._inv2a = (0.5 / self.acc).tolist()
        self.inp.max_velocity = self._vl
        self.inp.max_acceleration = self._al
        self._jl = self.jerk.tolist()
        self.inp.max_jerk = self._jl
        self._tracking = not synchronized
        if synchronized:
            self.inp.synchronization = ruckig.Synchronization.Phase
            self.inp.minimum_duration = None
        else:  # tracking: reach the reference's state at the output time (class docstring)
            self.inp.synchronization = ruckig.Synchronization.Time
            self.inp.minimum_duration = self.dt

    def reset(self, q: np.ndarray, dq: np.ndarray | None = None, ddq: np.ndarray | None = None) -> None:
        """Set the filter state (the state the robot is commanded at)."""
        n = self.n

        def as_list(x: Any) -> list[float]:
            return [0.0] * n if x is None else np.broadcast_to(np.asarray(x, dtype=float), (n,)).tolist()

        self._ql, self._dql, self._ddql = as_list(q), as_list(dq), as_list(ddq)
        self._ddq_out = False
        self.inp.current_position = self._ql
        self.inp.current_velocity = self._dql
        self.inp.current_acceleration = self._ddql

    @property
    def q_list(self) -> list[float]:
        """The filter's position [rad] (n floats; do not modify)."""
        return self._ql

    @property
    def q(self) -> np.ndarray:
        """Position [rad] (n,), a copy."""
        return np.array(self._ql)

    @property
    def dq(self) -> np.ndarray:
        """Velocity [rad/s] (n,), a copy."""
        return np.array(self._dql)

    @property
    def ddq(self) -> np.ndarray:
        """Acceleration [rad/s²] (n,), a copy."""
        return np.array(self.out.new_acceleration if self._ddq_out else self._ddql)

    def _vel_limits(self) -> tuple[list[float], list[float]]:
        """Velocity limits (upper, negated) of this update."""
        if self.velocity_fn is not None:
            v = self.velocity_fn(np.array(self._ql)) * self.fraction
            np.minimum(v, self.vel, out=v)
            np.maximum(v, 1e-3, out=v)
            vl = v.tolist()
            self.inp.max_velocity = vl
            return vl, [-x for x in vl]
        return self._vl, self._nvl

    def track(self, p: np.ndarray | list[float], v: np.ndarray | list[float], a: np.ndarray | list[float]) -> int:
        """One update toward the target state (position ``p``, velocity ``v``, acceleration ``a``;
        arrays or lists of n floats)."""
        return self.track_lists(p.tolist() if isinstance(p, np.ndarray) else list(p),
                                v.tolist() if isinstance(v, np.ndarray) else list(v),
                                a.tolist() if isinstance(a, np.ndarray) else list(a))

    def track_lists(self, tp: list[float], tv: list[float], ta: list[float]) -> int:
        """:meth:`track` on fresh lists of n floats, which it clamps in place (the hot path:
        no copies)."""
        vel, nvel = self._vel_limits()
        lo, hi, acc, nacc, inv2a, q, dq = self._lo, self._hi, self._al, self._nal, self._inv2a, self._ql, self._dql
        direct = self._tracking and self._mode == "pos"  # the target may be passed through
        for i in range(self.n):
            x = tp[i]
            d = dq[i]
            l_ = lo[i]
            h_ = hi[i]
            stop = q[i] + d * abs(d) * inv2a[i]  # braking distance guard
            if l_ <= x <= h_ and l_ <= stop <= h_:  # the usual case: clamp velocity, acceleration
                y = tv[i]
                if y > vel[i]:
                    tv[i] = vel[i]
                    direct = False
                elif y < nvel[i]:
                    tv[i] = nvel[i]
                    direct = False
                y = ta[i]
                if y > acc[i]:
                    ta[i] = acc[i]
                    direct = False
                elif y < nacc[i]:
                    ta[i] = nacc[i]
                    direct = False
                continue
            direct = False
            if x < l_ or x > h_:  # the target itself is beyond the range: counted
                self._count_clamp(i, l_ - x if x < l_ else x - h_)
            if x < l_ or stop < l_:
                tp[i] = l_
            elif x > h_ or stop > h_:
                tp[i] = h_
            else:  # NaN (target or state): left as it is, for ruckig to refuse
                continue
            tv[i] = 0.0
            ta[i] = 0.0
        inp = self.inp
        if direct and self._reachable(tp, tv, ta, vel):
            # the target is the end of one constant-jerk period within every limit: ruckig
            # (time synchronization, minimum duration one period) would return it; skip it
            self._ql, self._dql, self._ddql = tp, tv, ta
            self._ddq_out = False
            inp.current_position = tp
            inp.current_velocity = tv
            inp.current_acceleration = ta
            return FILTER_WORKING
        if self._mode != "pos":
            inp.control_interface = ruckig.ControlInterface.Position
            self._mode = "pos"
        inp.target_position = tp
        inp.target_velocity = tv
        inp.target_acceleration = ta
        return self._update()

    def _count_clamp(self, i: int, excess: float) -> None:
        """Joint ``i``'s target was ``excess`` [rad] beyond the range (the rare path)."""
        self.clamp_ticks[i] += 1
        self.clamps += 1
        if excess > self.clamp_excess[i]:
            self.clamp_excess[i] = excess

    def _reachable(self, tp: list[float], tv: list[float], ta: list[float], vel: list[float]) -> bool:
        """Whether the (in-range, clamped) target state is reached from the filter's state in
        one period by a constant jerk within the jerk limit, the velocity staying within
        ``vel`` on the way (the acceleration is linear: its ends are within the limit). A
        target at rest (a hold, the end of the episode) is left to ruckig, whose result
        says when it is reached.

        The constant-jerk prediction must match the target's position to
        :data:`_DIRECT_POS_TOL` and its velocity to :data:`_DIRECT_VEL_TOL` — a target on one
        cubic piece of the streamer's spline does to round-off; one across a knot of the
        spline falls back to ruckig."""
        if not (any(tv) or any(ta)):
            return False  # a target at rest: ruckig says when it is reached (FILTER_FINISHED)
        dt = self.dt
        a0l = self.out.new_acceleration if self._ddq_out else self._ddql
        q, dq, jl = self._ql, self._dql, self._jl
        for i in range(self.n):
            a0 = a0l[i]
            a1 = ta[i]
            j = (a1 - a0) / dt
            if abs(j) > jl[i]:
                return False
            v0 = dq[i]
            if abs(v0 + 0.5 * dt * (a0 + a1) - tv[i]) > _DIRECT_VEL_TOL:
                return False
            if abs(q[i] + dt * (v0 + dt * (2.0 * a0 + a1) / 6.0) - tp[i]) > _DIRECT_POS_TOL:
                return False
            if a0 * a1 < 0.0:  # the velocity turns inside the period: its extreme
                ve = v0 - 0.5 * a0 * a0 / j
                if abs(ve) > vel[i]:
                    return False
        return True

    def brake(self) -> int:
        """One update of a stop: velocity interface, target velocity and acceleration zero."""
        self._vel_limits()
        if self._mode != "vel":
            self.inp.control_interface = ruckig.ControlInterface.Velocity
            self.inp.target_velocity = [0.0] * self.n
            self.inp.target_acceleration = [0.0] * self.n
            self._mode = "vel"
        return self._update()

    def _update(self) -> int:
        try:
            r = self.otg.update(self.inp, self.out)
        except (ruckig.RuckigError, RuntimeError) as err:  # input refused
            self.error = str(err).strip()
            return FILTER_ERROR
        if r is not _WORKING and r is not _FINISHED:
            self.error = f"ruckig returned {r}"
            return FILTER_ERROR
        out = self.out
        out.pass_to_input(self.inp)
        ql = out.new_position
        self._ql = ql
        self._dql = out.new_velocity
        self._ddq_out = True
        lower, upper = self._lower, self._upper
        if not (all(map(_le, lower, ql)) and all(map(_le, ql, upper))):  # also catches NaN
            for i in range(self.n):
                if not lower[i] <= ql[i] <= upper[i]:
                    self.error = f"filter output joint {i} at {ql[i]:.5f} outside [{lower[i]}, {upper[i]}]"
                    break
            return FILTER_LIMIT
        return FILTER_FINISHED if r is _FINISHED else FILTER_WORKING


class GroupedFilter:
    """Independent :class:`JointFilter` groups over one joint vector (the hand's 16 joints),
    so that each group can be updated on its own tick of the hand's period. A group made
    of consecutive joints is written to :attr:`q` through a slice (cheaper per tick)."""

    def __init__(self, groups: list[np.ndarray], dt: float, lower: np.ndarray, upper: np.ndarray,
                 vel: np.ndarray, acc: np.ndarray, jerk: np.ndarray, margin: float) -> None:
        self.groups = groups
        self._dest: list[slice | np.ndarray] = [
            slice(int(g[0]), int(g[-1]) + 1) if len(g) and np.array_equal(g, np.arange(g[0], g[-1] + 1)) else g
            for g in groups]
        self.filters = [JointFilter(len(g), dt, lower[g], upper[g], vel[g], acc[g], jerk[g], margin=margin)
                        for g in groups]
        n = sum(len(g) for g in groups)
        self.q = np.zeros(n)
        self.lo = np.asarray(lower, dtype=float) + margin
        self.hi = np.asarray(upper, dtype=float) - margin
        self.status = [FILTER_WORKING] * len(groups)
        self.error = ""

    def reset(self, q: np.ndarray) -> None:
        self.q[:] = q
        for f, g in zip(self.filters, self.groups, strict=True):
            f.reset(self.q[g])
        self.status = [FILTER_WORKING] * len(self.groups)

    def set_fraction(self, fraction: float, synchronized: bool) -> None:
        for f in self.filters:
            f.set_fraction(fraction, synchronized)
        self.status = [FILTER_WORKING] * len(self.groups)

    def track(self, k: int, p: list[float], v: list[float], a: list[float]) -> int:
        """Group ``k`` toward (p, v, a) (its joints; arrays or lists, not modified)."""
        f = self.filters[k]
        return self._done_update(k, f, f.track(p, v, a))

    def track_lists(self, k: int, p: list[float], v: list[float], a: list[float]) -> int:
        """:meth:`track` on fresh lists, clamped in place (:meth:`JointFilter.track_lists`)."""
        f = self.filters[k]
        return self._done_update(k, f, f.track_lists(p, v, a))

    def _done_update(self, k: int, f: JointFilter, r: int) -> int:
        self.q[self._dest[k]] = f._ql
        self.status[k] = r
        if r < 0:
            self.error = f.error
        return r

    @property
    def done(self) -> bool:
        st = self.status
        return st.count(FILTER_FINISHED) == len(st)
