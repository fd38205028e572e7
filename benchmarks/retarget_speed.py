"""Retargeting speed on MuJoCo Warp: the paper's optimizer settings, end to end, with metrics.

Two steps, because the kinematic stage (IK, Pinocchio) runs on the workstation and the
physics stage on a bare GPU machine (numpy, mujoco, mujoco_warp, warp only)::

    # 1. workstation: demo -> problem file (scene XML + references + evaluation data)
    python benchmarks/retarget_speed.py prepare --demo ../shared/demos/dexmv_mustard.npz \\
        --out bench/dexmv_problem.npz [--placement-shift 0.05]

    # 2. GPU machine: one table row per configuration
    python benchmarks/retarget_speed.py run --problem bench/dexmv_problem.npz \\
        --rows paper,paper16,peer16,wide16,batch16 --json out.json

Rows (``--rows``):

``paper``     the ``paper`` preset as is: 1024 samples × 4 variations (4096 worlds), 1.6 s
              horizon, ≤ 32 iterations per 0.4 s tick with its early stop.
``paper16``   the same at a fixed 16 iterations per tick (``min_iterations = 16``).
``peer16``    1024 samples × 1 variation (1024 worlds), 16 iterations: the public code's
              batch (its 0.51 s/iteration on an H200 is the peer figure).
``peer``      1024 samples × 1 variation with the preset's early stop (≤ 32 iterations).
``wide16``    2048 samples × 4 variations (8192 worlds), 16 iterations.
``batch16``   every problem given (``--problem`` repeated) in ONE batch
              (:func:`retarget.backends.warp.retarget_batch`), 1024 × 4 each, 16 iterations.
``batchpeer16`` the same batch mode at the peer's size per demo: 1024 × 1 each (2048
              worlds for two demos), 16 iterations.

Single-problem rows run the shipped pipeline's physics stage
(:func:`retarget.physics_stage.optimize_physics`: the optimizer with the commit filter, the
replay of the plan on MuJoCo CPU, the feasibility checks, one refinement of the first
divergent stretch); the metrics are those of the CPU replay (what the twin runs), with the
GPU nominal world's metrics beside them (``nominal_metrics``). ``--save-dir`` keeps each
row's plan for the workstation's export step. The batch rows run the library's batched
physics stage (:func:`retarget.group.optimize_physics_group`, what ``spider-deploy batch
--backend warp --demos-per-launch N`` runs: the first passes in one batch, the refinements of
the divergent demos in a second, each replayed on MuJoCo CPU) when the problem files carry
the physics inputs, else the optimizer only.

Columns: worlds (nworld), iterations run, s/iteration (mean wall time of one batched
rollout, host transfer included) and optimizer s/iteration (whole wall time / iterations:
sampling, weighting, nominal execution included), raw MuJoCo Warp steps/s of the same
scene at the same nworld (``benchmarks/warp_raw.py``: random position targets on the
robot actuators, guidance actuators held at 0, same buffers, from the problem's initial
state; ``--raw-from keyframe`` gives the definition of the 2026-12-13 rows at 60917c2:
from the robot's home keyframe, every actuator random, guidance included),
optimizer steps/s (physics steps simulated / wall time) and its ratio to the raw rate
(utilization), output frames per second (frames of the 50 Hz reference processed per
wall-clock second), real-time factor (demo seconds per wall second), and the tracking
metrics (:func:`retarget.evaluate.evaluate_tracking`: success rules spider and strict).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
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

__all__ = ["ROWS", "load_problem", "main", "prepare_problem", "run_row", "save_problem"]

OUTPUT_FPS = 50.0  # frames per second of the output reference (the 50 Hz frame clock)

#: row name -> (samples, variations, fixed iterations or None for the preset's early stop, batch)
ROWS: dict[str, tuple[int, int, int | None, bool]] = {
    "paper": (1024, 4, None, False),
    "paper16": (1024, 4, 16, False),
    "peer16": (1024, 1, 16, False),
    "peer": (1024, 1, None, False),
    "wide16": (2048, 4, 16, False),
    "batch16": (1024, 4, 16, True),
    "batchpeer16": (1024, 1, 16, True),
}


# --- problem file ---------------------------------------------------------------------------


def save_problem(path: str | os.PathLike, problem, eval_data: dict, meta: dict, physics=None) -> pathlib.Path:
    """Write ``problem`` (:class:`retarget.problem.RetargetProblem`) as a self-contained npz:
    the scene as MJCF (``spec.to_xml()``), every reference array, names, the initial state,
    and ``eval_data`` (demo times, demo object poses, object vertices) for the metrics."""
    p = problem
    st = p.initial_state
    arrays = {
        "format": np.array("spider-bench-problem/1"),
        "scene_xml": np.array(p.spec.to_xml()),
        "ctrl_ref": p.ctrl_ref, "qpos_robot_ref": p.qpos_robot_ref, "object_ref": p.object_ref,
        "palm_ref": p.palm_ref, "robot_joint_names": np.array(p.robot_joint_names),
        "actuator_names": np.array(p.actuator_names), "palm_site_name": np.array(p.palm_site_name),
        "object_body_name": np.array(p.object_body_name), "object_joint_name": np.array(p.object_joint_name),
        "tip_site_names": np.array(p.tip_site_names), "dt": np.array(p.dt), "name": np.array(p.name),
        "state_physics": st.physics, "state_warmstart": st.warmstart, "state_ctrl_history": st.ctrl_history,
        "meta": np.array(json.dumps(meta, sort_keys=True)),
    }
    if p.tip_ref is not None:
        arrays["tip_ref"] = p.tip_ref
    if p.contact_flags is not None:
        arrays["contact_flags"] = p.contact_flags
        arrays["contact_points_obj"] = p.contact_points_obj
    for k, v in eval_data.items():
        arrays[f"eval_{k}"] = np.asarray(v)
    if physics is not None:  # retarget.physics_stage.PhysicsInputs: the pipeline's physics stage
        arrays.update(physics.to_arrays())
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def load_problem(path: str | os.PathLike):
    """(problem, eval_data, meta) from :func:`save_problem`'s file; numpy + mujoco only.
    ``meta["physics_inputs"]``: the pipeline's physics-stage inputs when the file has them."""
    from retarget.problem import RetargetProblem, SimState

    z = np.load(path, allow_pickle=False)
    if str(z["format"]) != "spider-bench-problem/1":
        raise ValueError(f"{path}: not a benchmark problem file (format {z['format']})")
    spec = mujoco.MjSpec.from_string(str(z["scene_xml"]))
    model = spec.compile()
    st = SimState(z["state_physics"], z["state_warmstart"], z["state_ctrl_history"])
    names = lambda k: tuple(str(s) for s in z[k])  # noqa: E731
    prob = RetargetProblem(
        model=model, spec=spec, ctrl_ref=z["ctrl_ref"], qpos_robot_ref=z["qpos_robot_ref"],
        object_ref=z["object_ref"], palm_ref=z["palm_ref"], robot_joint_names=names("robot_joint_names"),
        palm_site_name=str(z["palm_site_name"]), object_body_name=str(z["object_body_name"]),
        object_joint_name=str(z["object_joint_name"]), tip_site_names=names("tip_site_names"),
        tip_ref=z["tip_ref"] if "tip_ref" in z else None,
        contact_flags=z["contact_flags"] if "contact_flags" in z else None,
        contact_points_obj=z["contact_points_obj"] if "contact_points_obj" in z else None,
        initial_state=st, actuator_names=names("actuator_names"), dt=float(z["dt"]), name=str(z["name"]),
    )
    ev = {k[5:]: z[k] for k in z.files if k.startswith("eval_")}
    meta = json.loads(str(z["meta"]))
    if "phys_control_names" in z.files:
        from retarget.physics_stage import PhysicsInputs

        meta["physics_inputs"] = PhysicsInputs.from_arrays(z, where=str(path))
    return prob, ev, meta


