"""benchmarks/commit_filter.py: what the optimizer's commit filter does to a kept plan."""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np
import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import commit_filter  # noqa: E402


@pytest.fixture(scope="module")
def prepared():
    from retarget.pipeline import PipelineConfig, prepare
    from spider_deploy.demos.default import make_default_demo

    cfg = PipelineConfig(duration=1.5)
    return prepare(make_default_demo(), cfg), cfg.optimizer_config()


def test_committed_controls_keep_the_clearance_and_change_only_where_needed(prepared):
    from retarget.physics_stage import PhysicsInputs

    prep, opt_cfg = prepared
    p = prep.problem
    ref = p.ctrl_ref
    clr = PhysicsInputs.from_prepared(prep).clearance(p.model, p.tip_site_names)
    # a reference lowered into the table: the committed rows come back above it
    low = ref.copy()
    arm = [i for i, n in enumerate(PhysicsInputs.from_prepared(prep).control_names) if n == "panda_joint4"]  # the elbow bent down
    low[:, arm] -= 0.4
    assert min(clr.link_gap(q) for q in low) < -0.01 or min(clr.arm_site_gap(q) for q in low) < -0.01
    for part in ("both", "clearance"):
        c = commit_filter.committed(prep, low, opt_cfg, part)
        assert c.shape == low.shape
        assert min(clr.link_gap(q) for q in c[:-1]) > -2e-3 and min(clr.arm_site_gap(q) for q in c[:-1]) > -2e-3
    # the clearance alone leaves rows that need nothing as they are
    c = commit_filter.committed(prep, ref, opt_cfg, "clearance")
    fine = [t for t in range(len(ref) - 1) if clr.link_gap(ref[t]) > 0 and clr.arm_site_gap(ref[t]) > 0
            and clr.lowest(ref[t]) > 0]
    assert fine and np.allclose(c[fine], np.clip(ref[fine], *p.ctrl_range))
    with pytest.raises(ValueError, match="part"):
        commit_filter.committed(prep, ref, opt_cfg, "nope")


def test_the_benchmark_reports_every_replay(tmp_path, capsys):
    out = tmp_path / "cf.json"
    assert commit_filter.main(["--default", "--json", str(out)]) == 0
    row = json.loads(out.read_text())["demos"]["default"]
    for k in ("reference", "reference_filtered", "feedforward", "feedforward_both", "feedforward_smoothing",
              "feedforward_clearance"):
        assert 0 <= row[k]["pos_mean_m"] < 1, (k, row[k])
    c = row["clearance"]
    assert 0 <= c["arm_link_rows_low"] <= 1 and c["arm_link_deepest_m"] <= 0 and c["rows_projected"] >= 0
    assert "| default |" in capsys.readouterr().out
