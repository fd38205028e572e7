"""The Allegro driver's position pipeline and torque law (:class:`~hardware.allegro.driver.AllegroDriver`).

:class:`PositionPipeline`: finger position frames -> plausible joint positions -> one
complete cycle (all 4 finger frames) -> filtered positions and velocities, with the
cycle intervals kept for the jitter figures. :class:`TorqueLaw`: the PD + gravity +
friction PWM of one cycle at the hand's full scale. Both hold plain state of the host
loop and are driven by the driver under its lock (not thread-safe on their own).

Loop, per complete cycle (all 4 finger frames): positions low-pass filtered, velocity
from filtered finite differences over the cycle's period (``dt = n * period``, ``n`` the
number of periods since the previous cycle), then
``pwm = clip(clip((kp (q* - q) + kd (qd* - qd)) / 1200 * full_scale + tau_g / 0.7 * full_scale, ±cap)
+ tau_f / 0.7 * full_scale, ±limit)`` with ``tau_g`` the optional gravity torques [N·m],
``cap`` the spec's per-joint PWM caps scaled to the full scale (and ``pwm_global_cap``),
``limit`` the full scale or ``pwm_global_cap`` (the supply's bound on the sum) and
``tau_f = c tanh(qd / v_s) + b qd`` [N·m] the gear-friction compensation (config
``friction_*``; the hand's gears take it before the servo's torque reaches the joint, so
the joint sees the capped PD torque of the plan's servo).

Plausibility (corrupt frames, rejected and counted): a position further than
``position_limit_margin_rad`` outside the joint limits; a jump since the finger's last
accepted frame beyond ``jump_velocity_factor * 7 rad/s * max(dt, period) + jump_margin_rad``.
A finger's first frame is only accepted once a second frame confirms it.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from hardware.allegro.config import AllegroDriverConfig
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT, AllegroHandSpec

__all__ = ["V4_SCALE", "PositionPipeline", "TorqueLaw", "alpha"]

log = logging.getLogger("hardware.allegro.driver")  # the driver's records, under its name

V4_SCALE = float(ALLEGRO_V4_RIGHT.pwm_full_scale["v4"])  # gains and PWM caps are given at the v4 scale


def alpha(cutoff_hz: float, dt: float) -> float:
    """First-order low-pass coefficient for ``cutoff_hz`` [Hz] over a step ``dt`` [s] (1: no filter)."""
    return 1.0 if cutoff_hz <= 0 else 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class PositionPipeline:
    """Position frames -> plausible positions -> complete cycles -> filtered ``q_f``, ``v_f``.

    Args:
        config: the driver's config (period, margins, offsets, filter cut-offs, jitter window).
        spec: hand spec (joint names, limits [rad], velocity limits [rad/s]).

    Attributes (arrays (16,) in CAN order): ``q_meas`` last accepted positions [rad],
    ``q_f`` filtered positions [rad] (rebound each cycle: read it through the pipeline),
    ``v_f`` filtered velocities [rad/s], ``t_ref`` (4,) when each finger's last frame was
    accepted [s], ``t_last_cycle`` [s] (None before the first cycle); counters
    ``dropped``, ``incomplete``, ``implausible``, ``cycles``.
    """

    def __init__(self, config: AllegroDriverConfig, spec: AllegroHandSpec) -> None:
        a = spec.as_arrays()
        self.joint_names = spec.joint_names
        self.lo, self.hi = a["lower"], a["upper"]
        m = config.position_limit_margin_rad
        lo_m, hi_m = self.lo - m, self.hi + m
        self._lo_f = [lo_m[4 * f: 4 * f + 4].tolist() for f in range(4)]
        self._hi_f = [hi_m[4 * f: 4 * f + 4].tolist() for f in range(4)]
        jv = a["vel"] * config.jump_velocity_factor
        self._jump_v = [jv[4 * f: 4 * f + 4].tolist() for f in range(4)]
        self._jump_margin = config.jump_margin_rad
        self._c2r = spec.counts_to_rad
        off = np.asarray(config.joint_offset_rad, dtype=float) if config.joint_offset_rad else np.zeros(16)
        self._off_f = [off[4 * f: 4 * f + 4].tolist() for f in range(4)]  # encoder zero offsets [rad]
        self.period = config.period_s
        self._cutoff_p, self._cutoff_v = config.position_cutoff_hz, config.velocity_cutoff_hz
        self.dropped = self.incomplete = self.implausible = self.cycles = 0
        self._t_seen: list[float | None] = [None] * 4
        self._q_ref: list[list[float] | None] = [None] * 4
        self.t_ref = [-math.inf] * 4
        self._confirmed = [False] * 4
        self._mask = 0
        self._t_cycle0 = 0.0
        self.q_meas = np.zeros(16)
        self.q_f = np.zeros(16)
        self.v_f = np.zeros(16)
        self.t_last_cycle: float | None = None
        self.intervals = np.full(config.jitter_window, np.nan)
        self.n_intervals = 0
        self._a_p = alpha(config.position_cutoff_hz, self.period)
        self._a_v = alpha(config.velocity_cutoff_hz, self.period)

    def seen(self, f: int, now: float) -> None:
        """A frame of finger ``f`` arrived at ``now`` [s] (accepted or not): count the gap."""
        ts = self._t_seen[f]
        if ts is not None:
            gap = int(round((now - ts) / self.period)) - 1
            if gap > 0:
                self.dropped += gap
        self._t_seen[f] = now

    def accept(self, f: int, c: tuple[int, ...], now: float) -> bool:
        """Finger ``f``'s counts ``c`` (4,) at ``now`` [s]; True when they complete a cycle.

        Rejected frames (beyond the limits + margin, or a jump) are counted in
        ``implausible``; a finger frame arriving twice in one cycle, or a cycle not
        closed within half a period, counts an ``incomplete`` cycle.
        """
        # Plain Python on the finger's 4 values: numpy's per-call overhead dominates at n = 4.
        self.seen(f, now)
        c2r = self._c2r
        o = self._off_f[f]
        q4 = [c[0] * c2r - o[0], c[1] * c2r - o[1], c[2] * c2r - o[2], c[3] * c2r - o[3]]
        lo, hi = self._lo_f[f], self._hi_f[f]
        for j in range(4):
            if q4[j] < lo[j] or q4[j] > hi[j]:
                self.implausible += 1
                log.debug("allegro driver: rejected %s position %.3f rad beyond limits [%.3f, %.3f] + margin",
                          self.joint_names[4 * f + j], q4[j], self.lo[4 * f + j], self.hi[4 * f + j])
                return False
        ref = self._q_ref[f]
        if ref is None:  # first frame of this finger: provisional until confirmed
            self._q_ref[f], self.t_ref[f] = q4, now
            return False
        dt = now - self.t_ref[f]
        if dt < self.period:
            dt = self.period
        vj = self._jump_v[f]
        for j in range(4):
            thr = vj[j] * dt + self._jump_margin
            if abs(q4[j] - ref[j]) > thr:
                self.implausible += 1
                log.debug("allegro driver: rejected %s jump %.3f rad in %.4f s (limit %.3f rad)",
                          self.joint_names[4 * f + j], q4[j] - ref[j], dt, thr)
                if not self._confirmed[f]:
                    self._q_ref[f], self.t_ref[f] = q4, now
                return False
        self._confirmed[f] = True
        self._q_ref[f], self.t_ref[f] = q4, now
        sl = slice(4 * f, 4 * f + 4)
        self.q_meas[sl] = q4
        bit = 1 << f
        if self._mask & bit or (self._mask and now - self._t_cycle0 > 0.5 * self.period):
            self.incomplete += 1
            self._mask = 0
        if self._mask == 0:
            self._t_cycle0 = now
        self._mask |= bit
        if self._mask == 0xF:
            self._mask = 0
            return True
        return False

    def filter(self, now: float) -> None:
        """Close the cycle completed at ``now`` [s]: record its interval, update ``q_f``, ``v_f``."""
        period = self.period
        if self.t_last_cycle is None:
            dt = period
        else:
            interval = now - self.t_last_cycle
            self.intervals[self.n_intervals % len(self.intervals)] = interval
            self.n_intervals += 1
            dt = max(1, int(round(interval / period))) * period
        self.t_last_cycle = now
        if self.cycles == 0:
            self.q_f[:] = self.q_meas
            self.v_f[:] = 0.0
        else:
            a_p = self._a_p if dt == period else alpha(self._cutoff_p, dt)
            a_v = self._a_v if dt == period else alpha(self._cutoff_v, dt)
            q_new = self.q_f + a_p * (self.q_meas - self.q_f)
            self.v_f += a_v * ((q_new - self.q_f) / dt - self.v_f)
            self.q_f = q_new
        self.cycles += 1

    def jitter(self) -> tuple[float, float, float, float, float]:
        """``(interval p50, p99, |interval - period| p50, p99, max)`` [s] over the window (nan before)."""
        n = min(self.n_intervals, len(self.intervals))
        iv = self.intervals[:n] if self.n_intervals <= len(self.intervals) else self.intervals
        if not n:
            return math.nan, math.nan, math.nan, math.nan, math.nan
        p50, p99 = (float(x) for x in np.percentile(iv, [50, 99]))
        jit = np.abs(iv - self.period)
        j50, j99 = (float(x) for x in np.percentile(jit, [50, 99]))
        return p50, p99, j50, j99, float(jit.max())


class TorqueLaw:
    """One cycle's PWM from targets and the filtered state (formula in the module docstring).

    Args:
        config: the driver's config (gains, friction compensation, ``pwm_global_cap``).
        spec: hand spec (PWM caps at the v4 scale, joint torque at full scale [N·m]).

    The caps are at the v4 scale until :meth:`set_full_scale` is told the hand's.
    """

    def __init__(self, config: AllegroDriverConfig, spec: AllegroHandSpec) -> None:
        self._caps_v4 = spec.as_arrays()["pwm_caps"]
        self._kp, self._kd = config.gains(spec)
        self.tau_max = spec.max_joint_torque
        self._fric_c = config.friction_coulomb_nm / self.tau_max  # normalized torque
        self._fric_b = config.friction_viscous_nm_s / self.tau_max
        self._fric_vs = config.friction_smoothing_rad_s
        self._global_cap = config.pwm_global_cap
        self.full_scale = 0
        self.caps = self._caps_v4.copy()
        self.pwm_limit = V4_SCALE  # |PWM| bound of the sum: full scale or the global (supply) cap

    def set_full_scale(self, scale: int) -> None:
        """The hand's PWM full scale (1200 for v4, 800 for v3): caps and limit scaled to it."""
        self.full_scale = scale
        self.caps = np.round(self._caps_v4 * scale / V4_SCALE)
        self.pwm_limit = float(scale)
        if self._global_cap is not None:
            self.caps = np.minimum(self.caps, self._global_cap)
            self.pwm_limit = float(min(scale, self._global_cap))

    def pwm(self, target: np.ndarray, qd_target: np.ndarray, q: np.ndarray, qd: np.ndarray,
            tau_g: np.ndarray | None) -> np.ndarray:
        """PWM counts (16,) (rounded) for targets ``target`` [rad], ``qd_target`` [rad/s],
        state ``q`` [rad], ``qd`` [rad/s] and gravity torques ``tau_g`` [N·m] (None: off)."""
        u = (self._kp * (target - q) + self._kd * (qd_target - qd)) / V4_SCALE
        if tau_g is not None:
            u = u + tau_g / self.tau_max
        pwm = np.minimum(np.maximum(u * self.full_scale, -self.caps), self.caps)
        if self._fric_c or self._fric_b:
            uf = self._fric_c * np.tanh(qd * (1.0 / self._fric_vs)) + self._fric_b * qd
            lim = self.pwm_limit
            pwm = np.minimum(np.maximum(pwm + uf * float(self.full_scale), -lim), lim)
        return np.rint(pwm)
