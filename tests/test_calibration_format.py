"""The calibration file: strict validation, round trips, dates and ages; the calibrate CLI."""

from __future__ import annotations

import copy
import datetime as dt
import json
import math

import numpy as np
import pytest

from calibration.frames import Mark
from calibration.table import register_table
from spider_deploy.cli import main
from spider_deploy.errors import FormatError
from spider_deploy.formats.calibration import (
    CALIBRATION_FORMAT,
    Calibration,
    HandMountCalibration,
    JointOffsetCalibration,
    calibration_age_s,
    describe_calibration,
    load_calibration,
    save_calibration,
    utc_now,
)
from spider_deploy.robots import get_robot_spec

SHEET = {"A": (0.0, 0.0, 0.0), "B": (0.3, 0.0, 0.0), "C": (0.3, 0.2, 0.0), "D": (0.0, 0.2, 0.0)}
HAND = get_robot_spec("franka_allegro").hand.joint_names


def T_true(yaw=0.3, origin=(0.4, -0.1, 0.01)):
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = origin
    return T


def marks(noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    T = T_true()
    return [Mark(n, p, tuple(T[:3, :3] @ p + T[:3, 3] + noise * rng.standard_normal(3))) for n, p in SHEET.items()]


def full_calibration() -> Calibration:
    _, table = register_table(marks(0.2e-3), tool="flange")
    offsets = JointOffsetCalibration(HAND, tuple(0.01 * i for i in range(16)), (0.001,) * 16, (0.002,) * 16,
                                     "flat", 3, utc_now())
    mount = HandMountCalibration((0.0, 0.0, 0.015), (1.0, 0.0, 0.0, 0.0), "default", created_utc=utc_now())
    return Calibration("franka_allegro", table=table, hand_mount=mount, joint_offsets=offsets, comment="test")


def test_round_trip_and_the_issue_shape(tmp_path):
    cal = full_calibration()
    p = save_calibration(cal, tmp_path / "calib.json")
    raw = json.loads(p.read_text())
    assert raw["format"] == CALIBRATION_FORMAT and raw["robot_name"] == "franka_allegro"
    T = raw["T_base_table"]
    assert len(T) == 4 and all(len(r) == 4 for r in T) and T[3] == [0.0, 0.0, 0.0, 1.0]
    assert np.allclose(np.array(T)[:3, 3], T_true()[:3, 3], atol=1e-3)  # row-major: translation in column 3
    assert len(raw["residuals_m"]) == len(SHEET)
    back = load_calibration(p)
    assert back == cal
    assert back.joint_offsets.offsets_for(tuple(reversed(HAND)))[0] == pytest.approx(0.15)


def _broken(tmp_path, mutate):
    raw = full_calibration().to_json()
    raw = copy.deepcopy(raw)
    mutate(raw)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(raw))
    return p


@pytest.mark.parametrize("mutate, message", [
    (lambda r: r.update(extra=1), r"unknown key\(s\) \['extra'\]"),
    (lambda r: r["table"].update(colour="red"), r"table: unknown key\(s\) \['colour'\]"),
    (lambda r: r.update(format="spider-deploy/calibration/0"), "format 'spider-deploy/calibration/0'"),
    (lambda r: r.update(robot_name="ur5_allegro"), "robot_name: unknown robot 'ur5_allegro'"),
    (lambda r: r.update(created_utc="yesterday"), "created_utc: 'yesterday' is not a date"),
    (lambda r: r["T_base_table"][0].__setitem__(3, "0.1"), r"T_base_table\[0\]\[3\]: expected a finite number"),
    (lambda r: r["T_base_table"][0].__setitem__(3, float("nan")), "NaN is not allowed"),
    (lambda r: r["T_base_table"][0].__setitem__(0, 2.0), "not a proper rotation"),
    (lambda r: r["T_base_table"].pop(), "expected a 4×4 matrix"),
    (lambda r: r["T_base_table"][3].__setitem__(0, 1.0), r"last row is \[1.0, 0.0, 0.0, 1.0\]"),
    (lambda r: r["residuals_m"].pop(), "3 values for 4 marks"),
    (lambda r: r["residuals_m"].__setitem__(0, "x"), r"residuals_m\[0\]: expected a finite number, got 'x'"),
    (lambda r: r.pop("residuals_m"), r"table registration incomplete.*lacks \['residuals_m'\]"),
    (lambda r: r["table"].update(rms_m=1.0), "table.rms_m 1.0 disagrees with residuals_m"),
    (lambda r: r["table"]["points"][1].update(name="A"), r"mark name\(s\) \['A'\] appear more than once"),
    (lambda r: r["hand_mount"].update(quat=[1.0, 1.0, 0.0, 0.0]), "hand_mount.quat .* is not a unit quaternion"),
    (lambda r: r["hand_mount"].update(source="guess"), "hand_mount.source 'guess'"),
    (lambda r: r["joint_offsets"]["offsets_rad"].pop(), "joint_offsets.offsets_rad: expected 16 numbers"),
    (lambda r: r["joint_offsets"]["joint_names"].reverse(), "are not franka_allegro's hand joints in CAN order"),
    (lambda r: r["joint_offsets"].update(n_trials=1.5), "n_trials: expected an integer"),
    (lambda r: r["joint_offsets"]["repeatability_rad"].__setitem__(2, -1.0), "is below 0.0"),
])
def test_validation_names_the_field(tmp_path, mutate, message):
    with pytest.raises(FormatError, match=message):
        load_calibration(_broken(tmp_path, mutate))


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(FormatError, match="none.json: no such file"):
        load_calibration(tmp_path / "none.json")
    (tmp_path / "x.json").write_text("{")
    with pytest.raises(FormatError, match="invalid JSON"):
        load_calibration(tmp_path / "x.json")


