"""Evaluation metrics and success rules (retarget.evaluate)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from retarget.evaluate import SPIDER_RULE, STRICT_RULE, evaluate_tracking, lowest_point_height
from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError


def _demo_track(T: int = 61, fps: float = 30.0, lift: float = 0.15):
    t = np.arange(T) / fps
    s = np.clip((t - 0.5) / 1.0, 0.0, 1.0)
    pose = np.zeros((T, 7))
    pose[:, 0] = 0.5
    pose[:, 2] = 0.04 + lift * s
    pose[:, 3] = 1.0
    return t, pose


def _box():
    h = np.array([0.03, 0.03, 0.04])
    return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h


def test_identical_trajectory_is_perfect_on_any_clock():
    t, pose = _demo_track()
    ts = np.arange(0, t[-1] + 1e-9, 0.01)  # the sim clock, 100 Hz
    sim = geo.interpolate_poses(t, pose, ts)
    m = evaluate_tracking(ts, sim, t, pose, vertices=_box())
    assert m.object_pos_err_mean_m < 1e-12 and m.object_rot_err_max_rad < 1e-6
    assert m.success_spider and m.success_strict
    assert m.lift_ratio == pytest.approx(1.0, abs=1e-9)
    assert m.demo_lift_m == pytest.approx(0.15, abs=1e-9)


def test_offsets_separate_the_two_rules():
    t, pose = _demo_track()
    off = pose.copy()
    off[:, 1] += 0.04  # 4 cm everywhere: SPIDER yes, strict no (mean >= 3 cm)
    m = evaluate_tracking(t, off, t, pose)
    assert m.object_pos_err_mean_m == pytest.approx(0.04)
    assert m.success_spider and not m.success_strict
    rot = pose.copy()
    rot[:, 3:] = geo.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.4)  # 0.4 rad everywhere
    m = evaluate_tracking(t, rot, t, pose)
    assert m.object_rot_err_mean_rad == pytest.approx(0.4, abs=1e-9)
    assert m.success_spider and not m.success_strict
    far = pose.copy()
    far[:, 0] += 0.2
    assert not evaluate_tracking(t, far, t, pose).success_spider


def test_final_error_matters_for_the_strict_rule():
    t, pose = _demo_track()
    sim = pose.copy()
    sim[-3:, 2] -= 0.15  # drops the object at the very end
    m = evaluate_tracking(t, sim, t, pose)
    assert m.object_pos_err_mean_m < 0.03 and m.object_pos_err_final_m > 0.05
    assert m.success_spider and not m.success_strict


def test_lift_ratio_uses_the_lowest_point_and_a_tilted_object():
    t, pose = _demo_track(lift=0.10)
    v = _box()
    sim = pose.copy()
    sim[:, 2] = pose[0, 2]  # never lifted
    m = evaluate_tracking(t, sim, t, pose, vertices=v)
    assert m.lift_ratio == pytest.approx(0.0)
    # lowest point of a box tilted by 90° about x: half-height becomes the half-depth
    q = geo.quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), math.pi / 2)
    z = lowest_point_height(np.concatenate([[0, 0, 1.0], q])[None], v)
    assert z[0] == pytest.approx(1.0 - 0.03)


def test_rules_and_bad_inputs():
    assert SPIDER_RULE.passes(0.09, 0.49, 10.0) and not SPIDER_RULE.passes(0.1, 0.1, 0.0)
    assert STRICT_RULE.passes(0.029, 0.29, 0.049) and not STRICT_RULE.passes(0.029, 0.29, 0.05)
    t, pose = _demo_track()
    bad = pose.copy()
    bad[10, 0] = np.nan
    m = evaluate_tracking(t, bad, t, pose)
    assert not m.success_spider and not m.success_strict and math.isnan(m.object_pos_err_mean_m)
    assert m.to_dict()["object_pos_err_mean_m"] is None
    with pytest.raises(ConfigError, match="do not match"):
        evaluate_tracking(t[:-1], pose, t, pose)


def test_contact_check_requires_demo_contact_and_the_robot_touching():
    from retarget.evaluate import check_contacts

    N, dt = 200, 0.01
    flags = np.zeros((N, 4), bool)
    robot = np.zeros(N, bool)
    # the demo's hand never touches: nothing is manipulated, whatever the robot does
    c = check_contacts(flags, robot | True, dt)
    assert not c.ok and "nothing is manipulated" in c.reason and c.demo_contact_s == 0.0
    assert not check_contacts(None, robot, dt).ok
    # 1 s of demo contact; the robot touches during 0.4 s of it, and elsewhere (not counted)
    flags[50:150, 1] = True
    robot[50:90] = True
    robot[160:] = True
    c = check_contacts(flags, robot, dt)
    assert not c.ok and c.share == pytest.approx(0.4) and "40%" in c.reason
    assert c.demo_contact_s == pytest.approx(1.0) and c.robot_contact_s == pytest.approx(0.4)
    robot[90:110] = True
    c = check_contacts(flags, robot, dt)
    assert c.ok and c.reason == "" and c.share == pytest.approx(0.6)
    assert check_contacts(flags, robot, dt, min_share=0.7).ok is False
    with pytest.raises(ConfigError, match="same rows"):
        check_contacts(flags[:-1], robot, dt)
    with pytest.raises(ConfigError, match="min_share"):
        check_contacts(flags, robot, dt, min_share=0.0)


def test_success_needs_the_contact_check_tracking_alone_is_kept():
    from retarget.evaluate import check_contacts

    t = np.linspace(0.0, 2.0, 61)
    pose = np.tile([0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0], (t.size, 1))
    m = evaluate_tracking(t, pose, t, pose)  # a resting object left alone: perfect tracking
    assert m.success_spider and m.success_strict and m.tracking_spider and m.contact_check is None
    g = m.with_contacts(check_contacts(np.zeros((t.size, 4), bool), np.zeros(t.size, bool), 2.0 / 60))
    assert not g.success_spider and not g.success_strict
    assert g.tracking_spider and g.tracking_strict
    d = g.to_dict()
    assert d["contact_check"]["ok"] is False and d["contact_check"]["share"] is None  # NaN -> None
