"""``spider-deploy check | dry-run | play`` end to end (the library behind them is tested apart)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from spider_deploy.cli import main
from spider_deploy.formats.episode import save_episode
from spider_deploy.formats.execlog import load_execlog

REPORT_KEYS = {"completed", "stop_reason", "arm_track_err_max_rad", "hand_track_err_max_rad",
               "object_pos_err_final_m", "limit_violations", "faults", "ticks", "overruns", "log_path"}


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    p = tmp_path_factory.mktemp("ep") / "good.npz"
    save_episode(synthetic_episode(duration=0.8, model_identity="project"), p)
    return p


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    ep = synthetic_episode(duration=0.8, model_identity="project")
    q = np.array(ep.q)
    q[40, 3] = -0.05  # panda_joint4 beyond its upper limit -0.0698 (a 20 mrad spike)
    p = tmp_path_factory.mktemp("ep") / "bad.npz"
    save_episode(dataclasses.replace(ep, q=q), p)
    return p


def test_check_ok_and_json(good, capsys):
    assert main(["check", str(good)]) == 0
    assert "pre-flight: OK" in capsys.readouterr().out
    assert main(["check", str(good), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] and rep["violations"] == []


def test_check_refuses_and_lists_violations(bad, capsys):
    assert main(["check", str(bad)]) == 2
    out = capsys.readouterr().out
    assert "FAILED" in out and "joint panda_joint4 position" in out and "t=0.400 s" in out
    assert "joint panda_joint4 velocity" in out  # the spike is also far too fast


def test_dry_run_writes_report_and_log(good, tmp_path, capsys):
    log, report = tmp_path / "run.npz", tmp_path / "run.json"
    assert main(["dry-run", str(good), "--log", str(log), "--report", str(report)]) == 0
    rep = json.loads(report.read_text())
    assert REPORT_KEYS <= set(rep)
    assert rep["completed"] and rep["limit_violations"] == 0 and rep["faults"] == []
    assert rep["log_path"] == str(log) and load_execlog(log).n_ticks == rep["ticks"]
    assert rep["preflight"]["ok"]
    assert "dry-run (lockstep): completed" in capsys.readouterr().out
    # the PNG next to the report and the Rerun recording beside the log
    assert rep["figure_path"] == str(report.with_suffix(".png")) and report.with_suffix(".png").stat().st_size > 10_000
    from spider_deploy.viz.rrd_read import read_rrd

    summary = read_rrd(log.with_suffix(".rrd"))
    assert rep["recording_path"] == str(log.with_suffix(".rrd"))
    assert {"episode_time", "wall_clock"} <= summary.timelines and summary.has_blueprint
    assert summary.under("plots"), sorted(summary.entities)[:20]


def test_dry_run_refused_by_preflight(bad, tmp_path):
    report = tmp_path / "r.json"
    assert main(["dry-run", str(bad), "--log", str(tmp_path / "l.npz"), "--report", str(report)]) == 2
    rep = json.loads(report.read_text())
    assert rep["stop_reason"] == "preflight" and not rep["completed"] and not (tmp_path / "l.npz").exists()


def test_dry_run_with_fault_stops(good, tmp_path, capsys):
    report = tmp_path / "f.json"
    rc = main(["dry-run", str(good), "--log", str(tmp_path / "f.npz"), "--report", str(report),
               "--fault", "estop@0.2", "--hand-on-stop", "release"])
    assert rc == 1
    rep = json.loads(report.read_text())
    assert rep["stop_reason"] == "estop" and rep["limit_violations"] == 0 and len(rep["faults"]) == 1
    assert "fault at t=" in capsys.readouterr().out


def test_bad_fault_spec_and_calibration_file(good, tmp_path, capsys):
    args = ["dry-run", str(good), "--log", str(tmp_path / "x.npz"), "--report", str(tmp_path / "x.json")]
    assert main(args + ["--fault", "meteor@1"]) == 2
    assert "meteor" in capsys.readouterr().err
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"format": "spider-twin-dynamics/1", "arm_damping": [1.0, 2.0]}))
    assert main(args + ["--twin-calibration", str(cal)]) == 2
    assert "arm_damping" in capsys.readouterr().err


def test_play_asks_before_moving(good, monkeypatch, capsys):
    monkeypatch.setattr("builtins.input", lambda prompt="": "no")
    monkeypatch.setattr("sys.stdin.isatty", lambda: True)  # a terminal that answers "no"
    called = []
    monkeypatch.setattr("hardware.session.play", lambda *a, **k: called.append(1))
    assert main(["play", str(good), "--robot", "franka_allegro", "--arm", "franka:172.16.0.2",
                 "--hand", "can:socketcan:can0"]) == 2
    out = capsys.readouterr()
    assert "pre-flight: OK" in out.out and "Type 'yes'" not in out.out and "nothing moved" in out.err
    assert not called


def test_play_yes_without_pylibfranka_fails_cleanly(good, monkeypatch, tmp_path, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "pylibfranka", None)
    rc = main(["play", str(good), "--robot", "franka_allegro", "--arm", "franka:172.16.0.2", "--hand", "can:virtual:nohand", "--yes",
               "--log", str(tmp_path / "p.npz")])
    assert rc == 2
    assert "pylibfranka" in capsys.readouterr().err


def test_play_argument_forms(good, capsys):
    assert main(["play", str(good), "--robot", "franka_allegro", "--arm", "ur5:1.2.3.4", "--hand", "can:socketcan:can0", "--yes"]) == 2
    assert "franka:HOST" in capsys.readouterr().err
    assert main(["play", str(good), "--robot", "franka_allegro", "--arm", "franka:1.2.3.4", "--hand", "socketcan:can0",
                 "--yes"]) == 2
    assert "can:INTERFACE:CHANNEL" in capsys.readouterr().err


def test_unknown_input_format(tmp_path, capsys):
    p = tmp_path / "x.npz"
    np.savez(p, format=np.array("something/else"))
    assert main(["dry-run", str(p), "--log", str(tmp_path / "l.npz"), "--report", str(tmp_path / "r.json")]) == 2
    assert "'format' is 'something/else'; expected one of" in capsys.readouterr().err
