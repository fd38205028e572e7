"""Episode: round trip, slicing, joint access, validation."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from spider_deploy import geometry as geo
from spider_deploy.errors import FormatError
from spider_deploy.formats import EPISODE_FORMAT, Episode, ModelIdentity, load_episode, save_episode

JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8)) + tuple(f"allegro_j{i}" for i in range(16))
TIPS = ("thumb_tip", "index_tip", "middle_tip", "ring_tip")
LINKS = ("thumb_link_3", "index_link_3")
DEMO_HASH = hashlib.sha256(b"demo").hexdigest()


def make_episode(N: int = 101, dt: float = 0.01, *, links=LINKS, **over) -> Episode:
    rng = np.random.default_rng(2)
    n = len(JOINTS)
    t = 0.2 + dt * np.arange(N)
    q = np.sin(t[:, None] + np.arange(n))
    kw = dict(
        dt=dt,
        times=t,
        joint_names=JOINTS,
        q=q,
        qd=np.cos(t[:, None] + np.arange(n)),
        tau_ff=0.1 * rng.normal(size=(N, n)),
        object_pose=np.concatenate([rng.normal(size=(N, 3)), geo.quat_exp(np.outer(t, [0, 0, 1.0]))], axis=1),
        tip_names=TIPS,
        tip_contact=rng.random((N, len(TIPS))) > 0.5,
        contact_links=links,
        contact_wrench=rng.normal(size=(N, len(links), 6)),
        robot_name="panda_allegro_right",
        model=ModelIdentity.of_bytes("panda_allegro_right.xml", b"<mujoco model='x'/>"),
        placement=np.array([0.6, -0.1, 0.0, *geo.quat_exp(np.array([0, 0, 0.5]))]),
        table_height=0.0,
        provenance={"demo_hash": DEMO_HASH, "tool_version": "0.1.0", "preset": "fast",
                    "command": "spider-deploy retarget demo.npz"},
        variations={"object_mass_scale": [0.8, 1.2], "friction": {"values": [0.6, 1.0]}},
        seeds=np.array([0, 1, 2]),
        metrics={"obj_pos_err_mean_m": 0.012},
        object_mesh_vertices=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]) * 0.05,
        object_mesh_faces=np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
    )
    kw.update(over)
    return Episode(**kw)


def test_roundtrip(tmp_path):
    ep = make_episode()
    p = save_episode(ep, tmp_path / "ep.npz")
    back = load_episode(p)
    assert back.content_hash == ep.content_hash
    assert back.n_steps == 101 and back.n_joints == 23 and back.duration == pytest.approx(1.0)
    np.testing.assert_array_equal(back.q, ep.q)
    np.testing.assert_array_equal(back.tip_contact, ep.tip_contact)
    assert back.tip_contact.dtype == bool
    assert back.demo_hash == DEMO_HASH
    assert back.variations_data["object_mass_scale"] == [0.8, 1.2]
    assert back.metrics_data == {"obj_pos_err_mean_m": 0.012}
    assert back.provenance_data["preset"] == "fast"
    assert back.seeds.tolist() == [0, 1, 2] and back.seeds.dtype == np.int64
    assert back.object_mesh_faces.dtype == np.int32
    with np.load(p, allow_pickle=False) as z:
        assert str(z["format"]) == EPISODE_FORMAT
        assert z["contact_wrench"].shape == (101, 2, 6)
    # JSON given as text or as a mapping gives the same record
    same = make_episode(provenance=json.dumps(ep.provenance_data))
    assert same.content_hash == ep.content_hash


def test_no_contact_links_and_no_mesh(tmp_path):
    ep = make_episode(links=(), object_mesh_vertices=None, object_mesh_faces=None)
    assert ep.contact_wrench.shape == (101, 0, 6)
    back = load_episode(save_episode(ep, tmp_path / "ep.npz"))
    assert back.contact_links == () and back.object_mesh_vertices is None


def test_joint_and_slice():
    ep = make_episode()
    j = ep.joint("panda_joint4")
    np.testing.assert_array_equal(j.q, ep.q[:, 3])
    np.testing.assert_array_equal(j.qd, ep.qd[:, 3])
    np.testing.assert_array_equal(j.tau_ff, ep.tau_ff[:, 3])
    with pytest.raises(FormatError, match=r"unknown joint\(s\) \['panda_joint8'\]; valid: \['panda_joint1'"):
        ep.joint("panda_joint8")
    s = ep.slice(0.5, 0.7)
    assert s.n_steps == 21
    assert s.times[0] == pytest.approx(0.5) and s.times[-1] == pytest.approx(0.7)
    np.testing.assert_array_equal(s.q, ep.q[30:51])
    np.testing.assert_array_equal(s.contact_wrench, ep.contact_wrench[30:51])
    assert s.provenance_data["slice"]["parent_hash"] == ep.content_hash
    r = ep.slice(0.5, 0.7, rebase=True)
    assert r.times[0] == 0.0 and r.times[-1] == pytest.approx(0.2)
    with pytest.raises(FormatError, match="holds no sample"):
        ep.slice(5.0, 6.0)


@pytest.mark.parametrize(
    "over, pattern",
    [
        (dict(times=0.2 + 0.01 * np.r_[np.arange(50), np.arange(51) + 50.5]),
         r"field 'times' step 0.015 s at index 50 differs from dt 0.01 s"),
        (dict(q=np.zeros((100, 23))), r"field 'q' has shape \(100, 23\), expected \(N, n\) with N=101 \(from 'times'\)"),
        (dict(tau_ff=np.zeros((101, 22))), r"field 'tau_ff' has shape \(101, 22\), expected \(N, n\) with n=23"),
        (dict(contact_wrench=np.zeros((101, 3, 6))), r"field 'contact_wrench' has shape \(101, 3, 6\), expected \(N, L, 6\) with L=2"),
        (dict(tip_names=("a", "a", "b", "c")), r"field 'tip_names' has duplicate names \['a'\]"),
        (dict(tip_contact=np.full((101, 4), 2)), r"field 'tip_contact' value 2 at index \(0, 0\) is not 0/1"),
        (dict(provenance={"tool_version": "x"}), r"field 'provenance' lacks the key\(s\) \['demo_hash'\]"),
        (dict(metrics={"x": float("nan")}), r"field 'metrics' is not valid JSON without NaN"),
        (dict(variations="[1, 2]"), r"field 'variations' must be a JSON object"),
        (dict(seeds=np.array([1.5])), r"field 'seeds' has dtype float64, expected an integer dtype"),
        (dict(dt=0.0), r"field 'dt' is 0 s, outside the limits \[0.0001, 0.1\] s"),
        (dict(object_mesh_faces=np.array([[0, 1, 9]])), r"field 'object_mesh_faces' vertex index 9"),
        (dict(qd=np.full((101, 23), np.nan)), r"field 'qd' has a non-finite value nan at index \(0, 0\)"),
    ],
)
def test_refusals(over, pattern):
    with pytest.raises(FormatError, match=pattern):
        make_episode(**over)


def test_non_unit_quaternion_in_file(tmp_path):
    p = save_episode(make_episode(), tmp_path / "ep.npz")
    with np.load(p, allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    entries["object_pose"][7, 3:] = [0.9, 0.0, 0.0, 0.0]
    np.savez(tmp_path / "bad.npz", **entries)
    with pytest.raises(FormatError, match=r"bad\.npz: Episode: field 'object_pose' quaternion at index \(7,\) has norm 0.9"):
        load_episode(tmp_path / "bad.npz")


def test_expected_positions_round_trip_slice_and_validate(tmp_path):
    base = make_episode()
    ep = make_episode(q_expected=base.q - 0.05)
    back = load_episode(save_episode(ep, tmp_path / "ep.npz"))
    np.testing.assert_array_equal(back.q_expected, ep.q_expected)
    assert back.content_hash == ep.content_hash != base.content_hash
    assert load_episode(save_episode(base, tmp_path / "b.npz")).q_expected is None  # optional
    s = ep.slice(0.5, 0.7)
    assert s.q_expected.shape == s.q.shape
    np.testing.assert_array_equal(s.q_expected, s.q - 0.05)
    with pytest.raises(FormatError, match="q_expected"):
        make_episode(q_expected=np.zeros((100, len(JOINTS))))
    bad = base.q.copy()
    bad[3, 2] = np.nan
    with pytest.raises(FormatError, match="q_expected"):
        make_episode(q_expected=bad)
