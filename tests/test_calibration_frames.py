"""Table frame registration: the rigid fit, the plane, degenerate sets, the file section."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.frames import (
    DegenerateMarksError,
    Mark,
    TableFitConfig,
    fit_plane,
    fit_rigid,
    fit_table_frame,
    marks_from_dict,
    rotation_angle,
)
from calibration.table import register_table
from spider_deploy.errors import ConfigError
from spider_deploy.geometry import quat_exp, quat_to_matrix

# A5 sheet of marks: corners and centre of a 0.3 m x 0.2 m rectangle on the table top.
SHEET = {"A": (0.0, 0.0, 0.0), "B": (0.3, 0.0, 0.0), "C": (0.3, 0.2, 0.0), "D": (0.0, 0.2, 0.0),
         "E": (0.15, 0.1, 0.0)}


def frame(yaw_deg: float, tilt_deg: float = 0.0, origin=(0.45, -0.1, 0.02)) -> np.ndarray:
    cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ct, st_ = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    Rx = np.array([[1, 0, 0], [0, ct, -st_], [0, st_, ct]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Rx
    T[:3, 3] = origin
    return T


def measure(T: np.ndarray, sheet=SHEET, noise=0.0, rng=None) -> list[Mark]:
    rng = rng or np.random.default_rng(0)
    out = []
    for n, p in sheet.items():
        b = T[:3, :3] @ np.asarray(p) + T[:3, 3] + noise * rng.standard_normal(3)
        out.append(Mark(n, p, tuple(b)))
    return out


def frame_error(Ta: np.ndarray, Tb: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])), math.degrees(rotation_angle(Ta[:3, :3], Tb[:3, :3]))


def test_exact_marks_give_the_frame_and_zero_residuals():
    T = frame(30.0, tilt_deg=1.5)
    fit = fit_table_frame(measure(T))
    dt, dr = frame_error(fit.T_base_table, T)
    assert dt < 1e-12 and dr < 1e-9
    assert np.all(fit.residuals_m < 1e-12) and fit.plane_rms_m < 1e-12
    assert fit.tilt_rad == pytest.approx(math.radians(1.5), abs=1e-9)
    assert fit.yaw_rad == pytest.approx(math.radians(30.0), abs=1e-9)
    # the plane's normal is the table's z axis; the round trip maps the marks back
    assert np.allclose(fit.plane_normal, T[:3, 2], atol=1e-12)
    assert np.allclose(fit.base_to_table(fit.table_to_base(np.array(list(SHEET.values())))), list(SHEET.values()))


# The recommended layout: a 3 x 3 grid over 0.6 m x 0.4 m, the frame's origin at its centre.
GRID = {f"{'LCR'[i + 1]}{'FMB'[j + 1]}": (0.3 * i, 0.2 * j, 0.0) for i in (-1, 0, 1) for j in (-1, 0, 1)}


def test_half_millimetre_noise_recovers_the_frame_within_1_mm_and_0_2_deg():
    """The issue's figure: 0.5 mm noise on every coordinate of every mark (0.87 mm in 3D),
    500 random frames: the 95th percentile within 1 mm / 0.2 deg, every origin within 1 mm."""
    rng = np.random.default_rng(7)
    et, er = [], []
    for _ in range(500):
        T = frame(rng.uniform(-180, 180), rng.uniform(0, 3), origin=rng.uniform([0.3, -0.3, -0.05], [0.7, 0.3, 0.05]))
        fit = fit_table_frame(measure(T, sheet=GRID, noise=0.5e-3, rng=rng))
        dt, dr = frame_error(fit.T_base_table, T)
        et.append(dt)
        er.append(dr)
        # the standard errors from the Jacobian are of the right size (within 5 sigma)
        assert dt < 5 * np.linalg.norm(fit.std_translation_m)
        assert math.radians(dr) < 5 * np.linalg.norm(fit.std_rotation_rad)
    assert np.percentile(et, 95) < 1e-3 and np.percentile(er, 95) < 0.2, (np.percentile(et, 95), np.percentile(er, 95))
    assert max(et) < 1e-3


def test_three_marks_are_enough_and_the_residuals_name_each_mark():
    sheet = {k: SHEET[k] for k in "ABD"}
    T = frame(-60.0)
    marks = measure(T, sheet=sheet, noise=0.2e-3)
    fit = fit_table_frame(marks)
    assert fit.names == ("A", "B", "D") and fit.residuals_m.shape == (3,)
    dt, dr = frame_error(fit.T_base_table, T)
    assert dt < 1e-3 and dr < 0.3


@given(rot=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       t=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
@settings(max_examples=60, deadline=None)
def test_rigid_fit_inverts_any_rigid_motion_of_a_3d_cloud(rot, t):
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.3, 0.3, (6, 3))
    R = quat_to_matrix(quat_exp(np.array(rot)))
    b = p @ R.T + np.array(t)
    T = fit_rigid(p, b)
    assert np.allclose(T[:3, :3], R, atol=1e-9) and np.allclose(T[:3, 3], t, atol=1e-9)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_mirrored_marks_are_refused():
    """Marks listed mirrored (x flipped): the fit stays a rotation (det +1); coplanar marks
    then fit exactly upside down, so the tilt refuses them; non-coplanar ones leave residuals."""
    T = frame(10.0)
    marks = measure(T)
    mirrored = [Mark(m.name, (-m.table_xyz[0], m.table_xyz[1], m.table_xyz[2]), m.base_xyz) for m in marks]
    assert np.linalg.det(fit_rigid(np.array([m.table_xyz for m in mirrored]),
                                   np.array([m.base_xyz for m in mirrored]))[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(DegenerateMarksError, match=r"z axis is 180.0 deg from base \+z.*mirrored"):
        fit_table_frame(mirrored)
    lifted = dict(SHEET, E=(0.15, 0.1, 0.05))  # one mark on a 5 cm block
    marks = measure(T, sheet=lifted)
    mirrored = [Mark(m.name, (-m.table_xyz[0], m.table_xyz[1], m.table_xyz[2]), m.base_xyz) for m in marks]
    with pytest.raises(DegenerateMarksError, match="off the fitted frame"):
        fit_table_frame(mirrored)


def test_plane_fit_of_a_tilted_plane():
    rng = np.random.default_rng(3)
    n = np.array([0.05, -0.02, 1.0])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    pts = np.array([0.5, 0, 0.1]) + rng.uniform(-0.2, 0.2, (20, 1)) * u + rng.uniform(-0.2, 0.2, (20, 1)) * v
    normal, offset, rms = fit_plane(pts)
    assert np.allclose(normal, n, atol=1e-12) and rms < 1e-12
    assert offset == pytest.approx(n @ np.array([0.5, 0, 0.1]))


# --- refusals ------------------------------------------------------------------------------


def test_collinear_marks_are_refused_naming_them():
    sheet = {"A": (0, 0, 0), "B": (0.1, 0.0, 0), "C": (0.2, 0.0005, 0), "D": (0.3, 0.0, 0)}
    with pytest.raises(DegenerateMarksError, match=r"collinear in the table frame.*\['A', 'B', 'C', 'D'\]|"
                                                   r"\['A', 'B', 'C', 'D'\] are \(nearly\) collinear in the table"):
        fit_table_frame(measure(frame(0), sheet=sheet))


def test_marks_too_close_are_refused_naming_the_pair():
    sheet = dict(SHEET, F=(0.305, 0.0, 0.0))
    with pytest.raises(DegenerateMarksError, match="marks B and F are 5.0 mm apart in the table frame"):
        fit_table_frame(measure(frame(0), sheet=sheet))


def test_two_marks_touched_at_one_place_are_refused_in_the_base_frame():
    marks = measure(frame(0))
    marks[2] = Mark("C", marks[2].table_xyz, marks[1].base_xyz)
    with pytest.raises(DegenerateMarksError, match="marks B and C are 0.0 mm apart in the base frame"):
        fit_table_frame(marks)


def test_duplicate_names_nan_and_too_few_are_refused():
    marks = measure(frame(0))
    with pytest.raises(DegenerateMarksError, match=r"\['A'\] appear more than once"):
        fit_table_frame(marks + [Mark("A", (0.1, 0.1, 0.0), (0.5, 0.1, 0.0))])
    bad = list(marks)
    bad[3] = Mark("D", (0.0, 0.2, 0.0), (float("nan"), 0.0, 0.0))
    with pytest.raises(DegenerateMarksError, match=r"base coordinates of mark\(s\) \['D'\] are not finite"):
        fit_table_frame(bad)
    with pytest.raises(DegenerateMarksError, match=r"2 mark\(s\) \['A', 'B'\]: a frame needs at least 3"):
        fit_table_frame(marks[:2])
    with pytest.raises(DegenerateMarksError, match=r"\['C'\] have no measured base_xyz"):
        fit_table_frame(marks[:2] + [Mark("C", (0.3, 0.2, 0.0))])


def test_one_mark_touched_wrong_is_refused_naming_it():
    marks = measure(frame(20.0), noise=0.2e-3)
    b = np.array(marks[4].base_xyz) + [0.0, 0.008, 0.0]  # 8 mm off
    marks[4] = Mark("E", marks[4].table_xyz, tuple(b))
    with pytest.raises(DegenerateMarksError, match=r"mark E is \d\.\d mm off the fitted frame"):
        fit_table_frame(marks)
    # with a looser limit it fits, and E carries the largest residual
    fit = fit_table_frame(marks, TableFitConfig(max_residual_m=0.02))
    assert fit.names[int(np.argmax(fit.residuals_m))] == "E"


def test_points_json_shape_is_strict():
    good = {"points": [{"name": "A", "table_xyz": [0, 0, 0], "base_xyz": [0.5, 0, 0]}]}
    assert marks_from_dict(good)[0] == Mark("A", (0.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    with pytest.raises(ConfigError, match=r"points\[0\] \(A\): unknown key\(s\) \['base'\]"):
        marks_from_dict({"points": [{"name": "A", "table_xyz": [0, 0, 0], "base": [0, 0, 0]}]})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['marks'\]"):
        marks_from_dict({"marks": []})
    with pytest.raises(ConfigError, match=r"table_xyz: expected \[x, y, z\]"):
        marks_from_dict({"points": [{"name": "A", "table_xyz": [0, 0], "base_xyz": [0, 0, 0]}]})
    with pytest.raises(ConfigError, match="'base_xyz' is missing"):
        marks_from_dict({"points": [{"name": "A", "table_xyz": [0, 0, 0]}]})
    assert marks_from_dict({"points": [{"name": "A", "table_xyz": [0, 0, 0]}]}, need_base=False)[0].base_xyz is None


def test_register_table_gives_the_file_section():
    T = frame(45.0, tilt_deg=0.5)
    fit, sec = register_table(measure(T, noise=0.3e-3), tool="index_tip")
    assert np.allclose(sec.matrix, fit.T_base_table) and sec.tool == "index_tip"
    assert [p.name for p in sec.points] == list(SHEET) and len(sec.residuals_m) == 5
    assert sec.yaw_deg == pytest.approx(45.0, abs=0.2) and sec.tilt_deg == pytest.approx(0.5, abs=0.2)
    assert sec.rms_m == pytest.approx(fit.rms_m)
