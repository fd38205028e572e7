"""The robot's own checks of a 1 kHz joint-position command stream.

The Franka controller differentiates the commanded positions by backward differences at
1 ms and aborts the motion when the stream leaves the limits:

=========================  =================================================
check                      libfranka error flag
=========================  =================================================
q outside [lower, upper]   ``joint_motion_generator_position_limits_violation``
|Δq/dt| > q̇_max(q)         ``joint_motion_generator_velocity_limits_violation``
|Δ²q/dt²| > q̈_max          ``joint_motion_generator_velocity_discontinuity``
|Δ³q/dt³| > q⃛_max          ``joint_motion_generator_acceleration_discontinuity``
=========================  =================================================

:class:`JointMotionChecker` does exactly that, allocation-free per call. The twin's Franka
server uses it to reject streams as the robot would; the streamer uses the same class to
count any violation in what it sent (the dry-run report's ``limit_violations``).
"""

from __future__ import annotations

import math

import numpy as np

from spider_deploy.robots.spec import ArmSpec

__all__ = [
    "CHECK_ACC",
    "CHECK_FLAGS",
    "CHECK_JERK",
    "CHECK_NONFINITE",
    "CHECK_POS",
    "CHECK_VEL",
    "JointMotionChecker",
]

CHECK_POS, CHECK_VEL, CHECK_ACC, CHECK_JERK, CHECK_NONFINITE = 1, 2, 4, 8, 16

# bit -> (libfranka error flag, quantity, unit)
CHECK_FLAGS: dict[int, tuple[str, str, str]] = {
    CHECK_POS: ("joint_motion_generator_position_limits_violation", "position", "rad"),
    CHECK_VEL: ("joint_motion_generator_velocity_limits_violation", "velocity", "rad/s"),
    CHECK_ACC: ("joint_motion_generator_velocity_discontinuity", "acceleration", "rad/s^2"),
    CHECK_JERK: ("joint_motion_generator_acceleration_discontinuity", "jerk", "rad/s^3"),
    CHECK_NONFINITE: ("joint_motion_generator_position_limits_violation", "position (non-finite)", "rad"),
}


