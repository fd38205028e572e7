"""One sniffer for every command: the same files are the same kind everywhere."""

from __future__ import annotations

import numpy as np
import pytest

from spider_deploy.commands.hw import load_episode_or_demo
from spider_deploy.demos import make_default_demo, write_default_demo
from spider_deploy.errors import FormatError
from spider_deploy.formats import load_demo
from spider_deploy.formats.sniff import KINDS, file_kind, is_demo
from spider_deploy.viz.recordings import detect_kind


def _spider_file(path, d):
    fingers = np.concatenate(
        [d.fingertips, np.broadcast_to(d.wrist_pose[:, None, 3:], (d.n_frames, 5, 4))], axis=-1)
    np.savez(path, qpos_wrist_right=d.wrist_pose, qpos_finger_right=fingers,
             qpos_obj_right=d.object_pose, qpos_wrist_left=np.zeros((d.n_frames, 7)))
    return path


def test_kinds(tmp_path):
    d = make_default_demo(seed=0)
    hoi = write_default_demo(tmp_path / "demo.npz", seed=0)
    spider = _spider_file(tmp_path / "keypoints.npz", d)
    parts = tmp_path / "log.npz.parts"
    parts.mkdir()
    rrd = tmp_path / "x.rrd"
    rrd.write_bytes(b"")
    assert file_kind(hoi) == "demo-hoi" and file_kind(spider) == "demo-spider"
    assert file_kind(parts) == "execution" and file_kind(rrd) == "rrd"
    assert all(is_demo(k) == k.startswith("demo") for k in KINDS)
    # view opens what the other commands take, under the same name
    assert detect_kind(hoi) == detect_kind(spider) == "demo"
    assert load_demo(spider, fps=30.0).n_frames == d.n_frames


def test_refusals_name_what_was_found(tmp_path):
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, format=np.array("someone-else/3"), x=np.zeros(3))
    with pytest.raises(FormatError, match=r"'format' is 'someone-else/3'; expected one of 'hoi-npz/1'"):
        file_kind(foreign)
    with pytest.raises(FormatError, match="no such file"):
        file_kind(tmp_path / "missing.npz")
    (tmp_path / "plain").mkdir()
    with pytest.raises(FormatError, match="not an execution log's .parts"):
        file_kind(tmp_path / "plain")
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(FormatError, match="not a readable .npz"):
        file_kind(junk)


def test_dry_run_and_retarget_accept_the_same_demo_files(tmp_path):
    spider = _spider_file(tmp_path / "keypoints.npz", make_default_demo(seed=0))
    # a SPIDER keypoints file is a demo to dry-run too; without its frame rate both say so
    with pytest.raises(FormatError, match=r"stores no frame rate: pass fps \(--fps\)"):
        load_episode_or_demo(spider)
    with pytest.raises(FormatError, match=r"stores no frame rate"):
        from retarget.files import load_demo_arg

        load_demo_arg(str(spider))
    ep_like = tmp_path / "log.npz.parts"
    ep_like.mkdir()
    with pytest.raises(FormatError, match="is an execution log .*expected an episode or a demo"):
        load_episode_or_demo(ep_like)
