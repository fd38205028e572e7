"""The CLI skeleton: every command has --help, unbuilt ones exit 2, errors become exit 2."""

from __future__ import annotations

import json

import pytest

from spider_deploy.cli import _COMMANDS, build_parser, main

BUILT = {"demo", "retarget", "check", "dry-run", "play", "hand", "view", "batch", "calibrate"}


@pytest.mark.parametrize("name", [c.name for c in _COMMANDS])
def test_every_command_has_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: spider-deploy " + name)


def test_unbuilt_command_says_so_and_exits_2(capsys, monkeypatch):
    # a command whose module does not exist yet must refuse, not pretend
    import spider_deploy.cli as cli

    later = cli._Command("later", "a command not built yet", "spider_deploy.commands.not_there", "add_later_parser",
                         "later_main", "issue 99")
    monkeypatch.setattr(cli, "_COMMANDS", cli._COMMANDS + (later,))
    assert main(["later"]) == 2
    err = capsys.readouterr().err
    assert "not built yet" in err and "nothing was done" in err


def test_built_commands_are_wired():
    p = build_parser()
    sub = next(a for a in p._actions if a.dest == "command")
    for name in BUILT:
        assert "[not built yet]" not in (sub.choices[name].description or ""), name


def test_library_errors_become_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert main(["check", str(bad)]) == 2
    assert "FormatError" in capsys.readouterr().err


def test_demo_job_writes_every_artifact(tmp_path, monkeypatch):
    """`spider-deploy demo` on the `ci` preset runs every stage that can run and names artifacts.

    Whether the short-budget episode meets the strict rule is the retargeting tests' business;
    here each stage must either succeed or say why, and what it wrote must exist."""
    from spider_deploy.commands.app import run_demo

    run = run_demo(tmp_path / "out", preset="ci")
    names = [s for s, _, _ in run.stages]
    assert names[:3] == ["demo", "retarget", "check"], run.stages
    assert run.stages[0][1] == "ok"
    for key in ("demo", "demo recording", "episode", "kinematic reference", "pre-flight report"):
        assert run.artifacts[key].is_file(), key
    # the retargeting recording has the scene, IK vs optimized joints and the optimizer history
    from spider_deploy.viz.rrd_read import read_rrd

    rr_sum = read_rrd(run.artifacts["recording"])
    assert {"episode_time", "opt_step", "tick"} <= rr_sum.timelines
    for ent in ("plots/optimizer/best", "plots/optimizer/mean", "plots/cost/total", "info/variations"):
        assert rr_sum.under(ent), ent
    assert rr_sum.under("world/scene") and rr_sum.under("plots/joints")
    rep = json.loads(run.artifacts["pre-flight report"].read_text())
    assert "ok" in rep
    # a failed check stops before the twin; a passed one must lead to a dry-run with a log
    check_ok = run.stages[2][1] == "ok"
    assert ("dry-run" in names) == check_ok
    if check_ok:
        assert run.artifacts["execution log"].is_file()
