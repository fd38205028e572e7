"""The streamer's filters reproduce a reference that is within the limits.

The ruckig filter exists to keep what is sent within the robot's limits; a reference that
already is must come out unchanged. With ruckig's default per-joint time-optimal profiles
it did not: the filter ran ahead of the reference and, where the reference's acceleration
changed sign, left it (20 mrad on panda_joint2 and 0.22 rad on a finger of the default
demo's episode), which moved the grasped box off the plan in the dry-run.
"""

from __future__ import annotations

import numpy as np
from test_stream_standins import synthetic_episode

from hardware.filters import FILTER_ERROR, FILTER_FINISHED, JointFilter
from hardware.session import dry_run
from hardware.stream_types import ARM_DT, StreamConfig
from spider_deploy.formats.execlog import load_execlog
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.franka import PANDA
from spider_deploy.trajectory import SplineTrack

ROBOT = get_robot_spec("franka_allegro")
EP_DT = 0.005  # [s] the episodes' sample period


def _reference(n: int, center: np.ndarray, amp: float, seed: int, duration: float = 2.0,
               freqs: tuple[float, ...] = (0.4, 0.9, 1.7)) -> SplineTrack:
    """A smooth reference (sums of sines at ``freqs`` [Hz]) sampled at the episode period."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration + 1e-9, EP_DT)
    q = np.tile(np.asarray(center, dtype=float), (len(t), 1))
    for j in range(n):
        for f in freqs:
            q[:, j] += rng.uniform(0.3, 1.0) * amp * np.sin(2 * np.pi * f * t + rng.uniform(0.0, 6.0))
    return SplineTrack(0.0, EP_DT, q, smoothing_s=0.01)


def _track(f: JointFilter, ref: SplineTrack, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Filter outputs and reference positions at every period, starting on the reference."""
    f.reset(*ref.eval_scaled(period, 1.0))
    f.set_fraction(0.9, synchronized=False)
    out, want = [], []
    for k in range(2, int(ref.duration / period)):
        p, v, a = ref.eval_scaled(k * period, 1.0)
        want.append(list(p))
        assert f.track_lists(p, v, a) >= 0, f.error
        out.append(f.q)
    return np.array(out), np.array(want)


def _within(out: np.ndarray, period: float, lim: dict, fraction: float) -> None:
    """Velocity, acceleration and jerk of the output positions (finite differences, as the
    robot checks the commands) within ``fraction`` of the limits."""
    for k, name in ((1, "vel"), (2, "acc"), (3, "jerk")):
        d = np.abs(np.diff(out, k, axis=0)).max(axis=0) / period**k
        assert (d <= fraction * lim[name] * (1 + 1e-3)).all(), f"{name}: {d} vs {fraction} x {lim[name]}"


def test_arm_filter_reproduces_a_reference_within_the_limits():
    lim = PANDA.as_arrays()
    for seed in range(3):
        ref = _reference(7, PANDA.home, 0.03, seed)
        _, v, a = ref.sample(np.arange(0.0, ref.duration, ARM_DT))
        # the reference is inside the filter's 0.9 fraction of the limits
        assert (np.abs(v).max(0) < 0.7 * lim["vel"]).all() and (np.abs(a).max(0) < 0.7 * lim["acc"]).all()
        f = JointFilter(7, ARM_DT, lim["lower"], lim["upper"], lim["vel"], lim["acc"], lim["jerk"], margin=0.01)
        out, want = _track(f, ref, ARM_DT)
        err = np.abs(out - want).max()
        assert err < 1e-6, f"seed {seed}: the filter left the reference by {err:.2e} rad"
        _within(out, ARM_DT, lim, 0.9)


def test_hand_filter_reproduces_a_reference_within_the_limits():
    lim = ROBOT.hand.as_arrays()
    period = ARM_DT * StreamConfig().hand_period_ticks
    center = 0.5 * (lim["lower"] + lim["upper"])
    for seed in range(3):
        ref = _reference(16, center, 0.08, seed)
        f = JointFilter(16, period, lim["lower"], lim["upper"], lim["vel"], lim["acc"], lim["jerk"])
        out, want = _track(f, ref, period)
        err = np.abs(out - want).max()
        assert err < 1e-6, f"seed {seed}: the hand filter left the reference by {err:.2e} rad"


