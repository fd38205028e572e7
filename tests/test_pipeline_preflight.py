"""What ``retarget`` exports passes the pre-flight: one source of the margins, the export's
own check of them agrees with ``hardware.preflight``, and the export's smoothing always
reaches the limits (a wrist turn too fast for the arm is spread out, not exported)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hardware import PreflightConfig, preflight
from retarget.deployable import check_deployable, position_bounds
from retarget.pipeline import PipelineConfig, retarget
from spider_deploy.demos.default import make_default_demo
from spider_deploy.errors import ConfigError
from spider_deploy.margins import DEPLOY_MARGINS
from spider_deploy.robots import get_robot_spec
from spider_deploy.trajectory import smooth_within_limits

SPEC = get_robot_spec("franka_allegro")


def test_the_preflight_defaults_are_the_deployment_margins():
    """PreflightConfig's defaults and DEPLOY_MARGINS are the same numbers (the export builds
    to the latter, ``check`` refuses by the former)."""
    pf = PreflightConfig()
    m = DEPLOY_MARGINS
    assert (pf.limit_fraction, pf.position_margin_rad, pf.hand_position_margin_rad, pf.tip_clearance_m,
            pf.flange_clearance_m, pf.arm_link_clearance_m, pf.smoothing_s, pf.hand_period_s) == (
        m.limit_fraction, m.position_margin_rad, m.hand_position_margin_rad, m.tip_clearance_m,
        m.flange_clearance_m, m.arm_link_clearance_m, m.smoothing_s, m.hand_period_s)
    from hardware.safety import ARM_TICK

    assert ARM_TICK == m.arm_period_s
    with pytest.raises(ConfigError, match="export_limit_fraction"):
        PipelineConfig(export_limit_fraction=m.limit_fraction + 0.05)


@pytest.fixture(scope="module")
def out():
    """2 s of the default demo (approach and descent onto the box), ci preset."""
    return retarget(make_default_demo(0), PipelineConfig(preset="ci", duration=2.0, seed=1, refine=False))


def test_the_exported_episode_passes_the_preflight(out):
    r = out.report
    assert r["export"]["deployable"]["ok"], r["export"]["deployable"]["violations"]
    pf = preflight(out.episode, SPEC, config=PreflightConfig())
    assert pf.ok, pf.to_text()
    lo, hi = position_bounds(SPEC)
    assert np.all(out.episode.q >= lo - 1e-9) and np.all(out.episode.q <= hi + 1e-9)


def test_the_export_check_and_the_preflight_flag_the_same_violations(out):
    """A wrist joint spun too fast and the flange pushed to the table: both the export's
    check and the pre-flight name them."""
    ep = out.episode
    q = np.array(ep.q, copy=True)
    j7 = SPEC.joint_names.index("panda_joint7")
    n = q.shape[0]
    ramp = np.clip((np.arange(n) - n // 2) / 40.0, 0.0, 1.0)  # 0.6 rad in 0.2 s: 3 rad/s > 2.61
    q[:, j7] += 0.6 * ramp
    dep = check_deployable(q, ep.dt, SPEC)
    assert not dep.ok and any("velocity: joint panda_joint7" in v for v in dep.violations)
    bad = dataclasses.replace(ep, q=q, qd=np.gradient(q, ep.dt, axis=0))
    pf = preflight(bad, SPEC, config=PreflightConfig())
    names = {(v.check, v.subject) for v in pf.violations}
    assert ("velocity", "joint panda_joint7") in names
    assert dep.peaks["velocity"]["panda_joint7"] == pytest.approx(
        max(abs(v.value) / (v.limit / DEPLOY_MARGINS.limit_fraction) for v in pf.violations
            if (v.check, v.subject) == ("velocity", "joint panda_joint7")), abs=1e-4)  # peaks: 4 decimals
    # the table raised to 3.5 cm under the flange's lowest point
    m = out.prepared.problem.model
    import mujoco

    d = mujoco.MjData(m)
    adr = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, nm)] for nm in SPEC.joint_names]
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    z = []
    for row in ep.q:
        d.qpos[adr] = row
        mujoco.mj_kinematics(m, d)
        z.append(d.site_xpos[sid, 2])
    table = min(z) - 0.035
    dep = check_deployable(ep.q, ep.dt, SPEC, model=m, table_height=table)
    assert any(v.startswith("table_clearance: site flange") for v in dep.violations)
    pf = preflight(dataclasses.replace(ep, table_height=table), SPEC, config=PreflightConfig())
    assert ("table_clearance", "site flange") in {(v.check, v.subject) for v in pf.violations}


def test_limit_smoothing_spreads_a_turn_too_fast_for_the_arm():
    """2.5 rad of panda_joint7 in ~0.5 s (3x its velocity limit): the export's smoothing
    (rounds enough for its bridge to span the episode) ends within the limits."""
    lim = SPEC.limits()
    N, dt = 1134, 0.005
    t = np.arange(N) * dt
    q = np.tile(SPEC.home, (N, 1))
    q[:, 6] = 2.5 / (1.0 + np.exp(-(t - 2.5) / 0.08)) - 1.25
    kw = dict(lower=lim["lower"], upper=lim["upper"], vel=lim["vel"], acc=lim["acc"], jerk=lim["jerk"],
              fraction=0.8, cutoff_hz=8.0, rest_s=0.1)
    _, short = smooth_within_limits(q, dt, **kw)  # the default 25 rounds: not enough
    assert not short.ok
    x, rep = smooth_within_limits(q, dt, **kw, max_rounds=N // 3 + 10)
    assert rep.ok and check_deployable(x, dt, SPEC).ok
