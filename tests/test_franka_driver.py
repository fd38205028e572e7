"""The Franka driver: same code on the twin's server and on (a stand-in for) pylibfranka."""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import pytest
from test_stream_standins import make_twin

from hardware.franka.driver import ARM_ERROR, ARM_OK, FrankaArm, FrankaArmConfig
from hardware.franka.libfranka_backend import LibfrankaRobot, convert_errors
from hardware.franka.types import ERROR_NAMES, Errors, FrankaError, RobotMode
from hardware.twin.franka_server import TwinFrankaServer
from spider_deploy.errors import ConfigError, DriverError


def test_driver_on_the_twin_status_codes_and_shutdown():
    server = TwinFrankaServer(make_twin())
    cfg = FrankaArmConfig(upper_torque_thresholds=(30.0,) * 7, joint_impedance=(500.0,) * 7)
    with pytest.raises(DriverError, match="open the driver"):
        FrankaArm(server).start()
    with FrankaArm(server, cfg) as arm:
        assert np.allclose(server.upper_torque, 30.0) and np.allclose(server.K, 500.0)
        st = arm.start()
        q = np.array(st.q_d)
        assert arm.write(q) == ARM_OK and arm.read() == ARM_OK and arm.active
        assert arm.state.robot_mode == RobotMode.kMove and arm.period_ms == 1
        q2 = q.copy()
        q2[2] += 1e-3  # a 1 mrad step: a discontinuity
        assert arm.write(q2) == ARM_OK
        assert arm.read() == ARM_ERROR
        assert isinstance(arm.fault, FrankaError)
        assert arm.fault.errors.joint_motion_generator_acceleration_discontinuity
        assert not arm.active
    # after a clean motion, exiting the context stops it (robot back to idle, holding)
    server.automatic_error_recovery()
    with FrankaArm(server) as arm:
        st = arm.start()
        arm.write(st.q_d)
        arm.read()
    assert server.mode == RobotMode.kIdle and not server.control.active


def test_config_is_validated():
    with pytest.raises(ConfigError, match="upper_force_thresholds"):
        FrankaArmConfig(upper_force_thresholds=(1.0,) * 5)


def test_period_counts_cycles_the_robot_ran_without_us():
    twin = make_twin(realtime=True)
    server = TwinFrankaServer(twin)
    with FrankaArm(server) as arm:
        st = arm.start()
        arm.write(st.q_d)
        arm.read()
        arm.write(arm.state.q_d)
        t0 = time.perf_counter()
        time.sleep(0.006)
        late_ms = (time.perf_counter() - t0) * 1e3
        if arm.read() != ARM_OK:  # a loaded machine overslept past 20 cycles: the robot's verdict
            assert late_ms >= 19 and arm.fault.errors.communication_constraints_violation
            return
        assert arm.period_ms >= 5
        # the robot extrapolated from rest: still at the commanded pose, at rest
        np.testing.assert_allclose(arm.state.q_d, st.q_d, atol=1e-12)
        arm.write(arm.state.q_d, finished=True)
    assert server.missed_total >= 4 and not server.errors


# --- pylibfranka backend, on a stand-in module ------------------------------------------


