"""Allegro joint offsets: encoder zero errors planted on the twin's firmware, measured through
the real driver over the virtual CAN bus, recovered, then applied by the driver."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.offsets import OffsetConfig, driver_offsets, measure_offsets, reference_pose
from calibration.rig import POINTING_HAND_Q, HandFixture, TwinRig
from hardware.allegro.config import AllegroDriverConfig
from hardware.twin.allegro_firmware import FirmwareConfig
from spider_deploy.cli import main
from spider_deploy.errors import ConfigError
from spider_deploy.formats.calibration import load_calibration
from spider_deploy.robots import get_robot_spec

HAND = get_robot_spec("franka_allegro").hand
NAMES = HAND.joint_names
LIM = HAND.as_arrays()


def planted(seed: int, amp: float = 0.1) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-amp, amp, 16)


def calibrate(rig: TwinRig, *, seating=1e-3, seed=0, config=None, ref=None):
    ref = reference_pose("flat", NAMES) if ref is None else ref
    fixture = HandFixture(rig, reference_pose("flat", NAMES), seating_sigma_rad=seating, seed=seed)
    rig.hold(0.3)
    return measure_offsets(rig.hand, ref, place=fixture.engage, remove=fixture.release, advance=rig.advance,
                           config=config, reference_name="flat")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planted_offsets_are_recovered_within_0_01_rad(seed):
    """The issue's figure, through the real driver and CAN frames: offsets of up to 0.1 rad
    planted on the twin's encoders, the hand seated on the plate 3 times with 1 mrad of
    seating error per joint."""
    off = planted(seed)
    with TwinRig(firmware=FirmwareConfig(encoder_offset_rad=tuple(off))) as rig:
        cal = calibrate(rig, seed=seed)
    err = np.abs(np.array(cal.offsets_rad) - off)
    print(f"seed {seed}: largest recovery error {err.max() * 1e3:.2f} mrad ({NAMES[int(np.argmax(err))]}), "
          f"repeatability <= {max(cal.repeatability_rad) * 1e3:.2f} mrad")
    assert err.max() < 0.01
    assert cal.joint_names == NAMES and cal.n_trials == 3 and cal.reference == "flat"
    assert 0 < max(cal.repeatability_rad) < 0.005  # the seating error shows as spread
    assert all(r >= 0 for r in cal.residuals_rad)


def test_the_driver_applies_the_offsets():
    off = planted(5)
    fw = FirmwareConfig(encoder_offset_rad=tuple(off))
    with TwinRig(firmware=fw) as rig:
        cal = calibrate(rig)
    target = np.array(POINTING_HAND_Q)
    for offsets, expect in ((None, off), (driver_offsets(cal, NAMES), np.zeros(16))):
        drv = AllegroDriverConfig(joint_offset_rad=offsets) if offsets is not None else None
        with TwinRig(firmware=fw, driver=drv, hand_q=target) as rig:
            rig.hold(1.0)
            seen = rig.hand.state().q_raw - rig.twin.hand_q()
        # what the driver reports differs from the true joint by what is left uncorrected
        np.testing.assert_allclose(seen, expect, atol=0.01)
    # and a calibration made through a driver that already applies offsets measures what is left
    with TwinRig(firmware=fw, driver=AllegroDriverConfig(joint_offset_rad=driver_offsets(cal, NAMES))) as rig:
        again = calibrate(rig, seed=9)
    assert np.abs(np.array(again.offsets_rad) - off).max() < 0.01


def test_unrepeatable_seating_and_a_wrong_pose_are_refused():
    with TwinRig(firmware=FirmwareConfig(encoder_offset_rad=tuple(planted(3)))) as rig:
        with pytest.raises(ConfigError, match=r"not repeatable over 3 trials \(limit 0.01 rad\): .*rad"):
            calibrate(rig, seating=0.03)
    with TwinRig() as rig:
        wrong = reference_pose("flat", NAMES)
        wrong[NAMES.index("index_j1")] = 0.5  # the hand is not where the reference says
        with pytest.raises(ConfigError, match=r"beyond 0.3 rad: index_j1 -0.500 rad; was the hand in the 'flat' pose"):
            calibrate(rig, ref=wrong, config=OffsetConfig(n_trials=1))


def test_reference_poses_and_configs_are_validated():
    q = reference_pose("flat", NAMES, LIM["lower"], LIM["upper"])
    assert q[NAMES.index("thumb_j0")] == pytest.approx(0.263) and np.count_nonzero(q) == 1
    with pytest.raises(ConfigError, match="unknown reference pose 'fist'"):
        reference_pose("fist", NAMES)
    with pytest.raises(ConfigError, match=r"unknown joint\(s\) \['pinky_j0'\]"):
        reference_pose({"pinky_j0": 0.1}, NAMES)
    with pytest.raises(ConfigError, match="thumb_j0 0.000 outside"):
        reference_pose({"thumb_j0": 0.0}, NAMES, LIM["lower"], LIM["upper"])
    with pytest.raises(ConfigError, match="joint_offset_rad: 3 values"):
        AllegroDriverConfig(joint_offset_rad=(0.1, 0.2, 0.3))
    with pytest.raises(ConfigError, match="beyond 0.5 rad"):
        AllegroDriverConfig(joint_offset_rad=(0.6,) + (0.0,) * 15)
    with pytest.raises(ConfigError, match="encoder_offset_rad: 2 values"):
        FirmwareConfig(encoder_offset_rad=(0.1, 0.2))
    with pytest.raises(ConfigError, match="n_trials 0"):
        OffsetConfig(n_trials=0)


def test_cli_offsets_on_the_twin(tmp_path, capsys):
    out = tmp_path / "calib.json"
    assert main(["calibrate", "offsets", "--hand", "twin", "--twin-plant-seed", "7", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    err = float(text.split("largest recovery error ")[1].split()[0])
    assert err < 0.01
    cal = load_calibration(out)
    np.testing.assert_allclose(cal.joint_offsets.offsets_rad, planted(7), atol=0.01)
    assert main(["calibrate", "offsets", "--hand", "usb:0", "-o", str(out)]) == 2
    assert "expected can:IFACE:CHANNEL or twin" in capsys.readouterr().err
