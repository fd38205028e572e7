"""Demo format: the shared DexMV file, corrupted variants, SPIDER layout, round trips."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from spider_deploy import geometry as geo
from spider_deploy.errors import FormatError
from spider_deploy.formats import (
    FINGER_NAMES,
    Demo,
    bone_length_series,
    bone_lengths,
    load_demo,
    load_hoi_npz,
    load_obj_mesh,
    load_spider_keypoints,
    palm_frame_from_keypoints,
    save_hoi_npz,
)

# README verification table of dexmv_mustard.npz [cm]: wrist->base, then bones outward
README_BONES_CM = {
    "thumb": (3.7, 3.1, 2.7, 3.3),
    "index": (8.8, 3.3, 2.2, 2.4),
    "middle": (9.3, 3.2, 2.4, 2.3),
    "ring": (8.4, 2.9, 2.5, 2.5),
    "pinky": (8.0, 2.1, 1.9, 1.8),
}


@pytest.fixture(scope="module")
def dexmv_entries(dexmv_path):
    with np.load(dexmv_path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _write(tmp_path: pathlib.Path, entries: dict, name: str = "dexmv.npz") -> pathlib.Path:
    p = tmp_path / name
    np.savez(p, **entries)
    return p


def test_dexmv_loads_with_readme_figures(dexmv_path):
    d = load_hoi_npz(dexmv_path)
    assert d.n_frames == 122
    assert d.fps == 30.0
    assert d.duration == pytest.approx(4.0667, abs=1e-4)
    assert d.times[-1] == pytest.approx(121 / 30)
    assert d.object_name == "006_mustard_bottle"
    assert d.object_faces.shape == (4998, 3) and d.object_faces.dtype == np.int32
    assert d.table_height == 0.0
    assert "Apache" in d.license and "DexMV" in d.source
    bl = bone_lengths(d) * 100
    assert bl.shape == (5, 4)
    for f, name in enumerate(FINGER_NAMES):
        np.testing.assert_allclose(bl[f], README_BONES_CM[name], atol=0.1, err_msg=name)
    # rigid skeleton: README says largest frame-to-frame std 0.46 mm
    assert bone_length_series(d.right_keypoints).std(axis=0).max() == pytest.approx(0.46e-3, abs=0.01e-3)
    # arrays are read-only
    with pytest.raises(ValueError):
        d.wrist_pose[0, 0] = 1.0


def test_palm_frame_convention_on_dexmv(dexmv_path):
    d = load_hoi_npz(dexmv_path)
    np.testing.assert_allclose(d.wrist_pose[:, :3], d.right_keypoints[:, 0])
    local = geo.pose_apply(geo.pose_inverse(d.wrist_pose)[:, None], d.right_keypoints)
    # +x toward the fingers: the middle MCP lies on +x at the bone length
    np.testing.assert_allclose(local[:, 9, 1:], 0.0, atol=1e-9)
    assert np.all(local[:, 9, 0] > 0.08)
    # +z out of the palm: the fingertips flex to +z (README chirality check: +3.7 cm)
    assert local[:, [8, 12, 16, 20], 2].mean() > 0.03
    # +y toward the pinky for a right hand: thumb on -y, pinky on +y
    assert np.all(local[:, 1, 1] < 0) and np.all(local[:, 17, 1] > 0)
    # sign-continuous, unit quaternions
    q = d.wrist_pose[:, 3:]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)


def test_hash_roundtrip_and_resample(dexmv_path, tmp_path):
    d = load_hoi_npz(dexmv_path)
    out = save_hoi_npz(d, tmp_path / "copy.npz")
    d2 = load_demo(out)
    assert d2.content_hash == d.content_hash
    np.testing.assert_array_equal(d2.right_keypoints, d.right_keypoints)
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temporary file
    # resample to 50 fps: same span, slerped object, consistent derived fields
    r = d.resample(50.0)
    assert r.fps == 50.0 and r.n_frames == 202
    assert r.times[-1] <= d.times[-1] + 1e-9
    assert r.content_hash != d.content_hash
    t_src = d.times
    mid = np.searchsorted(r.times, t_src[60])
    np.testing.assert_allclose(r.object_pose[mid, :3], d.object_pose[60, :3], atol=2e-3)
    # every original frame time that lands on the new clock is reproduced exactly
    k = np.arange(0, 122, 3)  # t = k/30 = (5k/3)/50 exact for k % 3 == 0
    np.testing.assert_allclose(r.right_keypoints[(k * 5) // 3], d.right_keypoints[k], atol=1e-12)
    assert np.all(geo.quat_angle(r.object_pose[(k * 5) // 3, 3:], d.object_pose[k, 3:]) < 1e-7)


def _evil(marker: str) -> None:  # executed only if something unpickles the array
    pathlib.Path(marker).write_text("executed")


class _Evil:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (_evil, (self.marker,))


CORRUPTIONS = {
    "missing key": (lambda e: e.pop("object_pose"), r"field 'object_pose' is missing"),
    "nan": (lambda e: e["right_keypoints"].__setitem__((17, 4, 2), np.nan),
            r"field 'right_keypoints' has a non-finite value nan at index \(17, 4, 2\)"),
    "wrong shape": (lambda e: e.__setitem__("right_keypoints", e["right_keypoints"][:, :20]),
                    r"dexmv\.npz: field 'right_keypoints' has shape \(122, 20, 3\), expected \(T, 21, 3\)"),
    "wrong format": (lambda e: e.__setitem__("format", np.array("hoi-npz/2")),
                     r"field 'format' is 'hoi-npz/2', expected 'hoi-npz/1'"),
    "non-unit quaternion": (lambda e: e["object_pose"].__setitem__((0, 30, 3), 1.5),
                            r"field 'object_pose' quaternion at index \(0, 30\) has norm"),
    "face out of range": (lambda e: e["object_0_faces"].__setitem__((7, 1), 2501),
                          r"field 'object_0_faces' vertex index 2501 at \[7, 1\] is out of range: the mesh has 2501 vertices"),
    "negative face": (lambda e: e["object_0_faces"].__setitem__((0, 0), -1), r"field 'object_0_faces' vertex index -1"),
    "float faces": (lambda e: e.__setitem__("object_0_faces", e["object_0_faces"].astype(float)),
                    r"field 'object_0_faces' has dtype float64, expected an integer dtype"),
    "T mismatch": (lambda e: e.__setitem__("object_pose", e["object_pose"][:, :120]),
                   r"field 'object_pose' has shape \(1, 120, 7\), expected \(K, T, 7\) with T=122 \(from 'right_keypoints'\)"),
    "fps zero": (lambda e: e.__setitem__("fps", np.float64(0.0)), r"field 'fps' is 0, expected a value > 0"),
    "empty mesh": (lambda e: e.__setitem__("object_0_faces", np.zeros((0, 3), np.int32)),
                   r"field 'object_0_faces' .*must be at least 1"),
    "names count": (lambda e: e.__setitem__("object_names", np.array(["a", "b"])),
                    r"field 'object_names' has 2 names, expected 1"),
    "string fps": (lambda e: e.__setitem__("fps", np.array("30")), r"field 'fps' has dtype <U2"),
    "inf table": (lambda e: e.__setitem__("table_height", np.float64(np.inf)),
                  r"field 'table_height' has a non-finite value inf"),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_corrupted_variants_are_refused(case, dexmv_entries, tmp_path):
    entries = {k: np.array(v, copy=True) for k, v in dexmv_entries.items()}
    mutate, pattern = CORRUPTIONS[case]
    mutate(entries)
    path = _write(tmp_path, entries)
    with pytest.raises(FormatError, match=pattern):
        load_hoi_npz(path)


def test_object_array_is_refused_and_never_executed(dexmv_entries, tmp_path):
    marker = tmp_path / "marker.txt"
    entries = dict(dexmv_entries)
    entries["fps"] = np.array([_Evil(str(marker))], dtype=object)
    path = tmp_path / "dexmv.npz"
    np.savez(path, **entries)  # numpy pickles object arrays when writing (its default)
    with pytest.raises(FormatError, match=r"dexmv\.npz: field 'fps' is an object array"):
        load_demo(path)
    assert not marker.exists()
    # an object array under an unknown key is ignored (never loaded), not executed
    entries = dict(dexmv_entries)
    entries["future_field"] = np.array([_Evil(str(marker))], dtype=object)
    np.savez(path, **entries)  # numpy pickles object arrays when writing (its default)
    d = load_demo(path)
    assert d.n_frames == 122
    assert not marker.exists()


def test_unknown_keys_ignored_and_not_written(dexmv_entries, tmp_path):
    entries = dict(dexmv_entries)
    entries["hoi_v2_extra"] = np.arange(3)
    d = load_hoi_npz(_write(tmp_path, entries))
    out = save_hoi_npz(d, tmp_path / "out.npz")
    with np.load(out, allow_pickle=False) as z:
        assert "hoi_v2_extra" not in z.files
        assert set(z.files) == {"format", "fps", "right_keypoints", "object_pose", "object_names",
                                "object_0_vertices", "object_0_faces", "table_height", "source",
                                "license", "processing"}


def test_not_an_npz_and_missing_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_text("hello")
    with pytest.raises(FormatError, match="not a readable .npz"):
        load_demo(bad)
    with pytest.raises(FormatError, match="no such file"):
        load_demo(tmp_path / "nope.npz")
    np.savez(bad, foo=np.zeros(2))
    with pytest.raises(FormatError, match="no .format. field and not SPIDER keypoints"):
        load_demo(bad)


def test_object_index(dexmv_entries, tmp_path):
    with pytest.raises(FormatError, match=r"object_index 1 is out of range: the file has 1 object"):
        load_hoi_npz(_write(tmp_path, dict(dexmv_entries)), object_index=1)


def test_demo_constructor_checks_consistency(dexmv_path):
    d = load_hoi_npz(dexmv_path)
    tips = np.array(d.fingertips)
    tips[3, 1, 0] += 0.01
    with pytest.raises(FormatError, match="field 'fingertips' differs"):
        Demo(fps=d.fps, wrist_pose=d.wrist_pose, fingertips=tips, object_pose=d.object_pose,
             object_name="x", right_keypoints=d.right_keypoints)
    wrist = np.array(d.wrist_pose)
    wrist[:, 3:] = geo.quat_multiply(wrist[:, 3:], geo.quat_exp(np.array([0.0, 0.0, 0.1])))
    with pytest.raises(FormatError, match="field 'wrist_pose' differs from the palm frame"):
        Demo(fps=d.fps, wrist_pose=wrist, fingertips=d.fingertips, object_pose=d.object_pose,
             object_name="x", right_keypoints=d.right_keypoints)
    with pytest.raises(FormatError, match="given together"):
        Demo(fps=d.fps, wrist_pose=d.wrist_pose, fingertips=d.fingertips, object_pose=d.object_pose,
             object_name="x", object_vertices=d.object_vertices)
    with pytest.raises(FormatError, match="degenerate"):
        palm_frame_from_keypoints(np.zeros((3, 21, 3)))


def _spider_file(tmp_path, d: Demo, **override) -> pathlib.Path:
    fingers = np.concatenate(
        [d.fingertips, np.broadcast_to(d.wrist_pose[:, None, 3:], (d.n_frames, 5, 4))], axis=-1
    )
    entries = {"qpos_wrist_right": d.wrist_pose, "qpos_finger_right": fingers,
               "qpos_obj_right": d.object_pose, "qpos_wrist_left": np.zeros((d.n_frames, 7))}
    entries.update(override)
    p = tmp_path / "trajectory_keypoints.npz"
    np.savez(p, **entries)
    return p


def test_spider_layout(dexmv_path, tmp_path):
    d = load_hoi_npz(dexmv_path)
    p = _spider_file(tmp_path, d)
    s = load_spider_keypoints(p, fps=30.0)
    assert s.wrist_frame == "spider" and s.right_keypoints is None and not s.has_mesh
    np.testing.assert_allclose(s.fingertips, d.fingertips)
    np.testing.assert_allclose(s.object_pose, d.object_pose)
    assert s.duration == pytest.approx(d.duration)
    with pytest.raises(FormatError, match="pass fps"):
        load_demo(p)
    # mesh from an OBJ file (a quad face is fanned into two triangles)
    obj = tmp_path / "cube.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\nf 1/1/1 2/2/2 -1\n")
    V, F = load_obj_mesh(obj)
    assert V.shape == (4, 3) and F.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 3]]
    s2 = load_demo(p, fps=30.0, mesh=obj)
    assert s2.object_name == "cube" and s2.object_faces.shape == (3, 3)
    s3 = load_demo(p, fps=30.0, mesh=(d.object_vertices, d.object_faces))
    assert s3.object_vertices.shape == (2501, 3)
    r = s.resample(15.0)
    assert r.wrist_frame == "spider" and r.n_frames == 61
    np.testing.assert_allclose(r.wrist_pose[10, :3], d.wrist_pose[20, :3], atol=1e-12)
    with pytest.raises(FormatError, match="right_keypoints"):
        save_hoi_npz(s2, tmp_path / "x.npz")
    with pytest.raises(FormatError, match="right_keypoints"):
        bone_lengths(s)


def test_spider_layout_refusals(dexmv_path, tmp_path):
    d = load_hoi_npz(dexmv_path)
    bad_q = np.array(d.wrist_pose)
    bad_q[5, 3:] *= 2
    with pytest.raises(FormatError, match=r"field 'qpos_wrist_right' quaternion at index \(5,\)"):
        load_spider_keypoints(_spider_file(tmp_path, d, qpos_wrist_right=bad_q), fps=30)
    with pytest.raises(FormatError, match=r"field 'qpos_finger_right' has shape \(122, 4, 7\), expected \(T, 5, 7\)"):
        load_spider_keypoints(_spider_file(tmp_path, d, qpos_finger_right=np.zeros((122, 4, 7))), fps=30)
    with pytest.raises(FormatError, match=r"field 'qpos_obj_right' has shape \(100, 7\), expected \(T, 7\) with T=122"):
        load_spider_keypoints(_spider_file(tmp_path, d, qpos_obj_right=d.object_pose[:100]), fps=30)
    with pytest.raises(FormatError, match="fps 0 must be"):
        load_spider_keypoints(_spider_file(tmp_path, d), fps=0)
