"""Quaternion/pose maths: properties (hypothesis) and known values."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from spider_deploy import geometry as g

# local settings only: never change the global hypothesis profile other test files use
PROP = settings(max_examples=60, deadline=None)

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, (3,), elements=st.floats(-2.0, 2.0, allow_nan=False))


@st.composite
def quats(draw):
    q = draw(arrays(np.float64, (4,), elements=finite))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return g.quat_normalize(q)


@st.composite
def poses(draw):
    return np.concatenate([draw(vec3), draw(quats())])


def same_rotation(a, b, tol=1e-9):
    return abs(abs(float(np.dot(a, b))) - 1.0) < tol


@PROP
@given(quats(), quats(), vec3)
def test_multiply_matches_matrix_product(a, b, v):
    np.testing.assert_allclose(
        g.quat_to_matrix(g.quat_multiply(a, b)), g.quat_to_matrix(a) @ g.quat_to_matrix(b), atol=1e-12
    )
    np.testing.assert_allclose(g.quat_rotate(a, v), g.quat_to_matrix(a) @ v, atol=1e-12)


@PROP
@given(quats(), quats(), quats())
def test_multiply_associative(a, b, c):
    np.testing.assert_allclose(
        g.quat_multiply(g.quat_multiply(a, b), c), g.quat_multiply(a, g.quat_multiply(b, c)), atol=1e-12
    )


@PROP
@given(quats())
def test_conjugate_is_inverse(q):
    np.testing.assert_allclose(g.quat_multiply(q, g.quat_conjugate(q)), g.IDENTITY_QUAT, atol=1e-12)
    np.testing.assert_allclose(g.quat_inverse(2.0 * q), 0.5 * g.quat_conjugate(q), atol=1e-12)


@PROP
@given(quats())
def test_matrix_roundtrip(q):
    m = g.quat_to_matrix(q)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m) == pytest.approx(1.0, abs=1e-12)
    q2 = g.matrix_to_quat(m)
    assert q2[0] >= 0
    assert same_rotation(q, q2)


def test_matrix_to_quat_near_pi():
    # 180 degrees about a tilted axis: w == 0, the w-branch is unusable
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    q = g.quat_from_axis_angle(axis, np.pi)
    assert same_rotation(g.matrix_to_quat(g.quat_to_matrix(q)), q)


@PROP
@given(arrays(np.float64, (3,), elements=st.floats(-3.0, 3.0, allow_nan=False)))
def test_exp_log_roundtrip(r):
    if np.linalg.norm(r) > np.pi - 1e-6:
        r = r / np.linalg.norm(r) * (np.pi - 1e-3)
    np.testing.assert_allclose(g.quat_log(g.quat_exp(r)), r, atol=1e-9)


@PROP
@given(quats())
def test_log_exp_same_rotation(q):
    r = g.quat_log(q)
    assert np.linalg.norm(r) <= np.pi + 1e-12
    assert same_rotation(g.quat_exp(r), q)
    assert np.linalg.norm(r) == pytest.approx(g.quat_angle(q, g.IDENTITY_QUAT), abs=1e-7)


def test_exp_known_values():
    q = g.quat_exp(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-15)
    np.testing.assert_allclose(g.quat_rotate(q, [1.0, 0, 0]), [0, 1.0, 0], atol=1e-15)
    np.testing.assert_allclose(g.quat_exp(np.zeros(3)), g.IDENTITY_QUAT)
    np.testing.assert_allclose(g.quat_log(g.IDENTITY_QUAT), np.zeros(3))


@PROP
@given(quats(), quats(), st.floats(0.0, 1.0))
def test_slerp_properties(a, b, t):
    s = g.quat_slerp(a, b, t)
    assert np.linalg.norm(s) == pytest.approx(1.0, abs=1e-12)
    assert same_rotation(g.quat_slerp(a, b, 0.0), a)
    assert same_rotation(g.quat_slerp(a, b, 1.0), b)
    total = g.quat_angle(a, b)
    # constant angular speed along the geodesic
    assert g.quat_angle(a, s) == pytest.approx(t * total, abs=1e-6)
    assert g.quat_angle(s, b) == pytest.approx((1 - t) * total, abs=1e-6)


def test_slerp_takes_shortest_arc():
    a = g.IDENTITY_QUAT
    b = -g.quat_exp(np.array([0.0, 0.0, 0.2]))  # same as +0.2 rad, opposite sign
    mid = g.quat_slerp(a, b, 0.5)
    assert g.quat_angle(mid, g.quat_exp(np.array([0.0, 0.0, 0.1]))) < 1e-12


@PROP
@given(arrays(np.float64, (12, 4), elements=finite), arrays(np.bool_, (12,)))
def test_continuity(raw, flips):
    raw = raw + np.array([2.0, 0, 0, 0])  # keep away from zero norm
    q = g.quat_normalize(raw)
    q = np.cumsum(q, axis=0)  # a smooth-ish path
    q = g.quat_normalize(q) * np.where(flips, -1.0, 1.0)[:, None]
    c = g.quat_continuous(q)
    assert np.all(np.sum(c[1:] * c[:-1], axis=-1) >= 0)
    np.testing.assert_allclose(np.abs(np.sum(c * q, axis=-1)), 1.0, atol=1e-12)
    np.testing.assert_array_equal(c[0], q[0])


@PROP
@given(poses(), poses(), vec3)
def test_pose_compose_inverse(a, b, p):
    ab = g.pose_multiply(a, b)
    np.testing.assert_allclose(g.pose_to_matrix(ab), g.pose_to_matrix(a) @ g.pose_to_matrix(b), atol=1e-12)
    np.testing.assert_allclose(g.pose_apply(ab, p), g.pose_apply(a, g.pose_apply(b, p)), atol=1e-12)
    ident = g.pose_multiply(g.pose_inverse(a), a)
    np.testing.assert_allclose(ident[:3], 0.0, atol=1e-12)
    assert same_rotation(ident[3:], g.IDENTITY_QUAT)
    back = g.matrix_to_pose(g.pose_to_matrix(a))
    np.testing.assert_allclose(back[:3], a[:3], atol=1e-12)
    assert same_rotation(back[3:], a[3:])


def test_vectorised_shapes():
    rng = np.random.default_rng(0)
    q = g.quat_normalize(rng.normal(size=(5, 3, 4)))
    v = rng.normal(size=(5, 3, 3))
    assert g.quat_rotate(q, v).shape == (5, 3, 3)
    assert g.quat_to_matrix(q).shape == (5, 3, 3, 3)
    assert g.matrix_to_quat(g.quat_to_matrix(q)).shape == (5, 3, 4)
    pose = np.concatenate([rng.normal(size=(5, 3)), q[:, 0]], axis=-1)
    mesh = rng.normal(size=(8, 3))
    assert g.pose_apply(pose[:, None], mesh).shape == (5, 8, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        g.quat_multiply(np.zeros(3), np.zeros(4))


def test_interpolate_poses_on_common_clock():
    t = np.array([0.0, 1.0, 2.0])
    q = g.quat_exp(np.array([[0, 0, 0.0], [0, 0, 1.0], [0, 0, 2.0]]))
    q[1] *= -1  # sign flip in the data must not matter
    poses = np.concatenate([np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.0]]), q], axis=1)
    tn = np.array([0.0, 0.25, 1.5, 2.0])
    out = g.interpolate_poses(t, poses, tn)
    np.testing.assert_allclose(out[:, :3], [[0, 0, 0], [0.25, 0, 0], [1, 0.5, 0], [1, 1, 0]], atol=1e-12)
    angles = np.linalg.norm(g.quat_log(out[:, 3:]), axis=1)
    np.testing.assert_allclose(angles, [0.0, 0.25, 1.5, 2.0], atol=1e-9)
    assert np.all(np.sum(out[1:, 3:] * out[:-1, 3:], axis=1) > 0)
    with pytest.raises(ValueError, match="leave the data range"):
        g.interpolate_poses(t, poses, np.array([2.5]))
    held = g.interpolate_poses(t, poses, np.array([-1.0, 3.0]), extrapolate="clamp")
    np.testing.assert_allclose(held[:, :3], [[0, 0, 0], [1, 1, 0]])


def test_interpolate_linear_and_clock():
    t = g.resample_times(0.0, 1.0, 0.25)
    np.testing.assert_allclose(t, [0, 0.25, 0.5, 0.75, 1.0])
    assert g.resample_times(0.0, 0.99, 0.25).size == 4
    vals = np.stack([t, 2 * t], axis=1)
    out = g.interpolate_linear(t, vals, np.array([0.1, 0.6]))
    np.testing.assert_allclose(out, [[0.1, 0.2], [0.6, 1.2]])
    with pytest.raises(ValueError, match="strictly increasing"):
        g.interpolate_linear(np.array([0.0, 0.0]), np.zeros((2, 1)), np.array([0.0]))
