"""Pre-flight checks: each limit kind refused with the violation named; fault specs."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from hardware.safety import PreflightConfig, parse_fault_spec, preflight
from spider_deploy.errors import ConfigError
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.models import load_model

ROBOT = get_robot_spec("franka_allegro")
IDENT = ("standin", "0" * 64)


@pytest.fixture(scope="module")
def fk_model():
    return load_model("franka_allegro")


def _check(ep, fk_model, **cfg):
    return preflight(ep, ROBOT, fk_model=fk_model, expected_identity=IDENT, config=PreflightConfig(**cfg))


def _kinds(report, subject=None):
    return {v.check for v in report.violations if subject is None or subject in v.subject}


def test_clean_episode_passes(fk_model):
    rep = _check(synthetic_episode(duration=1.0), fk_model)
    assert rep.ok, rep.to_text()
    assert set(rep.checks) >= {"model_identity", "nonfinite", "position", "velocity", "acceleration", "jerk",
                               "table_clearance", "workspace"}


def test_position_violation_named_with_time_value_and_limit(fk_model):
    ep = synthetic_episode(duration=1.0)
    q = np.array(ep.q)
    j = ROBOT.index("panda_joint4")[0]
    q[50:60, j] = ROBOT.joints[j].upper - 0.005  # inside the limit, but within the 0.02 margin
    rep = _check(dataclasses.replace(ep, q=q), fk_model)
    assert not rep.ok
    (v,) = [v for v in rep.violations if v.check == "position"]
    assert v.subject == "joint panda_joint4"
    assert v.limit == pytest.approx(ROBOT.joints[j].upper - 0.02)
    assert v.value == pytest.approx(ROBOT.joints[j].upper - 0.005)
    assert 0.49 <= v.t <= 0.6 and v.count == 10
    assert "panda_joint4 position" in v.message() and "t=0.5" in v.message()


def _bump(duration, amp_by_joint, dt=0.01):
    arm = np.zeros(7)
    for name, a in amp_by_joint.items():
        arm[ROBOT.index(name)[0]] = a
    return synthetic_episode(duration=duration, dt=dt, arm_amp=tuple(arm), hand_amp=0.0)


def test_velocity_violation(fk_model):
    # joint 7: v = amp·w/2 = 3.1 rad/s > 0.9·2.61; a = 9.9 < 18; jerk 31
    ep = _bump(2.0, {"panda_joint7": 2.0})
    rep = _check(ep, fk_model)
    assert _kinds(rep) == {"velocity"}, rep.to_text()
    (v,) = rep.violations
    assert v.subject == "joint panda_joint7" and v.limit == pytest.approx(0.9 * 2.61)
    assert abs(v.value) == pytest.approx(np.pi, rel=0.02)
    # at half speed the same episode is fine (velocity scales with the speed)
    assert _check(ep, fk_model, speed=0.5).ok


def test_acceleration_violation(fk_model):
    # joint 1: v = 1.26 rad/s, a = amp·w²/2 = 15.8 > 0.9·15, jerk 198
    rep = _check(_bump(0.5, {"panda_joint1": 0.2}), fk_model)
    assert _kinds(rep) == {"acceleration"}, rep.to_text()
    assert rep.violations[0].subject == "joint panda_joint1"
    assert "rad/s^2" in rep.violations[0].message()


def test_jerk_violation(fk_model):
    # 1 kHz samples with the acceleration switching ±10 rad/s² every 2 ms: jerk 1e4 > 0.9·7500
    ep = synthetic_episode(duration=0.2, dt=0.001, hand_amp=0.0, arm_amp=(0,) * 7)
    q = np.array(ep.q)
    n = q.shape[0]
    acc = 10.0 * np.where((np.arange(n) // 2) % 2 == 0, 1.0, -1.0)
    vel = np.cumsum(acc) * 1e-3
    q[:, 0] += np.cumsum(vel) * 1e-3
    rep = _check(dataclasses.replace(ep, q=q), fk_model, smoothing_s=0.0)  # as sampled
    assert "jerk" in _kinds(rep, "panda_joint1"), rep.to_text()
    assert "velocity" not in _kinds(rep)


def test_smoothing_removes_sample_noise_within_its_tolerance(fk_model):
    ep = synthetic_episode(duration=1.0)
    q = np.array(ep.q)
    # 0.2 mrad of noise away from the ends (the smoothing tapers off over 3σ at the ends)
    q[5:-5, 2] += 2e-4 * np.random.default_rng(0).standard_normal(q.shape[0] - 10)
    noisy = dataclasses.replace(ep, q=q)
    raw = _check(noisy, fk_model, smoothing_s=0.0)
    assert "jerk" in _kinds(raw, "panda_joint3")  # at 100 Hz, noise is jerk
    assert _check(noisy, fk_model).ok  # the streamer's 10 ms smoothing removes it
    q[50, 2] += 0.05  # a 5 cm spike: smoothing it away would move the target too far
    rep = _check(dataclasses.replace(ep, q=q), fk_model, smoothing_s=0.03)
    sm = [v for v in rep.violations if v.check == "smoothing"]
    assert sm and sm[0].subject == "joint panda_joint3" and sm[0].limit == pytest.approx(0.01)


def test_hand_limits_checked_at_333_hz(fk_model):
    ep = synthetic_episode(duration=0.3, hand_amp=0.9)  # fingers: v = 9.4 rad/s > 0.9·7
    rep = _check(ep, fk_model)
    assert "velocity" in _kinds(rep, "index_j1")


def test_nan_is_refused():
    ep = synthetic_episode(duration=0.5)
    q = np.array(ep.q)
    q[10, 9] = np.nan
    fake = types.SimpleNamespace(**{f.name: getattr(ep, f.name) for f in dataclasses.fields(ep)})
    fake.q = q
    rep = preflight(fake, ROBOT, expected_identity=IDENT)
    assert not rep.ok and _kinds(rep) == {"nonfinite"}
    assert "index_j2" in rep.violations[0].subject and rep.violations[0].t == pytest.approx(0.1)


def test_model_identity_mismatch(fk_model):
    rep = preflight(synthetic_episode(duration=1.0), ROBOT, fk_model=fk_model, expected_identity=("x", "1" * 64))
    assert _kinds(rep) == {"model_identity"}
    assert "sha256" in rep.violations[0].message()


def test_fingertips_below_table_and_outside_workspace(fk_model):
    rep = _check(synthetic_episode(duration=0.5, table_height=0.45), fk_model)
    assert "table_clearance" in _kinds(rep)
    assert any("site index_tip" == v.subject for v in rep.violations if v.check == "table_clearance")
    rep = _check(synthetic_episode(duration=0.5), fk_model, workspace_max=(0.2, 0.85, 1.3))
    ws = [v for v in rep.violations if v.check == "workspace"]
    assert ws and all(v.subject.endswith(" x") for v in ws) and "site flange x" in {v.subject for v in ws}


def test_report_lists_every_violation_as_text_and_json(fk_model):
    ep = _bump(0.5, {"panda_joint1": 0.4, "panda_joint7": 0.4})
    rep = _check(ep, fk_model)
    subjects = {(v.check, v.subject) for v in rep.violations}
    assert ("velocity", "joint panda_joint1") in subjects and ("acceleration", "joint panda_joint7") in subjects
    text = rep.to_text()
    assert text.count("\n  - ") == len(rep.violations)
    d = rep.to_dict()
    assert not d["ok"] and all({"check", "subject", "value", "limit", "t", "message"} <= set(v) for v in d["violations"])


def test_fault_spec_parsing():
    specs = parse_fault_spec("hand@0.5, sigint@1.25")
    assert [(s.kind, s.t) for s in specs] == [("hand", 0.5), ("sigint", 1.25)]
    for bad in ("bogus@1", "hand", "hand@x", "hand@-1"):
        with pytest.raises(ConfigError):
            parse_fault_spec(bad)


def test_hand_targets_on_their_stop_pass_unless_a_hand_margin_is_asked(fk_model):
    ep = synthetic_episode(duration=1.0)
    q = np.array(ep.q)
    j = ROBOT.index("index_j1")[0]
    q[:, j] = np.minimum(q[:, j] + 0.0, ROBOT.joints[j].upper)
    q[40:60, j] = ROBOT.joints[j].lower  # extended finger resting on its stop (held 0.2 s)
    ep2 = dataclasses.replace(ep, q=q, qd=np.gradient(q, ep.dt, axis=0))
    assert "position" not in _kinds(_check(ep2, fk_model, smoothing_s=0.0))
    rep = _check(ep2, fk_model, smoothing_s=0.0, hand_position_margin_rad=0.02)
    assert any(v.check == "position" and v.subject == "joint index_j1" for v in rep.violations)


def test_planned_contact_load_above_the_reflex_threshold_is_refused(fk_model):
    """A plan whose contacts push the robot harder than its Cartesian reflex threshold
    would stop mid-grasp on the real arm: refused, naming the axis, the force and the limit;
    a short spike is judged after the robot's own 5 ms estimate filter."""
    from hardware.franka.driver import FrankaArmConfig

    ep = synthetic_episode(duration=1.0)
    w = np.zeros((len(ep.times), 2, 6))
    w[:, 0, 2] = -3.0  # a light object held: 3 N on the robot
    rep = _check(dataclasses.replace(ep, contact_links=("palm", "thumb_tip"), contact_wrench=w), fk_model)
    assert rep.ok and "contact_load" in rep.checks, rep.to_text()
    w[40:60, 1, 2] = -25.0  # the thumb presses the object down: the robot feels +25 N more in z
    rep = _check(dataclasses.replace(ep, contact_links=("palm", "thumb_tip"), contact_wrench=w), fk_model)
    (v,) = [v for v in rep.violations if v.check == "contact_load"]
    assert v.subject == "force z" and v.limit == pytest.approx(FrankaArmConfig().upper_force_thresholds[2])
    assert v.value == pytest.approx(28.0, abs=0.1) and 0.4 <= v.t <= 0.6 and v.count >= 15
    assert "force z on the robot 28" in v.message() and "reflex" in v.message()
    spike = np.zeros_like(w)
    spike[50, 0, 2] = -30.0  # one 10 ms sample: the filtered estimate sees 26 N
    rep = _check(dataclasses.replace(ep, contact_links=("palm", "thumb_tip"), contact_wrench=spike), fk_model)
    assert "contact_load" in _kinds(rep)
    rep = _check(dataclasses.replace(ep, contact_links=("palm", "thumb_tip"), contact_wrench=spike), fk_model,
                 contact_force_limit_n=(40.0, 40.0, 40.0))
    assert rep.ok
    with pytest.raises(ConfigError, match="contact_force_fraction"):
        PreflightConfig(contact_force_fraction=1.5)


