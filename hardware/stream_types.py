"""The streamer's settings and result, and the ports it talks through.

:class:`StreamConfig` (frozen: fractions of the robot's limits, times [s], angles [rad]),
:class:`StreamResult` (what one run did, with its timing statistics: :func:`stats_us`,
:func:`jitter_us`), :data:`ARM_DT` (the tick); the ports: :class:`HandPort` (what the
:class:`~hardware.streamer.Streamer` calls on the hand driver), :class:`ExecLogSink` (where
it writes the run) and :class:`LogSinkFactory` (how :func:`~hardware.session.dry_run` and
:func:`~hardware.session.play` open that sink: the execution log by default; the commands
pass one that also records the run live to Rerun, so that nothing in ``hardware`` imports
the views).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from spider_deploy.errors import ConfigError

if TYPE_CHECKING:
    import mujoco

    from spider_deploy.formats.episode import Episode
    from spider_deploy.formats.execlog import ExecLogHeader

__all__ = ["ARM_DT", "ExecLogSink", "HandPort", "LogSinkFactory", "StreamConfig", "StreamResult", "clamp_total",
           "jitter_us", "stats_us"]

ARM_DT = 0.001  # [s] Franka cycle: the streamer's tick


@dataclass(frozen=True)
class StreamConfig:
    """Streamer settings. Fractions are of the robot's limits; times [s]; angles [rad]."""

    speed: float = 1.0  # time scale of the playback (0.5 = half speed)
    smoothing_s: float = 0.01  # Gaussian σ [s] applied to the episode's samples before the spline
    limit_fraction: float = 0.9  # of velocity / acceleration / jerk used by the filters
    position_margin_rad: float = 0.01  # kept from the arm's joint limits by its filter
    hand_position_margin_rad: float = 0.0  # the hand driver clamps to the joint range itself
    homing_fraction: float = 0.2  # of the limits during homing
    homing_tolerance_rad: float = 1e-3  # below this a homing phase is skipped
    settle_s: float = 0.05  # rest at the end of each homing phase and of the playback
    arm_track_err_max_rad: float = 0.1  # |q - q_d| bound (measured vs commanded)
    hand_track_err_max_rad: float = 0.4  # |q - target| bound of the hand
    track_err_ticks: int = 20  # consecutive ticks above a bound before the fault
    compute_budget_s: float = 3e-4  # per tick (libfranka's ≈ 300 µs), wall time
    lockstep_compute_budget_s: float = 5e-3  # in a lockstep dry-run (no deadline: a shared machine's slack)
    overrun_streak: int = 20  # consecutive ticks over budget → fault
    pause_ramp_s: float = 0.3  # rate ramp of pause / resume
    hand_on_stop: Literal["hold", "release"] = "hold"
    hand_period_ticks: int = 3  # hand update every 3 ms (333 Hz)
    hand_start_timeout_s: float = 2.0
    install_signal_handlers: bool = True
    # Python's cyclic garbage collector paused for the run: a collection pass lands on a
    # random tick and costs 0.1-1 ms there (the loop itself makes no reference cycles: its
    # arrays are freed by reference counting); collected once the run has ended
    pause_gc: bool = True

    def __post_init__(self) -> None:
        if not (0 < self.speed <= 2.0):
            raise ConfigError(f"StreamConfig.speed {self.speed} must be in (0, 2]")
        if not 0 <= self.smoothing_s <= 0.2:
            raise ConfigError(f"StreamConfig.smoothing_s {self.smoothing_s} must be in [0, 0.2] s")
        for k in ("limit_fraction", "homing_fraction"):
            v = getattr(self, k)
            if not 0 < v <= 1:
                raise ConfigError(f"StreamConfig.{k} {v} must be in (0, 1]")
        if self.hand_period_ticks < 1 or self.track_err_ticks < 1 or self.overrun_streak < 1:
            raise ConfigError("StreamConfig: hand_period_ticks, track_err_ticks and overrun_streak must be >= 1")


