"""The session's wiring: the pre-flight checks run once per run and are never bypassed, and
the execution log goes to the sink the caller passes."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from hardware import safety
from hardware.session import dry_run, execlog_writer, play, preflight_config_for
from hardware.stream_types import StreamConfig
from spider_deploy.cli import main
from spider_deploy.errors import ConfigError, SafetyError
from spider_deploy.formats.episode import save_episode
from spider_deploy.formats.execlog import load_execlog
from spider_deploy.robots import get_robot_spec

CFG = StreamConfig(install_signal_handlers=False)


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(duration=0.5, arm_amp=(0.05,) * 7, hand_amp=0.1, model_identity="project")


@pytest.fixture(scope="module")
def fast():
    return synthetic_episode(duration=0.3, model_identity="project")  # far too fast for 0.3 s


def _count_preflight(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = safety.preflight

    def counting(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(safety, "preflight", counting)
    return calls


def _run(ep, **kw):
    return dry_run(ep, config=CFG, start_arm_q=np.asarray(ep.q[0, :7]), settle_s=0.05, **kw)


def test_dry_run_command_runs_the_checks_once(episode, tmp_path, monkeypatch, capsys):
    p = tmp_path / "ep.npz"
    save_episode(episode, p)
    calls = _count_preflight(monkeypatch)
    assert main(["dry-run", str(p), "--log", str(tmp_path / "l.npz"), "--report", str(tmp_path / "r.json"),
                 "--no-rrd"]) == 0
    assert len(calls) == 1 and "pre-flight: OK" in capsys.readouterr().out


def test_a_report_lets_only_its_own_episode_move_with_its_own_settings(episode, fast, monkeypatch):
    robot = get_robot_spec(episode.robot_name)
    rep = safety.preflight(episode, robot, config=preflight_config_for(CFG))
    assert rep.ok and rep.episode_hash == episode.content_hash and rep.config == preflight_config_for(CFG)
    bad = safety.preflight(fast, robot, config=preflight_config_for(CFG))
    calls = _count_preflight(monkeypatch)
    assert _run(episode, log_path=None, preflight_report=rep).report()["completed"]
    assert calls == []  # the report given is the check: not run again
    with pytest.raises(SafetyError, match="not this run's: it is of episode .*nothing moved"):
        _run(fast, log_path=None, preflight_report=rep)
    with pytest.raises(SafetyError, match=r"other stream settings than the run's: speed 1.0 \(the stream's: 0.5\)"):
        dry_run(episode, log_path=None, config=dataclasses.replace(CFG, speed=0.5), preflight_report=rep)
    with pytest.raises(SafetyError, match="other stream settings"):  # nor checks of other settings run now
        dry_run(episode, log_path=None, config=CFG,
                preflight_config=preflight_config_for(dataclasses.replace(CFG, limit_fraction=0.5)))
    with pytest.raises(SafetyError, match="its settings are not preflight_config"):
        dry_run(episode, log_path=None, config=CFG, preflight_report=rep,
                preflight_config=preflight_config_for(CFG, position_margin_rad=0.03))
    with pytest.raises(SafetyError, match="(?s)fails its pre-flight checks.*acceleration"):
        dry_run(fast, log_path=None, config=CFG, preflight_report=bad)
    assert calls == []


def test_play_checks_before_it_connects(episode, fast, monkeypatch):
    from hardware.franka import libfranka_backend

    connected = []
    monkeypatch.setattr(libfranka_backend, "LibfrankaRobot", lambda *a, **k: connected.append(a) or 1 / 0)
    calls = _count_preflight(monkeypatch)
    with pytest.raises(SafetyError, match="fails its pre-flight checks"):
        play(fast, host="robot", can_interface="virtual", can_channel="x", log_path=None, config=CFG)
    assert calls == [1] and connected == []  # no report given: play ran its own
    rep = safety.preflight(episode, get_robot_spec(episode.robot_name), config=preflight_config_for(CFG))
    with pytest.raises(SafetyError, match="not this run's"):
        play(fast, host="robot", can_interface="virtual", can_channel="x", log_path=None, config=CFG,
             preflight_report=rep)
    assert connected == []


def test_preflight_config_for_is_the_one_mapping():
    c = StreamConfig(speed=0.5, smoothing_s=0.02, limit_fraction=0.8, hand_period_ticks=4)
    p = preflight_config_for(c, position_margin_rad=0.03)
    assert (p.speed, p.smoothing_s, p.limit_fraction, p.hand_period_s, p.position_margin_rad) == (0.5, 0.02, 0.8,
                                                                                                  0.004, 0.03)
    with pytest.raises(ConfigError, match="speed"):
        preflight_config_for(c, speed=1.0)
    from spider_deploy.commands.hw import _preflight_config, add_check_parser

    ap = argparse.ArgumentParser()
    add_check_parser(ap.add_subparsers())
    args = ap.parse_args(["check", "ep.npz", "--speed", "0.5", "--smoothing", "0.02", "--limit-fraction", "0.8",
                          "--position-margin", "0.03", "--no-model-check"])
    assert _preflight_config(args) == preflight_config_for(
        StreamConfig(speed=0.5, smoothing_s=0.02, limit_fraction=0.8), position_margin_rad=0.03,
        hand_position_margin_rad=0.0, check_model_identity=False)


class _CountingSink:
    """A caller's sink: the execution log, plus counters as a live recording reports them."""

    def __init__(self, writer):
        self.writer, self.n, self.rerun_stats = writer, 0, None

    def append(self, *a, **kw):
        self.n += 1
        self.writer.append(*a, **kw)

    def event(self, *a):
        self.writer.event(*a)

    def close(self, exc=None):
        self.writer.close(exc)
        self.rerun_stats = {"pushed": self.n}


def test_the_execution_log_goes_to_the_callers_sink(episode, tmp_path):
    calls = []

    def sink(path, header, *, overwrite, episode=None, model=None):
        calls.append((header.mode, episode, model))
        return _CountingSink(execlog_writer(path, header, overwrite=overwrite))

    sink.recording_path = "somewhere.rrd"
    res = _run(episode, log_path=str(tmp_path / "a.npz"), log_sink=sink)
    rep = res.report()
    assert rep["completed"] and len(calls) == 1
    mode, ep, model = calls[0]
    assert mode == "dry-run" and ep is episode and model is not None  # the twin's model, for a 3D view
    assert load_execlog(tmp_path / "a.npz").n_ticks == rep["ticks"] == rep["rerun"]["pushed"]
    assert rep["recording_path"] == "somewhere.rrd"
    plain = _run(episode, log_path=str(tmp_path / "b.npz")).report()  # default: the log alone
    assert load_execlog(tmp_path / "b.npz").n_ticks == plain["ticks"] and plain["rerun"] == {}
    assert plain["recording_path"] is None
    with pytest.raises(ConfigError, match="give log_path"):
        _run(episode, log_path=None, log_sink=sink)