def test_filter_still_limits_a_reference_beyond_the_limits():
    lim = PANDA.as_arrays()
    ref = _reference(7, PANDA.home, 0.05, 0, freqs=(4.0,))  # up to 32 rad/s², within the speed limits
    _, v, a = ref.sample(np.arange(0.0, ref.duration, ARM_DT))
    assert (np.abs(v).max(0) < 0.8 * lim["vel"]).all() and (np.abs(a).max(0) > lim["acc"]).any()
    f = JointFilter(7, ARM_DT, lim["lower"], lim["upper"], lim["vel"], lim["acc"], lim["jerk"], margin=0.01)
    out, want = _track(f, ref, ARM_DT)
    assert np.abs(out - want).max() > 0.005  # it had to leave the reference
    _within(out, ARM_DT, lim, 0.9)


def test_synchronized_hold_finishes():
    """Homing holds the arm with its own position as the target (phase synchronization):
    that must report finished, or the streamer never leaves homing."""
    lim = PANDA.as_arrays()
    f = JointFilter(7, ARM_DT, lim["lower"], lim["upper"], lim["vel"], lim["acc"], lim["jerk"], margin=0.01)
    f.reset(np.array(PANDA.home))
    f.set_fraction(0.2, synchronized=True)
    z = [0.0] * 7
    codes = [f.track(f.q_list, z, z) for _ in range(5)]
    assert codes[-1] == FILTER_FINISHED and FILTER_ERROR not in codes


def test_dry_run_sends_the_episode_unchanged(tmp_path):
    ep = synthetic_episode(duration=0.8, arm_amp=(0.05,) * 7, hand_amp=0.1, model_identity="project")
    cfg = StreamConfig(install_signal_handlers=False)
    log = tmp_path / "track.npz"
    rep = dry_run(ep, log_path=str(log), config=cfg, start_arm_q=np.asarray(ep.q[0, :7]), settle_s=0.05).report()
    assert rep["completed"] and rep["limit_violations"] == 0
    L = load_execlog(log)
    t_play = next(e["t"] for e in rep["events"] if e["text"] == "phase play")
    names = list(ep.joint_names)
    ia = [names.index(n) for n in ROBOT.arm.joint_names]
    ih = [names.index(n) for n in ROBOT.hand.joint_names]
    q = np.asarray(ep.q)
    arm = SplineTrack(0.0, ep.dt, q[:, ia], np.asarray(ep.qd[0])[ia], np.asarray(ep.qd[-1])[ia], smoothing_s=cfg.smoothing_s)
    hand = SplineTrack(0.0, ep.dt, q[:, ih], np.asarray(ep.qd[0])[ih], np.asarray(ep.qd[-1])[ih],
                       smoothing_s=cfg.smoothing_s)
    t_ep = np.asarray(L.t) - t_play
    play = np.nonzero((t_ep > 0.0) & (t_ep < float(ep.times[-1])))[0]
    err_arm = np.abs(np.asarray(L.arm_q_cmd)[play] - arm.sample(t_ep[play])[0]).max()
    assert err_arm < 1e-6, f"the arm command left the episode by {err_arm:.2e} rad"
    sent = play[np.rint(np.asarray(L.t)[play] / ARM_DT).astype(int) % cfg.hand_period_ticks == 0]
    err_hand = np.abs(np.asarray(L.hand_q_cmd)[sent] - hand.sample(t_ep[sent])[0]).max()
    assert err_hand < 1e-4, f"the hand targets left the episode by {err_hand:.2e} rad"