def prepare_problem(demo_path: str, out: str, *, duration: float | None, shift: float, robot: str,
                    max_hulls: int | None = None, max_hull_vertices: int | None = None) -> None:
    """Workstation step: contacts, placement, scene and IK (the pipeline's stages 1-4)."""
    import spider_deploy.config as C
    from retarget.physics_stage import PhysicsInputs
    from retarget.pipeline import ObjectConfig, PipelineConfig, prepare
    from spider_deploy.formats.demo import load_demo
    from spider_deploy.formats.placement import Placement

    demo = load_demo(demo_path)
    obj = ObjectConfig()
    if max_hulls is not None:
        obj = C.replace(obj, max_hulls=max_hulls)
    if max_hull_vertices is not None:
        obj = C.replace(obj, max_hull_vertices=max_hull_vertices)
    cfg = PipelineConfig(robot=robot, duration=duration, object=obj)
    t0 = time.perf_counter()
    prep = prepare(demo, cfg)
    if shift:  # a second demo for the batch row: the same demo placed ``shift`` further in y
        pl = prep.placement
        prep = prepare(demo, cfg, placement=Placement(yaw=pl.yaw, x=pl.x, y=pl.y + shift, table_height=pl.table_height,
                                                      demo_table_height=pl.demo_table_height, source="manual"))
    dr = prep.demo_robot
    ev = {"demo_times": dr.times, "demo_object_pose": dr.object_pose, "object_vertices": dr.object_vertices}
    meta = {"demo": os.path.basename(demo_path), "robot": robot, "duration": duration,
            "max_hulls": obj.max_hulls, "max_hull_vertices": obj.max_hull_vertices,
            "placement_shift_m": shift, "prepare_s": time.perf_counter() - t0, "timings": prep.timings,
            "scene_info": {k: v for k, v in prep.scene_info.items() if isinstance(v, (int, float, str))},
            "pipeline": {"refine": cfg.refine, "refine_guidance": cfg.refine_guidance, "dt": cfg.dt,
                         "feasibility": dataclasses.asdict(cfg.feasibility)}}
    path = save_problem(out, prep.problem, ev, meta, physics=PhysicsInputs.from_prepared(prep))
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB): {prep.problem.n_rows} rows, "
          f"{prep.problem.duration:.2f} s, prepare {meta['prepare_s']:.1f} s")