def _fake_pylibfranka(fail_connect=False):
    m = types.ModuleType("pylibfranka")

    class FrankaException(Exception):
        pass

    for name in ("ControlException", "CommandException", "NetworkException", "RealtimeException",
                 "InvalidOperationException"):
        setattr(m, name, type(name, (FrankaException,), {}))
    m.FrankaException = FrankaException
    m.RealtimeConfig = types.SimpleNamespace(kEnforce="E", kIgnore="I")
    m.ControllerMode = types.SimpleNamespace(JointImpedance="JI", CartesianImpedance="CI")

    class JointPositions:
        def __init__(self, q):
            self.q = list(q)
            self.motion_finished = False

    m.JointPositions = JointPositions

    class Duration:
        def __init__(self, ms):
            self._ms = ms

        def to_msec(self):
            return self._ms

        def to_sec(self):
            return self._ms / 1000

    class Ctrl:
        def __init__(self, robot):
            self.robot, self.sent, self.reads = robot, [], 0

        def readOnce(self):
            self.reads += 1
            if self.robot.fail_next_read:
                raise m.ControlException("Motion aborted by reflex! [cartesian_reflex]")
            return self.robot.read_once(), Duration(1)

        def writeOnce(self, cmd):
            if not isinstance(cmd, JointPositions):
                raise TypeError("expected pylibfranka.JointPositions")
            self.sent.append((list(cmd.q), cmd.motion_finished))

    class Robot:
        def __init__(self, host, rt):
            if fail_connect:
                raise m.NetworkException(f"cannot connect to {host}")
            self.host, self.rt, self.calls, self.fail_next_read = host, rt, [], False
            self.errors = types.SimpleNamespace(**{n: False for n in ERROR_NAMES})

        def read_once(self):
            return types.SimpleNamespace(q=np.zeros(7), q_d=np.full(7, 0.1), dq=np.zeros(7), dq_d=np.zeros(7),
                                         ddq_d=np.zeros(7), last_motion_errors=self.errors)

        def start_joint_position_control(self, mode):
            self.calls.append(("start", mode))
            self.ctrl = Ctrl(self)
            return self.ctrl

        def set_collision_behavior(self, *a):
            self.calls.append(("collision", a))

        def set_joint_impedance(self, k):
            self.calls.append(("impedance", k))

        def automatic_error_recovery(self):
            self.calls.append(("recover",))

        def stop(self):
            self.calls.append(("stop",))

    m.Robot = Robot
    return m


def test_libfranka_backend_runs_the_same_driver(monkeypatch):
    plf = _fake_pylibfranka()
    monkeypatch.setitem(sys.modules, "pylibfranka", plf)
    backend = LibfrankaRobot("172.16.0.2")
    assert backend._robot.host == "172.16.0.2" and backend._robot.rt == "E"
    with FrankaArm(backend) as arm:
        st = arm.start()
        assert ("start", "JI") in backend._robot.calls
        assert arm.write(st.q_d) == ARM_OK and arm.read() == ARM_OK
        assert arm.write(st.q_d, finished=True) == ARM_OK
    sent = backend._robot.ctrl.sent
    assert sent == [([0.1] * 7, False), ([0.1] * 7, True)]
    assert backend._robot.calls[0][0] == "collision" and ("stop",) not in backend._robot.calls


def test_libfranka_exceptions_become_franka_errors(monkeypatch):
    plf = _fake_pylibfranka()
    monkeypatch.setitem(sys.modules, "pylibfranka", plf)
    backend = LibfrankaRobot("robot")
    with FrankaArm(backend) as arm:
        arm.start()
        backend._robot.errors.cartesian_reflex = True
        backend._robot.fail_next_read = True
        assert arm.read() == ARM_ERROR
        assert arm.fault.kind == "control" and arm.fault.errors.active() == ["cartesian_reflex"]
        assert "cartesian_reflex" in str(arm.fault)
    monkeypatch.setitem(sys.modules, "pylibfranka", _fake_pylibfranka(fail_connect=True))
    with pytest.raises(FrankaError) as ei:
        LibfrankaRobot("10.0.0.9")
    assert ei.value.kind == "network" and "10.0.0.9" in str(ei.value)


def test_missing_pylibfranka_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylibfranka", None)
    with pytest.raises(DriverError, match=r"spider-deploy\[franka\]"):
        LibfrankaRobot("robot")


def test_errors_type():
    e = Errors(["joint_reflex", "communication_constraints_violation"])
    assert bool(e) and e.joint_reflex and not e.cartesian_reflex
    assert str(e) == "[joint_reflex, communication_constraints_violation]"
    assert len(ERROR_NAMES) == 37 and not Errors()
    with pytest.raises(ValueError, match="unknown Franka error flag"):
        Errors(["bogus"])
    assert convert_errors(types.SimpleNamespace(power_limit_violation=True)).active() == ["power_limit_violation"]