def test_an_arm_link_under_the_table_is_refused(fk_model):
    """The lowest point of each arm link's collision geometry is checked, not only the sites:
    a table raised to just under the wrist housing's lowest point passes the site checks
    (tips and flange are higher) and is refused by the link check."""
    import mujoco

    from hardware.safety import _arm_link_geoms, _lowest_points

    ep = synthetic_episode(duration=1.0, arm_amp=(0,) * 7, hand_amp=0.0)
    d = mujoco.MjData(fk_model)
    for i, n in enumerate(ROBOT.joint_names):
        j = mujoco.mj_name2id(fk_model, mujoco.mjtObj.mjOBJ_JOINT, n)
        d.qpos[fk_model.jnt_qposadr[j]] = ep.q[0, i]
    mujoco.mj_kinematics(fk_model, d)
    geoms, links = _arm_link_geoms(fk_model, ROBOT)
    assert len(links) == 6 and geoms and "panda_link1" not in links
    low = _lowest_points(fk_model, d, geoms, len(links))
    assert np.all(np.isfinite(low))
    # the lowest point lies under every geom centre of its link
    for g, li in geoms:
        assert low[li] <= d.geom_xpos[g][2] + 1e-12
    lowest = int(np.argmin(low))
    table = float(low[lowest]) + 0.002  # 2 mm into the table
    hit = dataclasses.replace(ep, table_height=table)
    rep = _check(hit, fk_model, tip_clearance_m=0.0, flange_clearance_m=0.0)
    bad = [v for v in rep.violations if v.subject.startswith("link ")]
    assert bad and bad[0].check == "table_clearance" and links[lowest] in {v.subject[5:] for v in bad}, rep.to_text()
    assert min(v.value for v in bad) == pytest.approx(-0.002, abs=1e-6)  # the lowest link, 2 mm in
    # 2 cm lower the links clear it
    ok = _check(dataclasses.replace(ep, table_height=table - 0.02 - 0.005), fk_model, tip_clearance_m=0.0,
                flange_clearance_m=0.0)
    assert not [v for v in ok.violations if v.subject.startswith("link ")], ok.to_text()
    with pytest.raises(ConfigError, match="arm_link_clearance_m"):
        PreflightConfig(arm_link_clearance_m=-0.01)
