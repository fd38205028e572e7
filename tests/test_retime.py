"""Retiming (retarget.retime): the slowdown a joint trajectory needs, the retimed demo,
the record a kinematic reference keeps, and the pipeline's use of it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from retarget.retime import (
    RetimeConfig,
    plan_retiming,
    retime_demo,
    retiming_from_record,
    retiming_record,
    slowdown_profile,
)
from spider_deploy import geometry as geo
from spider_deploy.demos.default import make_default_demo
from spider_deploy.errors import ConfigError

DT = 0.005
VEL = np.array([2.0, 2.0])
ACC = np.array([1e4, 1e4])  # accelerations free: the velocity term alone decides
NAMES = ("a", "b")


def _ramp_trajectory(speed_of_limit: float, duration: float = 2.0) -> np.ndarray:
    """Joint a at rest, then moving at ``speed_of_limit`` x 0.8 x its limit for 1 s, then at rest."""
    t = np.arange(int(round(duration / DT)) + 1) * DT
    v = np.where((t > 0.5) & (t < 1.5), speed_of_limit * 0.8 * VEL[0], 0.0)
    q = np.zeros((len(t), 2))
    q[:, 0] = np.cumsum(v) * DT
    return q


def test_a_joint_at_twice_the_allowed_speed_needs_a_slowdown_of_two():
    s, worst = slowdown_profile(_ramp_trajectory(2.0), DT, VEL, ACC, RetimeConfig(window_s=0.0, smoothing_s=0.01))
    mid = slice(int(0.7 / DT), int(1.3 / DT))
    assert np.allclose(s[mid], 2.0, atol=0.02)
    assert np.all(worst[mid] == 0)
    assert s[: int(0.4 / DT)].max() == pytest.approx(1.0)  # at rest: no slowdown


def test_the_slowdown_is_capped_and_the_cap_is_reported():
    cfg = RetimeConfig(max_slowdown=3.0, window_s=0.0, smoothing_s=0.01)
    rt = plan_retiming(_ramp_trajectory(10.0), DT, VEL, ACC, 30.0, NAMES, cfg)
    assert rt is not None
    assert rt.summary["slowdown_max"] == pytest.approx(3.0)
    assert rt.summary["slowdown_max_joint"] == "a"
    # 1 s at 3x (plus the smoothing's edges) instead of 1 s: about 2 s longer
    assert rt.duration_s == pytest.approx(2.0 + 2.0, abs=0.1)
    st = rt.summary["stretches_demo_s"]
    assert len(st) == 1 and st[0][0] == pytest.approx(0.5, abs=0.05) and st[0][1] == pytest.approx(1.5, abs=0.05)


def test_a_slow_trajectory_is_left_alone():
    assert plan_retiming(_ramp_trajectory(0.9), DT, VEL, ACC, 30.0, NAMES, RetimeConfig()) is None
    assert plan_retiming(_ramp_trajectory(3.0), DT, VEL, ACC, 30.0, NAMES, RetimeConfig(enabled=False)) is None


def test_the_retimed_clock_is_monotone_and_keeps_both_ends():
    rt = plan_retiming(_ramp_trajectory(2.5), DT, VEL, ACC, 30.0, NAMES, RetimeConfig())
    assert rt is not None
    src = rt.source_times
    assert src[0] == 0.0 and np.all(np.diff(src) > 0)
    assert src[-1] <= 2.0 + 1e-9 and src[-1] > 2.0 - 1.0 / 30.0
    assert rt.duration_s > 2.0
    # where the joint moves, the new clock runs about 2.5x slower than the demo's
    mid = (src > 0.8) & (src < 1.2)
    assert np.allclose(np.diff(src)[mid[:-1]] * 30.0, 1 / 2.5, atol=0.05)


def test_a_retimed_demo_is_the_same_motion_played_slower():
    demo = make_default_demo(seed=0)
    T = float(demo.times[-1])
    # slow the middle third down by 2 (a synthetic trajectory of the demo's length)
    t = np.arange(int(round(T / DT)) + 1) * DT
    v = np.where((t > T / 3) & (t < 2 * T / 3), 2.0 * 0.8 * VEL[0], 0.0)
    q = np.stack([np.cumsum(v) * DT, np.zeros_like(t)], axis=1)
    rt = plan_retiming(q, DT, VEL, ACC, demo.fps, NAMES, RetimeConfig())
    assert rt is not None
    slow = retime_demo(demo, rt)
    assert slow.n_frames == len(rt.source_times) > demo.n_frames
    assert slow.fps == demo.fps
    # both ends are the demo's; every retimed frame is the demo at its source time
    np.testing.assert_allclose(slow.object_pose[0], demo.object_pose[0], atol=1e-12)
    np.testing.assert_allclose(slow.fingertips[-1], geo.interpolate_linear(demo.times, demo.fingertips,
                                                                            rt.source_times[-1:])[0], atol=1e-12)
    k = len(rt.source_times) // 2
    want = geo.interpolate_linear(demo.times, demo.fingertips, rt.source_times[k:k + 1])[0]
    np.testing.assert_allclose(slow.fingertips[k], want, atol=1e-12)
    # the fingertips move at most as fast as in the demo, and slower in the stretch
    sp_demo = np.linalg.norm(np.diff(demo.fingertips, axis=0), axis=2).max() * demo.fps
    sp_slow = np.linalg.norm(np.diff(slow.fingertips, axis=0), axis=2).max() * slow.fps
    assert sp_slow <= sp_demo + 1e-9
    assert "retimed" in slow.processing
    with pytest.raises(ConfigError, match="fps"):
        retime_demo(demo, dataclasses.replace(rt, fps=demo.fps * 2))


def test_the_kinematic_reference_record_round_trips_and_is_checked():
    rt = plan_retiming(_ramp_trajectory(2.0), DT, VEL, ACC, 30.0, NAMES, RetimeConfig())
    rec = retiming_record(rt, RetimeConfig())
    back = retiming_from_record(rec, 2.0)
    assert back is not None
    np.testing.assert_allclose(back.source_times, rt.source_times, atol=1e-8)
    assert back.summary == rt.summary
    assert retiming_from_record(retiming_record(None, RetimeConfig()), 2.0) is None
    bad = dict(rec, source_times=list(reversed(rec["source_times"])))
    with pytest.raises(ConfigError, match="monotone"):
        retiming_from_record(bad, 2.0)
    with pytest.raises(ConfigError, match="monotone"):
        retiming_from_record(rec, 1.0)  # longer than the demo it is for
    with pytest.raises(ConfigError, match="incomplete"):
        retiming_from_record({"applied": True}, 2.0)


@pytest.mark.parametrize("bad", [dict(fraction=0.0), dict(fraction=1.5), dict(smoothing_s=-1.0),
                                 dict(min_slowdown=0.5), dict(min_slowdown=5.0, max_slowdown=4.0)])
def test_bad_settings_are_refused_by_name(bad):
    with pytest.raises(ConfigError, match="RetimeConfig"):
        RetimeConfig(**bad)


def test_bad_trajectories_are_refused():
    with pytest.raises(ConfigError, match="q must be"):
        slowdown_profile(np.zeros((2, 2)), DT, VEL, ACC, RetimeConfig())
    with pytest.raises(ConfigError, match="vel and acc"):
        slowdown_profile(np.zeros((10, 2)), DT, np.array([1.0]), ACC, RetimeConfig())
    with pytest.raises(ConfigError, match="dt"):
        slowdown_profile(np.zeros((10, 2)), 0.0, VEL, ACC, RetimeConfig())


def test_the_pipeline_retimes_a_fast_demo_and_reuses_its_kinematic_reference():
    """The default demo played 2.5x faster needs retiming; the report says so, the episode is
    longer than the fast demo, and the written kinematic reference fits a second run."""
    from retarget.pipeline import PipelineConfig, kinref_matches, retarget

    demo = make_default_demo(seed=0)
    fast = dataclasses.replace(demo, fps=demo.fps * 2.5)
    cfg = PipelineConfig(preset="ci", seed=3, refine=False, optimize=False)
    out = retarget(fast, cfg)
    rt = out.report["retime"]
    assert rt["applied"] and rt["slowdown_max"] > 1.05
    assert rt["duration_s"] > rt["duration_demo_s"] == pytest.approx(float(fast.times[-1]), abs=1.0 / fast.fps)
    assert out.report["frames"] == rt["frames_demo"]
    assert out.episode.times[-1] == pytest.approx(rt["duration_s"], abs=2 * cfg.dt)
    assert kinref_matches(out.kinref, fast, cfg) is None
    again = retarget(fast, cfg, kinref=out.kinref)
    assert again.report["timings_s"]["ik_cached"] is True
    np.testing.assert_allclose(again.episode.q, out.episode.q)
    off = dataclasses.replace(cfg, retime=RetimeConfig(enabled=False))
    assert "retimed" in kinref_matches(out.kinref, fast, off)
    assert "retiming settings" in kinref_matches(out.kinref, fast, dataclasses.replace(cfg, retime=RetimeConfig(
        fraction=0.5)))