@dataclass
class StreamResult:
    """What a run did. Times [s], errors [rad]."""

    completed: bool
    stop_reason: str
    ticks: int = 0
    overruns: int = 0
    missed_cycles: int = 0  # robot cycles without our command (extrapolated by the robot)
    limit_violations: int = 0
    # targets beyond a joint's streamed range (its limits less the margin), clamped by the
    # filters: {joint: {"ticks", "max_excess_rad"}} and their total (:func:`clamp_total`)
    clamped: dict[str, dict[str, float]] = field(default_factory=dict)
    clamped_total: dict[str, float] = field(default_factory=dict)
    arm_track_err_max_rad: float = 0.0
    hand_track_err_max_rad: float = 0.0
    faults: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    compute_us: dict[str, float] = field(default_factory=dict)  # whole tick, hand I/O included
    stream_compute_us: dict[str, float] = field(default_factory=dict)  # without the hand driver calls
    hand_io_us: dict[str, float] = field(default_factory=dict)  # spin_once + set_target + state
    period_jitter_us: dict[str, float] = field(default_factory=dict)
    homing_s: float = 0.0
    play_s: float = 0.0
    stop_s: float = 0.0
    log_path: str | None = None
    log_errors: list[str] = field(default_factory=list)  # what the log's sink raised during the run
    log_error: str | None = None  # closing (consolidating) the log failed: why; what is on disk stays
    arm_q_final: list[float] = field(default_factory=list)
    hand_q_final: list[float] = field(default_factory=list)
    rerun: dict[str, Any] = field(default_factory=dict)  # live Rerun recording's counters (play)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class HandPort(Protocol):
    """What the streamer needs from the hand driver (:class:`hardware.allegro.driver.AllegroDriver`)."""

    @property
    def fault(self) -> Any: ...

    def spin_once(self, timeout: float = 0.0) -> int: ...

    def set_target(self, q: np.ndarray, qd_ff: np.ndarray | None = None) -> Any: ...

    def state(self) -> Any: ...

    def hold(self) -> None: ...

    def release(self) -> None: ...



class ExecLogSink(Protocol):
    """Where the streamer writes a run: an
    :class:`~spider_deploy.formats.execlog.ExecLogWriter`, or a sink around one that also
    sends the run elsewhere (the commands' live Rerun recording). ``append`` is called on
    the control thread every tick and must not block; ``close`` once, by the session, with
    the exception that ended the run (or None).

    A sink that records the run elsewhere too may carry ``rerun_stats`` once closed (a
    dataclass or dict of counters: ticks pushed, logged, dropped ...); the session reports
    it as the run's ``rerun`` counters.
    """

    def append(self, t: float, arm_q_cmd: np.ndarray, arm_q_meas: np.ndarray, hand_q_cmd: np.ndarray,
               hand_q_meas: np.ndarray, *, compute_s: float = 0.0, overrun: bool = False,
               object_pose_twin: np.ndarray | None = None) -> None: ...

    def event(self, t: float, level: str, source: str, text: str) -> None: ...

    def close(self, exc: BaseException | None = None) -> None: ...


class LogSinkFactory(Protocol):
    """Opens the execution log of one run at ``path`` [.npz] with ``header``; called once
    per run, after the pre-flight checks passed and before anything moves.

    ``episode``: the episode whose object track a recording may compare the twin's object
    with (a dry-run; None on the robot); ``model``: the twin's ``MjModel`` (a dry-run; None
    on the robot). A factory whose sinks record elsewhere too may name where:
    ``recording_path`` (str or None), reported as the run's ``recording_path``.
    """

    def __call__(self, path: str, header: ExecLogHeader, *, overwrite: bool, episode: Episode | None = None,
                 model: mujoco.MjModel | None = None) -> ExecLogSink: ...

def clamp_total(clamped: dict[str, dict[str, float]]) -> dict[str, float]:
    """The total of per-joint clamps ``clamped`` ({joint: {"ticks", "max_excess_rad"}}):
    ``joint_ticks`` (clamped updates summed over the joints), ``joints`` and the largest
    ``max_excess_rad`` [rad]; zeros for none."""
    return {"joint_ticks": int(sum(c["ticks"] for c in clamped.values())), "joints": len(clamped),
            "max_excess_rad": float(max((c["max_excess_rad"] for c in clamped.values()), default=0.0))}


def stats_us(xs: list[float]) -> dict[str, float]:
    """p50, p99, max and mean of times ``xs`` [s], in µs ({} for none)."""
    if not xs:
        return {}
    a = np.asarray(xs) * 1e6
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean())}


def jitter_us(periods: list[float]) -> dict[str, float]:
    """|period − 1 ms| statistics [µs] of tick periods ``periods`` [s], with the shortest and the median period."""
    if not periods:
        return {}
    p = np.asarray(periods)
    j = np.abs(p - ARM_DT) * 1e6
    return {"p50": float(np.percentile(j, 50)), "p99": float(np.percentile(j, 99)), "max": float(j.max()),
            "period_min_us": float(p.min() * 1e6), "period_p50_us": float(np.percentile(p, 50) * 1e6)}
