"""Outputs never destroy data: refused before any work unless ``--force``, never an input,
never a killed run's ``.parts`` log; ``view`` opens that log (docs/reliability.md, "Outputs").

Every case runs the real command in-process; the work it must not start (the retargeting
pipeline, the twin's dry-run) is replaced by a tripwire that fails the test if called.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from spider_deploy.cli import main
from spider_deploy.errors import FormatError
from spider_deploy.formats import ModelIdentity
from spider_deploy.formats.episode import save_episode
from spider_deploy.formats.execlog import ExecLogHeader, ExecLogWriter, load_execlog
from spider_deploy.formats.placement import Placement, save_placement


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    p = tmp_path_factory.mktemp("ep") / "good.npz"
    save_episode(synthetic_episode(duration=0.8, model_identity="project"), p)
    return p


@pytest.fixture
def tripwires(monkeypatch):
    """The pipeline and the dry-run: calling either means the work started."""
    import hardware
    import retarget.pipeline

    started = []

    def trip(name):
        def f(*a, **k):
            started.append(name)
            raise AssertionError(f"{name} started although an output path was bad")
        return f

    monkeypatch.setattr(retarget.pipeline, "retarget", trip("retarget"))
    monkeypatch.setattr(hardware, "dry_run", trip("dry_run"), raising=False)
    monkeypatch.setattr(hardware, "play", trip("play"), raising=False)
    return started


def _refused(argv, capsys, *words):
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


def _snapshot(folder):
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


def test_retarget_refuses_existing_outputs_before_the_work(tmp_path, tripwires, capsys):
    out = tmp_path / "ep.npz"
    out.write_bytes(b"an episode")
    _refused(["retarget", "default", "-o", out, "--quiet"], capsys, "-o/--output", "exists", "--force")
    (tmp_path / "new.placement.json").write_text("{}")
    _refused(["retarget", "default", "-o", tmp_path / "new.npz", "--quiet"], capsys, "placement", "exists")
    rep = tmp_path / "r.json"
    rep.write_text("{}")
    _refused(["retarget", "default", "-o", tmp_path / "n2.npz", "--report", rep, "--quiet"], capsys, "--report")
    assert out.read_bytes() == b"an episode" and rep.read_text() == "{}"
    assert tripwires == []


def test_retarget_never_overwrites_its_input(tmp_path, tripwires, capsys, dexmv_path):
    demo = tmp_path / "demo.npz"
    demo.write_bytes(dexmv_path.read_bytes())
    before = demo.read_bytes()
    _refused(["retarget", demo, "-o", demo, "--force", "--quiet"], capsys, "is the input")
    os.link(demo, tmp_path / "hard.npz")
    os.symlink(demo, tmp_path / "soft.npz")
    _refused(["retarget", demo, "-o", tmp_path / "hard.npz", "--force", "--quiet"], capsys, "is the input")
    _refused(["retarget", demo, "-o", tmp_path / "soft.npz", "--force", "--quiet"], capsys, "is the input")
    _refused(["retarget", demo, "-o", tmp_path / "x.npz", "--report", demo, "--force", "--quiet"], capsys,
             "--report", "is the input")
    _refused(["retarget", demo, "-o", tmp_path / "y.npz", "--kinref", demo, "--force", "--quiet"], capsys,
             "--kinref", "is the input")
    pl = tmp_path / "pl.json"
    save_placement(Placement(yaw=0.0, x=0.5, y=0.0), pl)
    _refused(["retarget", demo, "-o", tmp_path / "z.npz", "--placement", pl, "--report", pl, "--force",
              "--quiet"], capsys, "--report", "is the input")
    assert demo.read_bytes() == before and tripwires == []


def test_bad_output_paths_are_found_before_the_work(tmp_path, tripwires, capsys, episode):
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("x")
    cases = [
        (["--log", tmp_path / "adir"], "is a directory"),
        (["--log", tmp_path / "afile" / "log.npz"], "is a file, not a folder"),
        (["--report", "/sys/spider-deploy-report.json"], "cannot create a file in /sys"),
        (["--rrd", tmp_path / "adir"], "is a directory"),
        (["--rrd", "/sys/x.rrd"], "cannot create a file"),
    ]
    for extra, words in cases:
        args = {"--log": tmp_path / "l.npz", "--report": tmp_path / "r.json"}
        args.update(dict(zip(extra[::2], extra[1::2], strict=True)))
        argv = ["dry-run", episode] + [x for kv in args.items() for x in kv]
        _refused(argv, capsys, words)
    _refused(["retarget", "default", "-o", tmp_path / "afile" / "ep.npz", "--quiet"], capsys, "not a folder")
    _refused(["retarget", "default", "-o", tmp_path / "adir", "--quiet"], capsys, "is a directory")
    assert tripwires == [] and not (tmp_path / "l.npz").exists()


def test_dry_run_refuses_existing_outputs_and_its_input(tmp_path, tripwires, capsys, episode):
    log, rep = tmp_path / "l.npz", tmp_path / "r.json"
    log.write_bytes(b"old log")
    rep.write_text("old report")
    _refused(["dry-run", episode, "--log", log, "--report", tmp_path / "n.json"], capsys, "--log", "exists")
    _refused(["dry-run", episode, "--log", tmp_path / "n.npz", "--report", rep], capsys, "--report", "exists")
    _refused(["dry-run", episode, "--log", episode, "--report", tmp_path / "n.json", "--force"], capsys,
             "--log", "is the input")
    _refused(["dry-run", episode, "--log", tmp_path / "n.npz", "--report", episode, "--force"], capsys,
             "--report", "is the input")
    _refused(["dry-run", episode, "--log", tmp_path / "same.npz", "--report", tmp_path / "same.npz", "--force"],
             capsys, "two outputs")
    assert log.read_bytes() == b"old log" and rep.read_text() == "old report" and tripwires == []


def _header():
    return ExecLogHeader(episode_hash="a" * 64, robot_name="franka_allegro", model=ModelIdentity("m", "b" * 64),
                         mode="dry-run", arm_joint_names=tuple(f"panda_joint{i}" for i in range(1, 8)),
                         hand_joint_names=tuple(f"j{i}" for i in range(16)), start_wall_time=0.0)


def _killed_log(path, n=300):
    """What a run killed mid-way leaves: header and chunks in ``path.parts``, no ``path``."""
    w = ExecLogWriter(path, _header(), background=False, block_rows=100)
    for k in range(n):
        w.append(k * 1e-3, np.zeros(7), np.zeros(7), np.zeros(16), np.zeros(16))
    w.flush()
    return path  # never closed: the parts stay as a kill leaves them


def test_a_killed_runs_parts_are_never_deleted(tmp_path, tripwires, capsys, episode):
    log = _killed_log(tmp_path / "run.npz")
    parts = sorted(p.name for p in (tmp_path / "run.npz.parts").iterdir())
    _refused(["dry-run", episode, "--log", log, "--report", tmp_path / "r.json", "--force"], capsys,
             "run.npz.parts", "never replaced")
    with pytest.raises(FormatError, match="never deleted"):
        ExecLogWriter(log, _header(), overwrite=True)
    assert sorted(p.name for p in (tmp_path / "run.npz.parts").iterdir()) == parts and tripwires == []


def test_view_opens_a_killed_runs_parts(tmp_path, capsys):
    log = _killed_log(tmp_path / "run.npz")
    for arg in (tmp_path / "run.npz.parts", log):  # the directory, or the log's own name
        for f in tmp_path.glob("*.rrd"):
            f.unlink()
        assert main(["view", str(arg), "--no-viewer", "--no-robot-model"]) == 0, capsys.readouterr().err
        out = capsys.readouterr().out
        assert "wrote" in out and "incomplete" in out
        assert (tmp_path / "run.rrd").stat().st_size > 1000
    assert load_execlog(tmp_path / "run.npz.parts").n_ticks == 300


def test_view_refuses_to_replace_a_recording_without_force(tmp_path, capsys, episode):
    rrd = tmp_path / "ep.rrd"
    rrd.write_bytes(b"a recording")
    _refused(["view", episode, "-o", rrd, "--no-viewer", "--no-robot-model"], capsys, "exists", "--force")
    assert rrd.read_bytes() == b"a recording"
    assert main(["view", str(episode), "-o", str(rrd), "--no-viewer", "--no-robot-model", "--force"]) == 0
    assert rrd.stat().st_size > 1000


def test_play_never_replaces_a_log(tmp_path, tripwires, capsys, episode):
    log = tmp_path / "p.npz"
    log.write_bytes(b"a run on the robot")
    _refused(["play", episode, "--robot", "franka_allegro", "--arm", "franka:1.2.3.4", "--hand", "can:virtual:x",
              "--yes", "--log", log, "--force"], capsys, "--log", "never replaced")
    assert log.read_bytes() == b"a run on the robot" and tripwires == []


def test_dry_run_with_force_replaces_its_outputs(tmp_path, capsys, episode):
    log, rep = tmp_path / "l.npz", tmp_path / "r.json"
    args = ["dry-run", str(episode), "--log", str(log), "--report", str(rep), "--no-rrd"]
    assert main(args) == 0
    first = log.stat().st_mtime_ns
    assert main(args) == 2 and "exists" in capsys.readouterr().err
    assert main(args + ["--force"]) == 0 and log.stat().st_mtime_ns != first
    assert load_execlog(log).complete
