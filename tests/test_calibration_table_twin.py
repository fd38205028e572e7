"""Interactive table registration against the twin: the arm jogged to each mark through the
Franka driver (the twin's server), the hand held by the Allegro driver over CAN, scripted
operator input; the fitted frame is compared with the frame the marks were laid out in."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.frames import Mark, rotation_angle
from calibration.probe import ArmProbe, JogConfig, ToolKinematics, tool_for
from calibration.rig import POINTING_HAND_Q, ScriptedOperator, TwinRig
from calibration.table import SessionAborted, record_marks, register_table

# a 3 x 2 grid over 0.36 m x 0.3 m, the frame's origin at its centre; corners first
SHEET = {"LF": (-0.18, -0.15, 0.0), "RF": (0.18, -0.15, 0.0), "RB": (0.18, 0.15, 0.0), "LB": (-0.18, 0.15, 0.0),
         "CF": (0.0, -0.15, 0.0), "CB": (0.0, 0.15, 0.0)}
FAST = JogConfig(max_step_m=0.1, tool_speed_m_s=0.1, limit_fraction=0.3, settle_s=0.1, measure_cycles=50)


def true_frame(yaw_deg: float, origin) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = origin
    return T


@pytest.fixture()
def rig():
    with TwinRig("franka_allegro", hand_q=np.array(POINTING_HAND_Q)) as r:
        r.hold(0.3)
        yield r


@pytest.mark.slow
def test_interactive_registration_on_the_twin_recovers_the_frame(rig):
    """The issue's second figure: the frame from an interactive run on the twin through the
    driver, the operator aiming with 0.5 mm of error, within 1 mm / 0.2 deg."""
    T = true_frame(15.0, (0.57, 0.0, 0.0))
    robot = rig.robot
    kin = ToolKinematics(robot, tool_for(robot, "index_tip"), hand_q=rig.hand_q)
    probe = ArmProbe(rig.arm, kin, FAST, on_cycle=rig.spin)
    truth = {n: T[:3, :3] @ np.array(p) + T[:3, 3] for n, p in SHEET.items()}
    op = ScriptedOperator(rig, kin.tool.site, kin.tool.probe_radius_m, truth, aim_sigma_m=0.5e-3, seed=3)
    out = op.log
    marks = [Mark(n, p) for n, p in SHEET.items()]
    recorded = record_marks(probe, marks, op, out.append)
    assert [m.name for m in recorded] == list(SHEET)
    assert "approach" in " ".join(op.lines)
    assert not any(line.startswith("refused") for line in out), out
    fit, sec = register_table(recorded, tool="index_tip")
    dt = float(np.linalg.norm(fit.T_base_table[:3, 3] - T[:3, 3]))
    dr = math.degrees(rotation_angle(fit.T_base_table[:3, :3], T[:3, :3]))
    print(f"twin interactive registration: {dt * 1e3:.3f} mm, {dr:.3f} deg, rms {fit.rms_m * 1e3:.3f} mm")
    assert dt < 1e-3 and dr < 0.2
    # what the operator aimed at is what was recorded (the driver chain adds < 0.1 mm)
    for m in recorded:
        assert np.linalg.norm(np.array(m.base_xyz) - op.aim[m.name]) < 1e-4, m.name
    # the pad touched the table (no mark recorded in the air, none pushed into the table)
    assert all(abs(m.base_xyz[2]) < 1e-4 for m in recorded)
    assert sec.tool == "index_tip" and len(sec.residuals_m) == len(SHEET)


def test_session_commands_refusals_and_abort(rig):
    robot = rig.robot
    kin = ToolKinematics(robot, tool_for(robot, "flange"), hand_q=rig.hand_q)
    probe = ArmProbe(rig.arm, kin, JogConfig(max_step_m=0.02), on_cycle=rig.spin)
    p0 = probe.measure(10)[0]
    script = iter(["where", "x+ 30", "x+ 10", "step 2", "y-", "frobnicate", "approach", "record", "record",
                   "done", "abort"])
    out: list[str] = []
    with pytest.raises(SessionAborted, match="aborted by the operator"):
        record_marks(probe, [Mark(n, p) for n, p in SHEET.items()], lambda _: next(script), out.append)
    text = "\n".join(out)
    assert "refused: jog step 30.0 mm exceeds the 20 mm limit" in text
    assert "refused: unknown command 'frobnicate'" in text
    assert "refused: approach needs 3 recorded marks" in text
    assert "recorded LF" in text and "recorded RF" in text
    assert "refused: 2 mark(s) ['LF', 'RF']: a frame needs at least 3" in text
    p1 = probe.measure(10)[0]
    np.testing.assert_allclose(p1 - p0, [0.010, -0.002, 0.0], atol=2e-5)  # x+ 10, y- 2 (step 2)
    # input that ends is an abort too
    with pytest.raises(SessionAborted, match="input ended"):
        record_marks(probe, [Mark("A", (0, 0, 0))], lambda _: (_ for _ in ()).throw(EOFError()), out.append)


def test_a_jog_into_the_table_stops_with_the_robots_flags_and_recovers(rig):
    robot = rig.robot
    kin = ToolKinematics(robot, tool_for(robot, "index_tip"), hand_q=rig.hand_q)
    probe = ArmProbe(rig.arm, kin, JogConfig(max_step_m=0.5, tool_speed_m_s=0.1), on_cycle=rig.spin)
    z = probe.measure(10)[0][2]
    out: list[str] = []
    script = iter([f"move 0 0 {-(z + 0.03) * 1e3:.1f}", "recover", "z+ 5", "abort"])
    with pytest.raises(SessionAborted):
        record_marks(probe, [Mark(n, p) for n, p in SHEET.items()], lambda _: next(script), out.append)
    text = "\n".join(out)
    assert "refused: the arm stopped during the jog" in text and "reflex" in text, text
    assert "robot errors cleared" in text
    assert any(line.startswith("tool at") for line in out[out.index("robot errors cleared"):])
