"""Where the MuJoCo Warp time goes on the retargeting scene: one lever at a time.

Subcommands (problem file from ``benchmarks/retarget_speed.py prepare``)::

    # MuJoCo CPU (any machine): which collision pairs ever pass a bounding-sphere
    # broadphase or touch, and the solver's iteration counts (float64 and at the float32
    # tolerance MuJoCo Warp uses), from the demo's start and from a held grasp
    python benchmarks/warp_levers.py pairs --problem .whl/bench2/dexmv.npz

    # CPU backend vs Warp backend (Warp CPU device) returns on the problem's own scene
    python benchmarks/warp_levers.py agree --problem .whl/bench2/dexmv.npz

    # MuJoCo CPU: a saved plan (retarget_speed.py run --save-dir) replayed under each
    # variant against the scene's own physics: does the lever change what the plan does?
    python benchmarks/warp_levers.py replay --problem .whl/bench3/dexmv.npz \\
        --plan plans/paper16.npz --variants iter4,iter6,iter8,tol4,tol3

    # MuJoCo Warp (GPU, or the Warp CPU device): raw steps/s and solver iterations of each
    # variant of the rollout scene, same start states and random position targets
    python benchmarks/warp_levers.py raw --problem .whl/bench2/dexmv.npz --nworld 1024 4096 \\
        --variants baseline,implicit,iter30,ls10,arm_self_off,pyramidal,no_guidance,no_contact

Variants (``--variants``; ``+`` combines, e.g. ``implicit+arm_self_off``):

``baseline``      the pipeline's rollout scene as built (``scene.SCENE_*`` settings, guidance
                  tendons, the backend's buffers)
``implicit``, ``implicitfast``  that integrator (the scene's own: ``scene.SCENE_INTEGRATOR``)
``iterN``, ``lsN``  solver iterations / line-search iterations capped at N (MuJoCo's
                  defaults: 100 / 50)
``tolE``          solver tolerance 10^-E (MuJoCo Warp raises anything below 1e-6 to 1e-6)
``cg``            CG solver instead of Newton
``pyramidal``     pyramidal cone, impratio 1 (the pre-grasp-fix physics; information only)
``pyr``, ``impN``   pyramidal cone alone / impratio N alone (what of the two costs what)
``no_guidance``   without the four guidance tendons and actuators
``arm_self_off``  every arm link excluded from contact with every other robot body
                  (arm-arm, arm-hand pairs: none passes the broadphase in ``pairs``; only
                  the broadphase kernel gets shorter)
``no_sensor``     sensors disabled (what the Warp backend now does on the device: its
                  cost kernels read poses directly; physics unchanged)
``no_contact``    contacts disabled (lower bound: smooth dynamics + integrator only)
``buffers2``      nconmax and njmax doubled
``spgN``          N steps per graph launch instead of 160

Imports only numpy, mujoco, mujoco_warp, warp and the project's pure-numpy modules.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import pathlib
import sys
import time
from collections.abc import Sequence

import mujoco
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

__all__ = ["launch_profile", "main", "pair_activity", "start_states", "variant_problem"]

_INTEGRATORS = {"implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
                "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}


def _category(m: mujoco.MjModel, rm, g: int) -> str:
    if g in set(int(x) for x in rm.object_geom_ids):
        return "object"
    b = int(m.geom_bodyid[g])
    if b == 0:
        return "table"
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
    if "_link" in name:
        return "arm"
    return "hand"


def variant_problem(problem, levers: Sequence[str]):
    """``problem`` with the spec-level levers applied (integrator, solver, cone, excludes)."""
    spec = problem.spec.copy()
    o = spec.option
    for lv in levers:
        if lv in _INTEGRATORS:
            o.integrator = _INTEGRATORS[lv]
        elif lv.startswith("iter"):
            o.iterations = int(lv[4:])
        elif lv.startswith("ls"):
            o.ls_iterations = int(lv[2:])
        elif lv.startswith("tol"):
            o.tolerance = 10.0 ** -int(lv[3:])
        elif lv == "cg":
            o.solver = mujoco.mjtSolver.mjSOL_CG
        elif lv == "pyramidal":
            o.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
            o.impratio = 1.0
        elif lv == "pyr":
            o.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
        elif lv.startswith("imp"):
            o.impratio = float(lv[3:])
        elif lv == "no_sensor":
            o.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        elif lv == "no_contact":
            o.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        elif lv == "arm_self_off":
            arm = [b.name for b in spec.bodies if "_link" in b.name]
            robot = [b.name for b in spec.bodies if b.name and b.name != problem.object_body_name
                     and b.name != "world"]
            for i, a in enumerate(arm):
                for b in robot:
                    if b != a and (b not in arm or arm.index(b) > i):
                        spec.add_exclude(bodyname1=a, bodyname2=b)
        else:
            raise SystemExit(f"unknown lever {lv!r}")
    model = spec.compile()
    return dataclasses.replace(problem, spec=spec, model=model)


def start_states(problem, rm, grasp_time: float = 2.5) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Start points ``name -> (full-physics state, ctrl (nu,))``: the demo's start, and the
    state after ``grasp_time`` [s] of the reference controls (guidance off; a held grasp on
    the DexMV demo), each with the reference control of that instant."""
    m = rm.model
    d = mujoco.MjData(m)
    problem.initial_state.apply(m, d)
    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    x = np.empty(mujoco.mj_stateSize(m, spec))
    u = np.zeros(m.nu)
    u[rm.robot_actuator_ids] = problem.ctrl_ref[0]
    mujoco.mj_getState(m, d, x, spec)
    out = {"start": (x.copy(), u.copy())}
    n = min(int(round(grasp_time / problem.dt)), problem.ctrl_ref.shape[0])
    for i in range(n):
        d.ctrl[:] = 0.0
        d.ctrl[rm.robot_actuator_ids] = problem.ctrl_ref[i]
        mujoco.mj_step(m, d)
    mujoco.mj_getState(m, d, x, spec)
    u[rm.robot_actuator_ids] = problem.ctrl_ref[n - 1]
    out["grasp"] = (x.copy(), u.copy())
    return out


