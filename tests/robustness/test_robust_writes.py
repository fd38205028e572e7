"""Every write is atomic and follows no link (docs/reliability.md, "Writes").

A planted symbolic link at the old fixed temporary name, or at the target, never gets its
target overwritten; a write that dies before its rename leaves the old file whole and no
temporary file behind; the files written get the permissions ``open`` would give.
"""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

from spider_deploy.formats.placement import Placement, load_placement, save_placement
from spider_deploy.formats.twin_dynamics import TwinDynamics, load_twin_dynamics, save_twin_dynamics


@pytest.fixture
def victim(tmp_path):
    v = tmp_path / "victim.txt"
    v.write_text("precious")
    return v


def test_placement_never_writes_through_a_planted_link(tmp_path, victim):
    target = tmp_path / "ep.placement.json"
    # the fixed temporary name the placement writer used before, and the target itself
    os.symlink(victim, tmp_path / "ep.placement.json.tmp")
    save_placement(Placement(yaw=0.3, x=0.5, y=-0.1), target)
    assert victim.read_text() == "precious"
    assert load_placement(target).x == 0.5 and not target.is_symlink()
    os.symlink(victim, tmp_path / "link.placement.json")
    save_placement(Placement(yaw=0.0, x=0.1, y=0.2), tmp_path / "link.placement.json")
    assert victim.read_text() == "precious" and not (tmp_path / "link.placement.json").is_symlink()


def test_twin_dynamics_never_writes_through_a_planted_link(tmp_path, victim):
    target = tmp_path / "twin.json"
    for pid in range(os.getpid() - 2, os.getpid() + 3):  # the pid-named temporary it used before
        os.symlink(victim, tmp_path / f".twin.json.{pid}.tmp")
    save_twin_dynamics(TwinDynamics(object_mass=0.3), target)
    assert victim.read_text() == "precious"
    assert load_twin_dynamics(target).object_mass == 0.3


def _kill_before_rename(monkeypatch):
    def boom(*a, **k):
        raise KeyboardInterrupt("killed before the rename")

    monkeypatch.setattr(os, "replace", boom)


def test_saved_files_get_the_usual_permissions(tmp_path):
    from spider_deploy.formats._npz import write_npz_atomic

    old = os.umask(0o022)
    try:
        p = write_npz_atomic(tmp_path / "a.npz", {"x": np.zeros(3)})
        assert stat.S_IMODE(p.stat().st_mode) == 0o644  # mkstemp alone gives 0600
    finally:
        os.umask(old)


def test_a_write_killed_before_its_rename_leaves_the_old_file(tmp_path, monkeypatch):
    """The JSON reports (dry-run, play, retarget), placements, npz files and PNG figures."""
    from spider_deploy.commands.hw import _write_json
    from spider_deploy.formats._npz import write_npz_atomic
    from spider_deploy.viz.reports import execution_figure

    files = {n: tmp_path / n for n in ("r.json", "p.json", "a.npz", "f.png")}
    for p in files.values():
        p.write_bytes(b"old")
    _kill_before_rename(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        _write_json(str(files["r.json"]), {"completed": True})
    with pytest.raises(KeyboardInterrupt):
        save_placement(Placement(yaw=0.0, x=0.0, y=0.0), files["p.json"])
    with pytest.raises(KeyboardInterrupt):
        write_npz_atomic(files["a.npz"], {"x": np.zeros(3)})
    t = np.linspace(0, 1, 20)
    with pytest.raises(KeyboardInterrupt):
        execution_figure(files["f.png"], t=t, joint_names=("j",), q_cmd=t[:, None], q_meas=t[:, None])
    for p in files.values():
        assert p.read_bytes() == b"old", p.name
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted(files)  # no temporary left


def test_atomic_write_permissions_and_cleanup(tmp_path):
    from spider_deploy.files import atomic_write, write_json_atomic

    old = os.umask(0o022)
    try:
        p = write_json_atomic(tmp_path / "a" / "b.json", {"x": 1})  # missing folders are made
        assert json.loads(p.read_text()) == {"x": 1}
        assert stat.S_IMODE(p.stat().st_mode) == 0o644  # as open() gives, not mkstemp's 0600
        with pytest.raises(ValueError), atomic_write(tmp_path / "c.bin") as f:
            f.write(b"half")
            raise ValueError("the writer failed")
        assert not (tmp_path / "c.bin").exists() and os.listdir(tmp_path) == ["a"]
    finally:
        os.umask(old)
