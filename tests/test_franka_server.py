"""The twin's Franka server: the robot's own checks, communication, reflexes, recovery."""

from __future__ import annotations

import numpy as np
import pytest
import ruckig
from test_stream_standins import make_twin

from hardware.franka.limits import JointMotionChecker
from hardware.franka.types import ControllerMode, FrankaError, JointPositions, RobotMode
from hardware.twin.franka_server import MISSED_CYCLES_LIMIT, TwinFrankaServer
from spider_deploy.robots.franka import FR3, PANDA


@pytest.fixture
def server():
    twin = make_twin("franka_allegro")
    return TwinFrankaServer(twin)


def _ruckig_stream(q0, q1, vel, acc, jerk, n=7):
    """Positions of a ruckig move q0 -> q1 at 1 ms with the given (possibly too high) limits."""
    otg, inp, out = ruckig.Ruckig(n, 1e-3), ruckig.InputParameter(n), ruckig.OutputParameter(n)
    inp.current_position, inp.target_position = list(q0), list(q1)
    inp.current_velocity = inp.current_acceleration = [0.0] * n
    inp.target_velocity = inp.target_acceleration = [0.0] * n
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(vel), list(acc), list(jerk)
    qs = []
    while True:
        r = otg.update(inp, out)
        qs.append(np.array(out.new_position))
        out.pass_to_input(inp)
        if r == ruckig.Result.Finished:
            return qs


def _play(server, qs, finish=True):
    """Stream ``qs`` after the start pose; return the FrankaError raised, or None."""
    ctrl = server.start_joint_position_control(ControllerMode.JointImpedance)
    state, _ = ctrl.readOnce()
    try:
        ctrl.writeOnce(JointPositions(state.q_d))
        for i, q in enumerate(qs):
            ctrl.readOnce()
            cmd = JointPositions(q)
            cmd.motion_finished = finish and i == len(qs) - 1
            ctrl.writeOnce(cmd)
        if not ctrl.finished:
            ctrl.readOnce()
    except FrankaError as err:
        return err
    return None


def _limits(arm):
    a = arm.as_arrays()
    return a["vel"], a["acc"], a["jerk"]


def test_smooth_stream_is_accepted_and_tracked(server):
    q0 = server.q_c.copy()
    vel, acc, jerk = _limits(PANDA)
    qs = _ruckig_stream(q0, q0 + np.array([0.3, -0.2, 0.2, 0.3, -0.4, 0.3, 0.5]), 0.5 * vel, 0.5 * acc, 0.5 * jerk)
    assert _play(server, qs) is None
    assert server.mode == RobotMode.kIdle and not server.errors
    for _ in range(300):
        st = server.read_once()
    np.testing.assert_allclose(st.q_d, qs[-1], atol=1e-12)
    assert np.abs(st.q - qs[-1]).max() < 5e-3  # joint impedance settles on the target


def test_first_command_must_equal_commanded_pose(server):
    ctrl = server.start_joint_position_control()
    state, _ = ctrl.readOnce()
    ctrl.writeOnce(JointPositions(state.q_d + 1e-4))
    with pytest.raises(FrankaError) as ei:
        ctrl.readOnce()
    assert ei.value.errors.joint_position_motion_generator_start_pose_invalid
    assert ei.value.kind == "control"
    assert server.mode == RobotMode.kReflex


@pytest.mark.parametrize("kind,flag", [
    ("velocity", "joint_motion_generator_velocity_limits_violation"),
    ("acceleration", "joint_motion_generator_velocity_discontinuity"),
    ("jerk", "joint_motion_generator_acceleration_discontinuity"),
])
def test_each_limit_kind_is_rejected_with_its_flag(server, kind, flag):
    vel, acc, jerk = _limits(PANDA)
    lim = {"velocity": (1.3 * vel, 0.5 * acc, 0.3 * jerk),
           "acceleration": (0.9 * vel, 1.6 * acc, 0.9 * jerk),
           "jerk": (0.9 * vel, 0.9 * acc, 2.0 * jerk)}[kind]
    q0 = server.q_c.copy()
    step = np.zeros(7)
    step[6] = 2.5  # joint 7 only: wide range, light link
    qs = _ruckig_stream(q0, q0 + step, *lim)
    err = _play(server, qs)
    assert err is not None, f"{kind} violation was accepted"
    assert err.errors.active() == [flag], err.errors.active()
    assert "panda_joint7" in str(err)


