"""The hand chain reproduces the plan's servo under contact.

Retargeting plans the hand as MuJoCo position servos (the host loop's public gains through
the PWM caps, ``spider_deploy.robots.models`` ``hand_actuation="position"``). On the robot
(and in the twin) the same motion goes through the Allegro driver, the CAN bus and the
firmware, whose gears take friction. Here one scene, the ``allegro_floating`` model with a
fixed block in front of the index finger, runs both ways in lockstep: the index finger is
driven through the block (a ramp like a grasp's closing, then pressing at the PWM cap), and
the chain's joint positions, net joint torques and contact torques must match the servo's.
Without the driver's gear-friction compensation they do not (this is what made the DexMV
grasp fail in the dry-run: the object was shoved when the thumb met it).
"""

from __future__ import annotations

import uuid

import mujoco
import numpy as np
import pytest

from hardware.allegro import AllegroDriver, AllegroDriverConfig
from hardware.twin.allegro_firmware import FirmwareConfig, HandTwin, hand_home
from spider_deploy.clock import SimClock
from spider_deploy.errors import ConfigError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT as SPEC
from spider_deploy.robots.models import robot_mjspec

NAMES = SPEC.joint_names
INDEX = [NAMES.index(f"index_j{j}") for j in range(4)]
PRESSING = [NAMES.index("index_j1"), NAMES.index("index_j2")]
T_RAMP, T_END = 0.3, 0.7  # [s] target ramp, end of the run (pressing from ~0.18 s on)
N_STEPS = int(round(T_END / 1e-3))
PERIOD = SPEC.position_period_ms  # target updates every 3 ms, as the streamer's
DQ = np.zeros(16)
DQ[PRESSING] = (1.0, 0.7)  # [rad] the targets end well inside the block

# Tolerances (chain vs servo). Inherent differences: 1 ms from the position sample to the
# torque, 3 ms zero-order hold of PWM, the velocity estimate's filter, quantization.
# Measured with the compensation: 6.6 mrad, 0.0029 N·m, 0.0014 N·m; without: 74 mrad,
# 0.0195 N·m, 0.022 N·m.
Q_TOL = 0.015  # [rad] max |q_chain - q_servo|, index finger, whole run (the other fingers
# hold; the chain's start-up lets them sag under gravity before the first cycle)
TAU_RMS_TOL = 0.006  # [N·m] rms net joint torque difference while pressing, pressing joints
CONTACT_TOL = 0.006  # [N·m] contact torque on the pressing joints at the end


def _scene(hand_actuation: str) -> mujoco.MjModel:
    s = robot_mjspec("allegro_floating", hand_actuation=hand_actuation, arm_actuation="position", timestep=0.001)
    block = s.worldbody.add_body(name="block", pos=[0.075, 0.045, 0.19])
    block.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, 0.02, 0.03], friction=[1.0, 0.005, 0.0001])
    return s.compile()


def _dofs(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in NAMES]
    return m.jnt_qposadr[jid], m.jnt_dofadr[jid]


def _target(k: int) -> np.ndarray:
    s = min(k * 1e-3 / T_RAMP, 1.0)
    return hand_home() + s * s * (3.0 - 2.0 * s) * DQ


def _record(out: dict[str, list], data: mujoco.MjData, qadr: np.ndarray, dadr: np.ndarray) -> None:
    out["q"].append(data.qpos[qadr].copy())
    out["tau"].append(data.qfrc_actuator[dadr].copy())  # net: servo, or motor + gear friction
    out["contact"].append(data.qfrc_constraint[dadr].copy())


def run_servo() -> dict[str, np.ndarray]:
    """The plan's hand: position servos, targets every 3 ms."""
    m = _scene("position")
    d = mujoco.MjData(m)
    qadr, dadr = _dofs(m)
    act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in NAMES])
    d.qpos[qadr] = hand_home()
    mujoco.mj_forward(m, d)
    out: dict[str, list] = {"q": [], "tau": [], "contact": []}
    for k in range(N_STEPS):
        if k % PERIOD == 0:
            d.ctrl[act] = _target(k)
        mujoco.mj_step(m, d)
        _record(out, d, qadr, dadr)
    return {k: np.array(v) for k, v in out.items()}


