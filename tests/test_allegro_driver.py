"""Allegro driver against the emulated firmware and a MuJoCo hand, in lockstep (SimClock)
over the python-can virtual bus: start-up, the host position loop, limits and caps,
shutdown on every exit path, the CAN log, determinism, gravity model and plant."""

from __future__ import annotations

import contextlib
import uuid
from types import SimpleNamespace

import can
import mujoco
import numpy as np
import pytest

from hardware.allegro import (
    AllegroDriver,
    AllegroDriverConfig,
    AllegroFault,
    AllegroTimeout,
    DriverPhase,
    FaultReason,
    MujocoGravityModel,
    SpinStatus,
    parse_can_arg,
)
from hardware.allegro import protocol as P
from hardware.twin.allegro_firmware import FaultInjection, FirmwareConfig, HandTwin, hand_home
from hardware.twin.hand_plant import MujocoHandPlant, build_hand_model, hand_spec
from spider_deploy.clock import SimClock
from spider_deploy.config import from_dict
from spider_deploy.errors import ConfigError, DriverError, SafetyError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT as SPEC

LIM = SPEC.as_arrays()
NAMES = SPEC.joint_names


def idx(*names: str) -> list[int]:
    return [NAMES.index(n) for n in names]


@contextlib.contextmanager
def rig(*, firmware: FirmwareConfig | None = None, faults: FaultInjection | None = None,
        gravity: bool = False, sniff: bool = False, start: bool = True, model=None, name=None, **cfg):
    name = name or f"t-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    twin = HandTwin(name, clock=clock, firmware=firmware or FirmwareConfig(), faults=faults or FaultInjection(), model=model)
    sniffer = can.Bus(interface="virtual", channel=name) if sniff else None
    g = MujocoGravityModel(twin.model) if gravity else None
    drv = AllegroDriver(AllegroDriverConfig(channel=name, gravity_compensation=gravity, **cfg), clock,
                        advance=twin.step, gravity=g)
    try:
        if start:
            drv.open()
        yield SimpleNamespace(clock=clock, twin=twin, drv=drv, sniffer=sniffer, name=name)
    finally:
        drv.close(raise_fault=False)
        twin.close()
        if sniffer is not None:
            sniffer.shutdown()


def drain(bus: can.BusABC) -> list:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(P.decode(m))
    return out


def run(r, seconds: float, each=None) -> None:
    def after() -> None:
        if each is not None:
            each()
        r.drv.spin_once()
    r.twin.run(seconds, after)


# --- start-up --------------------------------------------------------------------------------

def test_startup_sequence_and_identity():
    with rig(sniff=True) as r:
        drv = r.drv
        assert drv.running and drv.phase == DriverPhase.RUNNING
        assert drv.info.generation == 4 and drv.info.pwm_full_scale == 1200 and drv.pwm_full_scale == 1200
        assert drv.info.serial == "SAH040R1" and drv.info.side == "right"
        host = [m for m in drain(r.sniffer) if isinstance(m, (P.Request, P.SetPeriod, P.ServoOn, P.SetTorque))]
        kinds = [type(m).__name__ for m in host]
        # requests first, then set-period (manual's 6 bytes: position 3 ms, temperature 100 ms), servo on, torque
        assert kinds[:4] == ["Request", "Request", "SetPeriod", "ServoOn"]
        assert {host[0].msg_id, host[1].msg_id} == {P.MsgId.INFO, P.MsgId.SERIAL}
        assert host[2] == P.SetPeriod(3, 0, 100, None, 0)
        assert kinds[4:8] == ["SetTorque"] * 4
        # the listen window (30 ms) comes before any request
        assert drv.state().t >= drv.config.listen_s
        # before any set_target: hold the measured pose (no jump)
        q_start = drv.state().q.copy()  # the first confirmed cycle
        np.testing.assert_allclose(q_start, r.twin.q(), atol=2e-3)
        run(r, 0.3)
        st = drv.state()
        assert st.mode == "control"
        np.testing.assert_array_equal(st.target, q_start)
        assert np.max(np.abs(r.twin.q() - q_start)) < 0.05  # gravity sag only, no jump
        s = drv.stats()
        assert s.rate_hz == pytest.approx(1000 / 3, rel=1e-3)
        assert s.jitter_p99 < 1e-9 and s.incomplete_cycles == 0 and s.corrupt == 0