def _walk(m, rm, ctrl0: np.ndarray, n: int, T: int, std: float, seed: int) -> np.ndarray:
    """(n, T, nu) mean-reverting random position targets around ctrl0 (as warp_raw)."""
    rng = np.random.default_rng(seed)
    lo = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 0], -1.0)
    hi = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 1], 1.0)
    half = 0.5 * (hi - lo)
    u = np.empty((n, T, m.nu))
    c = np.repeat(ctrl0[None], n, axis=0)
    robot = np.zeros(m.nu, bool)
    robot[rm.robot_actuator_ids] = True
    for t in range(T):
        step = std * half * rng.normal(size=(n, m.nu))
        c = np.clip(c + 0.1 * (ctrl0 - c) + step, lo, hi)
        c[:, ~robot] = ctrl0[~robot]
        u[:, t] = c
    return u


def pair_activity(problem, rm, states: dict[str, tuple[np.ndarray, np.ndarray]], *, n: int = 64, T: int = 160,
                  std: float = 0.05, seed: int = 0, tolerance: float = 1e-6) -> dict:
    """MuJoCo CPU statistics of the rollout scene from each start state under random
    position targets (guidance actuators held at 0): per candidate collision pair (MuJoCo
    Warp's filtered NXN list) the fraction of analysed steps in which it passes MuJoCo
    Warp's broadphase filters (bounding spheres, then oriented boxes on the 6 face axes:
    these go to the narrowphase, box-box and anything with a mesh through GJK/EPA) and its
    contacts per step; per step the solver iterations (at ``tolerance``)."""
    import mujoco.rollout
    import mujoco_warp as mjw
    import warp as wp

    m = rm.model
    with wp.ScopedDevice("cpu"):
        mw = mjw.put_model(m)
    pairs = np.asarray(mw.nxn_geom_pair_filtered.numpy(), int).reshape(-1, 2)
    cats = [tuple(sorted((_category(m, rm, a), _category(m, rm, b)))) for a, b in pairs]
    m.opt.tolerance = tolerance
    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d = mujoco.MjData(m)
    res = {"pairs": pairs.tolist(), "categories": cats}
    for name, (x0, ctrl0) in states.items():
        u = _walk(m, rm, ctrl0, n, T, std, seed)
        init = np.repeat(x0[None], n, axis=0)
        state, _ = mujoco.rollout.rollout(m, d, init, u, nstep=T)
        near = np.zeros(len(pairs))
        touch = np.zeros(len(pairs))
        niter = []
        ncon = []
        idx = {(int(a), int(b)): k for k, (a, b) in enumerate(pairs)}
        sub = range(0, T, 4)
        for r in range(n):
            for t in sub:
                mujoco.mj_setState(m, d, state[r, t], spec)
                d.ctrl[:] = u[r, t]
                mujoco.mj_forward(m, d)
                niter.append(int(d.solver_niter[0]))
                ncon.append(int(d.ncon))
                near += _broadphase_pass(m, d, pairs)
                for g1, g2 in d.contact.geom[: d.ncon]:
                    k = idx.get((int(min(g1, g2)), int(max(g1, g2))))
                    if k is not None:
                        touch[k] += 1
        ns = n * len(sub)
        niter = np.array(niter)
        res[name] = {
            "near_frac": (near / ns).tolist(), "touch_frac": (touch / ns).tolist(),
            "niter_mean": float(niter.mean()), "niter_p99": float(np.percentile(niter, 99)),
            "niter_max": int(niter.max()), "niter_hist": np.bincount(niter).tolist(),
            "ncon_mean": float(np.mean(ncon)), "samples": ns,
            "obj_lift_end_mean": float(np.mean(state[:, -1, rm.obj_qpos_index[2]] - x0[rm.obj_qpos_index[2]])),
        }
    return res


