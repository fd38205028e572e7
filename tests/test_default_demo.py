"""The embedded default demo: valid HOI-npz, physically sensible contact, lift and timing."""

from __future__ import annotations

import numpy as np
import pytest

from spider_deploy import geometry as geo
from spider_deploy.demos import (
    BOX_SIZE,
    CONTACT_FINGERS,
    DEFAULT_DEMO_PHASES,
    LIFT_HEIGHT,
    box_mesh,
    box_signed_distance,
    make_default_demo,
    write_default_demo,
)
from spider_deploy.demos.default import _bone_points
from spider_deploy.errors import ConfigError
from spider_deploy.formats import FINGER_NAMES, bone_length_series, bone_lengths, load_hoi_npz

PH = {n: (a, b) for n, a, b in DEFAULT_DEMO_PHASES}
TIP = {name: 4 * i + 4 for i, name in enumerate(FINGER_NAMES)}
CONTACT_TIPS = [TIP[f] for f in CONTACT_FINGERS]


@pytest.fixture(scope="module")
def demo():
    return make_default_demo()


@pytest.fixture(scope="module")
def in_box_frame(demo):
    """Keypoints (T, 21, 3) and bone midpoints (T, 20, 3) in the box frame."""
    inv = geo.pose_inverse(demo.object_pose)[:, None]
    kp = geo.pose_apply(inv, demo.right_keypoints)
    return kp, _bone_points(kp)


def phase_mask(demo, start: str, end: str | None = None) -> np.ndarray:
    t = demo.times
    return (t >= PH[start][0] - 1e-9) & (t < PH[end or start][1] - 1e-9)


def test_passes_hoi_validation(demo, tmp_path):
    p = write_default_demo(tmp_path / "default.npz")
    back = load_hoi_npz(p)
    assert back.content_hash == demo.content_hash
    assert back.fps == 30.0 and back.n_frames == 171
    assert back.duration == pytest.approx(5.7)
    assert back.object_name == "box_5.5x7x8cm"
    assert "Apache-2.0" in back.license and "seed=0" in back.source


def test_box_mesh_closed_and_outward():
    v, f = box_mesh()
    assert v.shape == (8, 3) and f.shape == (12, 3) and f.dtype == np.int32
    # every directed edge appears once and its reverse once: closed and consistently oriented
    edges = {(int(a), int(b)) for tri in f for a, b in zip(tri, np.roll(tri, -1), strict=True)}
    assert len(edges) == 36 and all((b, a) in edges for a, b in edges)
    # outward: positive signed volume equal to the box volume, normals point away from the centre
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert vol == pytest.approx(np.prod(BOX_SIZE), rel=1e-12)
    n = np.cross(b - a, c - a)
    assert np.all(np.einsum("ij,ij->i", n, (a + b + c) / 3.0) > 0)


def test_signed_distance():
    h = np.array(BOX_SIZE) / 2
    pts = np.array([[0, 0, 0], [h[0] + 0.01, 0, 0], [h[0] + 0.003, h[1] + 0.004, 0], [0, 0, h[2] - 0.002]])
    np.testing.assert_allclose(box_signed_distance(pts), [-h[0], 0.01, 0.005, -0.002], atol=1e-12)


def test_contact_fingertips_on_the_surface_while_grasped(demo, in_box_frame):
    kp, _ = in_box_frame
    sd = box_signed_distance(kp[:, CONTACT_TIPS])  # (T, 3)
    grasp = phase_mask(demo, "hold", "settle")  # close end .. release start
    assert grasp.sum() == 78
    assert np.abs(sd[grasp]).max() < 0.005
    assert sd[grasp].min() > 0.0  # on the surface, not inside
    # opposition: thumb on the -x face, index and middle on the +x face
    assert np.all(kp[grasp][:, TIP["thumb"], 0] < -BOX_SIZE[0] / 2)
    assert np.all(kp[grasp][:, [TIP["index"], TIP["middle"]], 0] > BOX_SIZE[0] / 2)
    # well away during the approach
    approach = phase_mask(demo, "approach")
    assert box_signed_distance(kp[approach][:, [4, 8, 12, 16, 20]]).min() > 0.02