def test_position_limit_is_rejected():
    twin = make_twin("franka_allegro")
    q = np.array(PANDA.home)
    q[0] = PANDA.joints[0].upper - 0.05
    twin.set_state(arm_q=q)
    server = TwinFrankaServer(twin)
    target = q.copy()
    target[0] += 0.1  # 5 cm beyond the limit
    qs = _ruckig_stream(q, target, *(0.3 * x for x in _limits(PANDA)))
    err = _play(server, qs)
    assert err is not None and err.errors.joint_motion_generator_position_limits_violation
    assert "panda_joint1" in str(err)


def test_discontinuous_stream_rejected_as_the_robot_would(server):
    """A 1 mrad step on one joint: velocity 1 rad/s in one cycle from rest. The robot's
    backward differences see acceleration 1000 rad/s² and jerk 1e6 rad/s³."""
    q0 = server.q_c.copy()
    q1 = q0.copy()
    q1[3] += 1e-3
    err = _play(server, [q0, q0, q1, q1], finish=False)
    assert err is not None
    assert set(err.errors.active()) == {"joint_motion_generator_velocity_discontinuity",
                                        "joint_motion_generator_acceleration_discontinuity"}
    # the same step checked by the checker alone gives the same flags
    ch = JointMotionChecker(PANDA)
    ch.reset(q0)
    assert ch.check(q0) == 0
    assert ch.check(q1) == 4 | 8


def test_finishing_at_speed_is_a_discontinuity(server):
    q0 = server.q_c.copy()
    vel, acc, jerk = _limits(PANDA)
    qs = _ruckig_stream(q0, q0 + 0.5, 0.5 * vel, 0.5 * acc, 0.5 * jerk)
    err = _play(server, qs[: len(qs) // 2])  # motion_finished in mid-move
    assert err is not None and err.errors.joint_motion_generator_velocity_discontinuity


def test_missed_cycles_are_extrapolated_then_communication_violation(server):
    ctrl = server.start_joint_position_control()
    state, _ = ctrl.readOnce()
    ctrl.writeOnce(JointPositions(state.q_d))
    ctrl.readOnce()  # the cycle that carries the command
    for _ in range(MISSED_CYCLES_LIMIT - 1):  # 19 cycles without a command: extrapolated
        ctrl.readOnce()
    assert server.missed_total == MISSED_CYCLES_LIMIT - 1
    ctrl.writeOnce(JointPositions(server.q_c))
    st, _ = ctrl.readOnce()
    assert not server.errors and 0.05 < st.control_command_success_rate < 0.2
    for _ in range(MISSED_CYCLES_LIMIT - 1):
        ctrl.readOnce()
    with pytest.raises(FrankaError) as ei:
        ctrl.readOnce()  # the 20th missed cycle
    assert ei.value.errors.active() == ["communication_constraints_violation"]


def test_collision_reflex_and_recovery(server):
    twin = server.twin
    ctrl = server.start_joint_position_control()
    state, _ = ctrl.readOnce()
    ctrl.writeOnce(JointPositions(state.q_d))
    twin.push_body("hand_base", np.array([0.0, 80.0, 0.0]))
    with pytest.raises(FrankaError) as ei:
        for _ in range(500):
            ctrl.readOnce()
            ctrl.writeOnce(JointPositions(server.q_c))
    assert ei.value.errors.cartesian_reflex or ei.value.errors.joint_reflex
    twin.push_body(None)
    with pytest.raises(FrankaError):
        server.start_joint_position_control()
    server.automatic_error_recovery()
    for _ in range(300):
        server.read_once()
    ctrl = server.start_joint_position_control()
    state, _ = ctrl.readOnce()
    ctrl.writeOnce(JointPositions(state.q_d))
    ctrl.readOnce()
    assert not server.errors


def test_fr3_position_dependent_velocity_limit():
    ch = JointMotionChecker(FR3)
    q = np.array(FR3.home)
    q[0] = FR3.joints[0].upper - 0.01  # near the limit: ~0.05 rad/s allowed
    ch.reset(q)
    q2 = q.copy()
    q2[0] -= 0.5e-3  # 0.5 rad/s
    flags = ch.check(q2)
    assert flags & 2, ch.describe()
    assert "fr3_joint1 velocity" in ch.describe()
