"""retarget --calibration: the calibrated table frame places the demo, the calibrated mount
goes into every model build, the report records the file; the table-frame geometry."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from calibration.frames import Mark
from calibration.table import register_table
from spider_deploy.cli import main
from spider_deploy.errors import ConfigError
from spider_deploy.formats.calibration import (
    Calibration,
    HandMountCalibration,
    save_calibration,
    utc_now,
)
from spider_deploy.formats.placement import Placement, save_placement
from spider_deploy.geometry import quat_from_axis_angle
from spider_deploy.robots import get_robot_spec
from spider_deploy.table_frame import TableFrame, calibration_ref

DEFAULT_QUAT = get_robot_spec("franka_allegro").mount.quat


def _frame(z: float = 0.0, yaw_deg: float = 5.0, origin=(0.3, -0.3), tilt_deg: float = 0.0) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    ct, st = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Rx
    T[:3, 3] = [origin[0], origin[1], z]
    return T


def make_calibration(path, *, z: float = 0.0, yaw_deg: float = 5.0, origin=(0.3, -0.3), mount_dz: float = 0.003,
                     table: bool = True):
    """A calibration file: a table frame registered from 4 exact marks, a mount ``mount_dz``
    [m] further out than the spec's adapter."""
    tab = None
    if table:
        T = _frame(z, yaw_deg, origin)
        pts = [(0.0, 0.0, 0.0), (0.4, 0.0, 0.0), (0.0, 0.5, 0.0), (0.4, 0.5, 0.0)]
        marks = [Mark(n, p, tuple(T[:3, :3] @ np.array(p) + T[:3, 3])) for n, p in zip("ABCD", pts, strict=True)]
        _, tab = register_table(marks, "flange")
    mount = HandMountCalibration((0.0, 0.0, 0.015 + mount_dz), tuple(DEFAULT_QUAT), "default", created_utc=utc_now())
    save_calibration(Calibration("franka_allegro", table=tab, hand_mount=mount), path)
    return path


# --- the geometry -------------------------------------------------------------------------


def test_placement_for_puts_the_object_where_asked():
    tf = TableFrame(tuple(map(tuple, _frame(0.02, 30.0, (0.2, -0.4)))))
    start = np.concatenate([[0.1, -0.05, 0.03], quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.7)])
    pl = tf.placement_for(start, 0.0, 0.25, 0.35, math.radians(-40.0))
    got = tf.object_in_table(pl.apply_poses(start[None])[0])
    assert got["x"] == pytest.approx(0.25, abs=1e-9) and got["y"] == pytest.approx(0.35, abs=1e-9)
    assert math.degrees(got["yaw"]) == pytest.approx(-40.0, abs=1e-6)
    assert got["z"] == pytest.approx(0.03, abs=1e-9)  # the demo's height above its table kept
    assert pl.table_height == pytest.approx(0.02)


def test_height_of_a_slightly_tilted_table_and_a_tilted_one_refused():
    tf = TableFrame(tuple(map(tuple, _frame(0.0, 0.0, (0.0, 0.0), tilt_deg=0.5))))
    # tilted about x by +0.5°: the plane rises toward +y
    assert tf.height_at((0.3, 0.2)) == pytest.approx(0.2 * math.tan(math.radians(0.5)), rel=1e-6)
    assert tf.tilt_deg == pytest.approx(0.5, abs=1e-9)
    with pytest.raises(ConfigError, match="tilted 2.00° from level"):
        TableFrame(tuple(map(tuple, _frame(tilt_deg=2.0))))


# --- the command --------------------------------------------------------------------------


def _retarget(tmp_path, *extra, name="ep"):
    ep, rp = tmp_path / f"{name}.npz", tmp_path / f"{name}.json"
    code = main(["retarget", "default", "-o", str(ep), "--report", str(rp), "--preset", "ci", "--duration", "0.5",
                 "--quiet", "--ik-only", *extra])
    return code, ep, rp


def test_retarget_with_calibration_uses_its_table_and_mount(tmp_path):
    from spider_deploy.formats.episode import load_episode
    from spider_deploy.robots.models import robot_identity

    cal = make_calibration(tmp_path / "calib.json", z=0.012)
    code, ep, rp = _retarget(tmp_path, "--calibration", str(cal))
    assert code in (0, 1)
    rep = json.loads(rp.read_text())
    rec = rep["calibration"]
    assert rec["sha256"] == hashlib.sha256(cal.read_bytes()).hexdigest()
    assert rec["table_created_utc"] and rec["created_utc"]
    assert rec["hand_mount"]["pos"] == pytest.approx([0.0, 0.0, 0.018])
    assert rep["placement"]["table_height"] == pytest.approx(0.012, abs=1e-9)
    episode = load_episode(ep)
    assert episode.table_height == pytest.approx(0.012, abs=1e-9)
    # the mounted model's identity, not the default's; the pre-flight checked against it
    mounted = robot_identity("franka_allegro", mount=calibration_ref(Calibration.from_json(
        json.loads(cal.read_text()))).mount)
    assert episode.model.sha256 == mounted["sha256"] != robot_identity("franka_allegro")["sha256"]
    assert rep["preflight"]["ok"], rep["preflight"]["violations"]
    # the object's start in table coordinates agrees with the frame
    pt = rep["placement_table"]
    tf = calibration_ref(Calibration.from_json(json.loads(cal.read_text()))).table
    want = tf.object_in_table(episode.object_pose[0])
    assert pt["x"] == pytest.approx(want["x"], abs=2e-3) and pt["y"] == pytest.approx(want["y"], abs=2e-3)
    # the default model's check refuses the episode: it needs the same calibration
    assert main(["check", str(ep)]) == 2


def test_retarget_object_at_and_a_placement_off_the_table(tmp_path, capsys):
    cal = make_calibration(tmp_path / "calib.json", z=0.0)
    code, ep, rp = _retarget(tmp_path, "--calibration", str(cal), "--object-at", "250,300,-20")
    assert code in (0, 1)
    rep = json.loads(rp.read_text())
    assert rep["placement"]["source"] == "calibration"
    pt = rep["placement_table"]
    assert (pt["x"], pt["y"]) == pytest.approx((0.25, 0.30), abs=1e-9)
    assert math.degrees(pt["yaw"]) == pytest.approx(-20.0, abs=1e-6)
    # a placement file made for a table 2 cm lower is refused
    pl = tmp_path / "low_placement.json"
    save_placement(Placement(yaw=0.0, x=0.55, y=0.0, table_height=-0.02), pl)
    capsys.readouterr()
    code, *_ = _retarget(tmp_path, "--calibration", str(cal), "--placement", str(pl), name="low")
    assert code == 2
    assert "calibrated table is at 0.0000 m" in capsys.readouterr().err
    # --object-at needs a table frame
    code, *_ = _retarget(tmp_path, "--object-at", "0,0,0", name="nocal")
    assert code == 2