# --- measurements ------------------------------------------------------------------------


class _Timed:
    """Wraps a backend and times its rollouts (the optimizer's view is unchanged).

    ``progress``: a JSON-lines file that gets one line per rollout (row, optimizer pass — 0
    the first, 1 the refinement —, iteration within the pass, rollout seconds, seconds since
    the row started), flushed at once — what a run cut by its machine's time limit still
    leaves behind."""

    def __init__(self, be, progress: str | None = None, row: str = "", t0: float | None = None,
                 stage: int = 0) -> None:
        self._be = be
        self.rollout_s: list[float] = []
        self._progress = progress
        self._row = row
        self._stage = stage
        self._t0 = time.perf_counter() if t0 is None else t0

    def __getattr__(self, name):
        return getattr(self._be, name)

    def rollout(self, *a, **kw):
        t0 = time.perf_counter()
        r = self._be.rollout(*a, **kw)
        t1 = time.perf_counter()
        self.rollout_s.append(t1 - t0)
        if self._progress is not None:
            with open(self._progress, "a") as f:
                nworld = int(self._be.n_samples * self._be.n_variations)
                f.write(json.dumps({"row": self._row, "pass": self._stage, "iteration": len(self.rollout_s),
                                    "rollout_s": t1 - t0, "since_start_s": t1 - self._t0, "nworld": nworld}) + "\n")
        return r


def _cfg(samples: int, variations: int, iters: int | None, **over):
    import spider_deploy.config as C
    from retarget.config import preset

    cfg = preset("paper")
    ch: dict = {"n_samples": samples, "variations": {"n_variations": variations}}
    if iters is not None:
        ch.update(max_iterations=iters, min_iterations=iters)
    ch.update(over)
    return C.replace(cfg, **ch)


def _metrics(res, problem, ev) -> dict:
    from retarget.evaluate import evaluate_tracking

    t = res.time - res.time[0]
    m = evaluate_tracking(t, res.object_pose, ev["demo_times"] - ev["demo_times"][0], ev["demo_object_pose"],
                          vertices=ev.get("object_vertices"))
    return m.to_dict()


