"""CPU rollout backend: full-state copy, determinism, variations batch, nominal execution."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from retarget.problem import RetargetProblem

# --- a small scene: a 3-DoF "palm" with two pinching fingers, a box on a table ----------

BOX_HALF = 0.025  # [m]
TABLE_Z = 0.0


def pinch_spec(timestep: float = 0.01) -> mujoco.MjSpec:
    """Palm on 3 slides (wrist_x/y/z), two fingers on slides (index_j0, thumb_j0) closing
    along y, position servos; a 5 cm box (free joint ``object_free``) on a plane."""
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    w = spec.worldbody
    w.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1], friction=[1.0, 0.005, 0.0001])
    base = w.add_body(name="base", pos=[0, 0, 0.0])
    slide = mujoco.mjtJoint.mjJNT_SLIDE
    b = base
    for name, axis in (("wrist_x", [1, 0, 0]), ("wrist_y", [0, 1, 0]), ("wrist_z", [0, 0, 1])):
        b = b.add_body(name=f"{name}_link")
        b.add_joint(name=name, type=slide, axis=axis, range=[-1, 1], damping=5.0)
        b.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.005], mass=0.2, contype=0, conaffinity=0)
    b.add_site(name="palm", pos=[0, 0, 0])
    b.add_geom(name="palm_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.06, 0.01], pos=[0, 0, 0.01], mass=0.3)
    for fname, side in (("index", 1.0), ("thumb", -1.0)):
        f = b.add_body(name=f"{fname}_link", pos=[0, side * 0.05, -0.035])
        f.add_joint(name=f"{fname}_j0", type=slide, axis=[0, -side, 0], range=[0.0, 0.05], damping=1.0)
        f.add_geom(name=f"{fname}_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.012, 0.005, 0.02],
                   mass=0.05, friction=[1.5, 0.005, 0.0001])
        f.add_site(name=f"{fname}_tip", pos=[0, -side * 0.005, -0.01])
    for j, kp, lo, hi in (("wrist_x", 800, -1, 1), ("wrist_y", 800, -1, 1), ("wrist_z", 800, -1, 1),
                          ("index_j0", 200, 0, 0.05), ("thumb_j0", 200, 0, 0.05)):
        a = spec.add_actuator(name=j, target=j, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp, kv=0.1 * kp ** 0.5 * 4)
        a.ctrllimited = True
        a.ctrlrange = [lo, hi]
    o = w.add_body(name="object", pos=[0.0, 0.0, BOX_HALF])
    o.add_freejoint(name="object_free")
    o.add_geom(name="box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[BOX_HALF] * 3, mass=0.1)
    return spec


JOINTS = ("wrist_x", "wrist_y", "wrist_z", "index_j0", "thumb_j0")
TIPS = ("index_tip", "thumb_tip")


def pinch_problem(n_rows: int = 121, lift: float = 0.08, guidance: bool = True, start_z: float = 0.12) -> RetargetProblem:
    """Reference: descend onto the box, close the fingers, lift it by ``lift`` [m]."""
    spec = pinch_spec()
    m = spec.compile()
    t = np.arange(n_rows) / (n_rows - 1)
    grasp_z = BOX_HALF + 0.04  # palm height with the pads around the box
    z = np.where(t < 0.3, start_z + (grasp_z - start_z) * t / 0.3,
                 np.where(t < 0.5, grasp_z, grasp_z + lift * np.clip((t - 0.5) / 0.3, 0, 1)))
    close = np.clip((t - 0.3) / 0.15, 0, 1) * 0.04  # fingers close to 1 cm inside the box
    q = np.stack([np.zeros(n_rows), np.zeros(n_rows), z, close, close], axis=1)
    obj_z = BOX_HALF + np.where(t < 0.5, 0.0, lift * np.clip((t - 0.5) / 0.3, 0, 1))
    obj = np.zeros((n_rows, 7))
    obj[:, 2] = obj_z
    obj[:, 3] = 1.0
    palm = np.zeros((n_rows, 7))
    palm[:, 2] = z
    palm[:, 3] = 1.0
    flags = np.repeat((t >= 0.4)[:, None], 2, axis=1) if guidance else None
    pts = np.array([[0, BOX_HALF, 0], [0, -BOX_HALF, 0]]) if guidance else None
    return RetargetProblem(
        model=m, spec=spec, ctrl_ref=q, qpos_robot_ref=q, object_ref=obj, palm_ref=palm,
        robot_joint_names=JOINTS, palm_site_name="palm", object_body_name="object",
        object_joint_name="object_free", tip_site_names=TIPS, contact_flags=flags,
        contact_points_obj=pts, name="pinch",
    )


# --- tests ---------------------------------------------------------------------------------

import spider_deploy.config as C  # noqa: E402
from retarget.backends import make_backend  # noqa: E402
from retarget.backends.cpu import CpuBackend  # noqa: E402
from retarget.config import preset  # noqa: E402
from retarget.problem import SimState  # noqa: E402
from retarget.robust import VariationSet  # noqa: E402
from spider_deploy.errors import ConfigError  # noqa: E402


def small_cfg(**kw):
    base = dict(n_samples=8, horizon=0.2, tick=0.1, max_iterations=2, n_threads=2, variations={"n_variations": 3})
    base.update(kw)
    return C.replace(preset("ci"), **base)


def random_controls(backend, problem, seed=0, scale=0.01, start=0):
    rng = np.random.default_rng(seed)
    w = problem.window(start, backend.horizon)
    u = w.ctrl_ref[None] + scale * rng.standard_normal((backend.n_samples, backend.horizon, backend.nu))
    lo, hi = problem.ctrl_range
    return np.clip(u, lo, hi)


def test_rollout_from_copied_state_is_bit_identical():
    p = pinch_problem()
    cfg = small_cfg()
    with CpuBackend(p, cfg) as be:
        # drive into a grasp so contacts and warm-start are non-trivial
        for start in range(0, 60, 20):
            be.set_tick(p.window(start, be.horizon))
            be.step_nominal(p.window(start, be.horizon).ctrl_ref[:20])
        st = be.get_state()
        assert np.any(st.warmstart != 0)
        win = p.window(60, be.horizon)
        be.set_tick(win)
        u = random_controls(be, p, seed=1, start=60)
        a = be.rollout(u, terms=True)
        traj_a = be._state.copy()
        # disturb the backend, then restore the copied state
        be.step_nominal(win.ctrl_ref[:5])
        copied = SimState(st.physics.copy(), st.warmstart.copy(), st.ctrl_history.copy())
        be.reset(copied)
        be.set_tick(win)
        b = be.rollout(u, terms=True)
        np.testing.assert_array_equal(a.costs, b.costs)
        np.testing.assert_array_equal(traj_a, be._state)
        # without the warm-start the same rollout is NOT bit-identical (it is part of the state)
        be.reset(SimState(st.physics, np.zeros_like(st.warmstart), st.ctrl_history))
        c = be.rollout(u)
        assert not np.array_equal(a.costs, c.costs)


def test_nominal_execution_equals_rollout_of_sample_in_nominal_world():
    p = pinch_problem()
    cfg = small_cfg()
    with CpuBackend(p, cfg) as be:
        for start in range(0, 60, 10):  # reach contact
            be.set_tick(p.window(start, be.horizon))
            be.step_nominal(p.window(start, be.horizon).ctrl_ref[:10])
        win = p.window(60, be.horizon)
        be.set_tick(win)
        u = random_controls(be, p, seed=2, start=60)
        be.rollout(u)
        rolled = be._state[3, : be.horizon].copy()  # sample 3, variation 0
        traj = be.step_nominal(u[3])
        nq, nv = p.model.nq, p.model.nv
        np.testing.assert_array_equal(traj.qpos, rolled[:, 1 : 1 + nq])
        np.testing.assert_array_equal(traj.qvel, rolled[:, 1 + nq : 1 + nq + nv])
        assert traj.tip_contact.any() and traj.object_contact_force.max() > 0


def test_determinism_same_inputs_any_thread_count():
    p = pinch_problem()
    outs = []
    for nthread in (0, 1, 2):
        with CpuBackend(p, small_cfg(), nthread=nthread) as be:
            be.set_tick(p.window(30, be.horizon))
            outs.append(be.rollout(random_controls(be, p, seed=3, start=30), guidance_scale=0.7).costs)
    for o in outs[1:]:
        np.testing.assert_array_equal(outs[0], o)


def test_variations_batch_shape_and_effects():
    p = pinch_problem()
    vals = np.array([
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 0, 0, 3],       # latency only
        [3.0, 1, 1, 0, 0, 0],     # heavy object
        [1, 1, 1, 0.01, 0.0, 0],  # start offset 1 cm in x
    ], dtype=float)
    vs = VariationSet(vals)
    with CpuBackend(p, small_cfg(n_samples=6), variations=vs) as be:
        assert be.n_variations == 4
        be.set_tick(p.window(0, be.horizon))
        u = random_controls(be, p, seed=4, scale=0.01)
        res = be.rollout(u, terms=True)
        assert res.costs.shape == (6, 4)
        assert set(res.terms) == {"obj_pos", "obj_rot", "palm_pos", "palm_rot", "joint"}
        assert all(t.shape == (6, 4) for t in res.terms.values())
        st = be._state.reshape(4, 6, be.horizon + 1, -1)
        # latency row: 3 steps of the held (initial) control, then the sample's controls
        assert not np.array_equal(st[1], st[0])
        # offset row: the object starts 1 cm away (it rests untouched at t = 0)
        ox = be.rm.obj_qpos_index[0]
        np.testing.assert_allclose(st[3, :, 0, ox] - st[0, :, 0, ox], 0.01, atol=1e-4)
        assert np.all(res.terms["obj_pos"][:, 3] > res.terms["obj_pos"][:, 0] + 0.005)
        # heavy object is a model-side change: per-row models differ in mass only there
        ob = be.rm.object_body_id
        assert be._models[2].body_mass[ob] == pytest.approx(3 * be._models[0].body_mass[ob])
        assert be._model_list[2 * 6] is be._models[2]


def test_guidance_off_is_bit_identical_to_scene_without_guidance():
    p = pinch_problem(guidance=True)
    q = pinch_problem(guidance=False)
    with CpuBackend(p, small_cfg()) as a, CpuBackend(q, small_cfg()) as b:
        assert a.rm.n_guides == 2 and b.rm.n_guides == 0
        for be in (a, b):
            be.set_tick(p.window(40, be.horizon))
        u = random_controls(a, p, seed=5, start=40)
        np.testing.assert_array_equal(a.rollout(u, guidance_scale=0.0).costs, b.rollout(u).costs)
        assert not np.array_equal(a.rollout(u, guidance_scale=1.0).costs, b.rollout(u).costs)


def test_window_gate_is_ignored_without_guidance_actuators():
    """A window carries the demo's contact flags whether or not the model has guidance
    (presets turn it off; the refinement turns it on for the same problem): a model
    without guidance actuators takes it and rolls out exactly like one whose guidance is
    at 0; a model with guidance needs one gate column per actuator."""
    from retarget.backends.base import guidance_gate

    p = pinch_problem(guidance=True)
    off = C.replace(small_cfg(), guidance={"enabled": False})
    with CpuBackend(p, off) as a, CpuBackend(p, small_cfg()) as b:
        assert a.rm.n_guides == 0 and b.rm.n_guides == 2
        win = p.window(40, a.horizon)
        assert win.guidance_gate.shape == (a.horizon, 2) and win.guidance_gate.any()
        for be in (a, b):
            be.set_tick(win)
        u = random_controls(a, p, seed=5, start=40)
        np.testing.assert_array_equal(a.rollout(u).costs, b.rollout(u, guidance_scale=0.0).costs)
    assert guidance_gate(win, 0, win.horizon).shape == (win.horizon, 0)
    np.testing.assert_array_equal(guidance_gate(win, 2, win.horizon), win.guidance_gate)
    with pytest.raises(ConfigError, match="3 guidance actuators"):
        guidance_gate(win, 3, win.horizon)
    with pytest.raises(ConfigError, match="horizon"):
        guidance_gate(win, 2, win.horizon + 1)


def test_threads_default_to_every_usable_core():
    import os

    from retarget.config import usable_cores

    assert usable_cores() == len(os.sched_getaffinity(0))
    p = pinch_problem()
    with CpuBackend(p, C.replace(small_cfg(), n_threads=None)) as be:
        assert be.n_threads == usable_cores()
    with CpuBackend(p, small_cfg(n_threads=1)) as be:
        assert be.n_threads == 1
    with pytest.raises(ConfigError, match="n_threads"):
        small_cfg(n_threads=-1)


def test_bad_inputs_raise_config_errors():
    p = pinch_problem()
    with make_backend("cpu", p, small_cfg()) as be:
        with pytest.raises(ConfigError, match="before set_tick"):
            be.rollout(np.zeros((be.n_samples, be.horizon, be.nu)))
        be.set_tick(p.window(0, be.horizon))
        with pytest.raises(ConfigError, match="expected shape"):
            be.rollout(np.zeros((be.n_samples + 1, be.horizon, be.nu)))
        with pytest.raises(ConfigError, match="guidance_scale"):
            be.rollout(np.zeros((be.n_samples, be.horizon, be.nu)), guidance_scale=2.0)
        with pytest.raises(ConfigError, match="horizon"):
            be.set_tick(p.window(0, be.horizon + 1))
    with pytest.raises(ConfigError, match="valid"):
        make_backend("nope", p, small_cfg())


def test_diverged_rollouts_score_inf():
    p = pinch_problem()
    vals = np.array([[1, 1, 1, 0, 0, 0], [1, 1, 1e9, 0, 0, 0]], dtype=float)  # absurd servo gain
    with CpuBackend(p, small_cfg(), variations=VariationSet(vals)) as be:
        be.set_tick(p.window(0, be.horizon))
        res = be.rollout(random_controls(be, p, seed=6, scale=0.3))
        assert np.all(np.isfinite(res.costs[:, 0]))
        assert np.all(np.isinf(res.costs[:, 1]))


def test_contact_buffer_overflow_is_reported():
    import dataclasses

    p = pinch_problem()
    with CpuBackend(p, small_cfg()) as be:  # enough memory: grasp the box, no overflow
        for start in range(0, 60, 20):
            be.set_tick(p.window(start, be.horizon))
            be.step_nominal(p.window(start, be.horizon).ctrl_ref[:20])
        be.set_tick(p.window(60, be.horizon))
        assert not be.rollout(random_controls(be, p, start=60)).overflow
        grasped = be.get_state()
    spec = p.spec.copy()
    spec.memory = 12000  # bytes: too small for the constraints of the 12 grasp contacts
    q = dataclasses.replace(p, model=spec.compile(), spec=spec, initial_state=None)
    with CpuBackend(q, small_cfg()) as be:
        be.reset(grasped)
        be.set_tick(q.window(60, be.horizon))
        assert be.rollout(random_controls(be, q, start=60)).overflow
        with pytest.raises(ConfigError, match="overflowed"):
            be.step_nominal(q.window(60, be.horizon).ctrl_ref[:10])


def test_table_force_term_counts_pressing_beyond_the_objects_weight():
    from retarget.backends.base import build_rollout_model

    p = pinch_problem(guidance=False)
    cfg = small_cfg(variations={"n_variations": 1})
    rm = build_rollout_model(p, cfg.cost, None)
    assert rm.table_force_adr >= 0
    assert rm.table_force_allow == pytest.approx(0.1 * 9.81, rel=1e-6)
    # at rest the touch sensor reads the box's weight
    d = mujoco.MjData(rm.model)
    p.initial_state.apply(rm.model, d)
    d.ctrl[rm.robot_actuator_ids] = p.ctrl_ref[0]  # the hand holds above the box
    for _ in range(50):
        mujoco.mj_step(rm.model, d)
    assert d.sensordata[rm.table_force_adr] == pytest.approx(0.981, rel=0.05)
    # pushing the box into the table costs, holding above it does not
    off = C.replace(cfg, cost=C.replace(cfg.cost, table_force=0.0, table_force_over=0.0))
    lin = C.replace(cfg, cost=C.replace(cfg.cost, table_force_over=0.0))
    low = C.replace(cfg, cost=C.replace(cfg.cost, table_force_limit=1.0))  # hinge from 1 N beyond the weight
    costs = {}
    for name, c in (("on", cfg), ("off", off), ("lin", lin), ("low", low)):
        with CpuBackend(p, c) as be:
            be.reset(p.initial_state)
            be.set_tick(p.window(0, be.horizon))
            u = np.repeat(p.ctrl_ref[:1][None], be.n_samples, axis=0).repeat(be.horizon, axis=1)
            u[1, :, 2] = BOX_HALF * 2 - 0.03  # palm driven 3 cm into the box top: presses it down
            costs[name] = be.rollout(u).costs[:, 0]
    extra = costs["on"] - costs["off"]
    assert abs(extra[0]) < 0.005 * 0.2  # the hand hovers: the box settling, < 0.2 N on average
    assert extra[1] > 0.005 * 5.0  # > 5 N beyond the weight, on average over the window
    # the hinge above table_force_limit: a 5 N push costs 0.1/N over a 1 N limit
    hinge = costs["low"] - costs["lin"]
    assert abs(hinge[0]) < 0.1 * 0.2 and hinge[1] > 0.1 * 3.0  # hover: only the settling transient


def test_contact_load_term_counts_the_robots_push_on_the_object_beyond_its_limit():
    """The contact-load cost reads the net robot–object contact force (a MuJoCo contact
    sensor over the robot's subtree, world axes): zero before the grasp, the box's weight
    while it is held up, the push when the grasping hand drives the box into the table;
    only its part above the limit costs."""
    from retarget.backends.base import build_rollout_model

    p = pinch_problem(guidance=False)
    base = small_cfg(variations={"n_variations": 1})
    base = C.replace(base, cost=C.replace(base.cost, table_force=0.0, table_force_over=0.0))
    assert build_rollout_model(p, base.cost, None).contact_load_adr == -1  # off by default: no sensor
    cfg = C.replace(base, cost=C.replace(base.cost, contact_load_over=0.1, contact_load_limit=1.0))
    rm = build_rollout_model(p, cfg.cost, None)
    assert rm.contact_load_adr >= 0 and rm.uses_sensors_on_device
    a = rm.contact_load_adr
    d = mujoco.MjData(rm.model)
    p.initial_state.apply(rm.model, d)
    load = []
    for t in range(len(p.ctrl_ref)):
        d.ctrl[rm.robot_actuator_ids] = p.ctrl_ref[t]
        mujoco.mj_step(rm.model, d)
        load.append(d.sensordata[a:a + 3].copy())
    load = np.array(load)
    assert np.abs(load[:40]).max() < 1e-9  # before the fingers reach the box
    lift = load[75:120]  # the box held up: the robot carries its weight, vertically
    assert abs(np.median(lift[:, 2]) - 0.1 * 9.81) < 0.3 and np.abs(lift[:, :2]).max() < 0.05
    with CpuBackend(p, base) as be:  # the box picked up and held 10 cm above the table
        for start in range(0, 100, 20):
            be.set_tick(p.window(start, be.horizon))
            be.step_nominal(p.window(start, be.horizon).ctrl_ref[:20])
        held = be.get_state()
    costs = {}
    for name, c in (("on", C.replace(cfg, cost=C.replace(cfg.cost, contact_load_limit=0.5))), ("off", base),
                    ("high", C.replace(cfg, cost=C.replace(cfg.cost, contact_load_limit=1000.0)))):
        with CpuBackend(p, c) as be:
            be.reset(held)
            be.set_tick(p.window(100, be.horizon))
            u = np.repeat(p.ctrl_ref[100:101][None], be.n_samples, axis=0).repeat(be.horizon, axis=1)
            u[1, :, 2] -= 0.12  # the wrist 12 cm lower: the held box pressed into the table
            costs[name] = be.rollout(u).costs[:, 0]
    extra = costs["on"] - costs["off"]
    # holding: the weight, 0.98 N, is 0.48 N over the 0.5 N limit at 0.1 per newton
    assert extra[0] == pytest.approx(0.1 * (0.1 * 9.81 - 0.5), abs=0.015)
    assert extra[1] > 2 * extra[0]  # pressing the box down loads the robot more
    np.testing.assert_allclose(costs["high"], costs["off"], atol=1e-12)  # under the limit: free
