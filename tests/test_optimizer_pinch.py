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


def _track(p, ctrl):
    """Execute ``ctrl`` open loop; mean |palm − palm_ref| [m] (fingers open: no contact)."""
    import mujoco

    m = p.model
    d = mujoco.MjData(m)
    p.initial_state.apply(m, d)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "palm")
    err = []
    for t in range(p.n_steps):
        d.ctrl[p.actuator_ids] = ctrl[t]
        mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
        err.append(np.linalg.norm(d.site_xpos[sid] - p.palm_ref[t + 1, :3]))
    return float(np.mean(err))


def test_feedforward_reduces_servo_lag_and_can_be_disabled():
    from retarget.config import FeedforwardConfig
    from retarget.optimizer import feedforward_controls

    p = pinch_problem(n_rows=101, start_z=0.3)
    # a fast sideways swing of the palm high above the box (no contacts)
    q = p.qpos_robot_ref.copy()
    t = np.arange(p.n_rows) * p.dt
    q[:, 0] = 0.1 * np.sin(2 * np.pi * t)
    q[:, 2] = 0.3
    q[:, 3:] = 0.0
    import dataclasses

    p = dataclasses.replace(p, ctrl_ref=q, qpos_robot_ref=q, palm_ref=np.column_stack([q[:, :3], np.tile([1.0, 0, 0, 0], (p.n_rows, 1))]),
                            initial_state=None)
    off = feedforward_controls(p, FeedforwardConfig(enabled=False))
    np.testing.assert_array_equal(off, p.ctrl_ref)
    ff = feedforward_controls(p, FeedforwardConfig(enabled=True))
    lag_raw, lag_ff = _track(p, p.ctrl_ref), _track(p, ff)
    assert lag_ff < 0.3 * lag_raw, (lag_raw, lag_ff)
    # gravity on the (uncompensated) vertical slide: the target sits above the reference
    assert np.all(ff[:, 2] > q[:, 2])
    clipped = feedforward_controls(p, FeedforwardConfig(enabled=True, max_offset_arm=0.001))
    assert np.abs(clipped - q)[:, :3].max() <= 0.001 + 1e-12