def _broadphase_pass(m: mujoco.MjModel, d: mujoco.MjData, pairs: np.ndarray) -> np.ndarray:
    """(P,) bool: pair passes MuJoCo Warp's default broadphase filters (bounding spheres,
    then oriented bounding boxes on the 6 face axes; planes have no finite bound and pass)."""
    g1, g2 = pairs[:, 0], pairs[:, 1]
    margin = m.geom_margin[g1] + m.geom_margin[g2]
    ok = np.linalg.norm(d.geom_xpos[g1] - d.geom_xpos[g2], axis=1) < m.geom_rbound[g1] + m.geom_rbound[g2] + margin
    R1 = d.geom_xmat[g1].reshape(-1, 3, 3)
    R2 = d.geom_xmat[g2].reshape(-1, 3, 3)
    c1 = np.einsum("pij,pj->pi", R1, m.geom_aabb[g1, :3]) + d.geom_xpos[g1]
    c2 = np.einsum("pij,pj->pi", R2, m.geom_aabb[g2, :3]) + d.geom_xpos[g2]
    s1, s2 = m.geom_aabb[g1, 3:], m.geom_aabb[g2, 3:]
    axes = np.concatenate([R1, R2], axis=2)  # (P, 3, 6): columns are the face normals
    for a in range(6):
        n = axes[:, :, a]
        r1 = np.abs(s1 * np.einsum("pik,pi->pk", R1, n)).sum(axis=1)
        r2 = np.abs(s2 * np.einsum("pik,pi->pk", R2, n)).sum(axis=1)
        sep = np.abs(np.einsum("pi,pi->p", c2 - c1, n))
        ok &= ~(r1 + r2 + margin < sep)
    plane = (m.geom_type[g1] == mujoco.mjtGeom.mjGEOM_PLANE) | (m.geom_type[g2] == mujoco.mjtGeom.mjGEOM_PLANE)
    return ok | plane


def _expected_batch_max(hist: Sequence[int], nworld: int) -> float:
    """E[max of nworld iid draws] of the iteration histogram (capture_while runs the batch
    until its slowest world converges)."""
    h = np.asarray(hist, float)
    cdf = np.cumsum(h) / h.sum()
    k = np.arange(h.size)
    pmf_max = np.diff(np.concatenate([[0.0], cdf ** nworld]))
    return float(np.sum(k * pmf_max))


