"""Sizes are bounded before anything is allocated; a FIFO never blocks a reader; a damaged
file is one FormatError naming the field (docs/reliability.md, "Limits").
"""

from __future__ import annotations

import io
import os
import threading
import zipfile

import numpy as np
import pytest

from spider_deploy.errors import FormatError
from spider_deploy.formats import load_demo, load_episode, load_execlog, load_kinref


def forged_npz(path, entries, forged):
    """An .npz whose members in ``forged`` carry only a header declaring ``forged[k] = (shape,
    dtype)``: a few bytes on disk that would ask numpy for gigabytes."""
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in entries.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(v), allow_pickle=False)
            zf.writestr(k + ".npy", buf.getvalue())
        for k, (shape, dtype) in forged.items():
            buf = io.BytesIO()
            np.lib.format.write_array_header_1_0(buf, {"descr": np.dtype(dtype).str, "fortran_order": False,
                                                       "shape": shape})
            zf.writestr(k + ".npy", buf.getvalue() + b"\0" * 64)
    return path


def hoi_entries(T=40):
    t = np.linspace(0, 1, T)
    kp = np.zeros((T, 21, 3))
    kp[:, :, 0] = np.linspace(0, 0.1, 21)
    kp[:, 5, 1], kp[:, 17, 1] = 0.02, -0.02
    kp[:, 9, 0], kp[:, 9, 1] = 0.09, 0.0
    kp[:, :, 2] = 0.1 + 0.01 * t[:, None]
    pose = np.tile([0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0], (1, T, 1))
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]) * 0.05
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int32)
    return {"format": np.array("hoi-npz/1"), "fps": np.float64(30.0), "right_keypoints": kp, "object_pose": pose,
            "object_names": np.array(["box"]), "object_0_vertices": v, "object_0_faces": f,
            "table_height": np.float64(0.0), "source": np.array("test"), "license": np.array("test")}


def _one_line(err):
    text = str(err.value)
    assert "\n" not in text, text
    return text


@pytest.mark.parametrize("field, shape, dtype", [
    ("right_keypoints", (10**9, 21, 3), "<f8"),    # 504 GB of keypoints
    ("object_0_vertices", (3 * 10**8, 3), "<f8"),  # 7 GB of vertices
    ("object_pose", (1, 10**9, 7), "<f8"),
])
def test_a_forged_demo_header_is_refused_before_allocating(tmp_path, field, shape, dtype):
    e = hoi_entries()
    del e[field]
    p = forged_npz(tmp_path / "big.npz", e, {field: (shape, dtype)})
    assert p.stat().st_size < 50_000
    with pytest.raises(FormatError) as err:
        load_demo(p)
    assert f"field '{field}'" in _one_line(err) and ("limit" in str(err.value) or "truncated" in str(err.value))


def test_a_compressed_bomb_is_refused_by_the_frame_limit(tmp_path):
    """Real zeros that compress 1000:1: the header's frame count is over the limit."""
    e = hoi_entries(T=2)
    e["right_keypoints"] = np.zeros((150_000, 21, 3))
    e["object_pose"] = np.tile([0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0], (1, 150_000, 1))
    p = tmp_path / "bomb.npz"
    np.savez_compressed(p, **e)
    assert p.stat().st_size < 2_000_000
    with pytest.raises(FormatError) as err:
        load_demo(p)
    assert "T=150000 is above the limit of 100000" in _one_line(err)


@pytest.mark.parametrize("fps, words", [(1e-6, "field 'fps' is 1e-06 Hz, outside the limits [1, 1000] Hz"),
                                        (1e9, "field 'fps' is 1e+09 Hz, outside the limits")])
def test_absurd_frame_rates(tmp_path, fps, words):
    e = hoi_entries()
    e["fps"] = np.float64(fps)
    np.savez(tmp_path / "d.npz", **e)
    with pytest.raises(FormatError) as err:
        load_demo(tmp_path / "d.npz")
    assert words in _one_line(err)


