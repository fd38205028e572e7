"""The one progress helper: lines off a terminal, bars on one (nested), silent on request."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from spider_deploy.viz.progress import progress, progress_mode, track


def test_lines_mode_off_terminal(capsys, monkeypatch):
    monkeypatch.delenv("SPIDER_DEPLOY_PROGRESS", raising=False)
    with progress("IK reference", total=10, unit="frames") as p:
        for _ in range(10):
            p.advance()
    assert list(track(range(3), "ticks", unit="ticks")) == [0, 1, 2]
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "IK reference ..."
    assert err[1].startswith("IK reference: done 10/10 frames in ")
    assert err[3].startswith("ticks: done 3/3 ticks in ")


def test_stopped_on_exception(capsys, monkeypatch):
    monkeypatch.delenv("SPIDER_DEPLOY_PROGRESS", raising=False)
    with pytest.raises(RuntimeError), progress("homing", total=5) as p:
        p.advance(2)
        raise RuntimeError("fault")
    assert "homing: stopped 2/5 in" in capsys.readouterr().err


def test_silent(capsys, monkeypatch):
    monkeypatch.setenv("SPIDER_DEPLOY_PROGRESS", "0")
    assert progress_mode() == "off"
    with progress("x", total=2) as p:
        p.advance(2)
    assert capsys.readouterr().err == ""
    assert p.completed == 2


def test_nested_bars_share_one_display(monkeypatch):
    monkeypatch.setenv("SPIDER_DEPLOY_PROGRESS", "1")
    buf = io.StringIO()
    con = Console(file=buf, force_terminal=True, width=100)
    with progress("optimizing", total=2, unit="ticks", console=con) as outer:
        for _ in range(2):
            with progress("iterations", total=3, console=con) as inner:
                for _ in range(3):
                    inner.advance()
            outer.advance()
        with progress("compiling kernels", console=con):  # no total: spinner
            pass
    out = buf.getvalue()
    assert "optimizing" in out and "iterations" in out and "compiling kernels" in out
    assert outer.completed == 2
