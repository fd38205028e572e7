"""MuJoCo Warp backend on the Warp CPU device, against the MuJoCo CPU backend (the reference).

Agreement criteria (MuJoCo Warp computes in float32, MuJoCo in float64), per rollout of
0.2 s (20 steps) from the same committed state with the same controls, for every sample
and variation: ``|cost_warp - cost_cpu| <= RTOL * |cost_cpu| + ATOL`` with RTOL = 1e-3 and
ATOL = 1e-5 (mean per-step cost, ≈ metres of object error: 10 µm absolute); the per-term
diagnostics likewise. Measured on this scene: worst relative error ≈ 1e-5 in free motion,
resting contact, a held grasp and the lift, with and without guidance.

Known limits, measured and pinned down here:

* While the fingers close on the box (impacts, stick-slip), a few rollouts are chaotic:
  float32 vs float64 rounding grows into different outcomes (up to 80 % in a sample's
  return) while the median sample still agrees to 1e-6. That window is tested on the
  fraction of samples that agree (>= 60 %) and on the median.
* A velocity-dependent gain on a tendon that spans two kinematic trees (the guidance
  damping, fingertip ↔ object) is integrated differently by MuJoCo Warp's implicitfast
  (it keeps only the qDeriv entries inside M's sparsity). The tests run the guidance with
  damping 0, where both agree to 1e-5; see ``.notes/warp_constraints.md``.
* Mass variations need the mass-derived constants refreshed (``robust.apply_variation``
  calls ``mj_setConst``): MuJoCo reads ``dof_M0``, which MuJoCo Warp does not have.

The nominal execution agrees to 1e-6 in the joint state over 40 steps of reference
controls; the optimizer, on the same seed, gives the same success and lift within mm.

The Warp CPU kernels of MuJoCo Warp compile once per machine (≈ 2-4 min on 2 cores, then
cached in ``~/.cache/warp`` or ``WARP_CACHE_PATH``); every test here uses one scene, so
the compilation happens once per test session (in the ``compiled`` fixture).
"""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest
import warp as wp

import spider_deploy.config as C
from retarget.backends import warp_kernels as K
from retarget.backends.base import build_rollout_model
from retarget.backends.cpu import CpuBackend
from retarget.backends.warp import (
    PHYSICS_OVERFLOW,
    STATE_SIG,
    BufferSizes,
    DeviceSolver,
    WarpBackend,
    buffer_sizes,
    retarget_batch,
)
from retarget.config import PRESETS, preset
from retarget.optimizer import optimize
from retarget.problem import RetargetProblem, SimState
from retarget.robust import VariationSet
from spider_deploy.errors import ConfigError

RTOL, ATOL = 1e-3, 1e-5
DEVICE = "cpu"
HALF = 0.02  # box half size [m]

wp.config.quiet = True


# --- scene: a palm on three slides, two hinged fingers, a box on a table --------------------