def test_hand_never_inside_box_or_table(demo, in_box_frame):
    kp, bones = in_box_frame
    others = np.delete(np.arange(21), CONTACT_TIPS)
    assert box_signed_distance(kp[:, others]).min() > 0.002
    assert box_signed_distance(kp[:, CONTACT_TIPS]).min() > 0.0
    assert box_signed_distance(bones).min() > 0.002
    assert demo.right_keypoints[..., 2].min() > 0.01  # 1 cm above the table


def test_object_rests_lifts_and_follows_hand(demo):
    v = geo.pose_apply(demo.object_pose[:, None], demo.object_vertices)
    low = v[..., 2].min(axis=1)
    assert abs(low[0]) < 1e-9 and abs(low[-1]) < 1e-9  # on the table at start and end
    assert low.min() > -0.0005
    lift = low.max() - low[0]
    assert lift == pytest.approx(LIFT_HEIGHT, abs=0.005)
    on_table = ~phase_mask(demo, "lift", "place")
    assert np.all(low[on_table] < 1e-9)
    # still before the grasp and after the release
    before = demo.times < PH["lift"][0]
    np.testing.assert_allclose(demo.object_pose[before], demo.object_pose[0][None].repeat(before.sum(), 0))
    # rigid with the hand while grasped: the wrist-to-box transform is constant
    grasp = phase_mask(demo, "hold", "settle")
    rel = geo.pose_multiply(geo.pose_inverse(demo.wrist_pose[grasp]), demo.object_pose[grasp])
    assert np.abs(rel[:, :3] - rel[0, :3]).max() < 1e-9
    assert geo.quat_angle(rel[:, 3:], rel[0, 3:]).max() < 1e-9
    # placed 5 cm over and turned 20 degrees about the vertical
    np.testing.assert_allclose(demo.object_pose[-1, :3] - demo.object_pose[0, :3], [0, 0.05, 0], atol=1e-9)
    assert geo.quat_angle(demo.object_pose[-1, 3:], demo.object_pose[0, 3:]) == pytest.approx(np.deg2rad(20))


def test_bone_lengths_constant_and_human(demo):
    series = bone_length_series(demo.right_keypoints)
    assert series.std(axis=0).max() < 1e-9
    bl = bone_lengths(demo) * 100
    assert bl[2, 0] == pytest.approx(9.3, abs=0.1)  # wrist -> middle MCP, as DexMV
    np.testing.assert_allclose(bl[1], [8.8, 3.3, 2.2, 2.4], atol=0.1)


def test_smooth_and_human_speeds(demo):
    dt = 1.0 / demo.fps
    v = np.diff(demo.wrist_pose[:, :3], axis=0) / dt
    a = np.diff(v, axis=0) / dt
    assert np.linalg.norm(v, axis=1).max() < 1.0  # [m/s]
    assert np.linalg.norm(a, axis=1).max() < 6.0  # [m/s^2]
    tips_v = np.linalg.norm(np.diff(demo.fingertips, axis=0), axis=2) / dt
    assert tips_v.max() < 1.2


def test_deterministic_and_seeded():
    a = make_default_demo.__wrapped__(0)  # bypass the cache
    assert a.content_hash == make_default_demo(0).content_hash
    b = make_default_demo(3)
    assert b.content_hash != a.content_hash
    d = np.linalg.norm(a.wrist_pose[:, :3] - b.wrist_pose[:, :3], axis=1)
    assert 0 < d.max() < 0.002  # only the sub-millimetre tremor differs
    with pytest.raises(ConfigError, match="seed -1"):
        make_default_demo(-1)
