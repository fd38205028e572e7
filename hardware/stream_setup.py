"""What the streamer sets up before its first tick (:class:`~hardware.streamer.Streamer`).

:func:`plan_stream` prepares the episode: its arm and hand columns as smoothed C² spline
tracks (:class:`~spider_deploy.trajectory.SplineTrack`, Gaussian σ = ``smoothing_s``),
the ruckig filters within the robot's limits (:class:`~hardware.filters.JointFilter`
for the arm at 1 ms, FR3's position-dependent velocity included;
:class:`~hardware.filters.GroupedFilter` for the hand, one group per non-sending tick of
its period), the robot's own motion checks, and the planned hand shortfall (target − expected position) that the hand's
tracking monitor allows for: a :class:`StreamPlan`. :func:`start_hand` brings the hand
driver to running while the arm holds; :func:`run_conditions` holds the process-wide
conditions of a run: SIGINT / SIGTERM as a stop request (:func:`install_stop_signals`),
Python's cyclic garbage collector paused.
"""

from __future__ import annotations

import contextlib
import gc
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hardware.filters import GroupedFilter, JointFilter
from hardware.franka.driver import FrankaArm
from hardware.franka.limits import JointMotionChecker
from hardware.stream_types import ARM_DT, HandPort, StreamConfig
from spider_deploy.errors import ConfigError, DriverError, SafetyError
from spider_deploy.robots.spec import RobotSpec
from spider_deploy.trajectory import SplineTrack

__all__ = ["StreamPlan", "install_stop_signals", "plan_stream", "run_conditions", "start_hand"]


@dataclass
class StreamPlan:
    """The episode as the streamer plays it (arrays in the robot's arm / hand joint order).

    ``hand_group_tracks[k]``, ``hand_phases[k]`` (the tick phase, ``tick % period``, on
    which group ``k`` of ``hand_filter`` is updated) and ``hand_leads[k]`` [s] (how long
    before the send that is) describe the hand's groups; ``hand_shortfall`` is None
    without the episode's ``q_expected``.
    """

    arm_names: tuple[str, ...]
    arm_track: SplineTrack
    hand_track: SplineTrack
    arm_filter: JointFilter
    hand_filter: GroupedFilter
    hand_group_tracks: list[SplineTrack]
    hand_phases: list[int]
    hand_leads: list[float]
    checker: JointMotionChecker  # the robot's own backward-difference checks of every arm command
    hand_shortfall: SplineTrack | None