def grip_spec() -> mujoco.MjSpec:
    """Palm on slides ``px, py, pz``; fingers ``left``/``right`` on hinges (y axis) that swing
    their pads toward the box; position servos; a 4 cm box (``box_free``) on a plane."""
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.01
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    w = spec.worldbody
    w.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.05])
    b = w
    for name, axis in (("px", [1, 0, 0]), ("py", [0, 1, 0]), ("pz", [0, 0, 1])):
        b = b.add_body(name=f"{name}_body")
        b.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis, range=[-0.5, 0.5], damping=4.0)
        b.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.004], mass=0.25, contype=0, conaffinity=0)
    b.add_site(name="palm")
    b.add_geom(name="palm_box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.05, 0.008], pos=[0, 0, 0.012], mass=0.2)
    for name, side in (("left", 1.0), ("right", -1.0)):
        f = b.add_body(name=f"{name}_link", pos=[0, side * 0.042, 0])
        f.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[-side, 0, 0], range=[-0.2, 0.6], damping=0.05)
        f.add_geom(name=f"{name}_pad", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -0.045],
                   size=[0.006], mass=0.03, friction=[1.2, 0.005, 0.0001])
        f.add_site(name=f"{name}_tip", pos=[0, 0, -0.045])
    for j, kp, lo, hi in (("px", 600, -0.5, 0.5), ("py", 600, -0.5, 0.5), ("pz", 600, -0.5, 0.5),
                          ("left", 20.0, -0.2, 0.6), ("right", 20.0, -0.2, 0.6)):
        a = spec.add_actuator(name=j, target=j, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp, kv=2 * np.sqrt(kp) * (0.25 if j.startswith("p") else 0.05))
        a.ctrllimited = True
        a.ctrlrange = [lo, hi]
    o = w.add_body(name="box", pos=[0, 0, HALF])
    o.add_freejoint(name="box_free")
    o.add_geom(name="box_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[HALF] * 3, mass=0.15)
    return spec


JOINTS = ("px", "py", "pz", "left", "right")


def grip_problem(n_rows: int = 101, lift: float = 0.06, guidance: bool = True, y0: float = 0.0) -> RetargetProblem:
    """Reference: lower the palm over the box, close the fingers, lift by ``lift`` [m]."""
    spec = grip_spec()
    m = spec.compile()
    t = np.arange(n_rows) / (n_rows - 1)
    top, grasp = 0.11, HALF + 0.035
    up = lift * np.clip((t - 0.6) / 0.3, 0, 1) ** 2 * (3 - 2 * np.clip((t - 0.6) / 0.3, 0, 1))
    z = np.where(t < 0.3, top + (grasp - top) * t / 0.3, grasp) + up
    close = 0.45 * np.clip((t - 0.3) / 0.25, 0, 1)
    y = np.full(n_rows, y0)
    q = np.stack([np.zeros(n_rows), y, z, close, close], axis=1)
    obj = np.zeros((n_rows, 7))
    obj[:, 1] = y0
    obj[:, 2] = HALF + up
    obj[:, 3] = 1.0
    palm = np.zeros((n_rows, 7))
    palm[:, 1], palm[:, 2], palm[:, 3] = y, z, 1.0
    flags = np.repeat((t >= 0.45)[:, None], 2, axis=1) if guidance else None
    pts = np.array([[0, HALF, 0.0], [0, -HALF, 0.0]]) if guidance else None
    qpos0 = m.qpos0.copy()
    qpos0[:5] = q[0]
    qpos0[5:8] = [0, y0, HALF]
    d = mujoco.MjData(m)  # reference fingertips: forward kinematics of the reference joints
    tips = np.empty((n_rows, 2, 3))
    for i in range(n_rows):
        d.qpos[:5] = q[i]
        mujoco.mj_kinematics(m, d)
        tips[i] = [d.site("left_tip").xpos, d.site("right_tip").xpos]
    return RetargetProblem(
        model=m, spec=spec, ctrl_ref=q, qpos_robot_ref=q, object_ref=obj, palm_ref=palm, tip_ref=tips,
        robot_joint_names=JOINTS, palm_site_name="palm", object_body_name="box",
        object_joint_name="box_free", tip_site_names=("left_tip", "right_tip"), contact_flags=flags,
        contact_points_obj=pts, initial_state=SimState.from_qpos(m, qpos0, ctrl=q[0]), name=f"grip{y0:+.2f}",
    )


VARS = VariationSet(np.array([
    [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
    [0.8, 0.8, 1.1, 0.004, -0.003, 2.0],  # light, slippery, stiff, start offset, 2 steps latency
    [1.2, 1.2, 0.9, 0.0, 0.0, 1.0],  # heavy, grippy, soft, 1 step latency
]))


def small_cfg(**kw):
    base = dict(n_samples=6, horizon=0.2, tick=0.1, max_iterations=3, n_threads=1,
                variations={"n_variations": 3},
                guidance={"stiffness": 150.0, "damping_ratio": 0.0, "max_force": 4.0})
    base.update(kw)
    return C.replace(preset("ci"), **base)


def controls(be, p, start, seed=0, scale=(0.003, 0.003, 0.003, 0.02, 0.02)):
    """(S, H, nu) reference controls plus smooth noise (3 knots, linear in between) [m, rad]."""
    rng = np.random.default_rng(seed)
    H, K = be.horizon, 3
    knots = rng.standard_normal((be.n_samples, K, be.nu)) * np.asarray(scale)
    W = np.stack([np.interp(np.arange(H), np.linspace(0, H - 1, K), np.eye(K)[k]) for k in range(K)], axis=1)
    u = p.window(start, H).ctrl_ref[None] + np.einsum("hk,skj->shj", W, knots)
    lo, hi = p.ctrl_range
    return np.clip(u, lo, hi)


def drive(be, p, upto, step=20):
    """Execute the reference controls up to row ``upto`` (nominal world)."""
    for start in range(0, upto, step):
        be.set_tick(p.window(start, be.horizon))
        be.step_nominal(p.window(start, be.horizon).ctrl_ref[:step])


@pytest.fixture(scope="module")
def compiled():
    """Compile MuJoCo Warp's kernels for this scene once; report how long it took."""
    msgs: list[str] = []
    t0 = time.perf_counter()
    with WarpBackend(grip_problem(), small_cfg(), variations=VARS, device=DEVICE, status=msgs.append) as be:
        timings = dict(be.batch.timings)
    timings["total_s"] = time.perf_counter() - t0
    print(f"\nWarp CPU compile/initialisation: {timings}")
    return timings, msgs


def warp(p, cfg=None, **kw):
    kw.setdefault("variations", VARS)
    return WarpBackend(p, cfg or small_cfg(), device=DEVICE, **kw)


def cpu(p, cfg=None, **kw):
    kw.setdefault("variations", VARS)
    return CpuBackend(p, cfg or small_cfg(), **kw)


# --- tests ------------------------------------------------------------------------------------


def test_compilation_is_announced_and_cached(compiled):
    timings, msgs = compiled
    assert any("compiling MuJoCo Warp kernels" in m for m in msgs)
    assert any("kernels ready" in m for m in msgs)
    # a second backend in the same process finds every kernel loaded
    msgs2: list[str] = []
    with warp(grip_problem(), status=msgs2.append) as be:
        assert be.batch.timings["compile_s"] < max(5.0, 0.2 * timings["compile_s"])


def _agreement(wb, cb, p, start, gs, seed):
    """Both backends from the CPU's committed state, same controls: (warp, cpu) results."""
    for be in (wb, cb):
        be.set_tick(p.window(start, be.horizon))
    wb.reset(cb.get_state())
    u = controls(cb, p, start, seed=seed)
    return wb.rollout(u, guidance_scale=gs, terms=True), cb.rollout(u, guidance_scale=gs, terms=True)


@pytest.mark.parametrize("guidance_scale", [0.0, 0.7])
def test_rollout_returns_agree_with_cpu_backend(compiled, guidance_scale):
    p = grip_problem()
    with warp(p) as wb, cpu(p) as cb:
        # approach (box resting), held grasp, lift
        for start in (0, 20, 70, 80):
            while cb.get_state().physics[0] < start * p.dt - 1e-9:  # drive the CPU world there
                row = round(cb.get_state().physics[0] / p.dt)
                cb.set_tick(p.window(row, cb.horizon))
                cb.step_nominal(p.window(row, cb.horizon).ctrl_ref[:10])
            a, b = _agreement(wb, cb, p, start, guidance_scale, seed=start)
            assert a.costs.shape == b.costs.shape == (6, 3)
            assert np.all(np.isfinite(a.costs)) and not a.overflow
            np.testing.assert_allclose(a.costs, b.costs, rtol=RTOL, atol=ATOL, err_msg=f"window {start}")
            for k, v in b.terms.items():
                np.testing.assert_allclose(a.terms[k], v, rtol=RTOL, atol=ATOL, err_msg=f"{k}, window {start}")
            # not vacuous: samples and variations really differ, by far more than the tolerance
            assert np.ptp(b.costs) > 100 * ATOL


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_runs_on_both_backends(compiled, name):
    """Each preset's guidance and variation settings (a shorter window and fewer samples)
    on a problem with contact flags: its windows carry the gate whether or not the preset's
    model has guidance actuators, both backends take them, roll out and execute, and agree
    with guidance at 0."""
    p = grip_problem()
    base = preset(name)
    cfg = C.replace(base, n_samples=4, horizon=0.2, tick=0.1, n_threads=1)
    with warp(p, cfg, variations=None) as wb, cpu(p, cfg, variations=None) as cb:
        assert wb.n_variations == cb.n_variations == base.variations.n_variations
        assert wb.rm.n_guides == cb.rm.n_guides == (2 if base.guidance.enabled else 0)
        a, b = _agreement(wb, cb, p, 50, 0.0, seed=1)
        np.testing.assert_allclose(a.costs, b.costs, rtol=RTOL, atol=ATOL)
        g = wb.rollout(controls(wb, p, 50, seed=2), guidance_scale=0.5)
        assert np.all(np.isfinite(g.costs))
        for be in (wb, cb):
            tr = be.step_nominal(p.window(50, be.horizon).ctrl_ref[:10])
            assert np.all(np.isfinite(tr.qpos))


def test_contact_tip_cost_term_agrees_with_cpu_backend(compiled):
    p = grip_problem()
    cfg = small_cfg(cost={"contact_tip": 3.0})
    with warp(p, cfg) as wb, cpu(p, cfg) as cb:
        drive(cb, p, 70, step=10)
        a, b = _agreement(wb, cb, p, 70, 0.0, seed=7)
        assert "tip" in a.terms and "tip" in b.terms
        assert np.all(b.terms["tip"] > 1e-3)  # the term is on: pads sit off their reference points
        np.testing.assert_allclose(a.terms["tip"], b.terms["tip"], rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(a.costs, b.costs, rtol=RTOL, atol=ATOL)
    with warp(p) as plain:  # weight 0: no term, and the costs do not see it
        plain.set_tick(p.window(70, plain.horizon))
        assert "tip" not in plain.rollout(controls(plain, p, 70), terms=True).terms


def test_contact_load_cost_term_agrees_with_cpu_backend(compiled):
    """The robot–object contact load (a contact sensor, read on the device) costs the same
    on both backends, in the held grasp where it is on."""
    p = grip_problem()
    off = small_cfg(cost={"table_force": 0.0, "table_force_over": 0.0})
    on = small_cfg(cost={"table_force": 0.0, "table_force_over": 0.0, "contact_load_over": 0.5,
                         "contact_load_limit": 0.05})
    res = {}
    for name, cfg in (("on", on), ("off", off)):
        with warp(p, cfg) as wb, cpu(p, cfg) as cb:
            assert (wb.rm.contact_load_adr >= 0) == (cb.rm.contact_load_adr >= 0) == (name == "on")
            drive(cb, p, 80, step=10)
            res[name] = _agreement(wb, cb, p, 80, 0.0, seed=5)
            a, b = res[name]
            np.testing.assert_allclose(a.costs, b.costs, rtol=RTOL, atol=ATOL, err_msg=name)
    # not vacuous: the held box loads the robot beyond 0.05 N in every sample and world
    assert np.all(res["on"][1].costs - res["off"][1].costs > 100 * ATOL)


def test_rollouts_through_the_grasp_onset_agree_in_most_samples(compiled):
    p = grip_problem()
    with warp(p) as wb, cpu(p) as cb:
        drive(cb, p, 40, step=10)
        fracs = []
        for start in (40, 60):
            a, b = _agreement(wb, cb, p, start, 0.0, seed=start)
            ok = np.abs(a.costs - b.costs) <= RTOL * np.abs(b.costs) + ATOL
            fracs.append(ok.mean())
            assert np.median(np.abs(a.costs - b.costs) / b.costs) < RTOL
            drive_to = start + 20
            while round(cb.get_state().physics[0] / p.dt) < drive_to:
                row = round(cb.get_state().physics[0] / p.dt)
                cb.set_tick(p.window(row, cb.horizon))
                cb.step_nominal(p.window(row, cb.horizon).ctrl_ref[:10])
        assert min(fracs) >= 0.6, fracs


def test_nominal_execution_agrees_with_cpu_backend(compiled):
    p = grip_problem()
    with warp(p) as wb, cpu(p) as cb:
        trajs = []
        for be in (wb, cb):
            drive(be, p, 60)  # 60 steps (approach, grasp) executed by each backend on its own
            be.set_tick(p.window(60, be.horizon))
            trajs.append(be.step_nominal(p.window(60, be.horizon).ctrl_ref[:20]))  # the lift
        a, b = trajs
        np.testing.assert_allclose(a.qpos, b.qpos, atol=1e-6)
        np.testing.assert_allclose(a.costs, b.costs, rtol=RTOL, atol=ATOL)
        np.testing.assert_array_equal(a.tip_contact, b.tip_contact)
        assert a.tip_contact.all() and a.object_contact_force.max() > 5.0  # lifting: pads carry the box
        np.testing.assert_allclose(a.object_contact_force, b.object_contact_force, rtol=0.05, atol=0.02)
        np.testing.assert_allclose(a.final_state.ctrl_history, b.final_state.ctrl_history)


def test_restore_is_complete_and_repeatable(compiled):
    p = grip_problem()
    with warp(p) as be:
        drive(be, p, 60)
        st = be.get_state()
        assert np.any(st.warmstart != 0)
        be.set_tick(p.window(60, be.horizon))
        u = controls(be, p, 60, seed=3)
        a = be.rollout(u, terms=True)
        # scribble over every world's state, then roll out again: the graph restores it all
        d = be.batch._d
        for arr in (d.qpos, d.qvel, d.qacc_warmstart, d.act, d.ctrl, d.qfrc_applied, d.time):
            arr.fill_(0.37)
        b = be.rollout(u, terms=True)
        np.testing.assert_array_equal(a.costs, b.costs)
        for k in a.terms:
            np.testing.assert_array_equal(a.terms[k], b.terms[k])
        # a state copied out and back in gives the same rollout ...
        be.step_nominal(u[1, :5])
        be.reset(SimState(st.physics.copy(), st.warmstart.copy(), st.ctrl_history.copy()))
        np.testing.assert_array_equal(be.rollout(u).costs, a.costs)
        # ... and the warm-start is part of it
        be.reset(SimState(st.physics, np.zeros_like(st.warmstart), st.ctrl_history))
        assert not np.array_equal(be.rollout(u).costs, a.costs)


def test_broadcast_layout_is_mujocos_state_layout(compiled):
    """The committed state reaches every world in MuJoCo's own ``mj_getState`` layout."""
    import mujoco_warp as mjw

    p = grip_problem()
    with warp(p) as be:
        drive(be, p, 20)  # box untouched: the start offsets apply
        b = be.batch
        m = b._mjm
        out = wp.zeros((b.nworld, b._nsig), dtype=float, device=DEVICE)
        with wp.ScopedDevice(DEVICE):
            wp.launch(K.broadcast_state, dim=b.nworld,
                      inputs=[b._gv, b.n_variations, b._committed, b._obj_qadr, b._offs, b._offon],
                      outputs=[b._state_all, b._cost, b._terms, b._pending])
            mjw.set_state(b._m, b._d, b._state_all, STATE_SIG, active=b._ones)
            mjw.get_state(b._m, b._d, out, STATE_SIG, active=b._ones)
        host = mujoco.MjData(m)
        be.get_state().apply(m, host)
        host.ctrl[b.rm.robot_actuator_ids] = be.get_state().ctrl_history[-1]
        ref = np.empty(b._nsig)
        mujoco.mj_getState(m, host, ref, STATE_SIG)
        got = out.numpy().astype(float)
        assert b._groups[0].object_free
        ox = b._obj_qadr + 1  # time comes first
        for w in range(b.nworld):
            v = w % b.n_variations
            exp = ref.copy()
            exp[ox: ox + 2] += VARS.values[v, 3:5]
            np.testing.assert_allclose(got[w], exp, rtol=1e-6, atol=2e-6, err_msg=f"world {w}")


def test_variations_are_per_world_model_fields(compiled):
    p = grip_problem()
    with warp(p) as be, cpu(p) as cb:
        b = be.batch
        assert {"body_mass", "body_inertia", "geom_friction", "actuator_gainprm", "actuator_biasprm"} <= set(b.batched_fields)
        ob = b.rm.object_body_id
        mass = b._m.body_mass.numpy()
        assert mass.shape[0] == 3
        np.testing.assert_allclose(mass[:, ob], [cb._models[v].body_mass[ob] for v in range(3)], rtol=1e-6)
        gain = b._m.actuator_gainprm.numpy()
        np.testing.assert_allclose(gain[:, 0, 0], [600, 660, 540], rtol=1e-6)  # kp x (1, 1.1, 0.9)
        be.set_tick(p.window(0, be.horizon))
        res = be.rollout(controls(be, p, 0, seed=9), terms=True)
        # the offset row starts the box 5 mm away (it rests untouched at t = 0)
        assert np.all(res.terms["obj_pos"][:, 1] > res.terms["obj_pos"][:, 0] + 0.003)
        # the latency rows apply the held control first: they differ from the nominal row
        assert not np.allclose(res.terms["palm_pos"][:, 2], res.terms["palm_pos"][:, 0])


def test_overflow_grows_buffers_and_reruns(compiled):
    p = grip_problem()
    msgs: list[str] = []
    with warp(p, sizes=BufferSizes(nconmax=2, njmax=12), status=msgs.append) as tiny, warp(p) as ok:
        for be in (tiny, ok):
            drive(be, p, 40)
            be.set_tick(p.window(40, be.horizon))
        u = controls(ok, p, 40, seed=11)
        a, b = tiny.rollout(u), ok.rollout(u)
        assert tiny.batch.grow_events >= 1
        assert tiny.batch.sizes.njmax > 12 and not a.overflow
        assert any("overflow" in m for m in msgs)
        np.testing.assert_allclose(a.costs, b.costs, rtol=1e-4, atol=1e-6)
    assert PHYSICS_OVERFLOW & int(__import__("mujoco_warp").OverflowType.NEFC)


def test_buffer_sizes_cover_a_closed_grasp():
    p = grip_problem()
    rm = build_rollout_model(p, small_cfg().cost, small_cfg().guidance)
    sz = buffer_sizes(rm, p.palm_site_name)
    m = rm.model
    d = mujoco.MjData(m)
    # a closed grasp on the CPU: fingers squeezed into the box
    q = m.qpos0.copy()
    q[:5] = [0, 0, HALF + 0.035, 0.6, 0.6]
    q[5:8] = [0, 0, HALF]
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    assert d.ncon >= 3
    assert sz.nconmax >= d.ncon and sz.njmax >= d.nefc


def test_bad_inputs_raise_config_errors(compiled):
    p = grip_problem()
    with warp(p) as be:
        with pytest.raises(ConfigError, match="before set_tick"):
            be.rollout(np.zeros((be.n_samples, be.horizon, be.nu)))
        be.set_tick(p.window(0, be.horizon))
        with pytest.raises(ConfigError, match="expected shape"):
            be.rollout(np.zeros((be.n_samples + 1, be.horizon, be.nu)))
        with pytest.raises(ConfigError, match="guidance_scale"):
            be.rollout(np.zeros((be.n_samples, be.horizon, be.nu)), guidance_scale=1.5)
        with pytest.raises(ConfigError, match="horizon"):
            be.set_tick(p.window(0, be.horizon + 1))
    with pytest.raises(ConfigError, match="closed"):
        be.rollout(np.zeros((be.n_samples, be.horizon, be.nu)))


def test_device_solver_settings_reach_the_device_physics_only(compiled):
    """DeviceSolver (the benchmark's speed lever) changes the device model's solver and
    nothing else: a one-iteration cap changes the returns of a held grasp, a tolerance at
    MuJoCo Warp's own float32 floor changes nothing, and the host model keeps its solver."""
    p = grip_problem()
    start = 70  # the box is held: many constraint rows, the Newton loop runs several trips
    out = {}
    for key, solver in (("scene", None), ("floor", DeviceSolver(tolerance=1e-9)), ("cap1", DeviceSolver(iterations=1))):
        with warp(p, solver=solver) as wb:
            drive(wb, p, start)
            wb.set_tick(p.window(start, wb.horizon))
            out[key] = wb.rollout(controls(wb, p, start, seed=3)).costs
            if solver is not None and solver.iterations is not None:
                assert wb.batch._m.opt.iterations == 1
                assert wb.rm.model.opt.iterations == p.model.opt.iterations == 100
    np.testing.assert_array_equal(out["floor"], out["scene"])
    assert np.max(np.abs(out["cap1"] - out["scene"]) / np.abs(out["scene"])) > 1e-4


def test_device_solver_parsing_and_limits():
    s = DeviceSolver.parse("iterations=6, tolerance=1e-4")
    assert (s.iterations, s.tolerance, s.label()) == (6, 1e-4, "it6+tol1e-04")
    assert DeviceSolver.parse("").label() == ""
    for bad, field in (("iterations=0", "iterations"), ("tolerance=0.5", "tolerance"), ("iters=3", "expected"),
                       ("iterations=x", "not a number"), ("iterations=2.5", "not a number")):
        with pytest.raises(ConfigError, match=field):
            DeviceSolver.parse(bad)


def _metrics(res, p):
    obj = res.object_pose
    ref = p.object_ref
    pos = np.linalg.norm(obj[:, :3] - ref[:, :3], axis=1)
    dot = np.abs(np.sum(obj[:, 3:] * ref[:, 3:], axis=1))
    rot = 2 * np.arccos(np.clip(dot, 0, 1))
    lifted = obj[-1, 2] - HALF
    return dict(pos=pos.mean(), rot=rot.mean(), lifted=lifted, max_pos=pos.max())


def test_optimizer_result_agrees_in_metrics(compiled):
    p = grip_problem()
    # nominal world only: with the light, slippery, delayed variation row the worst-case
    # score makes both backends keep the box on the table (a property of this tiny scene)
    cfg = small_cfg(n_samples=16, horizon=0.4, tick=0.2, max_iterations=4, min_iterations=3,
                    variations={"n_variations": 1})
    out = {}
    for name, make in (("warp", warp), ("cpu", cpu)):
        with make(p, cfg, variations=VariationSet.nominal()) as be:
            res = optimize(p, cfg, backend=be)
        out[name] = _metrics(res, p)
        assert all(t.overflow_iterations == 0 for t in res.ticks)
    w, c = out["warp"], out["cpu"]
    for m in (w, c):
        assert m["pos"] < 0.1 and m["rot"] < 0.5  # the paper's success rule
        assert m["lifted"] > 0.04 and m["max_pos"] < 0.03  # strict: lifted 4 of 6 cm, tracked within 3 cm
    assert abs(w["pos"] - c["pos"]) < 2e-3
    assert abs(w["lifted"] - c["lifted"]) < 5e-3


def test_batch_mode_runs_demos_in_one_launch(compiled):
    probs = [grip_problem(y0=0.0), grip_problem(n_rows=81, y0=0.03)]
    cfg = small_cfg(n_samples=8, max_iterations=2, variations={"n_variations": 1})
    results, stats = retarget_batch(probs, cfg, variations=VariationSet.nominal(), device=DEVICE)
    assert len(results) == 2
    n_roll = [sum(t.iterations for t in r.ticks) for r in results]
    # one launch per lockstep iteration: never more than the longer demo's own rollouts
    # plus the other's (they overlap), and fewer than running them one after another
    assert max(n_roll) <= stats["launches"] < sum(n_roll)
    for r, p in zip(results, probs, strict=True):
        assert r.qpos.shape[0] == p.n_rows
        assert _metrics(r, p)["pos"] < 0.1
    # demo 1 really ran at y = 3 cm (its own state, not demo 0's)
    assert abs(results[1].object_pose[0, 1] - 0.03) < 1e-6
    with warp(probs[1], cfg, variations=VariationSet.nominal()) as be:
        single = optimize(probs[1], cfg, backend=be)
    # the same demo alone: same seed, same physics; only the contact order in the shared
    # contact pool differs (float32 rounding), so the outcomes agree closely, not bit for bit
    assert abs(_metrics(single, probs[1])["pos"] - _metrics(results[1], probs[1])["pos"]) < 5e-3


def test_raw_rate_counts_solver_iterations_and_holds_unrandomised_actuators(compiled):
    """benchmarks/warp_raw.py (the utilization reference) and warp_levers.launch_profile on
    the grip scene: solver-iteration statistics are consistent, actuators left out of
    ``random_actuators`` hold their start control, and the launch count splits into the
    part outside the solver loop and one per loop trip."""
    import pathlib
    import sys

    bench = str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks")
    if bench not in sys.path:
        sys.path.insert(0, bench)
    import warp_levers
    import warp_raw

    p = grip_problem(guidance=False)
    m = p.model
    d = mujoco.MjData(m)
    p.initial_state.apply(m, d)
    d.ctrl[:] = p.ctrl_ref[0]
    mujoco.mj_forward(m, d)
    r = warp_raw.measure_raw_rate(m, 4, nsteps=8, steps_per_graph=4, device=DEVICE, mjd=d,
                                  solver_stats=True, random_actuators=[0, 1])
    assert r.overflow == 0 and r.nan_worlds == 0
    assert 0.0 <= r.niter_mean <= r.niter_batch_max_mean <= m.opt.iterations
    assert r.best_steps_per_s >= r.steps_per_s > 0
    assert all(s > 0 for s in r.ctrl_std_end[:2]) and all(s == 0 for s in r.ctrl_std_end[2:])
    prof = warp_levers.launch_profile(m, d, nworld=2, nsteps=2, device=DEVICE)
    assert prof["per_step"] > 10 and prof["iterations"] >= 1 and prof["per_iteration"] >= 1
    assert sum(prof["by_module"].values()) == pytest.approx(prof["per_step"] + prof["per_iteration"] * prof["iterations"])
