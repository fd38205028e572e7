"""benchmarks/servo_lag.py: the IK-only replay with and without the servo feed-forward."""

from __future__ import annotations

import json
import pathlib
import sys

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import servo_lag  # noqa: E402


def test_feedforward_cuts_the_approach_lag_of_the_default_demo(tmp_path, capsys):
    out = tmp_path / "lag.json"
    assert servo_lag.main(["--default", "--json", str(out)]) == 0
    row = json.loads(out.read_text())["demos"]["default"]
    ref, ff = row["reference"], row["feedforward"]
    # the position servos trail the approach by centimetres; the feed-forward targets by millimetres
    assert ref["approach_tip_lag_max_m"] > 0.02, ref
    assert ff["approach_tip_lag_max_m"] < 0.3 * ref["approach_tip_lag_max_m"], (ref, ff)
    for r in (ref, ff):
        assert 0 <= r["pos_mean_m"] < 1 and 0 <= (r["contact_share"] or 0) <= 1
    text = capsys.readouterr().out
    assert "| default |" in text and "mean object error, feedforward" in text
