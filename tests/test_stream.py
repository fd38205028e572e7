"""The streamer: interpolation, the ruckig filter with position limits, homing, playback."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from hardware.filters import FILTER_ERROR, FILTER_FINISHED, FILTER_LIMIT, JointFilter
from hardware.franka.limits import JointMotionChecker
from hardware.session import dry_run
from hardware.stream_types import StreamConfig
from spider_deploy.formats.execlog import load_execlog
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.franka import PANDA
from spider_deploy.trajectory import SplineTrack

ROBOT = get_robot_spec("franka_allegro")
CFG = StreamConfig(install_signal_handlers=False)


# --- spline ------------------------------------------------------------------------------


def test_spline_interpolates_and_is_c2():
    rng = np.random.default_rng(0)
    q = np.cumsum(rng.normal(size=(40, 3)) * 0.01, axis=0)
    qd0, qd1 = np.array([0.1, 0.0, -0.2]), np.zeros(3)
    s = SplineTrack(0.5, 0.01, q, qd0, qd1)
    p, v, a = np.zeros(3), np.zeros(3), np.zeros(3)
    for k in range(40):
        s.eval(0.5 + k * 0.01 + 1e-12, p, v, a)
        np.testing.assert_allclose(p, q[k], atol=1e-9)
    # position, velocity and acceleration continuous at every knot: segment i-1 at its end
    # (u = h) equals segment i at u = 0
    h = 0.01
    for i in range(1, 39):
        a0, a1, a2, a3 = s.coef[i - 1]
        b0, b1, b2, _ = s.coef[i]
        np.testing.assert_allclose(a0 + a1 * h + a2 * h**2 + a3 * h**3, b0, atol=1e-12)
        np.testing.assert_allclose(a1 + 2 * a2 * h + 3 * a3 * h**2, b1, atol=1e-9)
        np.testing.assert_allclose(2 * a2 + 6 * a3 * h, 2 * b2, atol=1e-6)
    # clamped end velocity, and eval == sample
    _, v0, _ = s.sample(np.array([0.5 + 1e-9]))
    np.testing.assert_allclose(v0[0], qd0, atol=1e-5)
    ts = np.linspace(0.5, 0.89, 17)
    P, V, A = s.sample(ts)
    for i, t in enumerate(ts):
        s.eval(t, p, v, a)
        np.testing.assert_allclose(np.stack([p, v, a]), np.stack([P[i], V[i], A[i]]), atol=1e-9)


# --- filter -------------------------------------------------------------------------------


def _panda_filter(margin=0.01):
    a = PANDA.as_arrays()
    return JointFilter(7, 1e-3, a["lower"], a["upper"], 0.9 * a["vel"], 0.9 * a["acc"], 0.9 * a["jerk"],
                       margin=margin)


def test_filter_keeps_positions_inside_the_limits_and_the_stream_valid():
    f = _panda_filter()
    q0 = np.array(PANDA.home)
    q0[0] = PANDA.joints[0].upper - 0.3
    f.reset(q0)
    checker = JointMotionChecker(PANDA)
    checker.reset(q0)
    target = q0.copy()
    target[0] = PANDA.joints[0].upper + 0.5  # beyond the limit, and moving toward it fast
    vel = np.zeros(7)
    vel[0] = 2.0
    for _ in range(1500):
        r = f.track(target, vel, np.zeros(7))
        assert r >= 0
        assert f.q[0] <= PANDA.joints[0].upper - 0.01 + 1e-9
        assert checker.check(f.q) == 0, checker.describe()
    assert f.q[0] == pytest.approx(PANDA.joints[0].upper - 0.01, abs=1e-6)


def test_filter_brake_stops_within_the_limits():
    f = _panda_filter()
    q0 = np.array(PANDA.home)
    f.reset(q0, dq=0.9 * PANDA.as_arrays()["vel"] * np.sign(np.random.default_rng(1).normal(size=7)) * 0.5)
    checker = JointMotionChecker(PANDA)
    checker.resync(q0, f.dq, np.zeros(7))
    steps = 0
    r = f.brake()
    while r != FILTER_FINISHED and steps < 2000:
        assert checker.check(f.q) == 0, checker.describe()
        r = f.brake()
        steps += 1
    assert r == FILTER_FINISHED and steps < 500 and np.abs(f.dq).max() < 1e-9


def test_filter_reports_an_output_outside_the_range():
    f = _panda_filter(margin=0.0)
    q0 = np.array(PANDA.home)
    q0[3] = PANDA.joints[3].upper - 1e-4
    f.reset(q0, dq=np.r_[0, 0, 0, 2.0, 0, 0, 0])  # too fast to stop before the limit
    codes = {f.brake() for _ in range(50)}
    assert FILTER_LIMIT in codes


def test_filter_refuses_a_nan_target_instead_of_clamping_it():
    f = _panda_filter()
    q0 = np.array(PANDA.home)
    f.reset(q0)
    target = q0.copy()
    target[2] = np.nan
    assert f.track(target, np.zeros(7), np.zeros(7)) == FILTER_ERROR
    assert "nan" in f.error.lower()


def test_filter_track_leaves_its_inputs_alone_and_matches_track_lists():
    a, b = _panda_filter(), _panda_filter()
    q0 = np.array(PANDA.home)
    a.reset(q0)
    b.reset(q0)
    p = (q0 + np.r_[10.0, 0, 0, 0, 0, 0, 0]).tolist()  # beyond the range: clamped
    v = [5.0] * 7  # beyond the velocity limit: clamped
    acc = [0.0] * 7
    keep = (list(p), list(v), list(acc))
    for _ in range(20):
        ra = a.track(p, v, acc)
        rb = b.track_lists(list(p), list(v), list(acc))
        assert ra == rb >= 0
        assert a.q_list == b.q_list
    assert (p, v, acc) == keep
    np.testing.assert_array_equal(a.q, np.array(a.q_list))
    assert a.q[0] <= PANDA.joints[0].upper - 0.01 + 1e-9


def test_eval_scaled_matches_sample():
    rng = np.random.default_rng(3)
    q = np.cumsum(rng.normal(size=(30, 4)) * 0.01, axis=0)
    s = SplineTrack(0.2, 0.01, q, smoothing_s=0.01)
    ts = np.linspace(0.19, 0.5, 41)
    P, V, A = s.sample(ts)
    for k, t in enumerate(ts):
        p, v, a = s.eval_scaled(float(t), 0.7)
        np.testing.assert_allclose(p, P[k], atol=1e-12)
        np.testing.assert_allclose(v, 0.7 * V[k], atol=1e-9)
        np.testing.assert_allclose(a, 0.49 * A[k], atol=1e-6)


# --- whole runs on the twin ----------------------------------------------------------------


def test_play_completes_in_lockstep_with_zero_violations(tmp_path):
    ep = synthetic_episode(duration=1.0, model_identity="project")
    log = tmp_path / "run.npz"
    res = dry_run(ep, log_path=str(log), config=CFG, start_arm_q=np.asarray(ep.q[0, :7]), settle_s=0.1)
    rep = res.report()
    assert rep["completed"] and rep["stop_reason"] == "completed", rep["faults"]
    assert rep["limit_violations"] == 0 and rep["overruns"] >= 0
    assert rep["arm_track_err_max_rad"] < 0.03
    assert rep["hand_track_err_max_rad"] < 0.3
    assert rep["object_pos_err_final_m"] < 0.01  # nothing touches the box: it stays
    phases = [e["text"] for e in rep["events"] if e["text"].startswith("phase")]
    assert phases == ["phase homing_hand_open", "phase homing_arm", "phase homing_hand", "phase play", "phase finish"]
    L = load_execlog(log)
    assert L.complete and L.n_ticks == rep["ticks"] and L.object_pose_twin is not None
    # the last command is the episode's end, at rest
    np.testing.assert_allclose(L.arm_q_cmd[-1], ep.q[-1, :7], atol=1e-6)
    assert np.abs(np.diff(L.arm_q_cmd[-3:], axis=0)).max() < 1e-9


def test_far_start_is_homed_not_jumped(tmp_path):
    ep = synthetic_episode(duration=0.6, arm_amp=(0.05,) * 7, hand_amp=0.1, model_identity="project")
    start = np.asarray(ep.q[0, :7]) + np.array([0.5, 0.3, -0.4, 0.4, 0.5, -0.4, 0.6])
    log = tmp_path / "home.npz"
    cfg = StreamConfig(install_signal_handlers=False, homing_fraction=0.3)
    rep = dry_run(ep, log_path=str(log), config=cfg, start_arm_q=start, settle_s=0.05).report()
    assert rep["completed"] and rep["limit_violations"] == 0
    L = load_execlog(log)
    np.testing.assert_allclose(L.arm_q_cmd[0], start, atol=2e-3)  # began where the arm was
    steps = np.abs(np.diff(L.arm_q_cmd, axis=0))
    vmax = PANDA.as_arrays()["vel"]
    assert (steps <= 0.3 * vmax * 1e-3 + 1e-9).all()  # at most the homing speed, every tick
    t_play = next(e["t"] for e in rep["events"] if e["text"] == "phase play")
    assert t_play > 0.9  # a slow move, not a jump
    k = int(round(t_play / 1e-3)) - 1
    np.testing.assert_allclose(L.arm_q_cmd[k], ep.q[0, :7], atol=1e-4)  # at the start before playing


def test_pause_and_resume(tmp_path):
    ep = synthetic_episode(duration=0.8, model_identity="project")

    def hook(streamer, t_play):
        if 0.2 <= t_play < 0.7:
            streamer.pause()
        elif t_play >= 0.7:
            streamer.resume()

    from hardware import streamer as S

    seen = {}
    orig = S.Streamer.__init__

    def init(self, *a, **kw):
        kw["hooks"] = [hook, lambda s, t: seen.setdefault(round(t, 3), (s.t_ep, s.arm_filter.dq.copy()))]
        orig(self, *a, **kw)

    S.Streamer.__init__ = init
    try:
        rep = dry_run(ep, log_path=None, config=CFG, start_arm_q=np.asarray(ep.q[0, :7]), settle_s=0.05).report()
    finally:
        S.Streamer.__init__ = orig
    assert rep["completed"] and rep["limit_violations"] == 0
    assert rep["play_s"] > 0.8 + 0.4  # the pause added time
    t_ep_a, dq_a = seen[0.6]
    t_ep_b, _ = seen[0.65]
    assert t_ep_b == pytest.approx(t_ep_a) and np.abs(dq_a).max() < 1e-3  # at rest while paused


def test_realtime_dry_run_is_paced_by_the_wall_clock(tmp_path):
    ep = synthetic_episode(duration=0.5, arm_amp=(0.05,) * 7, hand_amp=0.1, model_identity="project")
    cfg = StreamConfig(install_signal_handlers=False, compute_budget_s=2e-3)  # not an RT kernel
    t0 = time.perf_counter()
    res = dry_run(ep, log_path=str(tmp_path / "rt.npz"), realtime=True, config=cfg,
                  start_arm_q=np.asarray(ep.q[0, :7]), settle_s=0.05)
    wall = time.perf_counter() - t0
    rep = res.report()
    sim = rep["ticks"] * 1e-3
    assert wall >= sim  # never faster than real time
    j = rep["period_jitter_us"]
    assert j["period_p50_us"] > 950 and {"p50", "p99"} <= set(j)  # 1 kHz (or slower), not faster
    assert rep["limit_violations"] == 0
    if not rep["completed"]:  # a loaded machine may stall the loop > 20 ms: the robot's verdict
        assert rep["stop_reason"] == "arm_error"
        assert rep["server"]["errors"] == ["communication_constraints_violation"], rep["server"]


def test_dry_run_refuses_an_episode_that_fails_preflight():
    from spider_deploy.errors import SafetyError

    ep = synthetic_episode(duration=0.3, model_identity="project")  # far too fast for 0.3 s
    with pytest.raises(SafetyError, match="acceleration") as ei:
        dry_run(ep, log_path=None, config=CFG)
    assert "nothing moved" in str(ei.value)


def test_fr3_position_dependent_velocity_limits_in_a_dry_run(tmp_path):
    ep = synthetic_episode("fr3_allegro", duration=0.8, arm_amp=(0.1, -0.1, 0.1, 0.1, 0.1, -0.1, 0.1),
                           model_identity=("x", "0" * 64))
    from hardware.session import preflight_config_for

    res = dry_run(ep, log_path=str(tmp_path / "fr3.npz"), config=CFG, start_arm_q=np.asarray(ep.q[0, :7]),
                  settle_s=0.05, preflight_config=preflight_config_for(CFG, check_model_identity=False))
    rep = res.report()
    assert rep["completed"] and rep["limit_violations"] == 0, rep["faults"]
    log = load_execlog(tmp_path / "fr3.npz")
    assert log.header.arm_joint_names[0] == "fr3_joint1"


def test_hand_monitor_bounds_the_deviation_from_the_planned_shortfall(tmp_path):
    """With ``q_expected`` a finger short of its target by plan (a grasp squeezing) is not a
    fault, and a finger that reaches a target it was planned to stop short of (the object
    is not there) is."""
    import dataclasses

    ep = synthetic_episode(duration=1.0, model_identity="project")
    j = ep.joint_names.index("index_j1")
    cfg = StreamConfig(install_signal_handlers=False, hand_track_err_max_rad=0.4)
    # the plan expected index_j1 to stop 0.5 rad short of its targets: the twin (nothing in
    # the way) reaches them, so the deviation from the plan is 0.5 rad > 0.4
    q_exp = np.array(ep.q, copy=True)
    q_exp[:, j] -= 0.5 * np.sin(np.pi * np.arange(ep.n_steps) / (ep.n_steps - 1))
    bad = dataclasses.replace(ep, q_expected=q_exp)
    rep = dry_run(bad, log_path=str(tmp_path / "a.npz"), config=cfg, start_arm_q=np.asarray(ep.q[0, :7]),
                  settle_s=0.05).report()
    assert rep["stop_reason"] == "tracking_error", rep["faults"]
    assert "index_j1" in rep["faults"][0]["text"]
    assert rep["limit_violations"] == 0
    # the plan expects what happens: no fault, the measured error stays small
    good = dataclasses.replace(ep, q_expected=np.array(ep.q, copy=True))
    rep = dry_run(good, log_path=str(tmp_path / "b.npz"), config=cfg, start_arm_q=np.asarray(ep.q[0, :7]),
                  settle_s=0.05).report()
    assert rep["completed"], rep["faults"]
    assert rep["hand_track_err_max_rad"] < 0.3


def test_garbage_collector_is_paused_during_the_run_and_restored(monkeypatch):
    """StreamConfig.pause_gc: no collector pass lands on a control tick; afterwards the
    collector runs again; ``pause_gc=False`` leaves it alone."""
    import gc

    from hardware import streamer as S

    ep = synthetic_episode(duration=0.6, arm_amp=(0.05,) * 7, hand_amp=0.1, model_identity="project")
    during = []
    orig = S.Streamer.__init__

    def init(self, *a, **kw):
        kw["hooks"] = [lambda s, t: during.append(gc.isenabled())]
        orig(self, *a, **kw)

    monkeypatch.setattr(S.Streamer, "__init__", init)
    assert gc.isenabled()
    rep = dry_run(ep, log_path=None, config=CFG, start_arm_q=np.asarray(ep.q[0, :7]), settle_s=0.05).report()
    assert rep["completed"] and during and not any(during)
    assert gc.isenabled() and gc.get_freeze_count() == 0
    during.clear()
    rep = dry_run(ep, log_path=None, config=dataclasses.replace(CFG, pause_gc=False),
                  start_arm_q=np.asarray(ep.q[0, :7]), settle_s=0.05).report()
    assert rep["completed"] and during and all(during)