def run_chain(**driver_cfg) -> dict[str, np.ndarray]:
    """The same scene with motors: driver -> virtual CAN -> emulated firmware (gear friction)."""
    name = f"servo-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    twin = HandTwin(name, clock=clock, model=_scene("torque"), q0=hand_home())
    qadr, dadr = _dofs(twin.model)
    drv = AllegroDriver(AllegroDriverConfig(channel=name, **driver_cfg), clock, advance=twin.step)
    out: dict[str, list] = {"q": [], "tau": [], "contact": []}
    try:
        drv.open()
        for k in range(N_STEPS):
            if k % PERIOD == 0:
                drv.set_target(_target(k))
            twin.step()
            drv.spin_once()
            _record(out, twin.data, qadr, dadr)
        drv.raise_if_fault()
    finally:
        drv.close(raise_fault=False)
        twin.close()
    return {k: np.array(v) for k, v in out.items()}


def _mismatch(chain: dict[str, np.ndarray], servo: dict[str, np.ndarray]) -> tuple[float, float, float]:
    press = slice(int(0.3 / 1e-3), N_STEPS)
    dq = float(np.abs(chain["q"][:, INDEX] - servo["q"][:, INDEX]).max())
    dtau = chain["tau"][press][:, PRESSING] - servo["tau"][press][:, PRESSING]
    rms = float(np.sqrt((dtau**2).mean(axis=0)).max())
    dc = float(np.abs(chain["contact"][-1, PRESSING] - servo["contact"][-1, PRESSING]).max())
    return dq, rms, dc


def test_chain_matches_the_plans_servo_pressing_on_a_block():
    servo = run_servo()
    # the finger really presses: contact on the pressing joints, the servo at its PWM cap
    assert np.all(np.abs(servo["contact"][-1, PRESSING]) > 0.1)
    cap_nm = SPEC.pwm_caps[PRESSING[0]] * SPEC.max_joint_torque / SPEC.pwm_full_scale["v4"]
    assert abs(abs(servo["tau"][-1, PRESSING[0]]) - cap_nm) < 1e-9

    dq, rms, dc = _mismatch(run_chain(), servo)
    assert dq <= Q_TOL, f"joint positions differ by {dq:.4f} rad > {Q_TOL}"
    assert rms <= TAU_RMS_TOL, f"pressing torque rms difference {rms:.4f} N·m > {TAU_RMS_TOL}"
    assert dc <= CONTACT_TOL, f"contact torque differs by {dc:.4f} N·m > {CONTACT_TOL}"

    # without the gear-friction compensation the chain is not the plan's servo
    dq0, rms0, dc0 = _mismatch(run_chain(friction_coulomb_nm=0.0, friction_viscous_nm_s=0.0), servo)
    assert dq0 > 2 * Q_TOL and rms0 > 2 * TAU_RMS_TOL and dc0 > 2 * CONTACT_TOL, (dq0, rms0, dc0)


def test_compensation_defaults_are_the_twins_gear_friction():
    cfg, fw = AllegroDriverConfig(), FirmwareConfig()
    assert (cfg.friction_coulomb_nm, cfg.friction_viscous_nm_s, cfg.friction_smoothing_rad_s) == \
        (fw.coulomb_friction_nm, fw.viscous_friction_nm_s, fw.friction_smoothing_rad_s)
    assert cfg.friction_coulomb_nm > 0 and cfg.friction_viscous_nm_s > 0
    with pytest.raises(ConfigError, match="friction_smoothing_rad_s"):
        AllegroDriverConfig(friction_smoothing_rad_s=0.0)
    with pytest.raises(ConfigError, match="friction_coulomb_nm"):
        AllegroDriverConfig(friction_coulomb_nm=-0.01)
