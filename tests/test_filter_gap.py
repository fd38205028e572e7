"""benchmarks/filter_gap.py: the commit filter's cost, measured without changing the plan."""

from __future__ import annotations

import pathlib
import sys

import numpy as np

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import filter_gap  # noqa: E402


def test_filter_gap_measures_every_tick_and_leaves_the_plan_as_it_was():
    from retarget.backends import make_backend
    from retarget.optimizer import optimize
    from retarget.physics_stage import PhysicsInputs
    from retarget.pipeline import PipelineConfig, prepare
    from spider_deploy.demos.default import make_default_demo

    cfg = PipelineConfig(preset="ci", duration=0.6, seed=2)
    prep = prepare(make_default_demo(), cfg)
    opt_cfg = cfg.optimizer_config()
    out = filter_gap.measure(prep, opt_cfg)
    assert out["n_ticks"] == len(out["ticks"]) >= 5
    for r in out["ticks"]:
        assert np.isfinite(r["raw"]) and np.isfinite(r["filtered"]) and r["raw"] > 0 and r["change_exec"] >= 0
    # the measuring rollouts draw nothing: the optimizer's result is the one made without them
    p = prep.problem
    calls = []
    f = PhysicsInputs.from_prepared(prep).commit_filter(p, opt_cfg)

    def spy(executed, plan):
        calls.append(1)
        return f(executed, plan)

    with make_backend("cpu", p, opt_cfg) as be:
        plain = optimize(p, opt_cfg, backend=be, commit_filter=spy)
    np.testing.assert_array_equal(plain.ctrl, out["result"].ctrl)
    assert len(calls) == out["n_ticks"]
    assert [t.committed_score for t in plain.ticks] == [t.committed_score for t in out["result"].ticks]


def test_filter_gap_main_prints_the_ticks(capsys, tmp_path):
    out = tmp_path / "gap.json"
    assert filter_gap.main(["default", "--preset", "ci", "--duration", "0.5", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ticks: filtered worse by > 10 %" in text and out.is_file()