def test_on_start_release_sends_zero_torque():
    with rig(on_start="release", sniff=True) as r:
        run(r, 0.05)
        torques = [m for m in drain(r.sniffer) if isinstance(m, P.SetTorque)]
        assert len(torques) >= 40 and all(m.pwm == (0, 0, 0, 0) for m in torques)
        assert r.drv.state().mode == "release"


def test_begin_and_spin_once_streamer_style():
    """The streamer's lockstep loop: step the twin, spin the driver, no blocking open()."""
    name = f"t-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    with HandTwin(name, clock=clock) as twin:
        drv = AllegroDriver(AllegroDriverConfig(channel=name), clock)
        with pytest.raises(ConfigError, match="advance"):
            drv.open()
        drv.begin()
        statuses = []
        while not drv.running and clock.now() < 0.5:
            twin.step()
            statuses.append(drv.spin_once())
        assert drv.running and SpinStatus.STARTING in statuses
        twin.step(3)
        assert drv.spin_once() in (SpinStatus.CYCLE, SpinStatus.IDLE)
        drv.close()
        assert drv.spin_once() == SpinStatus.CLOSED


# --- the loop ---------------------------------------------------------------------------------

def target_pose() -> np.ndarray:
    return LIM["lower"] + 0.35 * (LIM["upper"] - LIM["lower"])


def test_holds_target_pose_with_gravity_compensation():
    with rig(gravity=True) as r:
        tgt = target_pose()
        assert r.drv.set_target(tgt) == ()
        run(r, 1.2)
        err = np.abs(tgt - r.twin.q())
        assert err.max() < 1e-3, dict(zip(NAMES, err.round(5), strict=True))
        assert np.max(np.abs(r.drv.state().tau_gravity)) > 0.01  # fingers horizontal: real load


def test_hold_without_gravity_compensation_sags_by_load_over_stiffness():
    with rig() as r:
        tgt = target_pose()
        r.drv.set_target(tgt)
        run(r, 1.2)
        err = tgt - r.twin.q()
        # proportional stiffness 4000 PWM/rad = 2.33 N·m/rad: a few centiradians of sag
        assert 0.005 < np.abs(err).max() < 0.05


