"""The hardware registry: every registered robot with an arm has a driver and a twin plant
for its arm and its hand, and streams an episode on its twin through them."""

from __future__ import annotations

import numpy as np
import pytest

from hardware import dry_run
from hardware.robots import Arm, Hand, arm_hardware, hand_hardware, hardware_names
from spider_deploy.errors import ConfigError
from spider_deploy.robots import get_robot_spec, robot_names
from tests.test_stream_standins import synthetic_episode

ARM_ROBOTS = [n for n in robot_names() if get_robot_spec(n).arm is not None]


def test_every_registered_part_has_hardware():
    hands, arms = hardware_names()
    for name in robot_names():
        rs = get_robot_spec(name)
        assert rs.hand.name in hands
        if rs.arm is not None:
            assert rs.arm.name in arms
    with pytest.raises(ConfigError, match=r"no driver or twin for hand 'shadow'; registered: \['allegro_v4_right'\]"):
        hand_hardware("shadow")
    with pytest.raises(ConfigError, match="no driver or twin for arm 'ur5'"):
        arm_hardware("ur5")


@pytest.mark.parametrize("name", ARM_ROBOTS)
def test_twin_plants_speak_the_driver_interfaces(name):
    from hardware.twin.twin import Twin, build_twin_model

    rs = get_robot_spec(name)
    twin = Twin(build_twin_model(name), rs)
    hand, _fw, close = hand_hardware(rs.hand.name).twin(twin)
    try:
        assert isinstance(hand, Hand)  # the structural interface the streamer calls
        server = arm_hardware(rs.arm.name).twin(twin, rs)
        arm = arm_hardware(rs.arm.name).driver(server)
        assert isinstance(arm, Arm)
    finally:
        close()


@pytest.mark.parametrize("name", ARM_ROBOTS)
def test_each_robot_streams_on_its_twin(name, tmp_path):
    ep = synthetic_episode(name, duration=1.0, model_identity="project")
    n_arm = len(get_robot_spec(name).arm_joints)
    res = dry_run(ep, log_path=str(tmp_path / "run.npz"), start_arm_q=np.asarray(ep.q[0, :n_arm]), settle_s=0.05)
    rep = res.report()
    assert rep["completed"] and rep["limit_violations"] == 0, rep["stop_reason"]
    assert rep["arm_track_err_max_rad"] < 0.03


def test_a_floating_hand_is_not_streamed():
    ep = synthetic_episode("allegro_floating", duration=0.5, model_identity="project")
    with pytest.raises(ConfigError, match="allegro_floating has no arm to stream to"):
        dry_run(ep, log_path=None, check=False)