def test_a_demo_of_days_is_refused(tmp_path):
    e = hoi_entries(T=40_000)
    e["fps"] = np.float64(1.0)  # 40 000 s
    np.savez(tmp_path / "d.npz", **e)
    with pytest.raises(FormatError) as err:
        load_demo(tmp_path / "d.npz")
    assert "above the limit of 600 s" in _one_line(err)


def _episode_file(tmp_path, **over):
    from test_formats_episode import make_episode

    from spider_deploy.formats.episode import save_episode

    return save_episode(make_episode(**over), tmp_path / "ep.npz")


def test_episode_limits(tmp_path):
    p = _episode_file(tmp_path)
    with np.load(p, allow_pickle=False) as z:
        e = {k: z[k] for k in z.files}
    e.pop("content_sha256", None)
    long_dt = dict(e, dt=np.float64(100.0), times=e["times"][0] + 100.0 * np.arange(e["times"].size))
    np.savez(tmp_path / "dt.npz", **long_dt)
    with pytest.raises(FormatError) as err:
        load_episode(tmp_path / "dt.npz", require_checksum=False)
    assert "field 'dt' is 100 s, outside the limits [0.0001, 0.1] s" in _one_line(err)
    forged_npz(tmp_path / "q.npz", {k: v for k, v in e.items() if k != "q"}, {"q": ((10**9, 23), "<f8")})
    with pytest.raises(FormatError) as err:
        load_episode(tmp_path / "q.npz")
    assert "field 'q'" in _one_line(err)


def test_kinref_and_execlog_headers_are_bounded(tmp_path):
    forged_npz(tmp_path / "k.npz", {"format": np.array("spider-deploy/kinref/1")}, {"qpos": ((10**9, 23), "<f8")})
    with pytest.raises(FormatError) as err:
        load_kinref(tmp_path / "k.npz")
    assert "k.npz" in _one_line(err)
    forged_npz(tmp_path / "x.npz", {"format": np.array("spider-deploy/execlog/1")}, {"t": ((10**10,), "<f8")})
    with pytest.raises(FormatError) as err:
        load_execlog(tmp_path / "x.npz")
    assert "x.npz" in _one_line(err)


def _returns_within(fn, seconds=10.0):
    box = {}

    def run():
        try:
            box["value"] = fn()
        except BaseException as err:  # noqa: BLE001 - handed to the test
            box["error"] = err

    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(seconds)
    return th, box


@pytest.mark.allow_leaks
@pytest.mark.parametrize("loader", [load_demo, load_episode, load_kinref, load_execlog])
def test_a_fifo_is_refused_at_once(tmp_path, loader):
    fifo = tmp_path / "in.npz"
    os.mkfifo(fifo)
    th, box = _returns_within(lambda: loader(fifo))
    if th.is_alive():  # unblock the reader so the session can end, then fail
        with open(fifo, "wb"):
            pass
        th.join(5)
        pytest.fail(f"{loader.__name__} blocked on a FIFO")
    assert isinstance(box.get("error"), FormatError) and "FIFO" in str(box["error"]), box


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04" + b"\0" * 10, b"\x93NUMPY\x01\x00", b"hello"])
def test_empty_and_damaged_files_are_one_line_errors(tmp_path, content):
    for loader in (load_demo, load_episode, load_kinref, load_execlog):
        (tmp_path / "f.npz").write_bytes(content)
        with pytest.raises(FormatError) as err:
            loader(tmp_path / "f.npz")
        assert "f.npz" in _one_line(err)


def test_a_truncated_episode_is_one_line_error(tmp_path):
    p = _episode_file(tmp_path)
    data = p.read_bytes()
    for cut in (len(data) // 3, len(data) // 2, len(data) - 30):
        (tmp_path / "t.npz").write_bytes(data[:cut])
        with pytest.raises(FormatError) as err:
            load_episode(tmp_path / "t.npz")
        assert "t.npz" in _one_line(err)