def launch_profile(mjm: mujoco.MjModel, mjd: mujoco.MjData, *, nworld: int = 4, nsteps: int = 3,
                   device: str = "cpu", nconmax: int | None = None, njmax: int | None = None) -> dict:
    """Kernel launches of one ``mujoco_warp.step`` (eager, no graph), the quantity that
    bounds a small batch on a GPU (every launch is a graph node with a few µs of latency).

    Returns ``{"per_step": launches per step outside the solver loop, "per_iteration":
    launches per solver iteration, "iterations": solver loop trips per step (the
    batch's slowest world), "by_module": {module: launches per step}}``, means over
    ``nsteps`` steps from ``mjd``.
    """
    import mujoco_warp as mjw
    import warp as wp

    counts: collections.Counter = collections.Counter()
    state = {"in_loop": 0, "loop_launches": 0, "trips": 0}
    orig_launch, orig_tiled, orig_while = wp.launch, wp.launch_tiled, wp.capture_while

    def _key(kernel) -> str:
        mod = getattr(getattr(kernel, "module", None), "name", "") or ""
        return mod.split("__locals__")[0].replace("mujoco_warp._src.", "")

    def launch(kernel, *a, **kw):
        counts[_key(kernel)] += 1
        if state["in_loop"]:
            state["loop_launches"] += 1
        return orig_launch(kernel, *a, **kw)

    def launch_tiled(kernel, *a, **kw):
        counts[_key(kernel)] += 1
        if state["in_loop"]:
            state["loop_launches"] += 1
        return orig_tiled(kernel, *a, **kw)

    def capture_while(cond, while_body, **kw):
        def body(**k2):
            state["trips"] += 1
            state["in_loop"] += 1
            try:
                return while_body(**k2)
            finally:
                state["in_loop"] -= 1
        return orig_while(cond, body, **kw)

    with wp.ScopedDevice(device):
        m = mjw.put_model(mjm)
        m.opt.warn_overflow = 0
        d = mjw.put_data(mjm, mjd, nworld=nworld, nconmax=nconmax, njmax=njmax)
        mjw.step(m, d)  # compile / load outside the count
        wp.synchronize()
        wp.launch, wp.launch_tiled, wp.capture_while = launch, launch_tiled, capture_while
        try:
            counts.clear()
            for _ in range(nsteps):
                mjw.step(m, d)
            wp.synchronize()
        finally:
            wp.launch, wp.launch_tiled, wp.capture_while = orig_launch, orig_tiled, orig_while
    total = sum(counts.values())
    trips = state["trips"]
    per_iter = state["loop_launches"] / trips if trips else 0.0
    return {"per_step": (total - state["loop_launches"]) / nsteps, "per_iteration": per_iter,
            "iterations": trips / nsteps,
            "by_module": {k: v / nsteps for k, v in counts.most_common()}}


def _cmd_pairs(args) -> int:
    from retarget_speed import load_problem

    from retarget.backends.base import build_rollout_model
    from retarget.config import preset

    prob, _, _ = load_problem(args.problem)
    cfg = preset("paper")
    rm = build_rollout_model(prob, cfg.cost, cfg.guidance)
    m = rm.model
    states = start_states(prob, rm)
    t0 = time.perf_counter()
    res = pair_activity(prob, rm, states, n=args.samples, T=args.steps, std=args.std, tolerance=args.tolerance)
    print(f"rollout scene: nv {m.nv}, ngeom {m.ngeom}, {len(res['pairs'])} candidate pairs (filtered NXN); "
          f"{args.samples} rollouts x {args.steps} steps of random targets per start, "
          f"every 4th step analysed ({time.perf_counter() - t0:.0f} s)")
    by = collections.defaultdict(list)
    for k, c in enumerate(res["categories"]):
        by[c].append(k)
    names = list(states)
    print("| pair category | pairs | " + " | ".join(f"{s}: pairs ever past broadphase / ever touching, past broadphase per step"
                                            for s in names) + " |")
    print("|---|---|" + "---|" * len(names))
    for c, ks in sorted(by.items()):
        cells = []
        for s in names:
            nf = np.array(res[s]["near_frac"])[ks]
            tf = np.array(res[s]["touch_frac"])[ks]
            cells.append(f"{int(np.sum(nf > 0))} / {int(np.sum(tf > 0))}, {nf.sum():.1f}")
        print(f"| {c[0]}-{c[1]} | {len(ks)} | " + " | ".join(cells) + " |")
    for s in names:
        r = res[s]
        print(f"{s}: contacts/step {r['ncon_mean']:.1f}; solver iterations (tol {args.tolerance:g}) mean "
              f"{r['niter_mean']:.1f}, p99 {r['niter_p99']:.0f}, max {r['niter_max']}; expected slowest of "
              f"1024 worlds {_expected_batch_max(r['niter_hist'], 1024):.1f}, of 4096 "
              f"{_expected_batch_max(r['niter_hist'], 4096):.1f}; object lift at the end {100 * r['obj_lift_end_mean']:.1f} cm")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f)
    return 0