def test_dates_and_ages():
    cal = full_calibration()
    created = dt.datetime.strptime(cal.created_utc, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=dt.UTC)
    later = created + dt.timedelta(hours=5)
    assert calibration_age_s(cal.created_utc, later) == pytest.approx(5 * 3600)
    lines = describe_calibration(cal, now=later)
    assert "5.0 h ago" in lines[0]
    assert lines[1].startswith("  table frame: 4 marks, rms") and "yaw 17.19°" in lines[1]
    assert "hand mount: default" in lines[2] and "no touch check" in lines[2]
    assert "hand joint offsets: largest thumb_j3 +0.1500 rad" in lines[3]
    bare = describe_calibration(Calibration("franka_allegro"))
    assert "not calibrated" in bare[1] and "the robot model's default" in bare[2] and "none" in bare[3]


# --- CLI ---------------------------------------------------------------------------------------


def _points_file(tmp_path, ms):
    p = tmp_path / "points.json"
    p.write_text(json.dumps({"points": [{"name": m.name, "table_xyz": list(m.table_xyz),
                                         "base_xyz": list(m.base_xyz)} for m in ms]}))
    return p


def test_cli_table_from_points_writes_the_file(tmp_path, capsys):
    pts = _points_file(tmp_path, marks(0.3e-3))
    out = tmp_path / "calib.json"
    assert main(["calibrate", "table", "--points", str(pts), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "A            residual" in text and f"wrote {out}" in text
    cal = load_calibration(out)
    assert np.allclose(cal.table.matrix, T_true(), atol=2e-3)
    # a second run keeps the other sections of the file
    with_offsets = cal.with_section(joint_offsets=full_calibration().joint_offsets)
    save_calibration(with_offsets, out)
    assert main(["calibrate", "table", "--points", str(pts), "-o", str(out)]) == 0
    assert load_calibration(out).joint_offsets == with_offsets.joint_offsets
    assert main(["calibrate", "show", str(out)]) == 0
    assert "hand joint offsets: largest" in capsys.readouterr().out


def test_cli_refuses_degenerate_points_and_other_robots_file(tmp_path, capsys):
    ms = marks()
    collinear = [Mark(n, (x, 0.0, 0.0), (0.4 + x, 0.0, 0.0)) for n, x in (("A", 0.0), ("B", 0.1), ("C", 0.2))]
    assert main(["calibrate", "table", "--points", str(_points_file(tmp_path, collinear)),
                 "-o", str(tmp_path / "c.json")]) == 2
    assert "collinear" in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()
    other = tmp_path / "fr3.json"
    save_calibration(Calibration("fr3_allegro"), other)
    assert main(["calibrate", "table", "--points", str(_points_file(tmp_path, ms)), "-o", str(other)]) == 2
    assert "is a calibration of fr3_allegro, not franka_allegro" in capsys.readouterr().err
    assert main(["calibrate", "table", "-o", str(other)]) == 2
    assert "give --points" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_interactive_on_the_twin_with_scripted_input(tmp_path, capsys, monkeypatch):
    """`calibrate table --interactive --arm twin`, typed by a script: jog the flange over
    three marks laid out around its start, record each."""
    marks_file = tmp_path / "marks.json"
    marks_file.write_text(json.dumps({"points": [{"name": "P", "table_xyz": [0, 0, 0]},
                                                 {"name": "Q", "table_xyz": [0.1, 0, 0]},
                                                 {"name": "R", "table_xyz": [0, 0.08, 0]}]}))
    script = iter(["step 50", "record", "x+ 50", "x+", "record", "x- 50", "x-", "step 40", "y+", "y+", "record",
                   "done"])
    monkeypatch.setattr("builtins.input", lambda prompt="": next(script))
    out = tmp_path / "calib.json"
    pts = tmp_path / "measured.json"
    assert main(["calibrate", "table", "--interactive", "--marks", str(marks_file), "--arm", "twin",
                 "--save-points", str(pts), "-o", str(out)]) == 0
    cal = load_calibration(out)
    assert cal.table.tool == "flange" and cal.table.max_residual_m < 1e-4
    assert cal.table.yaw_deg == pytest.approx(0.0, abs=0.1) and cal.table.tilt_deg < 0.1
    measured = json.loads(pts.read_text())["points"]
    assert np.allclose(np.subtract(measured[1]["base_xyz"], measured[0]["base_xyz"]), [0.1, 0, 0], atol=1e-4)