def test_pass_through_matches_ruckig(monkeypatch):
    """A target one constant-jerk period away within the limits is passed through without
    ruckig (the tick's largest cost); the output is what ruckig gives, and a target that
    is not (beyond the acceleration limit, across the spline's knots) still goes to ruckig."""
    lim = PANDA.as_arrays()
    calls = {"n": 0}
    orig = JointFilter._update

    def counting(self):
        calls["n"] += 1
        return orig(self)

    monkeypatch.setattr(JointFilter, "_update", counting)
    ref = _reference(7, PANDA.home, 0.03, 1)

    def make():
        return JointFilter(7, ARM_DT, lim["lower"], lim["upper"], lim["vel"], lim["acc"], lim["jerk"], margin=0.01)

    out, want = _track(make(), ref, ARM_DT)
    n_ticks, n_ruckig = len(out), calls["n"]
    # the spline is C2: a tick across one of its knots is a constant jerk within 1e-9 rad
    # too, so only the first update (the filter not yet in position mode) needs ruckig
    assert n_ruckig <= 2, f"{n_ruckig} of {n_ticks} ticks needed ruckig"
    monkeypatch.setattr(JointFilter, "_reachable", lambda self, *a: False)
    out_r, _ = _track(make(), ref, ARM_DT)
    assert np.abs(out - out_r).max() < 1e-8
    assert np.abs(out - want).max() < 1e-6
    # beyond the limits: never passed through
    monkeypatch.undo()
    monkeypatch.setattr(JointFilter, "_update", counting)
    calls["n"] = 0
    fast = _reference(7, PANDA.home, 0.05, 0, freqs=(4.0,))
    out_f, want_f = _track(make(), fast, ARM_DT)
    assert calls["n"] > 0.2 * len(out_f)
    assert np.abs(out_f - want_f).max() > 0.005
    _within(out_f, ARM_DT, lim, 0.9)


def test_log_dates_the_playback(tmp_path, monkeypatch):
    """The log's ticks map to the episode's time line — the start pose while homing, the
    playback at its speed after the ``phase play`` event, unknown after a pause (logged as
    an event, its ramp is not) — so the twin object is compared with the episode's object
    where the playback was, not at the log's clock (which includes homing)."""
    from spider_deploy.formats.execlog import PAUSE_EVENT, PLAY_EVENT, RESUME_EVENT, playback_times

    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(playback_times(t, 0.5, None, 1.0), 0.5)
    np.testing.assert_allclose(playback_times(t, 0.0, 2.0, 0.5), [0.0, 0.0, 0.0, 0.5, 1.0])
    te = playback_times(t, 0.0, 1.0, 1.0, t_pause=3.0)
    np.testing.assert_allclose(te[:3], [0.0, 0.0, 1.0])
    assert np.isnan(te[3:]).all()

    ep = synthetic_episode(duration=0.8, arm_amp=(0.05,) * 7, hand_amp=0.1, model_identity="project")
    cfg = StreamConfig(install_signal_handlers=False, speed=0.5)
    log = tmp_path / "dated.npz"

    def pause_late(st, t_play):  # pause 0.3 s into the playback, resume 0.2 s later
        if abs(t_play - 0.3) < 0.5 * ARM_DT:
            st.pause()
        elif abs(t_play - 0.5) < 0.5 * ARM_DT:
            st.resume()

    from hardware import streamer as S

    orig = S.Streamer.__init__

    def with_hook(self, *a, **kw):
        kw["hooks"] = list(kw.get("hooks", ())) + [pause_late]
        orig(self, *a, **kw)

    monkeypatch.setattr(S.Streamer, "__init__", with_hook)
    rep = dry_run(ep, log_path=str(log), config=cfg, start_arm_q=np.asarray(ep.q[0, :7]), settle_s=0.05).report()
    assert rep["completed"]
    L = load_execlog(log)
    texts = [(e[0], e[3]) for e in L.events if e[2] == "stream"]
    t_play = next(t for t, x in texts if x == PLAY_EVENT)
    t_pause = next(t for t, x in texts if x == PAUSE_EVENT)
    assert any(x == RESUME_EVENT and t > t_pause for t, x in texts)
    assert t_play > 0.1  # homing took time: log time and episode time differ
    te = L.episode_times(float(ep.times[0]))
    lt = np.asarray(L.t)
    before = lt < t_play
    assert before.any() and np.all(te[before] == ep.times[0])
    mid = (lt >= t_play) & (lt < t_pause)
    np.testing.assert_allclose(te[mid], ep.times[0] + 0.5 * (lt[mid] - t_play), atol=1e-12)
    assert np.isnan(te[lt >= t_pause]).all()