def plan_stream(robot: RobotSpec, q_ref: np.ndarray, joint_names: Sequence[str], dt: float, config: StreamConfig,
                *, t0: float = 0.0, qd0: np.ndarray | None = None, qd1: np.ndarray | None = None,
                q_expected: np.ndarray | None = None) -> StreamPlan:
    """The :class:`StreamPlan` of the episode ``q_ref`` (N, n) [rad] (columns
    ``joint_names``, samples every ``dt`` [s] from ``t0``; ``qd0`` / ``qd1`` (n,) [rad/s]
    the velocities at its ends; ``q_expected`` (N, n) [rad] what the plan expects the robot
    to reach, or None).

    Raises:
        ConfigError: a robot without an arm, or an episode lacking its joints (named).
        SafetyError: non-finite targets, or a ``q_expected`` of another shape.
    """
    if robot.arm is None:
        raise ConfigError(f"Streamer: robot {robot.name} has no arm; streaming drives a Franka + Allegro")
    names = list(joint_names)
    lut = {n: i for i, n in enumerate(names)}
    arm_names, hand_names = robot.arm.joint_names, robot.hand.joint_names
    missing = [n for n in arm_names + hand_names if n not in lut]
    if missing:
        raise ConfigError(f"Streamer: episode lacks joint(s) {missing}; it has {names}")
    ia = np.array([lut[n] for n in arm_names])
    ih = np.array([lut[n] for n in hand_names])
    q_ref = np.asarray(q_ref, dtype=float)
    if not np.isfinite(q_ref).all():
        raise SafetyError("Streamer: episode targets contain NaN/inf (run the pre-flight checks)")

    def track(cols: np.ndarray) -> SplineTrack:  # the episode's columns ``cols``, smoothed
        return SplineTrack(t0, dt, q_ref[:, cols], None if qd0 is None else np.asarray(qd0)[cols],
                           None if qd1 is None else np.asarray(qd1)[cols], smoothing_s=config.smoothing_s)

    arm_track, hand_track = track(ia), track(ih)
    la, lh = robot.arm.as_arrays(), robot.hand.as_arrays()
    vfn = robot.arm.velocity_limits if robot.arm.position_dependent_velocity else None
    arm_filter = JointFilter(7, ARM_DT, la["lower"], la["upper"], la["vel"], la["acc"], la["jerk"],
                             margin=config.position_margin_rad, velocity_fn=vfn)
    # The hand's joints in groups, one group updated per non-sending tick of its period
    # (3 ms: ticks 1 and 2 filter 8 joints each, tick 0 talks to the driver).
    period = config.hand_period_ticks
    n_groups = max(1, period - 1)
    groups = [np.asarray(g) for g in np.array_split(np.arange(16), n_groups)]
    hand_filter = GroupedFilter(groups, ARM_DT * period, lh["lower"], lh["upper"], lh["vel"],
                                lh["acc"], lh["jerk"], config.hand_position_margin_rad)
    group_tracks = [track(ih[g]) for g in groups]
    # tick phase (tick % period) on which each group is filtered, and its lead to the send
    phases = [(k + 1) % period for k in range(n_groups)]
    checker = JointMotionChecker(robot.arm, dt=ARM_DT)
    shortfall: SplineTrack | None = None
    if q_expected is not None:
        qe = np.asarray(q_expected, dtype=float)
        if qe.shape != q_ref.shape or not np.isfinite(qe).all():
            raise SafetyError(f"Streamer: q_expected must be finite with the targets' shape {q_ref.shape}, "
                              f"got {qe.shape}")
        shortfall = SplineTrack(t0, dt, q_ref[:, ih] - qe[:, ih])
    return StreamPlan(arm_names=arm_names, arm_track=arm_track, hand_track=hand_track, arm_filter=arm_filter,
                      hand_filter=hand_filter, hand_group_tracks=group_tracks,
                      hand_phases=phases, hand_leads=[((-ph) % period) * ARM_DT for ph in phases],
                      checker=checker, hand_shortfall=shortfall)


def start_hand(hand: HandPort, arm: FrankaArm, timeout_s: float) -> None:
    """Bring the hand driver to running, ticking the arm (holding) meanwhile.

    Raises:
        DriverError: the hand faulted, or did not start within ``timeout_s`` [s of arm ticks].
    """
    phase = getattr(hand, "phase", None)
    begin = getattr(hand, "begin", None)  # a driver with a start phase (the Allegro's)
    if begin is not None and phase is not None and getattr(phase, "value", None) == "new":
        begin()
    if getattr(hand, "running", True):
        return
    n = 0
    while not getattr(hand, "running", True):
        if hand.fault is not None:
            raise DriverError(f"hand failed to start: {hand.fault}")
        if n * ARM_DT > timeout_s:
            raise DriverError(f"hand did not start within {timeout_s} s")
        arm.read_idle()
        hand.spin_once()
        n += 1


def install_stop_signals(request_stop: Callable[[str], None]) -> list[tuple[int, Any]]:
    """SIGINT and SIGTERM call ``request_stop("signal:<NAME>")``; only from the main thread
    (else nothing is installed). Returns the previous handlers, to restore."""
    if threading.current_thread() is not threading.main_thread():
        return []

    def handler(signum: int, frame: Any) -> None:
        request_stop(f"signal:{signal.Signals(signum).name}")

    return [(sig, signal.signal(sig, handler)) for sig in (signal.SIGINT, signal.SIGTERM)]


@contextlib.contextmanager
def run_conditions(config: StreamConfig, request_stop: Callable[[str], None]) -> Iterator[None]:
    """While a run goes on: SIGINT / SIGTERM call ``request_stop`` (``install_signal_handlers``,
    main thread only) and, with ``pause_gc``, the cyclic garbage collector is off (after one
    collection; what exists then is frozen, never scanned). Both are restored on exit."""
    old_handlers = install_stop_signals(request_stop) if config.install_signal_handlers else []
    gc_paused = config.pause_gc and gc.isenabled()
    if gc_paused:
        gc.collect()
        gc.freeze()  # what exists now is never scanned during the run
        gc.disable()
    try:
        yield
    finally:
        if gc_paused:
            gc.enable()
            gc.unfreeze()
        for sig, h in old_handlers:
            signal.signal(sig, h)