def trajectory(q0: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    j = idx("index_j1", "index_j2", "index_j3", "thumb_j2")
    amp = np.array([0.8, 0.9, 0.7, 0.6])
    w = 2 * np.pi * 0.5
    q, qd = q0.copy(), np.zeros(16)
    q[j] += amp * 0.5 * (1 - np.cos(w * t))
    qd[j] = amp * 0.5 * w * np.sin(w * t)
    return q, qd


def test_tracks_finger_trajectory():
    with rig(gravity=True) as r:
        q0 = r.drv.state().q.copy()
        t0 = r.clock.now()
        errs = []

        def each() -> None:
            q, qd = trajectory(q0, r.clock.now() - t0)
            r.drv.set_target(q, qd)
            errs.append(q - r.twin.q())

        run(r, 2.0, each)
        e = np.asarray(errs)[200:]
        j = idx("index_j1", "index_j2", "index_j3", "thumb_j2")
        rms = np.sqrt(np.mean(e[:, j] ** 2, axis=0))
        assert rms.max() < 0.01 and np.abs(e[:, j]).max() < 0.02, (rms, np.abs(e[:, j]).max(axis=0))
        assert np.abs(np.delete(e, j, axis=1)).max() < 0.01


def test_targets_clamped_to_limits_and_reported():
    with rig() as r:
        q = r.drv.state().q.copy()
        q[idx("index_j1")] = 5.0
        q[idx("thumb_j0")] = -1.0
        qd = np.zeros(16)
        qd[idx("ring_j2")] = 100.0
        clamped = r.drv.set_target(q, qd)
        assert set(clamped) == {"index_j1", "thumb_j0", "ring_j2"}
        st = r.drv.state()
        assert st.target[idx("index_j1")[0]] == LIM["upper"][idx("index_j1")[0]]
        assert st.target[idx("thumb_j0")[0]] == LIM["lower"][idx("thumb_j0")[0]]
        assert st.qd_target[idx("ring_j2")[0]] == 7.0
        assert r.drv.stats().targets_clamped == 3
        bad = q.copy()
        bad[3] = np.nan
        with pytest.raises(SafetyError, match="index_j3"):
            r.drv.set_target(bad)
        with pytest.raises(ConfigError, match=r"shape \(15,\)"):
            r.drv.set_target(np.zeros(15))


NO_FRICTION_COMP = {"friction_coulomb_nm": 0.0, "friction_viscous_nm_s": 0.0}


def friction_pwm(cfg: AllegroDriverConfig, v: np.ndarray, full_scale: float = 1200.0) -> np.ndarray:
    """The driver's gear-friction compensation [PWM] at velocity estimate ``v`` [rad/s]."""
    tau = cfg.friction_coulomb_nm * np.tanh(v / cfg.friction_smoothing_rad_s) + cfg.friction_viscous_nm_s * v
    return tau / SPEC.max_joint_torque * full_scale


def test_pwm_clamped_to_per_joint_caps():
    far = idx("index_j1", "middle_j2", "thumb_j0", "thumb_j3")
    caps = LIM["pwm_caps"]
    with rig(sniff=True, **NO_FRICTION_COMP) as r:
        q = r.drv.state().q.copy()
        q[far] = LIM["upper"][far]
        r.drv.set_target(q)
        run(r, 0.01)
        st = r.drv.state()
        assert np.all(np.abs(st.pwm) <= caps)
        np.testing.assert_array_equal(st.pwm[far], caps[far])  # saturated at the spec's caps
        for m in drain(r.sniffer):
            if isinstance(m, P.SetTorque):
                assert all(abs(v) <= c for v, c in zip(m.pwm, caps[4 * m.finger: 4 * m.finger + 4], strict=True))
    # with the gear-friction compensation (default) the cap bounds the servo's torque; the
    # compensation of the moving joints comes on top
    with rig() as r:
        q = r.drv.state().q.copy()
        q[far] = LIM["upper"][far]
        r.drv.set_target(q)
        run(r, 0.01)
        st = r.drv.state()
        comp = friction_pwm(r.drv.config, st.qd)
        assert np.all(np.abs(comp[far]) > 10)  # the saturated joints move: the compensation shows
        np.testing.assert_allclose(st.pwm[far], caps[far] + comp[far], atol=0.5)
        assert np.all(np.abs(st.pwm - comp) <= caps + 0.5)


def test_v3_hand_uses_800_pwm_scale():
    with rig(firmware=FirmwareConfig(hw_version=0x0301), **NO_FRICTION_COMP) as r:
        assert r.drv.pwm_full_scale == 800 and r.drv.info.generation == 3
        q = r.drv.state().q.copy()
        q[idx("index_j1")] = LIM["upper"][idx("index_j1")]
        r.drv.set_target(q)
        run(r, 0.01)
        assert r.drv.state().pwm[idx("index_j1")[0]] == 675 * 800 / 1200
    with rig(firmware=FirmwareConfig(hw_version=0x0301)) as r:  # compensation at the 800 scale
        q = r.drv.state().q.copy()
        q[idx("index_j1")] = LIM["upper"][idx("index_j1")]
        r.drv.set_target(q)
        run(r, 0.01)
        st = r.drv.state()
        j = idx("index_j1")[0]
        assert st.pwm[j] == pytest.approx(675 * 800 / 1200 + friction_pwm(r.drv.config, st.qd, 800.0)[j], abs=0.5)


def test_global_pwm_cap():
    # the global cap (supply voltage) bounds the whole PWM, friction compensation included
    for cfg in (NO_FRICTION_COMP, {}):
        with rig(pwm_global_cap=300, **cfg) as r:
            q = r.drv.state().q.copy()
            q[idx("index_j1")] = LIM["upper"][idx("index_j1")]
            r.drv.set_target(q)
            run(r, 0.01)
            st = r.drv.state()
            assert st.pwm[idx("index_j1")[0]] == 300
            assert np.all(np.abs(st.pwm) <= 300)


def test_left_hand_refused():
    with pytest.raises(AllegroFault, match="left hand") as ei:
        with rig(firmware=FirmwareConfig(side="left")):
            pass
    assert ei.value.reason == FaultReason.INCOMPATIBLE_HAND


def test_hand_already_over_temperature_refused():
    with pytest.raises(AllegroFault, match="over-temperature"):
        with rig(firmware=FirmwareConfig(initial_temperature_c=80.0)):
            pass


def test_8_byte_set_period_and_periodic_status():
    with rig(set_period_dlc=8, status_period_ms=10, sniff=True) as r:
        run(r, 0.2)
        msgs = drain(r.sniffer)
        sp = [m for m in msgs if isinstance(m, P.SetPeriod)]
        assert sp[0] == P.SetPeriod(3, 0, 100, 10, 0)
        assert P.encode(sp[0]).dlc == 8
        assert not any(isinstance(m, P.Request) and m.msg_id == P.MsgId.STATUS for m in msgs)
        assert r.drv.stats().status_rx >= 15
        assert r.drv.state().status.servo_on


def test_hand_expecting_8_byte_period_gives_clear_timeout():
    with pytest.raises(AllegroTimeout, match="set_period_dlc=8"):
        with rig(firmware=FirmwareConfig(accept_set_period_dlc=(8,))):
            pass


def test_no_hand_on_bus_times_out_naming_the_reply():
    name = f"t-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    with can.Bus(interface="virtual", channel=name):
        drv = AllegroDriver(AllegroDriverConfig(channel=name), clock, advance=lambda: clock.advance(0.001))
        with pytest.raises(AllegroTimeout, match="no info and serial reply .* after 3 request"):
            drv.open()
        assert drv.phase == DriverPhase.CLOSED


def test_release_then_hold():
    with rig(sniff=True) as r:
        r.drv.release()
        drain(r.sniffer)
        run(r, 0.03)
        torques = [m for m in drain(r.sniffer) if isinstance(m, P.SetTorque)]
        assert torques and all(m.pwm == (0, 0, 0, 0) for m in torques)
        run(r, 0.2)  # fingers sag under gravity
        r.drv.hold()
        q_hold = r.drv.state().q.copy()
        np.testing.assert_allclose(r.drv.state().target, np.clip(q_hold, LIM["lower"], LIM["upper"]))
        run(r, 0.5)
        assert r.drv.state().mode == "control"
        assert np.abs(r.twin.q() - q_hold).max() < 0.06


# --- shutdown on every exit path ------------------------------------------------------------

def assert_shutdown_frames(msgs: list) -> None:
    host = [m for m in msgs if isinstance(m, (P.SetTorque, P.SetPeriod, P.ServoOff, P.ServoOn))]
    tail = host[-6:]
    assert [type(m).__name__ for m in tail] == ["SetTorque"] * 4 + ["SetPeriod", "ServoOff"], tail
    assert all(m.pwm == (0, 0, 0, 0) for m in tail[:4])
    assert {m.finger for m in tail[:4]} == {0, 1, 2, 3}
    assert tail[4].position_ms == 0 and tail[4].temperature_ms == 0


def test_shutdown_frames_on_close():
    with rig(sniff=True) as r:
        run(r, 0.05)
        r.drv.close()
        assert_shutdown_frames(drain(r.sniffer))
        r.twin.step(2)  # the firmware reads them
        fw = r.twin.firmware
        assert not fw.servo_on and all(v == 0 for v in fw.periods_ms.values())
        r.drv.close()  # idempotent


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_shutdown_frames_on_exception_and_ctrl_c(exc):
    name = f"t-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    with HandTwin(name, clock=clock) as twin, can.Bus(interface="virtual", channel=name) as sniffer:
        drv = AllegroDriver(AllegroDriverConfig(channel=name), clock, advance=twin.step)
        with pytest.raises(type(exc)):
            with drv:
                twin.run(0.05, drv.spin_once)
                raise exc
        assert drv.phase == DriverPhase.CLOSED
        assert_shutdown_frames(drain(sniffer))


def test_unseen_fault_raised_on_close_and_seen_fault_not_twice():
    with rig(faults=FaultInjection(silent_at=0.2)) as r:
        run(r, 0.3)
        assert r.drv.fault is not None
        with pytest.raises(AllegroTimeout):
            r.drv.close()
        r.drv.close()  # second close: already raised, already closed
    with rig(faults=FaultInjection(silent_at=0.2)) as r:
        run(r, 0.3)
        with pytest.raises(AllegroTimeout):
            r.drv.raise_if_fault()
        r.drv.close()  # seen: not raised again


# --- CAN log ------------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix,digits", [(".blf", "1"), (".blf", "99999999"), (".log", "99999999")])
def test_can_log_records_every_frame(tmp_path, suffix, digits):
    # BLF keeps a 16-bit channel number from the name's trailing digits: a bus name whose
    # digits overflow it must still be logged, frame for frame
    path = tmp_path / f"hand{suffix}"
    with rig(log_path=str(path), name=f"t-{uuid.uuid4().hex[:6]}-{digits}") as r:
        run(r, 0.1)
        r.drv.close()
        s = r.drv.stats()
    frames = list(can.LogReader(str(path)))
    assert len(frames) == s.frames_rx + s.frames_tx
    ids = {m.arbitration_id for m in frames}
    assert {0x080, 0x084, 0x088, 0x08C, 0x180, 0x184, 0x188, 0x18C, 0x200, 0x220, 0x204, 0x100, 0x104} <= ids
    ts = [m.timestamp for m in frames]
    assert all(b >= a - 1e-6 for a, b in zip(ts, ts[1:], strict=False))  # the driver's clock, in order
    # first frame: the info request after the 30 ms listen window; last: servo off at close
    assert ts[-1] - ts[0] == pytest.approx(r.clock.now() - r.drv.config.listen_s, abs=1e-3)


def test_config_from_dict_and_can_arg():
    cfg = from_dict(AllegroDriverConfig, {"interface": "socketcan", "channel": "can0", "kp": [3000.0],
                                          "set_period_dlc": 8})
    kp, kd = cfg.gains()
    assert kp.shape == (16,) and np.all(kp == 3000.0) and np.all(kd == SPEC.kd_pwm_s_per_rad)
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(AllegroDriverConfig, {"kpp": 1})
    with pytest.raises(ConfigError, match="set_period_dlc"):
        from_dict(AllegroDriverConfig, {"set_period_dlc": 7})
    with pytest.raises(ConfigError, match="3 values"):
        AllegroDriverConfig(kd=(1.0, 2.0, 3.0))
    with pytest.raises(ConfigError, match="device_id"):
        AllegroDriverConfig(device_id=4)
    assert parse_can_arg("pcan:PCAN_USBBUS1") == ("pcan", "PCAN_USBBUS1")
    assert parse_can_arg("twin") == ("twin", "")
    with pytest.raises(ConfigError, match="INTERFACE:CHANNEL"):
        parse_can_arg("can0")


def test_device_id_1():
    with rig(firmware=FirmwareConfig(device_id=1), device_id=1, sniff=True) as r:
        run(r, 0.05)
        ids = {P.encode(m).arbitration_id for m in drain(r.sniffer) if isinstance(m, P.SetTorque)}
        assert ids == {0x181, 0x185, 0x189, 0x18D}


def test_lockstep_is_deterministic():
    def once() -> np.ndarray:
        with rig(faults=FaultInjection(seed=3, drop_fraction=0.02, delay_s=0.001, delay_jitter_s=0.001)) as r:
            q0 = r.drv.state().q.copy()
            t0 = r.clock.now()
            pwm = []

            def each() -> None:
                r.drv.set_target(*trajectory(q0, r.clock.now() - t0))
                pwm.append(r.drv.state().pwm)

            run(r, 0.4, each)
            return np.asarray(pwm)

    a, b = once(), once()
    np.testing.assert_array_equal(a, b)


def test_bad_interface_is_a_driver_error():
    drv = AllegroDriver(AllegroDriverConfig(interface="no_such_interface", channel="x"), SimClock(),
                        advance=lambda: None)
    with pytest.raises(DriverError, match="no_such_interface"):
        drv.open()


# --- gravity model and plant --------------------------------------------------------------------

def test_gravity_model_matches_mujoco_bias_and_orientation():
    rng = np.random.default_rng(1)
    quat = np.array([0.9, 0.3, -0.2, 0.25])
    quat /= np.linalg.norm(quat)
    model_a = build_hand_model(palm_quat=quat)  # the hand mounted at quat
    model_b = build_hand_model(palm_quat=(1.0, 0.0, 0.0, 0.0))
    ga = MujocoGravityModel(model_a)
    gb = MujocoGravityModel(model_b)
    gb.set_orientation(quat)  # model B told its real orientation is quat
    data = mujoco.MjData(model_a)
    plant = MujocoHandPlant(model_a, data)
    for _ in range(5):
        q = rng.uniform(LIM["lower"], LIM["upper"])
        plant.set_q(q)
        mujoco.mj_forward(model_a, data)
        np.testing.assert_allclose(ga.torques(q), data.qfrc_bias, atol=1e-12)
        np.testing.assert_allclose(gb.torques(q), data.qfrc_bias, atol=1e-9)
    gb.set_orientation(None)
    assert not np.allclose(gb.torques(q), data.qfrc_bias, atol=1e-4)
    with pytest.raises(ConfigError, match="unit quaternion"):
        gb.set_orientation((1.0, 1.0, 0.0, 0.0))


def test_set_orientation_needs_gravity_model():
    with pytest.raises(ConfigError, match="no gravity model"):
        AllegroDriver(AllegroDriverConfig(gravity_compensation=True), SimClock())
    with rig() as r:
        with pytest.raises(ConfigError, match="gravity compensation is off"):
            r.drv.set_orientation((1.0, 0.0, 0.0, 0.0))


def test_plant_qfrc_applied_and_actuator_paths():
    s = hand_spec()
    model_q = s.compile()
    for name in NAMES:
        s.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT, gear=[2.0, 0, 0, 0, 0, 0],
                       ctrlrange=[-1.0, 1.0], ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE)
    model_a = s.compile()
    tau = np.linspace(-0.5, 0.5, 16)
    for model, expect in ((model_q, "qfrc_applied"), (model_a, "actuator")):
        data = mujoco.MjData(model)
        plant = MujocoHandPlant(model, data)
        assert plant.actuation == expect
        plant.set_q(hand_home())
        plant.apply_torque(tau)
        mujoco.mj_step(model, data)
        applied = data.qfrc_applied if expect == "qfrc_applied" else data.qfrc_actuator
        np.testing.assert_allclose(applied, tau, atol=1e-12)
    data = mujoco.MjData(model_q)
    acc = MujocoHandPlant(model_q, data, accumulate=True)
    data.qfrc_applied[:] = 1.0
    acc.apply_torque(tau)
    np.testing.assert_allclose(data.qfrc_applied, 1.0 + tau)
    with pytest.raises(ConfigError, match="not in the model"):
        MujocoHandPlant(model_q, data, joint_names=("index_j0", "nope"))


