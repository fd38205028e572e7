"""Each robot folder's facts, pinned (a changed limit must be a deliberate change here too)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spider_deploy.errors import ConfigError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT, FINGERS, AllegroHandSpec
from spider_deploy.robots.franka import FR3, FRANKA_DEFAULT_JOINT_STIFFNESS, PANDA


def test_allegro_v4_right():
    h = ALLEGRO_V4_RIGHT
    assert FINGERS == ("index", "middle", "ring", "thumb")
    assert h.joint_names == tuple(f"{f}_j{j}" for f in FINGERS for j in range(4))  # CAN order
    assert h.joints[h.can_index(3, 0)].lower == 0.263 and h.joints[h.can_index(3, 0)].upper == 1.396
    assert h.joints[h.can_index(0, 0)].lower == -0.47 and h.joints[h.can_index(2, 3)].upper == 1.618
    assert h.pwm_caps[:4] == (375, 675, 450, 285) and h.pwm_caps[12:] == (525, 405, 270, 270)
    assert h.pwm_scale == 1200 and h.max_joint_torque == 0.70
    assert h.counts_to_rad == pytest.approx(333.3 / 65536 * math.pi / 180)
    assert {j.vel for j in h.joints} == {7.0}
    kp, kv, fmax = h.servo_gains()[0]
    assert kp == pytest.approx(4000 * 0.7 / 1200) and kv == pytest.approx(200 * 0.7 / 1200)
    assert fmax == pytest.approx(375 * 0.7 / 1200)
    q = h.open_pose()
    assert q[h.can_index(3, 0)] == pytest.approx(0.463) and q[0] == 0.0


def test_allegro_spec_refuses_a_wrong_shape():
    with pytest.raises(ConfigError, match="4 fingers x 4 joints"):
        AllegroHandSpec(name="x", joints=ALLEGRO_V4_RIGHT.joints[:12], pwm_caps=ALLEGRO_V4_RIGHT.pwm_caps[:12])
    with pytest.raises(ConfigError, match="15 PWM caps for 16 joints"):
        AllegroHandSpec(name="x", joints=ALLEGRO_V4_RIGHT.joints, pwm_caps=ALLEGRO_V4_RIGHT.pwm_caps[:15])


def test_franka_arms():
    assert PANDA.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    lo = [j.lower for j in PANDA.joints]
    assert lo == [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
    assert [j.vel for j in PANDA.joints] == [2.175] * 4 + [2.61] * 3
    assert [j.torque for j in PANDA.joints] == [87.0] * 4 + [12.0] * 3
    assert FR3.position_dependent_velocity and not PANDA.position_dependent_velocity
    assert [j.vel for j in FR3.joints] == [2.62] * 4 + [5.26, 4.18, 5.26]
    # FR3's velocity limit shrinks toward a position limit
    q = np.array([j.upper - 0.01 for j in FR3.joints])
    assert np.all(FR3.velocity_limits(q) < FR3.velocity_limits())
    assert FRANKA_DEFAULT_JOINT_STIFFNESS == (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)
