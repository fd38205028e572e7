"""check / dry-run / play --calibration: the mounted model, the episode's placement against
the calibrated table, where to put the object, the touch check of the placed object."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from calibration.touch import predicted_top, touch_check_twin
from spider_deploy.cli import main
from spider_deploy.formats.calibration import load_calibration
from spider_deploy.table_frame import (
    TableFrame,
    TableTolerance,
    calibration_ref,
    check_episode_table,
)
from tests.test_calibration_retarget import _frame, make_calibration


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """An IK-only episode of the default demo (0.5 s) retargeted with a calibration."""
    d = tmp_path_factory.mktemp("planned")
    cal = make_calibration(d / "calib.json", z=0.01)
    ep = d / "ep.npz"
    code = main(["retarget", "default", "-o", str(ep), "--preset", "ci", "--duration", "0.5", "--quiet", "--ik-only",
                 "--calibration", str(cal)])
    assert code in (0, 1)
    return d, ep, cal


def _box(h: float = 0.04):
    v = np.array([[x, y, z] for x in (-0.03, 0.03) for y in (-0.02, 0.02) for z in (-h, h)], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                  [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def test_predicted_top_of_a_turned_box():
    v, f = _box()
    q = np.array([math.cos(0.3), 0.0, 0.0, math.sin(0.3)])  # 0.6 rad about z: the top stays the top
    top = predicted_top(v, f, np.concatenate([[0.5, 0.1, 0.05], q]))
    assert top == pytest.approx([0.5, 0.1, 0.09], abs=1e-9)


def test_table_check_height_frame_and_where():
    tf = TableFrame(tuple(map(tuple, _frame(0.0, 5.0))))
    pose = np.array([0.55, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0])
    ep = SimpleNamespace(object_pose=pose[None], table_height=0.0, metrics_data={})
    ok = check_episode_table(ep, tf)
    assert ok.ok and ok.planned_where is None
    assert ok.where["x"] == pytest.approx(tf.to_table(pose[:3])[0]) and math.degrees(ok.where["yaw"]) == pytest.approx(-5.0)
    assert "place the object" in ok.lines()[0]
    # planned on a table 8 mm lower
    low = check_episode_table(SimpleNamespace(object_pose=pose[None], table_height=-0.008, metrics_data={}), tf)
    assert not low.ok and "-8.0 mm, tolerance 5 mm" in low.problems[0]
    # planned for a frame turned 10° and moved 3 cm: refused, within wider tolerances not
    rec = {"calibration": {"T_base_table": _frame(0.0, 15.0, (0.33, -0.3)).tolist(), "sha256": "ab" * 32}}
    other = SimpleNamespace(object_pose=pose[None], table_height=0.0, metrics_data=rec)
    res = check_episode_table(other, tf)
    assert not res.ok and "planned for another table frame (calibration abababababab" in res.problems[0]
    assert check_episode_table(other, tf, TableTolerance(shift_m=0.2, yaw_deg=15.0)).ok


def test_touch_check_on_the_twin(planned):
    _, ep_path, cal = planned
    from spider_deploy.formats.episode import load_episode

    ep = load_episode(ep_path)
    mount = calibration_ref(load_calibration(cal)).mount
    good = touch_check_twin(ep, mount=mount)
    top = predicted_top(ep.object_mesh_vertices, ep.object_mesh_faces, ep.object_pose[0])
    assert good.ok and abs(good.error_m) < 2e-3 and good.force_n > 2.0
    assert good.touched_m[2] == pytest.approx(top[2], abs=2e-3)
    miss = touch_check_twin(ep, mount=mount, object_shift=np.array([0.06, 0.0, 0.0]))
    assert not miss.ok and miss.touched_m is None and "no touch" in miss.message


def test_dry_run_with_calibration(planned, capsys):
    d, ep, cal = planned
    # without the calibration the mounted episode is refused by the model check
    assert main(["check", str(ep)]) == 2
    capsys.readouterr()
    assert main(["check", str(ep), "--calibration", str(cal)]) == 0
    out = capsys.readouterr().out
    assert "hand mount: default, pos (0.0000, 0.0000, 0.0180) m" in out and "ago" in out
    rp = d / "dr.json"
    code = main(["dry-run", str(ep), "--log", str(d / "log.npz"), "--report", str(rp), "--no-rrd", "--calibration",
                 str(cal), "--touch-check"])
    out = capsys.readouterr().out
    assert code == 0, out
    rep = json.loads(rp.read_text())
    assert rep["calibration"]["table"]["ok"] and rep["calibration"]["touch"]["ok"]
    assert "place the object (its frame origin) at table x" in out and "touched the object's top" in out
    # the twin's object 6 cm off: the touch misses, nothing is played
    log2 = d / "log2.npz"
    code = main(["dry-run", str(ep), "--log", str(log2), "--report", str(d / "dr2.json"), "--no-rrd",
                 "--calibration", str(cal), "--touch-check", "--twin-object-shift", "60,0,0"])
    assert code == 2 and "no touch down to 12 mm" in capsys.readouterr().err
    assert not log2.exists()


def test_another_table_frame_is_refused_by_dry_run_and_play(planned, capsys):
    d, ep, _ = planned
    moved = make_calibration(d / "moved.json", z=0.01, yaw_deg=20.0)
    code = main(["dry-run", str(ep), "--log", str(d / "log3.npz"), "--report", str(d / "dr3.json"), "--no-rrd",
                 "--calibration", str(moved)])
    err = capsys.readouterr().err
    assert code == 2 and "planned for another table frame" in err and not (d / "log3.npz").exists()
    lower = make_calibration(d / "lower.json", z=0.0)
    code = main(["play", str(ep), "--robot", "franka_allegro", "--arm", "franka:10.0.0.2", "--hand", "can:virtual:x",
                 "--yes", "--log", str(d / "play.npz"), "--calibration", str(lower)])
    cap = capsys.readouterr()
    assert code == 2 and "the calibrated table is at 0.0000 m" in cap.err
    assert "table frame: 4 marks" in cap.out  # the sections with their ages, before the refusal
    assert not (d / "play.npz").exists()
