"""Quaternion order conversions (spider_deploy.geometry): MuJoCo / project (w, x, y, z) <-> Rerun (x, y, z, w)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import rerun as rr
from hypothesis import given, settings
from hypothesis import strategies as st

from spider_deploy.errors import FormatError
from spider_deploy.geometry import quat_to_matrix as quat_wxyz_to_matrix
from spider_deploy.geometry import split_pose, wxyz_to_xyzw, xyzw_to_wxyz
from spider_deploy.viz.rr_util import rr_quaternion
from spider_deploy.viz.rrd_read import read_column

finite = st.floats(-1.0, 1.0, allow_nan=False)
quat4 = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 0.1)


def _xyzw_matrix(q):
    """Independent scalar-last formula (the convention Rerun documents for Quaternion(xyzw=))."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ])


def test_known_rotation_about_z():
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)  # 90 deg about +z
    q = np.array([c, 0.0, 0.0, s])
    np.testing.assert_allclose(wxyz_to_xyzw(q), [0.0, 0.0, s, c])
    r = quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(rr_quaternion(q).xyzw), [0.0, 0.0, s, c])


@settings(max_examples=60, deadline=None)
@given(quat4)
def test_round_trip_and_same_rotation_as_mujoco(q):
    q = np.asarray(q) / np.linalg.norm(q)
    xyzw = wxyz_to_xyzw(q)
    np.testing.assert_allclose(xyzw_to_wxyz(xyzw), q, atol=1e-12)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q)
    np.testing.assert_allclose(quat_wxyz_to_matrix(q), m.reshape(3, 3), atol=1e-9)
    np.testing.assert_allclose(_xyzw_matrix(xyzw), m.reshape(3, 3), atol=1e-9)


def test_batches_and_poses():
    q = np.tile([1.0, 0.0, 0.0, 0.0], (5, 3, 1))
    assert wxyz_to_xyzw(q).shape == (5, 3, 4)
    t, qq = split_pose(np.array([[1.0, 2.0, 3.0, 0.0, 1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(t, [[1, 2, 3]])
    np.testing.assert_allclose(qq, [[1, 0, 0, 0]])  # 180 deg about x: x-y-z-w = (1, 0, 0, 0)


def test_rejects_non_unit_and_bad_shapes():
    with pytest.raises(FormatError, match=r"index \(1,\).*norm 2\.0"):
        wxyz_to_xyzw(np.array([[1.0, 0, 0, 0], [2.0, 0, 0, 0]]), name="q")
    with pytest.raises(FormatError, match="shape"):
        wxyz_to_xyzw(np.zeros(3))
    with pytest.raises(FormatError, match="NaN"):
        wxyz_to_xyzw(np.array([np.nan, 0, 0, 1.0]))
    with pytest.raises(FormatError, match=r"\(\.\.\., 7\)"):
        split_pose(np.zeros((2, 6)))


def test_rerun_stores_what_we_converted(tmp_path):
    """The quaternion read back from the .rrd is x-y-z-w of the MuJoCo w-x-y-z we logged."""
    path = tmp_path / "q.rrd"
    rec = rr.RecordingStream("quat-test")
    rec.save(path)
    q_wxyz = np.array([[math.cos(0.3), math.sin(0.3), 0, 0], [math.cos(0.6), 0, 0, math.sin(0.6)]])
    rec.send_columns("body", indexes=[rr.TimeColumn("episode_time", duration=[0.0, 0.1])],
                     columns=rr.Transform3D.columns(translation=np.zeros((2, 3)), quaternion=wxyz_to_xyzw(q_wxyz)))
    rec.flush()
    rec.disconnect()
    t, vals = read_column(path, "body", "Transform3D:quaternion", "episode_time")
    np.testing.assert_allclose(t, [0.0, 0.1])
    got = np.array([v[0] for v in vals])
    np.testing.assert_allclose(got, q_wxyz[:, [1, 2, 3, 0]], atol=1e-6)  # float32 storage
