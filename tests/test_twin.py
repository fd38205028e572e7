"""The twin: one MuJoCo scene at 1 kHz, lockstep vs real time, calibration parameters."""

from __future__ import annotations

import json
import time

import mujoco
import numpy as np
import pytest

from hardware.franka.types import FrankaError, JointPositions
from hardware.twin.franka_server import TwinFrankaServer
from hardware.twin.twin import TWIN_DT, Twin, TwinDynamics, build_twin_model, load_twin_dynamics
from spider_deploy.clock import SimClock, WallClock
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.robots.spec import get_robot_spec

ROBOT = get_robot_spec("franka_allegro")


@pytest.fixture(scope="module")
def model():
    return build_twin_model("franka_allegro", table_height=0.0,
                            object_pose=np.array([0.55, 0.1, 0.04, 1.0, 0.0, 0.0, 0.0]))


def _twin(model, **kw):
    twin = Twin(model, ROBOT, **kw)
    twin.set_state(arm_q=np.array(ROBOT.arm.home), hand_q=ROBOT.home[7:])
    return twin


def test_object_settles_on_the_table_while_the_arm_holds(model):
    twin = _twin(model)
    assert isinstance(twin.clock, SimClock) and model.opt.timestep == TWIN_DT
    server = TwinFrankaServer(twin)
    for _ in range(500):
        server.read_once()
    assert twin.time == pytest.approx(0.5) and twin.clock.now() == pytest.approx(0.5)
    z = twin.object_pose()[2]
    assert 0.02 < z < 0.03  # 5 cm box resting on the table top (z = 0)
    assert np.abs(twin.arm_q() - np.array(ROBOT.arm.home)).max() < 2e-3
    assert not server.errors


def test_lockstep_is_deterministic(model):
    def run():
        twin = _twin(model)
        server = TwinFrankaServer(twin)
        ctrl = server.start_joint_position_control()
        st, _ = ctrl.readOnce()
        q0 = st.q_d.copy()
        for k in range(300):
            tau = min(k * 1e-3 / 0.25, 1.0)  # quintic smoothstep: jerk-limited from rest
            ctrl.writeOnce(JointPositions(q0 + 0.05 * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)))
            ctrl.readOnce()
        return twin.data.qpos.copy()

    a, b = run(), run()
    assert np.array_equal(a, b)


def test_realtime_mode_paces_to_the_wall_clock_and_counts_late_cycles(model):
    twin = _twin(model, realtime=True)
    assert isinstance(twin.wall, WallClock) and isinstance(twin.clock, SimClock)
    server = TwinFrankaServer(twin)
    t0 = time.perf_counter()
    for _ in range(200):
        server.read_once()
    wall = time.perf_counter() - t0
    assert wall >= 0.195  # cannot run ahead of real time
    ctrl = server.start_joint_position_control()
    st, _ = ctrl.readOnce()
    ctrl.writeOnce(JointPositions(st.q_d))
    ctrl.readOnce()
    ctrl.writeOnce(JointPositions(server.q_c))
    t_sleep = time.perf_counter()
    time.sleep(0.006)  # the host is late by ~6 cycles: the robot extrapolated them
    late_ms = (time.perf_counter() - t_sleep) * 1e3
    try:
        ctrl.readOnce()
    except FrankaError as err:  # a loaded machine overslept past 20 cycles: the robot's verdict
        assert late_ms >= 19 and err.errors.active() == ["communication_constraints_violation"]
    else:
        assert not server.errors
    assert server.missed_total >= 5
    assert abs(twin.time - (twin.wall.now() - server._t_base)) < 0.05
    assert twin.clock.now() == pytest.approx(twin.time)


def test_twin_dynamics_file(tmp_path, model):
    p = tmp_path / "twin.json"
    p.write_text(json.dumps({"format": "spider-twin-dynamics/1", "arm_armature": [0.2] * 7,
                             "hand_damping": [0.05] * 16, "object_mass": 0.4}))
    dyn = load_twin_dynamics(p)
    assert dyn.arm_armature == (0.2,) * 7
    m = build_twin_model("franka_allegro")
    twin = Twin(m, ROBOT, dynamics=dyn)
    m = twin.model  # the twin edits its own copy
    assert np.allclose(m.dof_armature[twin.arm_dadr], 0.2)
    assert np.allclose(m.dof_damping[twin.hand_dadr], 0.05)
    assert m.body_mass[twin.object_body] == pytest.approx(0.4)
    # the emulated controller's D sits in the arm joints' damping (implicit integration)
    assert np.allclose(m.dof_damping[twin.arm_dadr] - twin._physical_arm_damping, dyn.impedance_damping)
    p.write_text(json.dumps({"format": "spider-twin-dynamics/1", "arm_stiffness": [1] * 7}))
    with pytest.raises(ConfigError, match="arm_stiffness"):
        load_twin_dynamics(p)
    p.write_text(json.dumps({"format": "other", "object_mass": 1.0}))
    with pytest.raises(FormatError, match="format"):
        load_twin_dynamics(p)
    with pytest.raises(ConfigError, match="7 values"):
        TwinDynamics(arm_damping=(1.0, 2.0))


def test_twin_refuses_arm_position_servos_and_wrong_timestep():
    from spider_deploy.robots.models import robot_mjspec

    spec = robot_mjspec("franka_allegro", arm_actuation="position", timestep=TWIN_DT)
    with pytest.raises(ConfigError, match="arm_actuation='torque'"):
        Twin(spec.compile(), ROBOT, object_body=None)
    spec = robot_mjspec("franka_allegro", arm_actuation="torque", timestep=0.002)
    with pytest.raises(ConfigError, match="timestep"):
        Twin(spec.compile(), ROBOT, object_body=None)


def test_disturbances_reach_the_joints(model):
    twin = _twin(model)
    twin.disturb_joint("index_j1", 0.3)
    twin.push_body("palm", np.array([0.0, 0.0, -10.0]))
    twin.step()
    dof = model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "index_j1")]
    assert twin.qfrc_disturbance[dof] != 0.0
    assert np.abs(twin.external_arm_torque()).max() > 1.0  # 10 N on the palm, seen at the arm joints
    twin.push_body(None)
    twin.disturb_joint("index_j1", 0.0)
    assert not np.any(twin.qfrc_disturbance)