def test_on_project_allegro_floating_model():
    """The project's own hand model (torque actuation): hold a pose with gravity compensation."""
    models = pytest.importorskip("spider_deploy.robots.models", reason="project model module not present")
    model = models.load_model("allegro_floating", hand_actuation="torque", timestep=0.001)
    with rig(model=model, gravity=True) as r:
        assert r.twin.plant.actuation == "actuator"  # motors, ctrl in N·m
        tgt = target_pose()
        r.drv.set_target(tgt)
        run(r, 1.0)
        assert np.abs(tgt - r.twin.q()).max() < 2e-3
        assert r.drv.fault is None


def test_firmware_as_device_of_the_project_twin():
    """The firmware inside hardware.twin.twin.Twin (Franka + Allegro, lockstep): the driver
    holds a pose with gravity compensation fed the palm's orientation every cycle."""
    models = pytest.importorskip("spider_deploy.robots.models", reason="project model module not present")
    from hardware.twin.allegro_firmware import AllegroFirmware
    from hardware.twin.twin import Twin
    from spider_deploy.robots import get_robot_spec

    rs = get_robot_spec("franka_allegro")
    model = models.load_model("franka_allegro", hand_actuation="torque", arm_actuation="torque", timestep=0.001)
    twin = Twin(model, rs, object_body=None)
    twin.set_state(arm_q=np.array(rs.arm.home))
    arm_act = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in rs.arm.joint_names]

    class ArmHold:  # stands in for the Franka server: a stiff joint PD on the arm's motors
        def pre_step(self, tw):
            tw.data.ctrl[arm_act] = 200 * (np.array(rs.arm.home) - tw.arm_q()) - 20 * tw.arm_dq()

        def post_step(self, tw):
            pass

    twin.add_device(ArmHold())
    name = f"t-{uuid.uuid4().hex[:8]}"
    palm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "palm")
    with can.Bus(interface="virtual", channel=name) as bus:
        fw = AllegroFirmware(bus, MujocoHandPlant(twin.model, twin.data, accumulate=True), twin.clock)
        twin.add_device(fw)
        cfg = AllegroDriverConfig(channel=name, gravity_compensation=True)
        with AllegroDriver(cfg, twin.clock, advance=twin.step, gravity=MujocoGravityModel(model)) as drv:
            tgt = target_pose()
            drv.set_target(tgt)
            for _ in range(800):
                twin.step()
                drv.set_orientation(twin.data.xquat[palm])
                drv.spin_once()
            assert drv.fault is None
            assert np.abs(tgt - twin.hand_q()).max() < 2e-3
