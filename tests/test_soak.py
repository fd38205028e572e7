"""The soak's short version (15 s of motion in lockstep; ``benchmarks/soak.py --minutes 10``
is the full one): runs of a looped episode through the real drivers on the twin, the
memory they leave behind bounded, every tick in time, every log complete."""

from __future__ import annotations

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))

import soak  # noqa: E402


@pytest.mark.slow
def test_short_soak(tmp_path):
    r = soak.soak(15.0, unit_s=5.0, log_dir=tmp_path)
    assert r["motion_s"] >= 15.0 and r["runs"] >= 3
    # every run completed (an overrun streak, a fault, a violation would have stopped one)
    assert r["completed"] == r["runs"] and r["limit_violations"] == 0
    assert r["logs_complete"] == r["runs"]  # each log complete, with every tick
    # memory: after the warm-up run, the later runs leave (almost) nothing behind
    assert r["rss_growth_mib"] < 32.0, r
    # the lockstep deadline: the streamer's rule is a streak of overruns (none: every run
    # completed); single late ticks are the shared machine's preemptions, a small fraction
    assert r["ticks_over_deadline"] <= 0.01 * r["ticks"], r
    assert r["tick_us"]["p50"] < 1000.0, r
    assert "soak:" in soak.format_soak(r)
    assert not list(tmp_path.iterdir())  # the logs were checked and removed