def raw_start(problem, rm, start: str) -> mujoco.MjData | None:
    """Start data of the raw-rate measurement: ``"keyframe"`` (the robot's home keyframe,
    the 2026-12-13 rows at 60917c2), ``"start"`` (the problem's initial state) or ``"grasp"`` (2.5 s into
    the reference controls); ctrl = the reference control there."""
    if start == "keyframe":
        return None
    import warp_levers

    x0, u0 = warp_levers.start_states(problem, rm)[start]
    d = mujoco.MjData(rm.model)
    mujoco.mj_setState(rm.model, d, x0, int(mujoco.mjtState.mjSTATE_FULLPHYSICS))
    d.ctrl[:] = u0
    mujoco.mj_forward(rm.model, d)
    return d


def _physics_kwargs(meta: dict) -> dict:
    """The pipeline's refinement settings stored by ``prepare`` (defaults for older files)."""
    from retarget.feasibility import FeasibilityConfig
    from spider_deploy.config import from_dict

    pl = meta.get("pipeline", {})
    feas = from_dict(FeasibilityConfig, pl["feasibility"]) if "feasibility" in pl else FeasibilityConfig()
    return {"feasibility": feas, "refine": bool(pl.get("refine", True)),
            "refine_guidance": float(pl.get("refine_guidance", 2.0))}


