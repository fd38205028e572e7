"""The robot registry: every registered robot passes the same checks, and a new hand needs
only its own folder (spec + model module) — nothing in the generic code changes."""

from __future__ import annotations

import numpy as np
import pytest

from spider_deploy.errors import ConfigError
from spider_deploy.robots import get_robot_spec, registry, robot_names
from spider_deploy.robots.models import load_model, model_identity, robot_mjspec
from spider_deploy.robots.spec import VIRTUAL_WRIST, RobotSpec


@pytest.mark.parametrize("name", robot_names())
def test_every_registered_robot_builds_with_its_names_and_limits(name):
    rs = get_robot_spec(name)
    assert registry.hand(rs.hand.name) is rs.hand
    if rs.arm is not None:
        assert registry.arm(rs.arm.name) is rs.arm
    m = load_model(name)
    assert [m.joint(i).name for i in range(m.njnt)] == list(rs.joint_names)
    lim = rs.limits()
    np.testing.assert_allclose(m.jnt_range[:, 0], lim["lower"])
    np.testing.assert_allclose(m.jnt_range[:, 1], lim["upper"])
    assert all(lo <= q <= hi for q, lo, hi in zip(rs.home, lim["lower"], lim["upper"], strict=True))
    for s in (rs.palm_site, *rs.fingertip_sites):
        assert m.site(s).id >= 0
    for g in rs.hand.fingertip_geoms:
        assert m.geom(g).id >= 0
    assert len(rs.hand.servo_gains()) == len(rs.hand.joints)


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ConfigError, match=r"unknown robot 'ur5_allegro'; valid: \['franka_allegro'"):
        get_robot_spec("ur5_allegro")
    with pytest.raises(ConfigError, match="unknown hand 'shadow'"):
        registry.hand("shadow")
    with pytest.raises(ConfigError, match="unknown arm 'ur5'"):
        registry.arm("ur5")


def test_a_name_cannot_be_registered_twice_with_other_facts():
    rs = get_robot_spec("franka_allegro")
    registry.register_robot(rs)  # the same facts again: fine
    import dataclasses

    with pytest.raises(ConfigError, match="registered already, with other facts"):
        registry.register_robot(dataclasses.replace(rs, palm_site="other_palm"))


def test_a_new_hand_is_one_folder(monkeypatch):
    from tests.robots.pincer import PINCER

    panda = registry.arm("panda")
    monkeypatch.setattr(registry, "_ROBOTS", dict(registry._ROBOTS))
    monkeypatch.setattr(registry, "_HANDS", dict(registry._HANDS))
    registry.register_robot(RobotSpec(name="franka_pincer", arm=panda, hand=PINCER))
    registry.register_robot(RobotSpec(name="pincer_floating", hand=PINCER, wrist_joints=VIRTUAL_WRIST,
                                      flange_site=None))
    for name, n in (("franka_pincer", 7 + 2), ("pincer_floating", 6 + 2)):
        rs = get_robot_spec(name)
        m = load_model(name)
        assert m.njnt == n and [m.actuator(i).name for i in range(m.nu)] == list(rs.joint_names)
        assert m.site("left_tip").id >= 0 and m.geom("right_tip_pad").id >= 0
        torque = load_model(name, hand_actuation="torque", arm_actuation="torque")
        np.testing.assert_allclose(torque.actuator_ctrlrange[-2:], [[-1.5, 1.5], [-1.5, 1.5]])
    # a different hand is a different model identity
    assert model_identity(robot_mjspec("franka_pincer"))["sha256"] != \
        model_identity(robot_mjspec("franka_allegro"))["sha256"]
    with pytest.raises(ConfigError, match="test_pincer: no Menagerie reference model"):
        robot_mjspec("franka_pincer", source="menagerie")
