"""Joint trajectories the robot can follow, from sampled references.

Retargeting produces joint samples at the sim step (10 ms) from human motion, which is
faster and noisier than a Franka or an Allegro may move: on the DexMV mustard demo the IK
solution asked the Panda's joints for up to 4x their velocity limit and the fingers for
8x, much of it mocap jitter (a wrist "turning" 7 rad/s for one frame).
:func:`smooth_within_limits` turns such samples into samples whose interpolation (the
streamer's C² cubic spline) stays inside a fraction of the velocity, acceleration and jerk
limits, moving them as little as it can: a smoothing spline with a jerk penalty, whose
data weights are lowered around every remaining violation until none is left.

The one C² cubic spline of the project is :class:`SplineTrack` (clamped or natural ends;
the streamer evaluates it every 1 ms tick without allocating, the pre-flight checks and
:func:`cubic_spline` sample it vectorized), and the one Gaussian smoother is
:func:`gaussian_smooth` (ends held by padding, or kept by a tapering width).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from spider_deploy.errors import ConfigError

__all__ = ["WRENCH_ESTIMATE_FILTER_S", "SmoothReport", "SplineTrack", "contact_force_on_robot", "cubic_spline", "first_order_lowpass", "gaussian_smooth",
           "smooth_within_limits"]


#: [s] time constant of the Franka's external-wrench estimate as the twin models it
WRENCH_ESTIMATE_FILTER_S = 0.005


def first_order_lowpass(x: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """``x`` (N, ...) sampled every ``dt`` [s] through y_k = y_{k-1} + a (x_k − y_{k-1}),
    a = 1 − exp(−dt/τ), y_0 = x_0 (τ ≤ 0 returns a copy)."""
    x = np.asarray(x, dtype=float)
    if tau <= 0 or x.shape[0] < 2:
        return x.copy()
    a = 1.0 - np.exp(-dt / tau)
    y = np.empty_like(x)
    acc = x[0].copy()
    for k in range(x.shape[0]):
        acc += a * (x[k] - acc)
        y[k] = acc
    return y


def contact_force_on_robot(contact_wrench: np.ndarray, dt: float,
                           filter_s: float = WRENCH_ESTIMATE_FILTER_S) -> np.ndarray:
    """The force (N, 3) [N] the object's contacts put on the robot, from an episode's
    ``contact_wrench`` (N, L, 6: the wrench each robot link applies ON the object), low-pass
    filtered with ``filter_s`` like the Franka's external-wrench estimate (the quantity its
    Cartesian collision reflex compares with its thresholds)."""
    w = np.asarray(contact_wrench, dtype=float)
    if w.ndim != 3 or w.shape[2] != 6:
        raise ConfigError(f"contact_force_on_robot: contact_wrench must be (N, L, 6), got {w.shape}")
    return first_order_lowpass(-w[:, :, :3].sum(axis=1), dt, filter_s)


def _gauss_weights(offsets: np.ndarray, sigma: float) -> np.ndarray:
    """Normalized Gaussian weights at ``offsets`` (σ in the offsets' units)."""
    w = np.exp(-0.5 * (offsets / sigma) ** 2)
    return w / w.sum()


def gaussian_smooth(x: np.ndarray, sigma: float, *, dt: float = 1.0,
                    ends: Literal["hold", "taper"] = "hold") -> np.ndarray:
    """Zero-phase Gaussian smoothing along axis 0 of ``x`` (N, n), standard deviation
    ``sigma`` in the units of ``dt`` (the sample period; rows by default). σ ≤ 0 returns
    a copy.

    ``ends`` says what the kernel does near the first and last samples:

    * ``"hold"``: kernel radius round(3σ) rows (at least 1), the end samples repeated
      beyond the data (edge padding): the ends are pulled toward their neighbours
      (retargeting's reference, the inverse-dynamics derivatives);
    * ``"taper"``: the width tapers to zero, σ_i = σ · min(1, d_i / 3σ) with d_i the time
      to the nearer end, so that the kernel never reaches past the data: the first and
      last samples and the motion at the ends are kept as they are (the streamer's
      smoothing: homing ends at the first sample, the spline's clamped end velocities
      stay consistent).
    """
    x = np.asarray(x, dtype=float)
    if ends == "hold":
        s_rows = sigma / dt
        if s_rows <= 0 or x.shape[0] < 2:
            return x.copy()
        r = max(1, int(3.0 * s_rows + 0.5))
        k = _gauss_weights(np.arange(-r, r + 1), s_rows)
        xp = np.concatenate([np.repeat(x[:1], r, axis=0), x, np.repeat(x[-1:], r, axis=0)])
        win = np.lib.stride_tricks.sliding_window_view(xp, 2 * r + 1, axis=0)  # (N, n, 2r+1)
        return win @ k
    if ends != "taper":
        raise ConfigError(f"gaussian_smooth: ends {ends!r} must be 'hold' or 'taper'")
    N = x.shape[0]
    if sigma <= 0 or N < 3:
        return x.copy()
    out = x.copy()
    for i in range(1, N - 1):
        d = min(i, N - 1 - i)  # samples to the nearer end
        s_i = min(sigma, d * dt / 3.0)
        if s_i < 0.25 * dt:
            continue
        r = min(int(np.ceil(3.0 * s_i / dt)), d)
        out[i] = _gauss_weights(np.arange(-r, r + 1) * dt, s_i) @ x[i - r:i + r + 1]
    return out


class SplineTrack:
    """C² cubic spline through samples ``q`` (N, n) at uniform times ``t0 + k·dt``.

    End conditions: clamped to ``qd0``/``qd1`` (n,) [units/s] when given, else natural.
    ``smoothing_s`` > 0 first smooths the samples (Gaussian σ [s], the ends kept:
    :func:`~spider_deploy.trajectory.gaussian_smooth` with ``ends="taper"``);
    :attr:`deviation` is then the largest change per column. Outside ``[t0, t_end]`` the
    end samples are held with zero velocity. Evaluation allocates nothing but the lists it
    returns.
    """

    def __init__(self, t0: float, dt: float, q: np.ndarray,
                 qd0: np.ndarray | None = None, qd1: np.ndarray | None = None,
                 smoothing_s: float = 0.0) -> None:
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[0] < 1:
            raise ConfigError(f"SplineTrack: q must be (N, n) with N >= 1, got {q.shape}")
        if not dt > 0:
            raise ConfigError(f"SplineTrack: dt {dt} must be > 0")
        if smoothing_s > 0:
            qs = gaussian_smooth(q, smoothing_s, dt=dt, ends="taper")
            self.deviation = np.abs(qs - q).max(axis=0)
            q = qs
        else:
            self.deviation = np.zeros(q.shape[1])
        self.t0, self.dt, self.n = float(t0), float(dt), q.shape[1]
        N = q.shape[0]
        self.t_end = self.t0 + (N - 1) * self.dt
        self.q_first, self.q_last = q[0].copy(), q[-1].copy()
        if N == 1:
            self.coef = np.zeros((1, 4, self.n))
            self.coef[0, 0] = q[0]
            self.nseg = 1
            self._init_scratch()
            return
        h = self.dt
        M = self._second_derivatives(q, h, qd0, qd1)
        a = q[:-1]
        b = (q[1:] - q[:-1]) / h - h * (2 * M[:-1] + M[1:]) / 6.0
        c = M[:-1] / 2.0
        d = (M[1:] - M[:-1]) / (6.0 * h)
        self.coef = np.ascontiguousarray(np.stack([a, b, c, d], axis=1))  # (N-1, 4, n)
        self.nseg = N - 1
        self._init_scratch()

    def _init_scratch(self) -> None:
        self._W = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 2.0, 0]])
        self._Ws = self._W.copy()
        self._out = np.zeros((3, self.n))
        self._segs = list(self.coef)  # (4, n) views, one per segment: no view made per call

    @staticmethod
    def _second_derivatives(q: np.ndarray, h: float, qd0: np.ndarray | None, qd1: np.ndarray | None) -> np.ndarray:
        N, n = q.shape
        sub = np.ones(N)
        diag = np.full(N, 4.0)
        sup = np.ones(N)
        rhs = np.zeros((N, n))
        rhs[1:-1] = 6.0 / h**2 * (q[2:] - 2 * q[1:-1] + q[:-2])
        if qd0 is not None:
            diag[0], sup[0] = 2.0, 1.0
            rhs[0] = 6.0 / h * ((q[1] - q[0]) / h - np.asarray(qd0, dtype=float))
        else:
            diag[0], sup[0], rhs[0] = 1.0, 0.0, 0.0
        if qd1 is not None:
            sub[-1], diag[-1] = 1.0, 2.0
            rhs[-1] = 6.0 / h * (np.asarray(qd1, dtype=float) - (q[-1] - q[-2]) / h)
        else:
            sub[-1], diag[-1], rhs[-1] = 0.0, 1.0, 0.0
        # Thomas algorithm, vectorized over the n columns
        cp = np.zeros(N)
        dp = np.zeros((N, n))
        cp[0] = sup[0] / diag[0]
        dp[0] = rhs[0] / diag[0]
        for i in range(1, N):
            den = diag[i] - sub[i] * cp[i - 1]
            cp[i] = sup[i] / den if i < N - 1 else 0.0
            dp[i] = (rhs[i] - sub[i] * dp[i - 1]) / den
        M = np.zeros((N, n))
        M[-1] = dp[-1]
        for i in range(N - 2, -1, -1):
            M[i] = dp[i] - cp[i] * M[i + 1]
        return M

    @property
    def duration(self) -> float:
        return self.t_end - self.t0

    def eval(self, t: float, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        """Position, velocity, acceleration at time ``t`` [s] into ``p``, ``v``, ``a`` (n,)."""
        if t >= self.t_end or t <= self.t0:
            p[:] = self.q_last if t >= self.t_end else self.q_first
            v[:] = 0.0
            a[:] = 0.0
            return
        i = min(int((t - self.t0) / self.dt), self.nseg - 1)
        u = t - (self.t0 + i * self.dt)
        W = self._W  # rows: [1 u u² u³], [0 1 2u 3u²], [0 0 2 6u]
        W[0, 1] = u
        W[0, 2] = u * u
        W[0, 3] = u * u * u
        W[1, 2] = 2.0 * u
        W[1, 3] = 3.0 * u * u
        W[2, 3] = 6.0 * u
        np.dot(W, self.coef[i], out=self._out)
        p[:] = self._out[0]
        v[:] = self._out[1]
        a[:] = self._out[2]

    def eval_scaled(self, t: float, s: float) -> list[list[float]]:
        """``[p, s·v, s²·a]`` at time ``t`` [s] as fresh lists (time scale ``s``): the filter's input."""
        t0 = self.t0
        if t >= self.t_end or t <= t0:
            return [(self.q_last if t >= self.t_end else self.q_first).tolist(), [0.0] * self.n, [0.0] * self.n]
        i = int((t - t0) / self.dt)
        if i >= self.nseg:
            i = self.nseg - 1
        u = t - (t0 + i * self.dt)
        uu = u * u
        ss = s * s
        W = self._Ws
        W[0, 1] = u
        W[0, 2] = uu
        W[0, 3] = uu * u
        W[1, 1] = s
        W[1, 2] = 2.0 * u * s
        W[1, 3] = 3.0 * uu * s
        W[2, 2] = 2.0 * ss
        W[2, 3] = 6.0 * u * ss
        return np.dot(W, self._segs[i], out=self._out).tolist()

    def sample(self, ts: np.ndarray, *, rest_outside: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorized (K, n) position, velocity, acceleration at times ``ts`` (K,) [s].

        ``rest_outside``: at and beyond the ends the end samples held at rest, as
        :meth:`eval`; False: times clamped into ``[t0, t_end]``, the spline's own
        derivatives there."""
        ts = np.asarray(ts, dtype=float)
        x = np.clip((ts - self.t0) / self.dt, 0.0, None)
        i = np.minimum(x.astype(int), self.nseg - 1)
        u = (np.clip(ts, self.t0, self.t_end) - (self.t0 + i * self.dt))[:, None]
        c = self.coef[i]  # (K, 4, n)
        p = c[:, 0] + u * (c[:, 1] + u * (c[:, 2] + u * c[:, 3]))
        v = c[:, 1] + u * (2 * c[:, 2] + 3 * u * c[:, 3])
        a = 2 * c[:, 2] + 6 * u * c[:, 3]
        if not rest_outside:
            return p, v, a
        out = (ts >= self.t_end) | (ts <= self.t0)
        if out.any():
            p[ts >= self.t_end] = self.q_last
            p[ts <= self.t0] = self.q_first
            v[out] = 0.0
            a[out] = 0.0
        return p, v, a


def cubic_spline(q: np.ndarray, dt: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Natural C² cubic spline through samples ``q`` (N, n) at times ``k·dt``, evaluated at
    ``t`` (M,) [s] (clamped to the sample span): position, velocity, acceleration (M, n).
    The streamer's spline (:class:`SplineTrack`), with its own derivatives at the ends."""
    return SplineTrack(0.0, dt, q).sample(t, rest_outside=False)


def _banded_solve(diag_w: np.ndarray, lam: np.ndarray, rhs: np.ndarray, order: int) -> np.ndarray:
    """Solve (diag(w) + λ Dᵀ D) x = rhs per column, D the ``order``-th difference operator
    ((N-order) × N), by a banded Cholesky factorisation vectorised over the columns.

    diag_w, rhs: (N, n); lam: (n,). Returns x (N, n).
    """
    N, n = rhs.shape
    b = order
    coef = np.array([(-1.0) ** (b - i) * float(np.prod(range(i + 1, b + 1))) / float(np.prod(range(1, b - i + 1)))
                     for i in range(b + 1)])  # binomial with signs: D row = coef at offsets 0..b
    # band of DᵀD: B[k, r] = (DᵀD)[r, r + k], k = 0..b
    B = np.zeros((b + 1, N))
    for r0 in range(N - b):  # each difference row touches r0..r0+b
        for i in range(b + 1):
            for j in range(i, b + 1):
                B[j - i, r0 + i] += coef[i] * coef[j]
    A = B[:, :, None] * lam[None, None, :]  # (b+1, N, n)
    A[0] += diag_w
    # banded Cholesky: L lower with bandwidth b, stored as Lb[k, r] = L[r + k, r]
    Lb = np.zeros_like(A)
    for r in range(N):
        s = A[0, r].copy()
        for k in range(1, min(b, r) + 1):
            s -= Lb[k, r - k] ** 2
        if (s <= 0).any():
            raise ConfigError("limit smoothing: the system is not positive definite (weights too small)")
        d = np.sqrt(s)
        Lb[0, r] = d
        for k in range(1, min(b, N - 1 - r) + 1):
            t = A[k, r].copy()
            for m in range(1, min(b - k, r) + 1):
                t -= Lb[k + m, r - m] * Lb[m, r - m]
            Lb[k, r] = t / d
    y = np.zeros((N, n))
    for r in range(N):
        t = rhs[r].copy()
        for k in range(1, min(b, r) + 1):
            t -= Lb[k, r - k] * y[r - k]
        y[r] = t / Lb[0, r]
    x = np.zeros((N, n))
    for r in range(N - 1, -1, -1):
        t = y[r].copy()
        for k in range(1, min(b, N - 1 - r) + 1):
            t -= Lb[k, r] * x[r + k]
        x[r] = t / Lb[0, r]
    return x


@dataclass(frozen=True)
class SmoothReport:
    """What :func:`smooth_within_limits` did (per joint arrays in the input's column order).

    Attributes:
        max_shift, mean_shift: (n,) largest / mean |output − input| [rad or m].
        max_shift_time: (n,) time of the largest shift [s].
        vel_peak, acc_peak, jerk_peak: (n,) peaks of the output (C² spline through the
            samples, at the check step) as a fraction of the limits.
        rounds: reweighting rounds used; ok: every peak within ``fraction``.
        fraction, cutoff_hz: the settings.
    """

    max_shift: np.ndarray
    mean_shift: np.ndarray
    max_shift_time: np.ndarray
    vel_peak: np.ndarray
    acc_peak: np.ndarray
    jerk_peak: np.ndarray
    rounds: int
    ok: bool
    fraction: float
    cutoff_hz: float

    def to_dict(self, names) -> dict:
        """JSON-ready, per joint by name."""
        def per(a, nd=4):
            return {n: round(float(v), nd) for n, v in zip(names, a, strict=True)}
        return {"ok": self.ok, "rounds": self.rounds, "fraction": self.fraction, "cutoff_hz": self.cutoff_hz,
                "max_shift": per(self.max_shift), "mean_shift": per(self.mean_shift),
                "max_shift_time_s": per(self.max_shift_time, 3), "vel_peak_of_limit": per(self.vel_peak, 3),
                "acc_peak_of_limit": per(self.acc_peak, 3), "jerk_peak_of_limit": per(self.jerk_peak, 3)}


def _peaks(x: np.ndarray, dt: float, substeps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(vel, acc, jerk) by backward differences of the C² spline through ``x`` at
    ``dt/substeps``, each (M, n), and the sample index of each fine step (M,)."""
    h = dt / substeps
    t = np.arange((x.shape[0] - 1) * substeps + 1) * h
    P, _, _ = cubic_spline(x, dt, t)
    v = np.diff(P, axis=0) / h
    a = np.diff(v, axis=0) / h
    j = np.diff(a, axis=0) / h
    return v, a, j, np.arange(len(t)) // substeps


def smooth_within_limits(q: np.ndarray, dt: float, *, lower: np.ndarray, upper: np.ndarray, vel: np.ndarray,
                         acc: np.ndarray, jerk: np.ndarray, fraction: float = 0.8, cutoff_hz: float = 4.0,
                         max_rounds: int = 25, substeps: int = 10, pin_start: bool = True,
                         rest_s: float = 0.0, pin_rows: int = 0) -> tuple[np.ndarray, SmoothReport]:
    """Samples ``q`` (N, n) at ``dt`` [s] turned into samples whose C² spline stays within
    ``fraction`` of the velocity / acceleration / jerk limits, moved as little as needed.

    A smoothing spline: x minimises Σ w_t (x_t − q_t)² + λ Σ (Δ³x_t)², with λ putting the
    cutoff at ``cutoff_hz`` (λ = (2π f_c dt)⁻⁶; motion below it passes almost unchanged,
    mocap jitter above it is removed). Where x still breaks a limit, the data weights
    w_t around the violation are lowered and x solved again, with a window that grows each
    round: x then bridges the stretch with the smoothest (least-jerk) motion and rejoins
    the samples after it. Human motion the robot cannot follow at all (too fast for its
    velocity limit even when smoothed) stays in violation after ``max_rounds``: the report
    says so (``ok`` False) and the caller decides.

    Args:
        lower, upper: (n,) position range (the output is clipped into it).
        vel, acc, jerk: (n,) limits (> 0).
        fraction: share of the limits to stay within (the streamer checks 0.9 by default).
        pin_start: keep the first sample (the episode starts where homing ends).
        rest_s: the first ``rest_s`` seconds hold the first sample and the last ones
            the sample where they begin, so that the trajectory starts and ends at rest
            (the robot is homed to rest before it and holds still after it); the motion
            out of and into the holds stays within the limits like any other.
        pin_rows: keep the first ``pin_rows`` samples as they are (already executed
            motion that the rest must continue smoothly).

    Returns:
        ``(x (N, n), report)``.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[0] < 1 or not np.isfinite(q).all():
        raise ConfigError(f"smooth_within_limits: q must be finite (N, n), got shape {q.shape}")
    if not (dt > 0 and 0 < fraction <= 1 and cutoff_hz > 0 and max_rounds >= 1 and substeps >= 1):
        raise ConfigError(f"smooth_within_limits: need dt > 0, 0 < fraction <= 1, cutoff_hz > 0, max_rounds >= 1; "
                          f"got dt={dt}, fraction={fraction}, cutoff_hz={cutoff_hz}, max_rounds={max_rounds}")
    N, n = q.shape
    lims = {}
    for name, arr in (("lower", lower), ("upper", upper), ("vel", vel), ("acc", acc), ("jerk", jerk)):
        a = np.asarray(arr, dtype=float).reshape(-1)
        if a.shape != (n,):
            raise ConfigError(f"smooth_within_limits: {name} must have {n} values, got {a.shape[0]}")
        if name in ("vel", "acc", "jerk") and not (a > 0).all():
            raise ConfigError(f"smooth_within_limits: every {name} limit must be > 0, got {a.tolist()}")
        lims[name] = a
    if N < 4:
        x = np.clip(q, lims["lower"], lims["upper"])
        z = np.zeros(n)
        return x, SmoothReport(np.abs(x - q).max(0), np.abs(x - q).mean(0), z, z, z, z, 0, True, fraction, cutoff_hz)
    if rest_s < 0:
        raise ConfigError(f"smooth_within_limits: rest_s {rest_s} must be >= 0")
    q_in = q
    k_rest = min(int(round(rest_s / dt)), (N - 2) // 3)
    pinned = np.zeros(N, dtype=bool)
    if pin_start:
        pinned[0] = True
    pinned[:max(0, min(int(pin_rows), N))] = True
    if k_rest > 0:
        q = q.copy()
        q[1:k_rest + 1] = q[0]
        q[N - k_rest:] = q[N - 1 - k_rest]
        pinned[:k_rest + 1] = True
        pinned[N - 1 - k_rest:] = True
    lam = np.full(n, (2.0 * np.pi * cutoff_hz * dt) ** -6)
    w = np.ones((N, n))
    w[pinned] = 1e6
    f = fraction
    vmax, amax, jmax = lims["vel"] * f, lims["acc"] * f, lims["jerk"] * f
    rounds = 0
    ok = False
    for rounds in range(1, max_rounds + 1):
        x = _banded_solve(w, lam, w * q, 3)
        np.clip(x, lims["lower"], lims["upper"], out=x)
        v, a, j, row = _peaks(x, dt, substeps)
        bad = np.zeros((N, n), dtype=bool)
        for arr, lim in ((v, vmax), (a, amax), (j, jmax)):
            viol = np.abs(arr) > lim
            if viol.any():
                r_idx, c_idx = np.nonzero(viol)
                bad[row[r_idx], c_idx] = True
        if not bad.any():
            ok = True
            break
        radius = min(3 * rounds, N - 1)
        grown = np.zeros_like(bad)
        for s in range(-radius, radius + 1):
            lo, hi = max(0, s), min(N, N + s)
            grown[lo:hi] |= bad[lo - s:hi - s]
        w = np.where(grown, np.maximum(w * 0.1, 1e-8), w)
        w[pinned] = 1e6
    v, a, j, _ = _peaks(x, dt, substeps)
    shift = np.abs(x - q_in)
    rep = SmoothReport(
        max_shift=shift.max(0), mean_shift=shift.mean(0), max_shift_time=shift.argmax(0) * dt,
        vel_peak=np.abs(v).max(0) / lims["vel"], acc_peak=np.abs(a).max(0) / lims["acc"],
        jerk_peak=np.abs(j).max(0) / lims["jerk"], rounds=rounds, ok=ok, fraction=f, cutoff_hz=cutoff_hz,
    )
    return x, rep