class JointMotionChecker:
    """Backward-difference limit checks of a joint-position stream at period ``dt``.

    Args:
        arm: limits (positions, velocities — position-dependent for FR3 —, accelerations,
            jerks) from the spec.
        dt: command period [s] (1 ms on Franka).
        rel_tol: relative tolerance on every limit (float round-off only, not a margin).
        scale: factor applied to the velocity/acceleration/jerk limits (1 = the robot's).

    Call :meth:`reset` with the commanded pose at rest, then :meth:`check` with each new
    command; it returns a bit mask of ``CHECK_*`` flags (0 = fine) and accepts the command
    as the new previous sample either way. After a violation, :meth:`describe` names the
    worst joint, its value and the limit.
    """

    def __init__(self, arm: ArmSpec, dt: float = 1e-3, rel_tol: float = 1e-9, scale: float = 1.0) -> None:
        a = arm.as_arrays()
        self.arm = arm
        self.names = arm.joint_names
        self.dt = float(dt)
        self.inv_dt = 1.0 / self.dt
        tol = 1.0 + rel_tol
        self.lower = a["lower"] - 1e-12
        self.upper = a["upper"] + 1e-12
        self.vel = a["vel"] * scale * tol
        self.acc = a["acc"] * scale * tol
        self.jerk = a["jerk"] * scale * tol
        self.scale = float(scale)
        self.tol = tol
        self.pos_dependent = arm.position_dependent_velocity
        n = len(self.names)
        self.n = n
        # per-joint state and limits as Python floats: one pass over 7 floats is several
        # times cheaper than the dozen numpy calls on (7,) arrays it replaces
        self._qp = [0.0] * n
        self._v = [0.0] * n
        self._a = [0.0] * n
        self._j = [0.0] * n
        self._lo, self._hi = self.lower.tolist(), self.upper.tolist()
        self._vl, self._al, self._jl = self.vel.tolist(), self.acc.tolist(), self.jerk.tolist()
        self._vlim = self.vel.copy()
        self.last_q = np.zeros(n)
        self.last_flags = 0

    @property
    def q_prev(self) -> np.ndarray:
        """The last command [rad] (n,)."""
        return np.array(self._qp)

    @property
    def dq(self) -> np.ndarray:
        """Backward-difference velocity of the last command [rad/s] (n,)."""
        return np.array(self._v)

    @property
    def ddq(self) -> np.ndarray:
        return np.array(self._a)

    @property
    def dddq(self) -> np.ndarray:
        return np.array(self._j)

    def reset(self, q_c: np.ndarray) -> None:
        """Start a stream from the commanded pose ``q_c`` [rad] (7,), at rest."""
        self._qp = np.asarray(q_c, dtype=float).tolist()
        self._v = [0.0] * self.n
        self._a = [0.0] * self.n
        self._j = [0.0] * self.n
        self.last_flags = 0

    def resync(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> None:
        """Continue from a stream state the robot reports (after missed cycles): last
        command ``q``, its velocity ``dq`` and acceleration ``ddq``."""
        self._qp = np.asarray(q, dtype=float).tolist()
        self._v = np.asarray(dq, dtype=float).tolist()
        self._a = np.asarray(ddq, dtype=float).tolist()
        self._j = [0.0] * self.n

    def velocity_limit(self, q: np.ndarray) -> np.ndarray:
        """Velocity limit [rad/s] at ``q`` (scaled, with tolerance)."""
        if self.pos_dependent:
            np.multiply(self.arm.velocity_limits(np.asarray(q, dtype=float)), self.scale * self.tol, out=self._vlim)
        return self._vlim

    def check(self, q: np.ndarray) -> int:
        """Check the next command ``q`` [rad] (7,); return a ``CHECK_*`` bit mask."""
        ql = q.tolist() if isinstance(q, np.ndarray) else [float(x) for x in q]
        qp, vp, ap = self._qp, self._v, self._a
        inv = self.inv_dt
        lo, hi, al, jl = self._lo, self._hi, self._al, self._jl
        vl = self.velocity_limit(q).tolist() if self.pos_dependent else self._vl
        v_new, a_new, j_new = [0.0] * self.n, [0.0] * self.n, [0.0] * self.n
        flags = 0
        for i in range(self.n):
            x = ql[i]
            v = (x - qp[i]) * inv
            a = (v - vp[i]) * inv
            j = (a - ap[i]) * inv
            v_new[i], a_new[i], j_new[i] = v, a, j
            # "not (lo <= x <= hi)" is also true for NaN
            if not lo[i] <= x <= hi[i]:
                flags |= CHECK_POS
            m = vl[i]
            if not -m <= v <= m:
                flags |= CHECK_VEL
            m = al[i]
            if not -m <= a <= m:
                flags |= CHECK_ACC
            m = jl[i]
            if not -m <= j <= m:
                flags |= CHECK_JERK
        self._qp, self._v, self._a, self._j = ql, v_new, a_new, j_new
        if flags:
            self.last_q[:] = ql
            if not all(math.isfinite(x) for x in ql):
                flags = CHECK_NONFINITE
        self.last_flags = flags
        return flags

    def violations(self, flags: int | None = None) -> list[dict]:
        """Every violated (joint, quantity) of the last check: name, value, limit, flag."""
        flags = self.last_flags if flags is None else flags
        out: list[dict] = []
        q = self.last_q
        if flags & CHECK_NONFINITE:
            for i in np.nonzero(~np.isfinite(q))[0].tolist():
                out.append(dict(joint=self.names[i], quantity="position (non-finite)",
                                value=float(q[i]), limit=None, unit="rad",
                                flag=CHECK_FLAGS[CHECK_NONFINITE][0]))
            return out
        rows: tuple[tuple[int, np.ndarray | None, np.ndarray | None], ...] = (
            (CHECK_POS, None, None),
            (CHECK_VEL, self.dq, self.velocity_limit(q) / self.tol),
            (CHECK_ACC, self.ddq, self.acc / self.tol),
            (CHECK_JERK, self.dddq, self.jerk / self.tol),
        )
        for bit, val, lim in rows:
            if not flags & bit:
                continue
            flag, quantity, unit = CHECK_FLAGS[bit]
            if bit == CHECK_POS:
                for i in range(len(q)):
                    if q[i] < self.lower[i]:
                        out.append(dict(joint=self.names[i], quantity=quantity, value=float(q[i]),
                                        limit=float(self.lower[i] + 1e-12), unit=unit, flag=flag))
                    elif q[i] > self.upper[i]:
                        out.append(dict(joint=self.names[i], quantity=quantity, value=float(q[i]),
                                        limit=float(self.upper[i] - 1e-12), unit=unit, flag=flag))
                continue
            assert val is not None and lim is not None  # every row but the position one has both
            for i in np.nonzero(np.abs(val) > lim * self.tol)[0].tolist():
                out.append(dict(joint=self.names[i], quantity=quantity, value=float(val[i]),
                                limit=float(lim[i]), unit=unit, flag=flag))
        return out

    def describe(self, flags: int | None = None) -> str:
        """One line per violation: ``joint fr3_joint4 velocity 2.9 rad/s exceeds limit 2.62``."""
        parts = []
        for v in self.violations(flags):
            if v["limit"] is None:
                parts.append(f"joint {v['joint']} command is not finite ({v['value']})")
            else:
                parts.append(f"joint {v['joint']} {v['quantity']} {v['value']:.6g} {v['unit']} "
                             f"exceeds limit {v['limit']:.6g} ({v['flag']})")
        return "; ".join(parts)
