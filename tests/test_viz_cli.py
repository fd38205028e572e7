"""``spider-deploy view FILE``: builds the .rrd from a demo / episode / execution log, summarises it."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from spider_deploy import cli
from spider_deploy.commands.view import add_view_parser, view_main
from spider_deploy.errors import FormatError
from spider_deploy.formats import ExecLogHeader, ExecLogWriter, ModelIdentity, save_episode
from spider_deploy.viz.recordings import detect_kind
from spider_deploy.viz.rrd_read import read_rrd


def _parse(argv):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    add_view_parser(sub)
    return p.parse_args(["view", *argv])


def test_view_demo_via_main_cli(tmp_path, dexmv_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "demo.rrd"
    assert cli.main(["view", str(dexmv_path), "-o", str(out), "--summary"]) == 0
    text = capsys.readouterr().out
    assert f"wrote {out} (demo" in text and "no display found" in text
    assert "/world/hand/right/keypoints" in text and "/plots/contact/index" in text
    s = read_rrd(out)
    assert s.application_id == "spider-deploy-demo" and s.entities["/plots/contact/thumb"].rows == 122
    # a .rrd opens as it is
    assert view_main(_parse([str(out), "--no-viewer", "--summary"])) == 0
    assert "/world/object/mesh" in capsys.readouterr().out


def _episode_file(tmp_path):
    from spider_deploy.formats import Episode

    n = 20
    t = np.arange(n) * 0.01
    q = np.zeros((n, 2))
    ep = Episode(dt=0.01, times=t, joint_names=("panda_joint1", "index_j0"), q=q, qd=q, tau_ff=q,
                 object_pose=np.tile([0.3, 0, 0.05, 1.0, 0, 0, 0], (n, 1)), tip_names=("index_tip",),
                 tip_contact=np.zeros((n, 1), dtype=bool), contact_links=("f1",), contact_wrench=np.zeros((n, 1, 6)),
                 robot_name="not_a_robot", model=ModelIdentity("m", "0" * 64),
                 placement=np.array([0, 0, 0, 1.0, 0, 0, 0]), table_height=0.0,
                 provenance={"demo_hash": "1" * 64, "tool_version": "t"})
    return ep, save_episode(ep, tmp_path / "ep.npz")


def test_view_episode_and_execlog(tmp_path, capsys):
    ep, path = _episode_file(tmp_path)
    assert detect_kind(path) == "episode"
    assert view_main(_parse([str(path), "--no-viewer"])) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "joints and object only" in text  # unknown robot: no 3D robot, said so
    s = read_rrd(tmp_path / "ep.rrd")
    assert s.application_id == "spider-deploy-episode"
    assert s.entities["/plots/joints/arm/panda_joint1/opt"].rows == 20


def test_view_execlog(tmp_path, capsys):
    ep, ep_path = _episode_file(tmp_path)
    n = 50
    t = np.arange(n) * 1e-3
    h = ExecLogHeader(episode_hash=ep.content_hash, robot_name="not_a_robot", model=ModelIdentity("m", "0" * 64),
                      mode="dry-run", arm_joint_names=("panda_joint1",), hand_joint_names=("index_j0",),
                      start_wall_time=1.7e9, tick_dt=1e-3, has_object_pose=True)
    path = tmp_path / "log.npz"
    with ExecLogWriter(path, h, background=False, fsync=False) as w:
        for k in range(n):
            w.append(t[k], [0.0], [0.0], [0.0], [0.0], object_pose_twin=[0.3, 0, 0.06, 1.0, 0, 0, 0],
                     compute_s=1e-4, overrun=False)
        w.fault(0.01, "safety", "stop")
    assert detect_kind(path) == "execution"
    assert view_main(_parse([str(path), "--no-viewer", "--episode", str(ep_path)])) == 0
    s = read_rrd(tmp_path / "log.rrd")
    assert s.application_id == "spider-deploy-execution"
    assert s.entities["/plots/joints/index/index_j0"].rows == n
    assert s.entities["/events/safety"].rows == 1
    assert s.entities["/plots/object/pos_err"].rows > 0  # object vs the episode's plan
    capsys.readouterr()


def test_unknown_files(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, format=np.array("something/else"))
    with pytest.raises(FormatError, match="'format' is 'something/else'; expected one of"):
        detect_kind(p)
    with pytest.raises(FormatError, match="no such file"):
        detect_kind(tmp_path / "missing.npz")
    (tmp_path / "t.txt").write_text("hello")
    with pytest.raises(FormatError, match="not a readable .npz"):
        detect_kind(tmp_path / "t.txt")
    assert cli.main(["view", str(p), "--no-viewer"]) == 2  # FormatError -> exit 2 with the message
