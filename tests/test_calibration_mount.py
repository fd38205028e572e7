"""Hand mount: the default section, a check and a fit from touch points, on the twin (the hand
mounted 3.9 mm / 2.2 deg off the spec's adapter) and on synthetic touches; the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from calibration.mount import (
    MountTouch,
    TouchKinematics,
    check_mount,
    default_mount,
    fit_mount,
    mount_calibration,
    rotation_deg,
)
from calibration.probe import ArmProbe, JogConfig, ToolKinematics, tool_for
from calibration.rig import POINTING_HAND_Q, TwinRig
from spider_deploy.cli import main
from spider_deploy.errors import ConfigError
from spider_deploy.formats.calibration import Calibration, load_calibration, save_calibration
from spider_deploy.geometry import quat_from_axis_angle, quat_multiply
from spider_deploy.robots import MountTransform, get_robot_spec

ROBOT = get_robot_spec("franka_allegro")
A = np.array(POINTING_HAND_Q)
# the index pad in four places of the palm frame: pointing, straight, abducted either way
POSES = [A, np.r_[0.0, 0.0, 0.0, 0.0, A[4:]], np.r_[0.35, A[1:]], np.r_[-0.35, A[1:]]]


def off_mount(dp=(0.002, -0.003, 0.0015), yaw_deg=2.0, roll_deg=1.0) -> MountTransform:
    d = ROBOT.mount
    q = quat_multiply(quat_from_axis_angle(np.array([0.0, 0, 1]), math.radians(yaw_deg)),
                      quat_from_axis_angle(np.array([1.0, 0, 0]), math.radians(roll_deg)))
    return MountTransform(pos=tuple(np.add(d.pos, dp)), quat=tuple(quat_multiply(np.array(d.quat), q)))


def collect_touches(rig: TwinRig, point: np.ndarray, poses, rotations=(None,)) -> list[MountTouch]:
    """The operator touches ``point`` with the index pad (the twin's truth guides the jogs)."""
    kin = ToolKinematics(ROBOT, tool_for(ROBOT, "index_tip"), hand_q=rig.hand_q)
    probe = ArmProbe(rig.arm, kin, JogConfig(max_step_m=0.1, tool_speed_m_s=0.1, limit_fraction=0.3, settle_s=0.1,
                                             measure_cycles=50), on_cycle=rig.spin)
    r = kin.tool.probe_radius_m

    def goto(target):
        for _ in range(30):
            d = target - (rig.twin.site_pos("index_tip") - [0.0, 0.0, r])
            if np.linalg.norm(d) < 2e-5:
                return
            probe.jog(d * min(1.0, 0.09 / np.linalg.norm(d)))
        raise AssertionError(f"the pad did not reach {target}")

    out = []
    for hq in poses:
        rig.hand.set_target(hq)
        rig.hold(0.5)
        for rot in rotations:
            goto(point + [0.0, 0.0, 0.02])
            if rot is not None:
                probe.jog(np.zeros(3), rotation=np.asarray(rot))
            goto(point + [0.0, 0.0, 0.005])
            goto(point)
            arm_q, hand_q = probe.joints()
            out.append(MountTouch("index_tip", tuple(arm_q), tuple(hand_q), "P", tuple(point)))
            goto(point + [0.0, 0.0, 0.02])
            if rot is not None:
                probe.jog(np.zeros(3), rotation=-np.asarray(rot))
    return out


@pytest.mark.slow
def test_touches_on_the_twin_show_a_wrong_mount_and_fit_the_right_one(tmp_path):
    true = off_mount()
    P = np.array([0.55, 0.05, 0.0])
    with TwinRig(mount=true, hand_q=POSES[0]) as rig:
        rig.hold(0.3)
        touches = collect_touches(rig, P, POSES)
    before = check_mount(ROBOT, ROBOT.mount, touches)
    assert before.min() > 3e-3  # the default mount puts the pad 3.9 .. 5.6 mm off the point
    fit = fit_mount(ROBOT, touches)
    dpos = float(np.linalg.norm(np.subtract(fit.mount.pos, true.pos)))
    drot = rotation_deg(fit.mount, true)
    print(f"mount from 4 touches: {dpos * 1e3:.3f} mm, {drot:.3f} deg; residuals before "
          f"{before.max() * 1e3:.2f} mm, after {fit.residuals_m.max() * 1e3:.3f} mm")
    assert dpos < 2e-4 and drot < 0.1
    assert fit.residuals_m.max() < 1e-4 and np.all(fit.std_translation_m < 2e-4)
    np.testing.assert_allclose(check_mount(ROBOT, true, touches), 0.0, atol=1e-4)
    # stored in the calibration file, and read back as the MountTransform model builds take
    sec = mount_calibration(touches, fit.mount, fit.residuals_m)
    p = save_calibration(Calibration("franka_allegro", hand_mount=sec), tmp_path / "c.json")
    back = load_calibration(p).hand_mount
    assert back.source == "touch" and len(back.residuals_m) == 4 and isinstance(back.transform, MountTransform)
    assert np.allclose(back.transform.pos, fit.mount.pos)


def synthetic(mount: MountTransform, poses, flange_tilts, point=(0.5, 0.0, 0.0), noise=0.0, seed=0):
    """Touches of ``point`` computed with the model (arm IK per tilt), the mount ``mount``."""
    rng = np.random.default_rng(seed)
    point = np.asarray(point, float)
    out = []
    for hq in poses:
        kin = ToolKinematics(ROBOT, tool_for(ROBOT, "index_tip"), mount=mount, hand_q=hq)
        q = np.array(ROBOT.arm.home)
        _, R0 = kin.frame(q)
        from spider_deploy.geometry import quat_exp, quat_to_matrix

        for tilt in flange_tilts:
            R = quat_to_matrix(quat_exp(np.asarray(tilt, float))) @ R0
            qq = kin.ik(q, point + noise * rng.standard_normal(3), R, tol=1e-7, iterations=200)
            out.append(MountTouch("index_tip", tuple(qq), tuple(hq), "P", None))
    return out


def test_an_unknown_point_needs_the_hand_turned_and_other_pad_places():
    true = off_mount()
    tilts = [(0, 0, 0), (0.25, 0, 0), (0, 0.25, 0), (0, 0, 0.3)]
    touches = synthetic(true, POSES, tilts)
    fit = fit_mount(ROBOT, touches)
    assert float(np.linalg.norm(np.subtract(fit.mount.pos, true.pos))) < 1e-5
    assert rotation_deg(fit.mount, true) < 0.01 and np.allclose(fit.points["P"], [0.5, 0.0, 0.0], atol=1e-5)
    with pytest.raises(ConfigError, match="Jacobian is singular"):
        fit_mount(ROBOT, synthetic(true, POSES, tilts[:1]))  # the hand never turned: the point trades with t_m
    with pytest.raises(ConfigError, match="one fingertip in one pose fixes only where that pad sits"):
        fit_mount(ROBOT, synthetic(true, POSES[:1], tilts))
    with pytest.raises(ConfigError, match="different base_xyz"):
        check_mount(ROBOT, true, [MountTouch("index_tip", (0,) * 7, tuple(A), "P", (0, 0, 0)),
                                  MountTouch("index_tip", (0,) * 7, tuple(A), "P", (1, 0, 0))])


def test_kinematics_and_the_default_section():
    sec = default_mount(ROBOT)
    assert sec.source == "default" and sec.pos == ROBOT.mount.pos and sec.residuals_m == ()
    kin = TouchKinematics(ROBOT)
    pF, RF, v, r = kin.touch(MountTouch("index_tip", tuple(ROBOT.arm.home), tuple(A), "P"))
    assert r == pytest.approx(0.012) and 0.15 < np.linalg.norm(v) < 0.3 and v[2] > 0.15  # pad ~21 cm up the palm z
    with pytest.raises(ConfigError, match="touch site 'palm'"):
        kin.touch(MountTouch("palm", tuple(ROBOT.arm.home), tuple(A), "P"))
    with pytest.raises(ConfigError, match="no arm"):
        default_mount(get_robot_spec("allegro_floating"))


def test_cli_mount_default_and_touches_file(tmp_path, capsys):
    out = tmp_path / "calib.json"
    assert main(["calibrate", "mount", "-o", str(out)]) == 0
    assert load_calibration(out).hand_mount.source == "default"
    true = off_mount()
    touches = synthetic(true, POSES, [(0, 0, 0)])
    tf = tmp_path / "touches.json"
    tf.write_text(json.dumps({"touches": [{"site": t.site, "arm_q": list(t.arm_q), "hand_q": list(t.hand_q),
                                           "point": "P", "base_xyz": [0.5, 0.0, 0.0]} for t in touches]}))
    assert main(["calibrate", "mount", "--touches", str(tf), "-o", str(out)]) == 2  # check only: far off
    assert "mm off with the current mount" in capsys.readouterr().err
    assert main(["calibrate", "mount", "--touches", str(tf), "--fit", "-o", str(out)]) == 0
    cal = load_calibration(out)
    assert cal.hand_mount.source == "touch" and max(cal.hand_mount.residuals_m) < 1e-4
    assert np.allclose(cal.hand_mount.pos, true.pos, atol=1e-5)
    assert main(["calibrate", "mount", "--touches", str(tf), "-o", str(out)]) == 0  # the fitted one checks out
    assert "residual" in capsys.readouterr().out