def run_row(name: str, problems, evals, *, device: str | None, raw_steps: int, quick: bool = False,
            raw_from: str = "start", metas: Sequence[dict] | None = None, save_dir: str | None = None,
            progress: str | None = None, solver=None) -> dict:
    """Run one table row (see the module docstring); returns its record.

    ``solver``: a :class:`retarget.backends.warp.DeviceSolver` for the device model (the
    raw rate is measured with it too; the CPU replay keeps the scene's solver); the row is
    then named ``<row>@<solver label>``.

    Single-problem rows run the pipeline's physics stage
    (:func:`retarget.physics_stage.optimize_physics`: optimizer with the commit filter,
    replay on MuJoCo CPU, feasibility, refinement of the first divergent stretch) when the
    problem file carries its inputs, else the bare optimizer. ``save_dir``: write the plan
    (``<row>.npz``: ctrl, replayed object pose) there for the workstation's export step."""
    import warp as wp
    import warp_raw

    from retarget.backends.base import build_rollout_model
    from retarget.backends.warp import WarpBackend, buffer_sizes, retarget_batch
    from retarget.optimizer import optimize

    t_row = time.perf_counter()
    S, V, iters, batch = ROWS[name]
    tag = solver.label() if solver is not None else ""
    over = {}
    if quick:  # CPU smoke run of the code path: tiny batch, short horizon
        S, iters = 8, 2
        over = {"horizon": 0.2, "tick": 0.1}
    cfg = _cfg(S, V, iters, **over)
    probs = problems if batch else problems[:1]
    metas = list(metas) if metas is not None else [{} for _ in problems]
    nworld = S * V * len(probs)
    if tag:
        name = f"{name}@{tag}"
    status = lambda s: print(f"  [{name}] {s}", file=sys.stderr, flush=True)  # noqa: E731
    bkw = {"device": device, "status": status, "solver": solver}  # every Warp backend of the row
    rm = build_rollout_model(probs[0], cfg.cost, cfg.guidance)
    sizes = buffer_sizes(rm, probs[0].palm_site_name)
    raw_model = solver.applied_to(rm.model) if solver is not None else rm.model
    raw = warp_raw.measure_raw_rate(raw_model, nworld, nsteps=raw_steps, steps_per_graph=min(160, raw_steps),
                                    device=device, nconmax=sizes.nconmax, njmax=sizes.njmax, status=status,
                                    mjd=raw_start(probs[0], rm, raw_from), solver_stats=True,
                                    random_actuators=rm.robot_actuator_ids)
    rec: dict = {"row": name, "device_solver": tag or "scene", "samples": S, "variations": V, "demos": len(probs),
                 "nworld": nworld,
                 "fixed_iterations": iters, "raw_steps_per_s": raw.steps_per_s, "raw_overflow": raw.overflow,
                 "device": raw.device, "nconmax": sizes.nconmax, "njmax": sizes.njmax, "raw_from": raw_from,
                 "raw_niter_batch_max_mean": raw.niter_batch_max_mean, "dt": probs[0].dt,
                 "horizon_steps": cfg.horizon_steps(probs[0].dt)}
    first_pass_s = float("nan")
    if batch and all(m.get("physics_inputs") is not None for m in metas[:len(probs)]):
        # the library's batched physics stage (what `spider-deploy batch --backend warp` runs):
        # first passes in one batch, the refinements of the divergent demos in a second
        from retarget.group import optimize_physics_group

        t0 = time.perf_counter()
        outs, st = optimize_physics_group(probs, [m["physics_inputs"] for m in metas[:len(probs)]], cfg,
                                          backend_kwargs=bkw, **_physics_kwargs(metas[0]))
        wall = time.perf_counter() - t0
        rollout_s = float("nan")
        results = [r for o in outs for r in o.results]
        rec["launches"] = st["launches"]
        iters_run = st["launches"]
        steps = sum(o.sim_steps for o in outs)
        metrics = [o.metrics.to_dict() for o in outs]
        rec["refined"] = st["refined"]
        rec["stage"] = "pipeline physics stage, batched (retarget.group.optimize_physics_group)"
    elif batch:
        t0 = time.perf_counter()
        results, st = retarget_batch(probs, cfg, **bkw)
        wall = time.perf_counter() - t0
        rollout_s = float("nan")
        rec["launches"] = st["launches"]
        iters_run = st["launches"]
        steps = sum(r.rollout_steps for r in results)
        metrics = [_metrics(r, p, e) for r, p, e in zip(results, probs, evals, strict=False)]
        rec["stage"] = "optimizer (batch; problem files without physics inputs)"
    else:
        timers: list[_Timed] = []
        backends: list = []

        def wrap(be):
            backends.append(be)
            timers.append(_Timed(be, progress, name, t_row, stage=len(timers)))
            return timers[-1]

        inputs = metas[0].get("physics_inputs")
        t0 = time.perf_counter()
        if inputs is not None:
            from retarget.physics_stage import optimize_physics

            out = optimize_physics(probs[0], inputs, cfg, backend="warp", started=t0, wrap_backend=wrap,
                                   backend_kwargs=bkw, **_physics_kwargs(metas[0]))
            wall = time.perf_counter() - t0
            results = out.results
            steps = out.sim_steps
            metrics = [out.metrics.to_dict()]
            rec["stage"] = "pipeline physics stage (optimizer + commit filter, CPU replay, refinement)"
            rec["refinement"] = {k: v for k, v in out.refinement.items() if k not in ("before", "after")}
            rec["first_pass_metrics"] = out.refinement.get("before", out.metrics.to_dict())
            rec["feasibility_ok"] = bool(out.feasibility.ok)
            first_pass_s = float(np.sum(timers[0].rollout_s))
            if save_dir is not None:
                sp = pathlib.Path(save_dir)
                sp.mkdir(parents=True, exist_ok=True)
                fname = name.replace("@", "_").replace("+", "_")  # plain names come back from $OUT
                np.savez_compressed(sp / f"{fname}.npz", ctrl=out.ctrl, object_pose=out.replay.object_pose,
                                    format=np.array("spider-bench-plan/1"), meta=np.array(json.dumps(
                                        {"row": name, "device": raw.device, "problem": probs[0].name})))
        else:
            be = WarpBackend(probs[0], cfg, **bkw)
            try:
                results = [optimize(probs[0], cfg, backend=wrap(be))]
            finally:
                be.close()
            wall = time.perf_counter() - t0
            steps = results[0].rollout_steps
            metrics = [_metrics(results[0], probs[0], evals[0])]
            rec["stage"] = "optimizer only (problem file without physics inputs)"
        rollout_all = [x for t in timers for x in t.rollout_s]
        rollout_s = float(np.mean(rollout_all))
        iters_run = len(rollout_all)
        rec["grow_events"] = sum(b.batch.grow_events for b in backends)
        rec["backend_timings"] = backends[0].batch.timings
        rec["nominal_metrics"] = _metrics(results[0], probs[0], evals[0])
    frames = sum(p.duration * OUTPUT_FPS for p in probs)
    demo_s = sum(p.duration for p in probs)
    rec.update(
        wall_s=wall, iterations=iters_run, s_per_iteration=rollout_s, first_pass_rollout_s=first_pass_s,
        opt_s_per_iteration=wall / max(iters_run, 1), optimizer_steps_per_s=steps / wall,
        utilization=(steps / wall) / raw.steps_per_s, frames=frames, frames_per_s=frames / wall,
        realtime_factor=demo_s / wall, ticks=sum(len(r.ticks) for r in results),
        early_stops=sum(t.early_stop for r in results for t in r.ticks),
        overflow_iterations=sum(t.overflow_iterations for r in results for t in r.ticks),
        metrics=metrics,
    )
    wp.synchronize()
    return rec


