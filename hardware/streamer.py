"""The streamer: one clock driving the Franka at 1 kHz and the Allegro at 333 Hz.

An episode (samples at its own ``dt``) is smoothed (Gaussian, σ = ``smoothing_s``, 10 ms by
default; the pre-flight checks bound the deviation), interpolated by a C² cubic spline
(:class:`~spider_deploy.trajectory.SplineTrack`) and played open loop through ruckig online
filters (:class:`~hardware.filters.JointFilter`): the arm's every 1 ms with the robot's
velocity / acceleration / jerk limits times a safety fraction (FR3: the position-dependent
velocity limit), the hand's every 3rd tick with the hand's limits. Everything the streamer
sends to the arm also goes through :class:`~hardware.franka.limits.JointMotionChecker`
(the robot's own backward-difference checks), so a violation would be counted
(``limit_violations``). Built before the run by :mod:`hardware.stream_setup` (the tracks,
filters and checks; the hand started); the monitors' counters: :mod:`hardware.stream_monitors`.

Phases of :meth:`Streamer.run`, all on the arm's cycle (each ``arm.read()`` waits for the
next 1 ms robot cycle; in lockstep on the twin it steps the simulation):

1. **start**: start joint-position control, first command = the robot's ``q_d``;
2. **homing** (slow, ``homing_fraction`` of the limits, time-synchronized straight lines):
   open the hand; move the arm to the episode's start; close the hand to its start pose.
   A phase whose distance is below ``homing_tolerance_rad`` is skipped;
3. **play**: reference at the scaled time ``speed · t`` (pause/resume ramp the rate);
4. **finish**: hold the episode's last sample until the filters are at rest, then send
   the last command with ``motion_finished``.

Any fault (hand fault, arm error, arm/hand tracking error above a bound for
``track_err_ticks`` ticks, ``overrun_streak`` ticks over the compute budget, SIGINT /
SIGTERM, the e-stop callback, :meth:`Streamer.request_stop`, a filter error) switches to a
**controlled stop**: the arm filter brakes to zero velocity within the limits (velocity
interface), the hand holds or releases (``hand_on_stop``), then the motion is finished.
After an arm error the robot has already stopped itself; only the hand is handled.

Execution log: every tick goes to the ``log`` (an
:class:`~hardware.stream_types.ExecLogSink`: commanded / measured arm and hand joints, twin
object pose when an ``observer`` is given, compute time, overrun); phases, faults and the
stop reason are events. A sink that raises (a full disk, a folder that became unwritable)
is a fault like the others (``log_error``): a controlled stop, never an exception out of the
loop while the arm moves.

The hot loop uses status codes and preallocated arrays; exceptions are caught only at the
driver boundary. Threading: :meth:`Streamer.run` on one thread (the main thread when
signal handlers are to be installed); :meth:`request_stop`, :meth:`pause`,
:meth:`resume` from any thread.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from hardware.filters import FILTER_FINISHED, JointFilter
from hardware.franka.driver import ARM_OK, FrankaArm
from hardware.stream_monitors import Streak, clamped_joints, hand_q, max_abs_diff
from hardware.stream_setup import plan_stream, run_conditions, start_hand
from hardware.stream_types import (
    ARM_DT,
    ExecLogSink,
    HandPort,
    StreamConfig,
    StreamResult,
    clamp_total,
    jitter_us,
    stats_us,
)
from spider_deploy.errors import DriverError
from spider_deploy.formats.execlog import PAUSE_EVENT, RESUME_EVENT, ExecLogDiskFull
from spider_deploy.robots.spec import RobotSpec
from spider_deploy.trajectory import SplineTrack

__all__ = ["Streamer"]


# phases
_START, _HOME_HAND_OPEN, _HOME_ARM, _HOME_HAND, _PLAY, _FINISH, _STOP, _DONE = range(8)
_PHASE_NAMES = ("start", "homing_hand_open", "homing_arm", "homing_hand", "play", "finish", "stop", "done")


class Streamer:
    """Plays one episode on an arm driver and a hand port (see the module docstring).

    Args:
        robot: robot spec (joint names, limits).
        q_ref: episode joint targets (N, n) in ``joint_names`` order, at ``dt`` from ``t0``.
        joint_names: columns of ``q_ref`` (must contain the robot's arm and hand joints).
        dt, t0: episode sample period and first time [s].
        qd0, qd1: episode velocities at the first / last sample (n,), optional.
        arm: an opened :class:`~hardware.franka.driver.FrankaArm`.
        hand: a hand port (the Allegro driver), already started (``begin()``) or running.
        log: the execution log (:class:`~hardware.stream_types.ExecLogSink`), or None.
        observer: returns the twin's object pose (7,) each tick (dry-run), or None.
        estop: polled every tick; returning True triggers a controlled stop.
        hooks: called every tick as ``hook(streamer, t_play)`` (fault injection, tests).
        hand_open: hand pose used for homing (16,), default the spec's open pose.
        q_expected: the joint positions the plan expects the robot to reach (N, n), the
            episode's ``q_expected``, or None. A finger pressing the object stays short of
            its target by design (a grasp squeezes); with ``q_expected`` the hand's tracking
            monitor bounds the deviation from that planned shortfall, |target − measured −
            (q − q_expected)|, instead of |target − measured|.
    """

    _log_append: Callable[..., None] | None  # the log's append while it takes ticks, else None

    def __init__(
        self,
        robot: RobotSpec,
        q_ref: np.ndarray,
        joint_names: Sequence[str],
        dt: float,
        arm: FrankaArm,
        hand: HandPort,
        *,
        t0: float = 0.0,
        qd0: np.ndarray | None = None,
        qd1: np.ndarray | None = None,
        config: StreamConfig | None = None,
        log: ExecLogSink | None = None,
        observer: Callable[[], np.ndarray] | None = None,
        estop: Callable[[], bool] | None = None,
        hooks: Sequence[Callable[[Streamer, float], None]] = (),
        hand_open: np.ndarray | None = None,
        clock_now: Callable[[], float] = time.perf_counter,
        q_expected: np.ndarray | None = None,
    ) -> None:
        config = StreamConfig() if config is None else config
        plan = plan_stream(robot, q_ref, joint_names, dt, config, t0=t0, qd0=qd0, qd1=qd1, q_expected=q_expected)
        self.robot, self.config = robot, config
        self.arm, self.hand, self.log = arm, hand, log
        self.observer, self.estop, self.hooks = observer, estop, list(hooks)
        self._now = clock_now
        self._arm_names: tuple[str, ...] = plan.arm_names
        self.arm_track, self.hand_track = plan.arm_track, plan.hand_track
        self.arm_filter, self.hand_filter = plan.arm_filter, plan.hand_filter
        self._hand_group_tracks = plan.hand_group_tracks
        self._hand_phases, self._hand_leads = plan.hand_phases, plan.hand_leads
        self.checker = plan.checker
        self.hand_open = np.asarray(robot.home[-16:] if hand_open is None else hand_open, dtype=float)
        self.hand_shortfall: SplineTrack | None = plan.hand_shortfall  # for the hand's tracking monitor
        self._shortfall = np.zeros(16)
        # run state
        self._stop_request: str | None = None
        self._lock = threading.Lock()
        self._paused = False
        self.rate = 1.0
        self.t_play = 0.0  # playback time [s] (wall/sim time since play began)
        self.t_ep = 0.0  # episode time [s]
        self.phase = _START
        self.tick = 0
        self.violations = 0
        self.missed_cycles = 0
        self.faults: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.log_errors: list[str] = []  # what the log's sink raised (the first one stopped the run)
        self._log_failing = False
        self._log_path = str(getattr(log, "path", "")) or None
        # scratch
        self._z7 = [0.0] * 7
        self._z16 = [0.0] * 16
        self._hand_open_g = [self.hand_open[g].tolist() for g in self.hand_filter.groups]
        self._hand_start_g = [self.hand_track.q_first[g].tolist() for g in self.hand_filter.groups]
        self._arm_start = self.arm_track.q_first.tolist()
        self.q_cmd = np.zeros(7)
        self.hand_cmd = np.zeros(16)
        self.hand_meas = np.zeros(16)
        self._nan7 = np.full(7, np.nan)
        # what the tick reads, bound once
        self._speed, self._ramp = config.speed, ARM_DT / config.pause_ramp_s
        self._hand_period = config.hand_period_ticks
        self._hand_slots = [(k, ph, len(g)) for k, (ph, g) in
                            enumerate(zip(self._hand_phases, self.hand_filter.groups, strict=True))]
        self._arm_t0, self._arm_dur = self.arm_track.t0, self.arm_track.duration
        self._arm_eval = self.arm_track.eval_scaled
        self._check = self.checker.check
        self._budget = config.compute_budget_s

    # --- control from other threads / callbacks -------------------------------------------

    def request_stop(self, reason: str = "abort") -> None:
        """Ask for a controlled stop (thread-safe; the first reason wins)."""
        with self._lock:
            if self._stop_request is None:
                self._stop_request = reason

    def pause(self) -> None:
        """Ramp the playback rate to zero (the robot comes to rest on the trajectory)."""
        self._paused = True

    def resume(self) -> None:
        self._paused = False

    # --- events ---------------------------------------------------------------------------

    def event(self, level: str, source: str, text: str) -> None:
        t = self.tick * ARM_DT
        rec = {"t": t, "level": level, "source": source, "text": text}
        self.events.append(rec)
        if level == "fault":
            self.faults.append(rec)
        if self.log is not None:
            try:
                self.log.event(t, level, source, text)
            except Exception as err:  # the sink's boundary: a failing log stops the motion, never crashes it
                self._log_failed(err)

    def _log_failed(self, err: Exception) -> None:
        """The execution log's sink raised ``err``: a controlled stop (``log_error``). A disk
        that is full while the writer's reserve takes the rest of the run
        (:class:`~spider_deploy.formats.execlog.ExecLogDiskFull`) keeps the log; any other
        error detaches it (the result and its events still say everything)."""
        if self._log_failing:  # the fault's own event failed too
            return
        self._log_failing = True
        try:
            self.log_errors.append(f"{type(err).__name__}: {err}")
            if not isinstance(err, ExecLogDiskFull):
                self.log = None
                self._log_append = None
            self._fault("log", f"execution log: {type(err).__name__}: {err}", "log_error")
        finally:
            self._log_failing = False

    # --- the run --------------------------------------------------------------------------

    def run(self) -> StreamResult:
        """Home, play, finish (or stop on a fault). Returns the :class:`StreamResult`.

        Raises only for errors before anything moved (e.g. the arm refuses to start:
        :class:`~hardware.franka.types.FrankaError`).
        """
        with run_conditions(self.config, self.request_stop):  # signals as stop requests, GC paused
            self._begin()
            while self.phase != _DONE and self._tick():
                pass
            return self._result()

    # --- the run's phases: start, one tick (monitor, arm, hand, send, account), result -----

    def _begin(self) -> None:
        """Start: the hand driver running, joint-position control started, both filters at
        the commanded / measured state; the first command is exactly the robot's ``q_d``."""
        cfg, arm = self.config, self.arm
        start_hand(self.hand, arm, cfg.hand_start_timeout_s)
        state = arm.start()
        q_c = np.asarray(state.q_d, dtype=float)
        self.q_cmd[:] = q_c
        self.checker.reset(q_c)
        self.arm_filter.reset(q_c)
        self.arm_filter.set_fraction(cfg.homing_fraction, synchronized=True)
        hq = hand_q(self.hand.state())
        self.hand_meas[:] = hq
        self.hand_filter.reset(np.clip(hq, self.hand_filter.lo, self.hand_filter.hi))
        self.hand_filter.set_fraction(cfg.homing_fraction, synchronized=True)
        self.hand_cmd[:] = self.hand_filter.q
        arm.write(self.q_cmd)  # first command: exactly q_d
        self.event("info", "stream", f"start: arm q_d {np.round(q_c, 4).tolist()}")
        self._enter(_HOME_HAND_OPEN)
        self.tick_compute_s: list[float] = []  # per tick [s] (benchmarks)
        self.tick_hand_io_s: list[float] = []
        self._periods: list[float] = []
        self._t_prev: float | None = None
        # tracking errors [rad] and the tick's compute time [s] against their bounds
        self._arm_err = Streak(cfg.arm_track_err_max_rad, cfg.track_err_ticks)
        self._hand_err = Streak(cfg.hand_track_err_max_rad, cfg.track_err_ticks)
        self._overrun = Streak(self._budget, cfg.overrun_streak)
        self._was_paused = False
        self._arm_alive = True
        self._log_append = self.log.append if self.log is not None else None
        self._arm_clamps = 0
        self._hand_clamps = [0] * len(self.hand_filter.filters)
        self._clamp_told: set[str] = set()

    def _tick(self) -> bool:
        """One robot cycle: wait for it, monitor, filter and send the arm's and the hand's
        commands, change phase, log. False when the arm reported an error on reading (the
        robot has stopped itself; nothing more is sent)."""
        arm, now = self.arm, self._now
        if arm.read() != ARM_OK:
            self._arm_alive = False
            self._fault("arm", f"arm error: {arm.fault}", "arm_error")
            return False
        t0 = now()
        if arm.period_ms > 1:
            self._resync(arm.state, arm.period_ms - 1)
        if self._t_prev is not None:
            self._periods.append(t0 - self._t_prev)
        self._t_prev = t0
        tick = self.tick = self.tick + 1
        st = arm.state
        hs = self.hand.spin_once()
        t_io = now() - t0
        hfault = self._monitor(st, hs)
        ph = self.phase  # the phase the arm filter runs in this tick (a hand fault below may stop)
        r = self._arm_step(ph)
        t_io += self._hand_step(tick, ph, hfault)
        self._send(ph, r)
        self._account(tick, st, now() - t0, t_io)
        return True

    def _monitor(self, st: Any, hs: Any) -> Any:
        """The tick's monitors (hand fault, arm tracking error, stop request, e-stop, hooks):
        each one that fires starts the controlled stop. Returns the hand's fault or None."""
        hfault = self.hand.fault
        if hfault is not None and self.phase != _STOP:
            self._fault("hand", f"hand fault: {hfault}", "hand_fault")
        elif hs is not None and int(hs) == 3 and self.phase != _STOP:  # SpinStatus.FAULT
            self._fault("hand", "hand driver reports FAULT", "hand_fault")
        e = max_abs_diff(st.q, st.q_d)
        arm_err = self._arm_err
        if arm_err.update(e) and self.phase != _STOP:
            self._fault("stream", f"arm tracking error {e:.4f} rad exceeds {arm_err.bound} rad "
                        f"for {arm_err.n} ticks", "tracking_error")
        if self._stop_request is not None and self.phase != _STOP:
            reason = self._stop_request
            self._fault("stream" if not reason.startswith("signal") else "signal", f"stop requested: {reason}", reason)
        estop = self.estop
        if estop is not None and self.phase != _STOP and estop():
            self._fault("estop", "e-stop callback fired", "estop")
        for h in self.hooks:
            h(self, self.t_play)
        return hfault

    def _arm_step(self, ph: int) -> int:
        """The arm filter's update of this tick in phase ``ph`` (playback: the reference at
        the scaled episode time; homing: the episode's start; stop: braking; else hold)
        into :attr:`q_cmd`. Returns the filter's status."""
        af = self.arm_filter
        if ph == _PLAY or ph == _FINISH:
            rate = self.rate
            if self._paused is not self._was_paused:  # the log says when the playback time bends
                self._was_paused = self._paused
                self.event("info", "stream", PAUSE_EVENT if self._paused else RESUME_EVENT)
            if self._paused:
                if rate > 0.0:
                    rate = self.rate = max(0.0, rate - self._ramp)
            elif rate < 1.0:
                rate = self.rate = min(1.0, rate + self._ramp)
            s = self._speed * rate
            self.t_play += ARM_DT
            t_ep = self.t_ep = self.t_ep + s * ARM_DT
            p, v, a = self._arm_eval(self._arm_t0 + t_ep, s)
            r = af.track_lists(p, v, a)
        elif ph == _HOME_ARM:
            r = af.track(self._arm_start, self._z7, self._z7)
        elif ph == _STOP:
            r = af.brake() if self._arm_alive else FILTER_FINISHED
        else:  # holding while the hand homes
            r = af.track(af.q_list, self._z7, self._z7)
        if r < 0:
            if ph != _STOP:
                self._fault("stream", f"arm filter: {af.error}", "filter_error")
                r = af.brake()
            if r < 0:  # even the stop failed: hold the last command (robot will judge)
                af.reset(self.q_cmd, None, None)
        if af.clamps != self._arm_clamps:  # rare: a target beyond the range was clamped
            self._arm_clamps = af.clamps
            self._clamp_events(af, self._arm_names)
        self.q_cmd[:] = af.q_list
        return r

    def _hand_step(self, tick: int, ph: int, hfault: Any) -> float:
        """The hand at 333 Hz: each filter group runs on its own tick of the period, the
        driver calls on another, so that no single tick carries both (the target is
        computed for the time it is sent); on the sending tick the tracking monitor.
        Returns the time spent in the driver's calls [s]."""
        hm = tick % self._hand_period
        hf = self.hand_filter
        for k, hph, ng in self._hand_slots:
            if hm != hph:
                continue
            if ph == _PLAY or ph == _FINISH:
                s = self._speed * self.rate
                tr = self._hand_group_tracks[k]
                p, v, a = tr.eval_scaled(tr.t0 + self.t_ep + self._hand_leads[k] * s, s)
                hr = hf.track_lists(k, p, v, a)
            elif ph == _HOME_HAND_OPEN or ph == _HOME_ARM:
                z = self._z16[:ng]
                hr = hf.track(k, self._hand_open_g[k], z, z)
            elif ph == _HOME_HAND:
                z = self._z16[:ng]
                hr = hf.track(k, self._hand_start_g[k], z, z)
            else:
                continue
            if hr < 0 and self.phase != _STOP:
                self._fault("stream", f"hand filter: {hf.error}", "filter_error")
            gf = hf.filters[k]
            if gf.clamps != self._hand_clamps[k]:
                self._hand_clamps[k] = gf.clamps
                self._clamp_events(gf, [self.robot.hand.joint_names[j] for j in hf.groups[k]])
            self._hand_done = hf.done
        if hm != 0:
            return 0.0
        now, hand, hand_cmd, hand_meas = self._now, self.hand, self.hand_cmd, self.hand_meas
        t_io = 0.0
        if ph != _STOP:
            hand_cmd[:] = hf.q
            if hfault is None:
                try:
                    t_a = now()
                    hand.set_target(hand_cmd)
                    t_io += now() - t_a
                except DriverError as err:
                    self._fault("hand", f"hand set_target: {err}", "hand_fault")
        t_a = now()
        hst = hand.state()
        t_io += now() - t_a
        hand_meas[:] = hand_q(hst)
        if ph >= _HOME_HAND and ph != _STOP:
            hand_exp = self._shortfall
            hand_exp[:] = hand_cmd
            shortfall = self.hand_shortfall
            if shortfall is not None and (ph == _PLAY or ph == _FINISH):
                # a grasp presses by design: bound the deviation from the planned shortfall
                hand_exp -= shortfall.eval_scaled(shortfall.t0 + self.t_ep, 1.0)[0]
            e = max_abs_diff(hand_meas, hand_exp)
            if self._hand_err.update(e, self._hand_period) and self.phase != _STOP:
                j = int(np.argmax(np.abs(hand_meas - hand_exp)))
                self._fault("stream", f"hand tracking error {e:.3f} rad on "
                            f"{self.robot.hand.joint_names[j]} exceeds {self._hand_err.bound} rad", "tracking_error")
        return t_io

    def _send(self, arm_ph: int, r: int) -> None:
        """The robot's own check of the arm command, the command sent (``motion_finished``
        once the stop or the finish is complete), then the phase transitions. ``arm_ph``,
        ``r``: the phase the arm filter ran in this tick and its status."""
        q_cmd = self.q_cmd
        flags = self._check(q_cmd)
        if flags:
            self.violations += 1
            if self.violations <= 10:
                self.event("error", "stream", f"limit violation in the command: {self.checker.describe(flags)}")
        finished = False
        ph = self.phase
        # a stop is finished once the *braking* filter reports it (a fault raised after
        # this tick's playback update must not end the motion while the arm moves)
        if ph == _STOP and ((arm_ph == _STOP and r == FILTER_FINISHED) or not self._arm_alive):
            finished = True
        elif ph == _FINISH and r == FILTER_FINISHED and self._hand_done \
                and self.t_play - self._t_finish >= self.config.settle_s:
            finished = True
        if self._arm_alive and self.arm.write(q_cmd, finished=finished) != ARM_OK:
            self._arm_alive = False
            self._fault("arm", f"arm error on write: {self.arm.fault}", "arm_error")
            finished = True
        if finished:
            self._enter(_DONE)
        elif ph == _HOME_HAND_OPEN or ph == _HOME_ARM or ph == _HOME_HAND:
            self._homing_step(ph, r)
        elif ph == _PLAY and self.t_ep >= self._arm_dur:
            self._t_finish = self.t_play
            self._enter(_FINISH)

    def _account(self, tick: int, st: Any, c: float, t_io: float) -> None:
        """The tick's compute time ``c`` [s] against the budget (a streak of overruns is a
        fault), and the tick to the execution log."""
        over = c > self._budget
        ov = self._overrun
        if ov.update(c) and self.phase != _STOP and self.phase != _DONE:
            self._fault("stream", f"{ov.n} consecutive ticks over the compute budget "
                        f"{self._budget * 1e6:.0f} us (last {c * 1e6:.0f} us)", "overrun")
        self.tick_compute_s.append(c)
        self.tick_hand_io_s.append(t_io)
        if self._log_append is not None:
            obs = self.observer
            try:
                self._log_append(tick * ARM_DT, self.q_cmd, st.q, self.hand_cmd, self.hand_meas, compute_s=c,
                                 overrun=over, object_pose_twin=obs() if obs is not None else None)
            except Exception as err:  # the sink's boundary (see _log_failed)
                self._log_failed(err)

    def _clamp_events(self, f: JointFilter, names: Sequence[str]) -> None:
        """An event for each joint of filter ``f`` (columns ``names``) clamped for the first time."""
        for i, n in enumerate(names):
            if f.clamp_ticks[i] and n not in self._clamp_told:
                self._clamp_told.add(n)
                self.event("warning", "stream", f"target clamped: {n} {f.clamp_excess[i]:.4f} rad beyond "
                           f"[{f.lo[i]:.4f}, {f.hi[i]:.4f}] rad (its limits less the stream's margin)")

    def clamped(self) -> dict[str, dict[str, float]]:
        """Joints whose target was clamped: {joint: {"ticks": updates clamped (the arm's 1 ms
        ticks, the hand's 3 ms updates), "max_excess_rad": the largest excess [rad]}}."""
        parts = [(self.arm_filter, list(self._arm_names))]
        parts += [(f, [self.robot.hand.joint_names[j] for j in g])
                  for f, g in zip(self.hand_filter.filters, self.hand_filter.groups, strict=True)]
        return clamped_joints(parts)

    def _result(self) -> StreamResult:
        """Wrap-up: the run's result (the stop reason, counters, timing statistics)."""
        clamped = self.clamped()
        total = clamp_total(clamped)
        if clamped:
            self.event("warning", "stream", f"clamped: {total['joint_ticks']} joint-tick(s) on {total['joints']} "
                       f"joint(s), at most {total['max_excess_rad']:.4f} rad beyond the range: "
                       + ", ".join(f"{n} {c['ticks']}x {c['max_excess_rad']:.4f} rad" for n, c in clamped.items()))
        self.event("info", "stream", f"done: {self._stop_reason}")
        compute, hand_io, arm = self.tick_compute_s, self.tick_hand_io_s, self.arm
        return StreamResult(
            completed=self._stop_reason == "completed", stop_reason=self._stop_reason, ticks=self.tick,
            overruns=self._overrun.over, missed_cycles=self.missed_cycles,
            limit_violations=self.violations, clamped=clamped, clamped_total=total, arm_track_err_max_rad=self._arm_err.max,
            hand_track_err_max_rad=self._hand_err.max, faults=list(self.faults), events=list(self.events),
            compute_us=stats_us(compute), period_jitter_us=jitter_us(self._periods),
            stream_compute_us=stats_us([c - h for c, h in zip(compute, hand_io, strict=True)]),
            hand_io_us=stats_us(hand_io),
            homing_s=self._phase_time.get("homing", 0.0), play_s=self.t_play,
            stop_s=self._phase_time.get("stop", 0.0),
            log_path=self._log_path, log_errors=list(self.log_errors),
            arm_q_final=[float(x) for x in (arm.state.q if arm.state is not None else self._nan7)],
            hand_q_final=[float(x) for x in self.hand_meas],
        )

    # --- phases -----------------------------------------------------------------------------

    _stop_reason = "completed"
    _t_finish = 0.0
    _phase_t0 = 0
    _hand_done = True

    @property
    def _phase_time(self) -> dict[str, float]:
        return getattr(self, "_ptimes", {})

    def _enter(self, phase: int) -> None:
        prev = self.phase
        if not hasattr(self, "_ptimes"):
            self._ptimes: dict[str, float] = {}
        dur = (self.tick - self._phase_t0) * ARM_DT
        key = "homing" if prev in (_HOME_HAND_OPEN, _HOME_ARM, _HOME_HAND) else _PHASE_NAMES[prev]
        self._ptimes[key] = self._ptimes.get(key, 0.0) + dur
        self._phase_t0 = self.tick
        self.phase = phase
        if phase == _PLAY:
            self.arm_filter.set_fraction(self.config.limit_fraction, synchronized=False)
            self.hand_filter.set_fraction(self.config.limit_fraction, synchronized=False)
            self.t_play = 0.0
            self.t_ep = 0.0
        elif phase == _STOP:
            self.arm_filter.set_fraction(self.config.limit_fraction, synchronized=False)
        if phase != _DONE:
            self.event("info", "stream", f"phase {_PHASE_NAMES[phase]}")
        self._hand_done = False
        self._phase_settle = 0

    def _homing_step(self, ph: int, r: int) -> None:
        cfg = self.config
        tol = cfg.homing_tolerance_rad
        if ph == _HOME_HAND_OPEN:
            if self.tick - self._phase_t0 == 1 and np.max(np.abs(self.hand_filter.q - self.hand_open)) < tol:
                self._enter(_HOME_ARM)
                return
            if self._hand_done:
                self._settle_then(_HOME_ARM)
        elif ph == _HOME_ARM:
            if r == FILTER_FINISHED:
                self._settle_then(_HOME_HAND)
        elif ph == _HOME_HAND:
            if self._hand_done and r == FILTER_FINISHED:
                self._settle_then(_PLAY)

    def _resync(self, st: Any, missed: int) -> None:
        """The robot ran ``missed`` cycles on extrapolated commands: continue the filter
        and the limit checks from the motion it actually commanded."""
        self.missed_cycles += missed
        if self.missed_cycles <= 10 * missed:  # log the first few
            self.event("warning", "arm", f"{missed} cycle(s) without a command: the robot extrapolated; "
                       "continuing from its commanded state")
        q, dq, ddq = (np.asarray(x, dtype=float) for x in (st.q_d, st.dq_d, st.ddq_d))
        # dq_d / ddq_d are backward differences; ruckig's state is the trajectory's own
        # velocity at the sample: for the robot's constant-acceleration extrapolation that is
        # dq_d + ddq_d·dt/2 (without this the next command would carry a jerk of a/(2 dt²))
        self.arm_filter.reset(q, dq + 0.5 * ARM_DT * ddq, ddq)
        self.checker.resync(q, dq, ddq)
        self.q_cmd[:] = q

    def _settle_then(self, nxt: int) -> None:
        self._phase_settle = getattr(self, "_phase_settle", 0) + 1
        if self._phase_settle * ARM_DT >= self.config.settle_s:
            self._enter(nxt)

    def _fault(self, source: str, text: str, reason: str) -> None:
        if self.phase in (_STOP, _DONE):
            self.event("warning", source, f"during stop: {text}")
            return
        self._stop_reason = reason
        self.event("fault", source, text)
        self._enter(_STOP)
        self._stop_hand()

    def _stop_hand(self) -> None:
        hand = self.hand
        try:
            if self.config.hand_on_stop == "release":
                hand.release()
            else:
                hand.hold()
            self.event("info", "stream", f"hand {self.config.hand_on_stop}")
        except DriverError as err:
            self.event("warning", "hand", f"hand {self.config.hand_on_stop} failed: {err}")

