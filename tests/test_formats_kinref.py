"""Kinematic reference: round trip, validation, refusals."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from spider_deploy import geometry as geo
from spider_deploy.errors import FormatError
from spider_deploy.formats import (
    KINREF_FORMAT,
    KinematicReference,
    ModelIdentity,
    load_kinref,
    save_kinref,
)

JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8)) + tuple(f"allegro_j{i}" for i in range(16))
DEMO_HASH = hashlib.sha256(b"demo").hexdigest()


def make_ref(T: int = 40, **over) -> KinematicReference:
    rng = np.random.default_rng(1)
    q_obj = geo.quat_exp(np.linspace([0, 0, 0], [0, 0, 1.0], T))
    kw = dict(
        robot_name="panda_allegro_right",
        model=ModelIdentity.of_bytes("panda_allegro_right.xml", b"<mujoco/>"),
        joint_names=JOINTS,
        times=np.arange(T) / 30.0,
        qpos=rng.normal(size=(T, len(JOINTS))),
        placement=np.array([0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]),
        demo_hash=DEMO_HASH,
        residual_names=("wrist_pos", "wrist_rot", "thumb_tip"),
        ik_residuals=np.abs(rng.normal(size=(T, 3))) * 1e-3,
        object_pose=np.concatenate([rng.normal(size=(T, 3)), q_obj], axis=1),
        provenance='{"tool_version": "0.1.0"}',
    )
    kw.update(over)
    return KinematicReference(**kw)


def test_roundtrip(tmp_path):
    ref = make_ref()
    p = save_kinref(ref, tmp_path / "ref.npz")
    back = load_kinref(p)
    assert back.content_hash == ref.content_hash
    assert back.joint_names == JOINTS and back.n_frames == 40
    np.testing.assert_array_equal(back.qpos, ref.qpos)
    np.testing.assert_array_equal(back.qpos[:, back.joint_index("panda_joint4")[0]], ref.qpos[:, 3])
    np.testing.assert_array_equal(back.residual("thumb_tip"), ref.ik_residuals[:, 2])
    assert back.model == ref.model
    np.testing.assert_allclose(back.placement_matrix[:3, 3], [0.5, 0, 0])
    with np.load(p, allow_pickle=False) as z:
        assert str(z["format"]) == KINREF_FORMAT
    with pytest.raises(FormatError, match=r"unknown joint\(s\) \['nope'\]; valid: \['panda_joint1'"):
        back.joint_index("nope")


def test_placement_as_matrix():
    m = geo.pose_to_matrix(np.array([0.1, 0.2, 0.3, *geo.quat_exp(np.array([0, 0.3, 0.0]))]))
    ref = make_ref(placement=m)
    np.testing.assert_allclose(ref.placement_matrix, m, atol=1e-12)
    bad = m.copy()
    bad[0, 0] = 2.0
    with pytest.raises(FormatError, match="not a rigid transform"):
        make_ref(placement=bad)


@pytest.mark.parametrize(
    "over, pattern",
    [
        (dict(qpos=np.zeros((40, 22))), r"field 'qpos' has shape \(40, 22\), expected \(T, n\) with n=23 \(from 'joint_names'\)"),
        (dict(times=np.r_[np.arange(39) / 30, 0.5]), r"field 'times' is not strictly increasing: 0.5 at index 39"),
        (dict(joint_names=JOINTS[:-1] + ("panda_joint1",)), r"field 'joint_names' has duplicate names \['panda_joint1'\]"),
        (dict(demo_hash="abc"), r"field 'demo_hash' is 'abc', expected 64 lowercase hex digits"),
        (dict(ik_residuals=-np.ones((40, 3))), r"field 'ik_residuals' value -1 at \(0, 0\) is negative"),
        (dict(placement=np.array([0, 0, 0, 2.0, 0, 0, 0])), r"field 'placement' quaternion at index \(\) has norm 2"),
        (dict(qpos=np.full((40, 23), np.inf)), r"field 'qpos' has a non-finite value inf at index \(0, 0\)"),
    ],
)
def test_refusals(over, pattern):
    with pytest.raises(FormatError, match=pattern):
        make_ref(**over)


def test_file_refusals(tmp_path):
    p = save_kinref(make_ref(), tmp_path / "ref.npz")
    with np.load(p, allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    entries["format"] = np.array("spider-deploy/episode/1")
    np.savez(tmp_path / "bad.npz", **entries)
    with pytest.raises(FormatError, match=r"bad\.npz: field 'format' is 'spider-deploy/episode/1', expected 'spider-deploy/kinref/1'"):
        load_kinref(tmp_path / "bad.npz")
    entries["format"] = np.array(KINREF_FORMAT)
    entries["object_pose"] = entries["object_pose"][:10]
    entries["unknown_future_key"] = np.zeros(3)
    np.savez(tmp_path / "bad.npz", **entries)
    with pytest.raises(FormatError, match=r"bad\.npz: KinematicReference: field 'object_pose' has shape \(10, 7\), expected \(T, 7\) with T=40"):
        load_kinref(tmp_path / "bad.npz")