def _raw_sweep(paths: list[str], nworlds: list[int], device: str | None, raw_from: str = "start") -> None:
    """Raw steps/s of each problem's rollout scene (same buffers as the backend)."""
    import warp_raw

    from retarget.backends.base import build_rollout_model
    from retarget.backends.warp import buffer_sizes
    from retarget.config import preset

    cfg = preset("paper")
    print("| problem | object pieces (vertices) | worlds | raw steps/s | contacts/world |")
    print("|---|---|---|---|---|")
    for path in paths:
        prob, _, meta = load_problem(path)
        rm = build_rollout_model(prob, cfg.cost, cfg.guidance)
        sz = buffer_sizes(rm, prob.palm_site_name)
        m = rm.model
        pieces = [int(m.mesh_vertnum[m.geom_dataid[g]]) for g in rm.object_geom_ids
                  if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and (m.geom_contype[g] or m.geom_conaffinity[g])]
        for nw in nworlds:
            r = warp_raw.measure_raw_rate(m, nw, nsteps=320, steps_per_graph=160, device=device,
                                          mjd=raw_start(prob, rm, raw_from), random_actuators=rm.robot_actuator_ids,
                                          nconmax=sz.nconmax, njmax=sz.njmax)
            print(f"| {os.path.basename(path)} | {len(pieces)} ({'/'.join(map(str, pieces))}) | {nw} | "
                  f"{r.steps_per_s / 1e6:.2f} M | {r.max_nacon / nw:.1f} |", flush=True)


def summarize_progress(path: str | os.PathLike) -> list[dict]:
    """Per row and pass (0: first pass, 1: refinement) of a ``run --progress`` file: the
    rollouts, their mean wall time, the mean host time between two rollouts (sampling,
    weighting, nominal execution) and the span from the first to the last rollout's end."""
    groups: dict[tuple[str, int], list[dict]] = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                x = json.loads(line)
                groups.setdefault((x["row"], int(x["pass"])), []).append(x)
    out = []
    for (row, ps), xs in groups.items():
        r = np.array([x["rollout_s"] for x in xs])
        end = np.array([x["since_start_s"] for x in xs])
        gap = np.diff(end) - r[1:]
        out.append({"row": row, "pass": ps, "rollouts": len(xs), "nworld": xs[0]["nworld"],
                    "rollout_s_mean": float(r.mean()), "host_gap_s_mean": float(gap.mean()) if gap.size else float("nan"),
                    "span_s": float(end[-1] - end[0])})
    return out


def _fmt_table(recs: list[dict]) -> str:
    hdr = ("| row | worlds | iters | s/iter | opt s/iter | raw steps/s | opt steps/s | util | frames/s | RTF "
           "| obj err mean [cm] | rot err mean [rad] | lift [cm] | success spider / strict |")
    sep = "|" + "---|" * 14
    lines = [hdr, sep]
    for r in recs:
        ms = r["metrics"]
        err = " / ".join(f"{100 * m['object_pos_err_mean_m']:.1f}" if m["object_pos_err_mean_m"] is not None else "nan"
                         for m in ms)
        rot = " / ".join(f"{m['object_rot_err_mean_rad']:.2f}" if m["object_rot_err_mean_rad"] is not None else "nan"
                         for m in ms)
        lift = " / ".join(f"{100 * (m['lift_m'] or 0):.1f} of {100 * m['demo_lift_m']:.1f}" for m in ms)
        ok = " / ".join(f"{'yes' if m['success_spider'] else 'NO'} / {'yes' if m['success_strict'] else 'NO'}" for m in ms)
        spi = "n/a" if not np.isfinite(r["s_per_iteration"]) else f"{r['s_per_iteration']:.3f}"
        lines.append(
            f"| {r['row']} | {r['nworld']} | {r['iterations']} | {spi} | {r['opt_s_per_iteration']:.3f} | "
            f"{r['raw_steps_per_s'] / 1e6:.2f} M | {r['optimizer_steps_per_s'] / 1e6:.2f} M | "
            f"{100 * r['utilization']:.0f} % | {r['frames_per_s']:.1f} | {r['realtime_factor']:.2f} | {err} | {rot} | "
            f"{lift} | {ok} |"
        )
    return "\n".join(lines)


