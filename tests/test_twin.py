"""The twin: one MuJoCo scene at 1 kHz, lockstep vs real time, calibration parameters."""

from __future__ import annotations

import json
import time

import mujoco
import numpy as np
import pytest
import ruckig

from hardware.franka.types import FrankaError, JointPositions
from hardware.twin.franka_server import TwinFrankaServer
from hardware.twin.twin import TWIN_DT, Twin, build_twin_model
from spider_deploy.clock import SimClock, WallClock
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.twin_dynamics import TwinDynamics, load_twin_dynamics
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.franka import FRANKA_DEFAULT_JOINT_STIFFNESS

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


def test_arm_holds_a_grasp_load_as_stiff_as_the_robot(model):
    """A grasp load on the hand (1 kg weight and 15 N sideways at the palm, 1.5 N·m about the
    flange axis) deflects every arm joint by τ/K with Franka's default joint stiffness, as
    the robot's internal controller does: ≈ 2 mrad, not the 0.025 rad of the example gains
    (600…50 N·m/rad) under which the DexMV grasp slipped."""
    twin = _twin(model)
    server = TwinFrankaServer(twin)
    K = np.array(FRANKA_DEFAULT_JOINT_STIFFNESS)
    np.testing.assert_array_equal(server.K, K)
    for _ in range(300):  # the unpowered fingers settle
        server.read_once()
    q0 = twin.arm_q()
    palm = mujoco.mj_name2id(twin.model, mujoco.mjtObj.mjOBJ_BODY, "palm")
    force = np.array([0.0, 15.0, -9.81])
    jacp = np.zeros((3, twin.model.nv))
    mujoco.mj_jac(twin.model, twin.data, jacp, None, twin.data.xpos[palm], palm)
    tau_load = jacp[:, twin.arm_dadr].T @ force
    tau_load[6] += 1.5
    twin.push_body("palm", force)
    twin.disturb_joint(ROBOT.arm.joint_names[6], 1.5)
    for _ in range(700):
        server.read_once()
    deflection = twin.arm_q() - q0
    # static balance K Δq = J^T F: the stiffness, not the gravity model, carries the load
    np.testing.assert_allclose(deflection, tau_load / K, rtol=0.03, atol=2e-5)
    assert np.abs(deflection).max() < 3e-3
    assert not server.errors


def test_fast_move_is_tracked_and_the_held_pose_is_still(model):
    """A move at 90 % of the velocity/acceleration/jerk limits: the stiff controller tracks
    it within 2.5 mrad (1.1 measured), then holds the pose without a limit cycle. Clipping the
    internal loop's torque to the 1000 N·m/s user-torque rate lagged it to 6 mrad here and,
    in dry-runs, grew into an oscillation of joint 1 (−2.2 rad/s)."""
    twin = _twin(model)
    server = TwinFrankaServer(twin)
    lim = ROBOT.arm.as_arrays()
    ctrl = server.start_joint_position_control()
    st, _ = ctrl.readOnce()
    q0 = st.q_d.copy()
    ctrl.writeOnce(JointPositions(q0))
    otg, inp, out = ruckig.Ruckig(7, TWIN_DT), ruckig.InputParameter(7), ruckig.OutputParameter(7)
    inp.current_position, inp.target_position = list(q0), list(q0 + np.array([0.5, 0.3, -0.4, 0.4, 0.5, -0.4, 0.6]))
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = (list(0.9 * lim[k]) for k in ("vel", "acc", "jerk"))
    err_move = 0.0
    finished = False
    while not finished:
        finished = otg.update(inp, out) == ruckig.Result.Finished
        out.pass_to_input(inp)
        st, _ = ctrl.readOnce()
        err_move = max(err_move, float(np.abs(st.q - st.q_d).max()))
        cmd = JointPositions(out.new_position)
        cmd.motion_finished = finished
        ctrl.writeOnce(cmd)
    assert err_move < 2.5e-3
    tau, err = [], []
    for _ in range(1500):
        st = server.read_once()
        tau.append(st.tau_J)
        err.append(st.q - st.q_d)
    tau, err = np.array(tau[500:]), np.array(err[500:])  # the last second
    assert np.ptp(tau, axis=0).max() < 0.1  # [N·m] (0.03 measured: the fingers settling)
    assert np.abs(err).max() < 2e-5
    assert not server.errors
