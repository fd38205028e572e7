"""Virtual contact guidance: curriculum, elements, and that it actually pulls."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from test_backend_cpu import TIPS, pinch_problem, small_cfg

import spider_deploy.config as C
from retarget.backends.base import build_rollout_model
from retarget.backends.cpu import CpuBackend
from retarget.config import GuidanceConfig
from retarget.guidance import curriculum, release_iteration, schedule
from retarget.robust import VariationSet
from spider_deploy.errors import ConfigError


@pytest.mark.parametrize("shape", ["linear", "cosine", "step"])
@pytest.mark.parametrize("n_iter", [1, 2, 3, 8, 16, 32])
@pytest.mark.parametrize("frac", [0.0, 0.3, 0.5, 1.0])
def test_curriculum_is_off_in_the_last_iteration(shape, n_iter, frac):
    cfg = GuidanceConfig(shape=shape, release_fraction=frac, start=0.8)
    s = schedule(cfg, n_iter)
    assert s.shape == (n_iter,)
    assert s[-1] == 0.0
    assert np.all(np.diff(s) <= 1e-12)  # never increases
    r = release_iteration(cfg, n_iter)
    assert r <= n_iter - 1
    assert np.all(s[r:] == 0.0)
    if r > 0:
        assert s[0] == pytest.approx(0.8)
        assert np.all(s[:r] > 0)


def test_curriculum_values():
    cfg = GuidanceConfig(shape="linear", release_fraction=0.5, start=1.0)
    np.testing.assert_allclose(schedule(cfg, 9), [1, 0.75, 0.5, 0.25, 0, 0, 0, 0, 0])
    cos = GuidanceConfig(shape="cosine", release_fraction=0.5)
    assert curriculum(cos, 2, 9) == pytest.approx(0.5)
    assert release_iteration(GuidanceConfig(enabled=False), 8) == 0
    with pytest.raises(ConfigError):
        GuidanceConfig(start=1.5)


def test_guidance_elements_and_force_law():
    p = pinch_problem()
    cfg = GuidanceConfig(stiffness=500.0, damping=0.0, max_force=1e3)
    rm = build_rollout_model(p, small_cfg().cost, cfg)
    m = rm.model
    assert rm.n_guides == len(TIPS)
    assert m.nu == p.model.nu + len(TIPS)
    d = mujoco.MjData(m)
    p.initial_state.apply(m, d)
    d.ctrl[rm.guide_actuator_ids] = [1.0, 0.0]
    mujoco.mj_forward(m, d)
    tid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, rm.guidance.tendon_names[0])
    L = d.ten_length[tid]
    a0, a1 = rm.guide_actuator_ids
    assert L > 0.01
    assert d.actuator_force[a0] == pytest.approx(-500.0 * L, rel=1e-9)  # tension
    assert d.actuator_force[a1] == 0.0
    # with a rest length the pull is -k_p (L - L0) and never pushes
    rm0 = build_rollout_model(p, small_cfg().cost, GuidanceConfig(stiffness=500.0, damping=0.0, max_force=1e3,
                                                                   rest_length=0.01))
    d0 = mujoco.MjData(rm0.model)
    p.initial_state.apply(rm0.model, d0)
    d0.ctrl[rm0.guide_actuator_ids] = 1.0
    mujoco.mj_forward(rm0.model, d0)
    assert d0.actuator_force[rm0.guide_actuator_ids[0]] == pytest.approx(-500.0 * (L - 0.01), rel=1e-9)
    rm1 = build_rollout_model(p, small_cfg().cost, GuidanceConfig(stiffness=500.0, max_force=1e3, rest_length=1.0))
    d1 = mujoco.MjData(rm1.model)
    p.initial_state.apply(rm1.model, d1)
    d1.ctrl[rm1.guide_actuator_ids] = 1.0
    mujoco.mj_forward(rm1.model, d1)
    np.testing.assert_array_equal(d1.actuator_force[rm1.guide_actuator_ids], 0.0)  # L < L0: no push
    # the force is clipped to max_force
    rm2 = build_rollout_model(p, small_cfg().cost, GuidanceConfig(stiffness=1e5, max_force=7.0))
    d2 = mujoco.MjData(rm2.model)
    p.initial_state.apply(rm2.model, d2)
    d2.ctrl[rm2.guide_actuator_ids] = 1.0
    mujoco.mj_forward(rm2.model, d2)
    np.testing.assert_allclose(d2.actuator_force[rm2.guide_actuator_ids], -7.0)


def test_guidance_pulls_fingertip_to_its_contact_point():
    """Fingers commanded open: with guidance on, each fingertip is pulled toward its
    contact point on the box (and the box toward it); off, nothing moves."""
    p = pinch_problem()
    cfg = C.replace(small_cfg(n_samples=2), guidance={"stiffness": 400.0, "max_force": 15.0})
    with CpuBackend(p, cfg, variations=VariationSet.nominal()) as be:
        start = 40  # palm lowered around the box, contact flags on
        for s in range(0, start, 10):
            be.set_tick(p.window(s, be.horizon))
            be.step_nominal(p.window(s, be.horizon).ctrl_ref[:10])
        win = p.window(start, be.horizon)
        be.set_tick(win)
        u = np.repeat(win.ctrl_ref[None], 2, axis=0)
        u[:, :, 3:] = 0.0  # fingers open
        dist = {}
        for g in (0.0, 1.0):
            be.rollout(u, guidance_scale=g)
            m, d = be.rm.model, mujoco.MjData(be.rm.model)
            mujoco.mj_setState(m, d, be._state[0, be.horizon - 1], mujoco.mjtState.mjSTATE_FULLPHYSICS)
            mujoco.mj_forward(m, d)
            tid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, n) for n in be.rm.guidance.tendon_names]
            dist[g] = d.ten_length[tid].copy()
        assert np.all(dist[1.0] < dist[0.0] - 0.005), dist


def test_guidance_gains_scale_with_the_object_mass():
    cfg = GuidanceConfig(force_weight_ratio=2.0, saturation_length=0.01, damping_ratio=1.0)
    kp, kd, f = cfg.gains(0.5, 10.0)
    assert f == pytest.approx(10.0) and kp == pytest.approx(1000.0)
    assert kd == pytest.approx(2.0 * np.sqrt(1000.0 * 0.5))
    assert GuidanceConfig(max_force=7.0, stiffness=100.0, damping=3.0).gains(0.5) == (100.0, 3.0, 7.0)
    with pytest.raises(ConfigError):
        cfg.gains(0.0)
    p = pinch_problem()  # 0.1 kg box: F_max = 2.5 · 0.1 · 9.81
    rm = build_rollout_model(p, small_cfg().cost, GuidanceConfig())
    np.testing.assert_allclose(rm.model.actuator_forcerange[rm.guide_actuator_ids, 0], -2.5 * 0.1 * 9.81)


def test_a_guided_tick_cannot_stop_before_the_guidance_is_released():
    """The early stop fires from min_iterations on, and with guidance only once it is off:
    the cpu preset's first pass (no guidance) can stop after 6 of 12, its refinement
    (guidance released at 0.75) after 9."""
    from retarget.config import preset
    from retarget.physics_stage import least_iterations_per_tick, refinement_config

    cpu = preset("cpu")
    assert least_iterations_per_tick(cpu, guided=True) == 6  # guidance off in the preset
    ref = refinement_config(cpu, 2.0)
    assert ref.guidance.enabled and ref.guidance.release_fraction == pytest.approx(0.75)
    assert least_iterations_per_tick(ref, guided=True) == 9
    assert least_iterations_per_tick(ref, guided=False) == 6  # a scene without guidance actuators
    assert not refinement_config(cpu, 0.0).guidance.enabled


def test_the_refinement_estimate_counts_the_iterations_it_must_run():
    """plan_refinement's estimate: the stretch's share of the first pass's time, times the
    refinement's least iterations per tick over the first pass's; with a budget below it the
    refinement is not attempted."""
    from types import SimpleNamespace

    from retarget.config import preset
    from retarget.physics_stage import plan_refinement

    cpu = preset("cpu")
    problem = SimpleNamespace(dt=0.01, n_rows=1000, has_guidance_inputs=True)

    def first():
        return SimpleNamespace(feasibility=SimpleNamespace(divergent_segments=[(2.0, 4.0)]), refinement={})

    f = first()
    assert plan_refinement(problem, f, cpu, 100.0, refine_budget_s=1.0, first_iterations_per_tick=6.0) is None
    rows = f.refinement["rows"]
    assert rows == [200 - 40, 400 + 80]  # one 0.4 s tick before, two after
    share = (rows[1] - rows[0]) / 1000
    assert f.refinement["estimate_iteration_factor"] == pytest.approx(9 / 6)
    assert f.refinement["estimate_s"] == pytest.approx(100.0 * share * 9 / 6)
    assert "attempted" not in f.refinement
    f = first()  # a first pass that ran more iterations per tick than the floor: no scaling
    plan_refinement(problem, f, cpu, 100.0, refine_budget_s=1.0, first_iterations_per_tick=10.0)
    assert f.refinement["estimate_s"] == pytest.approx(100.0 * share)