def _cmd_raw(args) -> int:
    import warp as wp
    import warp_raw
    from retarget_speed import load_problem

    import spider_deploy.config as C
    from retarget.backends.base import build_rollout_model
    from retarget.backends.warp import buffer_sizes
    from retarget.config import preset

    wp.config.quiet = True
    prob0, _, _ = load_problem(args.problem)
    cfg = preset("paper")
    rows = []
    print("| variant | start | worlds | k steps/s (best launch) | solver iters mean / batch max per step | contacts/world | "
          "nefc max | nconmax/njmax | overflow | compile+capture s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for var in args.variants.split(","):
        levers = [x for x in var.split("+") if x and x != "baseline"]
        spec_levers = [x for x in levers if not x.startswith(("spg", "buffers")) and x != "no_guidance"]
        prob = variant_problem(prob0, spec_levers)
        gcfg = C.replace(cfg.guidance, enabled=False) if "no_guidance" in levers else cfg.guidance
        rm = build_rollout_model(prob, cfg.cost, gcfg)
        sz = buffer_sizes(rm, prob.palm_site_name)
        k = 2 if "buffers2" in levers else 1
        spg = next((int(x[3:]) for x in levers if x.startswith("spg")), args.steps_per_graph)
        states = start_states(prob, rm)
        for sname in args.starts:
            x0, u0 = states[sname]
            mjd = mujoco.MjData(rm.model)
            mujoco.mj_setState(rm.model, mjd, x0, int(mujoco.mjtState.mjSTATE_FULLPHYSICS))
            mjd.ctrl[:] = u0
            mujoco.mj_forward(rm.model, mjd)
            for nw in args.nworld:
                r = warp_raw.measure_raw_rate(rm.model, nw, nsteps=args.nsteps, steps_per_graph=spg,
                                              device=args.device, nconmax=k * sz.nconmax, njmax=k * sz.njmax,
                                              ctrl_std=args.std, mjd=mjd, solver_stats=True,
                                              random_actuators=rm.robot_actuator_ids)
                rec = dict(variant=var, start=sname, **dataclasses.asdict(r))
                rows.append(rec)
                print(f"| {var} | {sname} | {nw} | {r.steps_per_s / 1e3:.1f} ({r.best_steps_per_s / 1e3:.1f}) | {r.niter_mean:.1f} / "
                      f"{r.niter_batch_max_mean:.1f} | {r.max_nacon / nw:.1f} | {r.max_nefc} | "
                      f"{r.naconmax // nw}/{r.njmax} | {r.overflow} | {r.compile_s + r.capture_s:.0f} |", flush=True)
    print(f"device: {rows[0]['device'] if rows else '?'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


def _cmd_launches(args) -> int:
    from retarget_speed import load_problem

    import spider_deploy.config as C
    from retarget.backends.base import build_rollout_model
    from retarget.backends.warp import buffer_sizes
    from retarget.config import preset

    prob0, _, _ = load_problem(args.problem)
    cfg = preset("paper")
    out = {}
    print("| variant | start | launches per step outside the solver loop | per solver iteration | "
          "solver loop trips per step | top modules (launches per step) |")
    print("|---|---|---|---|---|---|")
    for var in args.variants.split(","):
        levers = [x for x in var.split("+") if x and x != "baseline"]
        prob = variant_problem(prob0, [x for x in levers if x != "no_guidance"])
        gcfg = C.replace(cfg.guidance, enabled=False) if "no_guidance" in levers else cfg.guidance
        rm = build_rollout_model(prob, cfg.cost, gcfg)
        sz = buffer_sizes(rm, prob.palm_site_name)
        for sname, (x0, u0) in start_states(prob, rm).items():
            if sname not in args.starts:
                continue
            mjd = mujoco.MjData(rm.model)
            mujoco.mj_setState(rm.model, mjd, x0, int(mujoco.mjtState.mjSTATE_FULLPHYSICS))
            mjd.ctrl[:] = u0
            mujoco.mj_forward(rm.model, mjd)
            r = launch_profile(rm.model, mjd, nworld=args.nworld, device=args.device,
                               nconmax=sz.nconmax, njmax=sz.njmax)
            out[f"{var}/{sname}"] = r
            top = ", ".join(f"{k} {v:.0f}" for k, v in list(r["by_module"].items())[:6])
            print(f"| {var} | {sname} | {r['per_step']:.0f} | {r['per_iteration']:.0f} | {r['iterations']:.1f} | {top} |",
                  flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def _cmd_agree(args) -> int:
    """CPU backend vs Warp backend returns on the problem's own scene, from the demo's start
    and from a held grasp, guidance off and at full strength."""
    from retarget_speed import load_problem

    import spider_deploy.config as C
    from retarget.backends.cpu import CpuBackend
    from retarget.backends.warp import WarpBackend
    from retarget.config import preset
    from retarget.problem import SimState
    from retarget.robust import VariationSet

    p, _, _ = load_problem(args.problem)
    S = args.samples
    cfg = C.replace(preset("paper"), n_samples=S, horizon=args.horizon, tick=0.1, variations={"n_variations": 1},
                    n_threads=1)
    vs = VariationSet(np.array([[1.0, 1.0, 1.0, 0.0, 0.0, 0.0]]))
    m = p.model
    d = mujoco.MjData(m)
    p.initial_state.apply(m, d)
    n = int(round(2.5 / p.dt))
    for i in range(n):
        d.ctrl[:] = p.ctrl_ref[i]
        mujoco.mj_step(m, d)
    starts = {"start": (p.initial_state, 0), "grasp": (SimState.from_data(m, d, p.ctrl_ref[n - 1:n]), n)}
    rng = np.random.default_rng(args.seed)
    lo, hi = p.ctrl_range
    sig = np.array([0.01 if nm.startswith(("panda", "fr3")) else 0.05 for nm in p.actuator_names])
    print(f"{args.problem}: {mujoco.mjtIntegrator(m.opt.integrator).name}, {mujoco.mjtCone(m.opt.cone).name}, "
          f"impratio {m.opt.impratio:g}; {S} samples x {args.horizon} s")
    print("| start | guidance | relative return difference, median / max |")
    print("|---|---|---|")
    with CpuBackend(p, cfg, variations=vs) as cb, WarpBackend(p, cfg, variations=vs, device=args.device) as wb:
        H = cb.horizon
        for name, (st, row) in starts.items():
            win = p.window(row, H)
            for be in (cb, wb):
                be.reset(st)
                be.set_tick(win)
            u = np.clip(win.ctrl_ref[None] + rng.normal(size=(S, 1, p.nu)) * sig, lo, hi)
            u = np.broadcast_to(u, (S, H, p.nu)).copy()
            for gs in (0.0, 1.0):
                rc, rw = cb.rollout(u, guidance_scale=gs), wb.rollout(u, guidance_scale=gs)
                rel = np.abs(rw.costs - rc.costs) / np.maximum(np.abs(rc.costs), 1e-12)
                print(f"| {name} | {gs:g} | {np.median(rel):.1e} / {rel.max():.1e} |", flush=True)
    return 0


def _cmd_replay(args) -> int:
    """A plan's MuJoCo CPU replay under each variant vs under the scene's own physics."""
    from retarget_speed import load_problem

    from retarget.evaluate import evaluate_tracking
    from retarget.feasibility import replay

    prob, ev, _ = load_problem(args.problem)
    z = np.load(args.plan, allow_pickle=False)
    if str(z["format"]) != "spider-bench-plan/1":
        raise SystemExit(f"{args.plan}: not a spider-bench-plan/1 file")
    u = np.asarray(z["ctrl"], float)
    t_demo = ev["demo_times"] - ev["demo_times"][0]

    def track(pose):
        t = prob.dt * np.arange(pose.shape[0])
        return evaluate_tracking(t, pose, t_demo, ev["demo_object_pose"], vertices=ev.get("object_vertices"))

    base = replay(prob, u).object_pose
    m0 = track(base)
    print(f"{args.plan} on {args.problem}: scene's physics: pos err mean {100 * m0.object_pos_err_mean_m:.1f} cm, "
          f"lift {m0.lift_ratio:.2f}, strict {m0.success_strict}")
    print("| variant | object vs the scene's replay, max / final [mm] | pos err mean / final [cm] | rot err mean [rad] | "
          "lift ratio | strict |")
    print("|---|---|---|---|---|---|")
    out = []
    for var in args.variants.split(","):
        levers = [x for x in var.split("+") if x and x != "baseline"]
        pose = replay(variant_problem(prob, levers), u).object_pose
        dev = np.linalg.norm(pose[:, :3] - base[:, :3], axis=1)
        mt = track(pose)
        out.append({"variant": var, "dev_max_m": float(dev.max()), "dev_final_m": float(dev[-1]), **mt.to_dict()})
        print(f"| {var} | {1e3 * dev.max():.1f} / {1e3 * dev[-1]:.1f} | {100 * mt.object_pos_err_mean_m:.1f} / "
              f"{100 * mt.object_pos_err_final_m:.1f} | {mt.object_rot_err_mean_rad:.3f} | {mt.lift_ratio:.2f} | "
              f"{'yes' if mt.success_strict else 'no'} |", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    pp = sub.add_parser("pairs", help="MuJoCo CPU: pair activity and solver iterations")
    pp.add_argument("--problem", required=True)
    pp.add_argument("--samples", type=int, default=32)
    pp.add_argument("--steps", type=int, default=160)
    pp.add_argument("--std", type=float, default=0.05)
    pp.add_argument("--tolerance", type=float, default=1e-6)
    pp.add_argument("--json", default=None)
    pr = sub.add_parser("raw", help="MuJoCo Warp: raw steps/s per variant")
    pr.add_argument("--problem", required=True)
    pr.add_argument("--variants", default="baseline,implicitfast,iter30,ls10,pyramidal,no_guidance,no_contact")
    pr.add_argument("--starts", nargs="+", default=["start", "grasp"])
    pr.add_argument("--nworld", type=int, nargs="+", default=[1024])
    pr.add_argument("--nsteps", type=int, default=320)
    pr.add_argument("--steps-per-graph", type=int, default=160)
    pr.add_argument("--std", type=float, default=0.05)
    pr.add_argument("--device", default=None)
    pr.add_argument("--json", default=None)
    pl = sub.add_parser("launches", help="MuJoCo Warp: kernel launches per step per variant")
    pl.add_argument("--problem", required=True)
    pl.add_argument("--variants", default="baseline,implicitfast,pyramidal,no_guidance,no_contact")
    pl.add_argument("--starts", nargs="+", default=["start", "grasp"])
    pl.add_argument("--nworld", type=int, default=4)
    pl.add_argument("--device", default="cpu")
    pl.add_argument("--json", default=None)
    pa = sub.add_parser("agree", help="CPU vs Warp backend returns on the problem's scene")
    pa.add_argument("--problem", required=True)
    pa.add_argument("--samples", type=int, default=6)
    pa.add_argument("--horizon", type=float, default=0.2)
    pa.add_argument("--seed", type=int, default=0)
    pa.add_argument("--device", default="cpu")
    pv = sub.add_parser("replay", help="MuJoCo CPU: a saved plan replayed under each variant")
    pv.add_argument("--problem", required=True)
    pv.add_argument("--plan", required=True, help="<row>.npz from retarget_speed.py run --save-dir")
    pv.add_argument("--variants", default="iter4,iter6,iter8,tol4,tol3")
    pv.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cmds = {"pairs": _cmd_pairs, "raw": _cmd_raw, "launches": _cmd_launches, "agree": _cmd_agree,
            "replay": _cmd_replay}
    return cmds[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