def export_plan(demo_path: str, plan_path: str, out: str, report: str | None, *, robot: str = "franka_allegro",
                duration: float | None = None, shift: float = 0.0) -> dict:
    """Workstation step after a GPU row: the row's plan through the pipeline's export (replay,
    smoothing within the limits, re-simulation, checks) into an episode + report, the same
    placement as ``prepare``. Returns the report."""
    from retarget.pipeline import PipelineConfig, prepare, retarget
    from spider_deploy.formats import save_episode
    from spider_deploy.formats.demo import load_demo
    from spider_deploy.formats.placement import Placement

    z = np.load(plan_path, allow_pickle=False)
    if "format" not in z.files or str(z["format"]) != "spider-bench-plan/1":
        raise SystemExit(f"{plan_path}: not a benchmark plan file")
    demo = load_demo(demo_path)
    cfg = PipelineConfig(robot=robot, duration=duration)
    placement = None
    if shift:
        pl = prepare(demo, cfg).placement
        placement = Placement(yaw=pl.yaw, x=pl.x, y=pl.y + shift, table_height=pl.table_height,
                              demo_table_height=pl.demo_table_height, source="manual")
    outp = retarget(demo, cfg, placement=placement, plan=z["ctrl"],
                    command=f"retarget_speed.py export --plan {plan_path}")
    rep_gpu = z["object_pose"]
    from retarget.feasibility import replay

    here = replay(outp.prepared.problem, z["ctrl"])
    dev = float(np.abs(here.object_pose[:, :3] - rep_gpu[:, :3]).max()) if rep_gpu.shape == here.object_pose.shape \
        else float("nan")
    r = dict(outp.report)
    r["plan_meta"] = json.loads(str(z["meta"]))
    r["replay_vs_gpu_host_max_m"] = dev
    save_episode(outp.episode, out)
    if report:
        pathlib.Path(report).write_text(json.dumps(r, indent=1, default=str))
    m = outp.metrics
    print(f"episode {out}: strict {m.success_strict}, spider {m.success_spider}, pos mean "
          f"{100 * m.object_pos_err_mean_m:.1f} cm, final {100 * m.object_pos_err_final_m:.1f} cm, rot mean "
          f"{m.object_rot_err_mean_rad:.3f} rad, lift ratio {m.lift_ratio:.2f}; plan before export: "
          f"{r['export'].get('before', {})}; replay here vs the GPU host's: {dev:.2e} m")
    return r


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    pp = sub.add_parser("prepare", help="workstation: demo -> problem file")
    pp.add_argument("--demo", required=True)
    pp.add_argument("--out", required=True)
    pp.add_argument("--duration", type=float, default=None)
    pp.add_argument("--placement-shift", type=float, default=0.0, help="shift the searched placement in y [m]")
    pp.add_argument("--robot", default="franka_allegro")
    pp.add_argument("--max-hulls", type=int, default=None, help="object convex pieces (pipeline default 8)")
    pp.add_argument("--max-hull-vertices", type=int, default=None, help="vertices per piece (default 128)")
    pw = sub.add_parser("raw", help="GPU machine: raw MuJoCo Warp steps/s of each problem's scene")
    pw.add_argument("--problem", action="append", required=True)
    pw.add_argument("--nworld", type=int, nargs="+", default=[1024, 4096])
    pw.add_argument("--device", default=None)
    pw.add_argument("--raw-from", choices=("keyframe", "start", "grasp"), default="start")
    pr = sub.add_parser("run", help="GPU machine: run the rows")
    pr.add_argument("--problem", action="append", required=True, help="problem file (repeat for batch16)")
    pr.add_argument("--rows", default="paper,paper16,peer16,wide16,batch16")
    pr.add_argument("--device", default=None)
    pr.add_argument("--raw-steps", type=int, default=320)
    pr.add_argument("--raw-from", choices=("keyframe", "start", "grasp"), default="start",
                    help="start of the raw-rate measurement (the 60917c2 rows: keyframe)")
    pr.add_argument("--quick", action="store_true", help="tiny sizes: a smoke run of the code path (CPU)")
    pr.add_argument("--json", default=None, help="append each row's record to this JSON-lines file")
    pr.add_argument("--save-dir", default=None, help="write each single-problem row's plan here (<row>.npz)")
    pr.add_argument("--device-solver", default="",
                    help="device model only, e.g. iterations=6,tolerance=1e-4 (retarget.backends.warp.DeviceSolver)")
    pr.add_argument("--progress", default=None,
                    help="JSON-lines file: one line per rollout (kept when the machine's time limit cuts the row)")
    pe = sub.add_parser("export", help="workstation: a row's saved plan -> episode + report (pipeline export)")
    pe.add_argument("--demo", required=True)
    pe.add_argument("--plan", required=True, help="<row>.npz from run --save-dir")
    pe.add_argument("-o", "--out", required=True)
    pe.add_argument("--report", default=None)
    pe.add_argument("--robot", default="franka_allegro")
    pe.add_argument("--placement-shift", type=float, default=0.0)
    pg = sub.add_parser("progress", help="summarize a run --progress file (per row and pass)")
    pg.add_argument("file")
    args = ap.parse_args(argv)
    if args.cmd == "progress":
        print("| row | pass | worlds | rollouts | s per rollout | host s between rollouts | span s |")
        print("|---|---|---|---|---|---|---|")
        for g in summarize_progress(args.file):
            print(f"| {g['row']} | {g['pass']} | {g['nworld']} | {g['rollouts']} | {g['rollout_s_mean']:.3f} | "
                  f"{g['host_gap_s_mean']:.3f} | {g['span_s']:.1f} |")
        return 0
    if args.cmd == "export":
        export_plan(args.demo, args.plan, args.out, args.report, robot=args.robot, shift=args.placement_shift)
        return 0
    if args.cmd == "prepare":
        prepare_problem(args.demo, args.out, duration=args.duration, shift=args.placement_shift, robot=args.robot,
                        max_hulls=args.max_hulls, max_hull_vertices=args.max_hull_vertices)
        return 0
    if args.cmd == "raw":
        _raw_sweep(args.problem, args.nworld, args.device, args.raw_from)
        return 0
    from retarget.backends.warp import DeviceSolver

    solver = DeviceSolver.parse(args.device_solver) if args.device_solver else None
    loaded = [load_problem(p) for p in args.problem]
    problems = [x[0] for x in loaded]
    evals = [x[1] for x in loaded]
    metas = [x[2] for x in loaded]
    recs = []
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    for name in args.rows.split(","):
        if name not in ROWS:
            raise SystemExit(f"unknown row {name!r}; valid: {sorted(ROWS)}")
        if ROWS[name][3] and len(problems) < 2:
            print(f"skipping {name}: give two or more --problem files", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        rec = run_row(name, problems, evals, device=args.device, raw_steps=args.raw_steps, quick=args.quick,
                      raw_from=args.raw_from, metas=metas, save_dir=args.save_dir, progress=args.progress,
                      solver=solver)
        rec["date"] = stamp
        rec["row_wall_s"] = time.perf_counter() - t0
        recs.append(rec)
        print(json.dumps(rec, default=str), flush=True)
        if args.json:
            with open(args.json, "a") as f:
                f.write(json.dumps(rec, default=str) + "\n")
    print()
    print(f"device: {recs[0]['device'] if recs else '?'}; date: {stamp}")
    print(_fmt_table(recs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
