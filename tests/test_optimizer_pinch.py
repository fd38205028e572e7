"""The optimizer end to end on a real MuJoCo scene (pinch gripper lifting a box)."""

from __future__ import annotations

import numpy as np
from test_backend_cpu import pinch_problem

import spider_deploy.config as C
from retarget.config import preset
from retarget.optimizer import optimize


def cfg_ci(**kw):
    base = dict(n_samples=16, horizon=0.4, tick=0.2, max_iterations=4, min_iterations=3, n_threads=2,
                variations={"n_variations": 2})
    base.update(kw)
    return C.replace(preset("ci"), **base)


def test_pinch_lift_is_deterministic_guided_and_tracks():
    p = pinch_problem(n_rows=101)
    cfg = cfg_ci()
    a = optimize(p, cfg)
    b = optimize(p, cfg)
    np.testing.assert_array_equal(a.ctrl, b.ctrl)
    np.testing.assert_array_equal(a.qpos, b.qpos)
    c = optimize(p, C.replace(cfg, seed=7))
    assert not np.array_equal(a.ctrl, c.ctrl)
    # every tick: guidance on in early iterations, off in the last one (and in the commit)
    for t in a.ticks:
        assert t.guidance[0] > 0 and t.guidance[-1] == 0.0
        assert np.isfinite(t.committed_score)
    # the box is lifted and tracked without guidance in the committed execution
    z_ref = p.object_ref[:, 2]
    assert a.object_pose[-1, 2] > z_ref[0] + 0.05
    assert a.terms["obj_pos"].mean() < 0.01
    assert a.tip_contact[-20:].mean() > 0.8
    assert a.variation_set.n == 2
    lo, hi = p.ctrl_range
    assert np.all(a.ctrl >= lo) and np.all(a.ctrl <= hi)
