"""Several demos in one MuJoCo Warp launch: the pipeline for a group of demos.

:func:`retarget_group` runs the pipeline (:func:`retarget.pipeline.retarget`) for G demos
of one config, with their physics stages sharing MuJoCo Warp batches
(:func:`retarget.backends.warp.retarget_batch`: G · S · V worlds per launch, so a GPU
fills with small demos):

1. each demo is prepared on the host (contacts, placement, scene, IK), one after another;
   a demo refused here (a bad file, no contact) is reported and the others go on;
2. the demos are split by scene structure (:func:`scene_layout_key`: MuJoCo Warp batches
   demos whose models differ only in per-world fields — the object's start pose, the
   references — not in their meshes or sizes); each part is one batch;
3. the first optimizer pass of the part runs in one batch, with each demo's own commit
   filter; each plan is replayed on MuJoCo CPU and checked
   (:func:`retarget.physics_stage.check_first_pass`); the refinements of the demos that
   diverge (:func:`retarget.physics_stage.plan_refinement`) run together in a second
   batch; each keeps its refinement only when it evaluates better
   (:func:`retarget.physics_stage.finish_physics`) — the single-demo pipeline's rules;
4. each demo is exported as the pipeline does (``prepared`` and ``physics`` handed to
   :func:`retarget.pipeline.retarget`).

When a batch cannot be built (the structures differ after all) or one demo's optimization
raises, the part's demos run one launch each, so one demo never fails the others. The
refinement budget (``refine_budget_s``) is not applied in a group: the group's wall time is
shared. Each output's report gets a ``group`` entry (demos, launches, the group's wall time;
``mode`` ``batch`` or ``single`` with the reason).
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, cast

import numpy as np

from retarget.feasibility import FeasibilityConfig
from retarget.physics_stage import (
    PhysicsInputs,
    PhysicsOutcome,
    check_first_pass,
    finish_physics,
    iterations_per_tick,
    optimize_physics,
    plan_refinement,
    record_iterations,
)
from retarget.problem import RetargetProblem
from spider_deploy.errors import ConfigError

if TYPE_CHECKING:
    from retarget.config import OptimizerConfig
    from retarget.pipeline import Prepared

__all__ = ["GroupMember", "optimize_physics_group", "retarget_group", "scene_layout_key"]

#: model sizes that must agree for two demos to share a MuJoCo Warp batch
_DIMS = ("nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nsite", "ntendon", "nmesh", "nmeshvert", "nmeshface",
         "nsensor", "neq")


def scene_layout_key(problem: RetargetProblem) -> str:
    """A key equal for demos whose scenes can share one MuJoCo Warp batch: the model's sizes,
    its meshes (vertices and faces), geom types and sizes, and the time step (16 hex digits).

    MuJoCo Warp batches per-world model fields (poses, masses, gains); meshes and sizes are
    one per batch, so demos of different objects never share one."""
    m = problem.model
    h = hashlib.sha256()
    h.update(repr(tuple(int(getattr(m, d)) for d in _DIMS) + (float(problem.dt),)).encode())
    for arr in (m.mesh_vert, m.mesh_face, m.geom_type, m.geom_size, m.geom_dataid):
        a = np.ascontiguousarray(arr)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _event(progress, g: int) -> Callable | None:
    return None if progress is None else (lambda kind, payload: progress(g, kind, payload))


def optimize_physics_group(problems: Sequence[RetargetProblem], inputs: Sequence[PhysicsInputs], opt_cfg, *,
                           feasibility: FeasibilityConfig | None = None, refine: bool = True,
                           refine_guidance: float = 2.0, progress: Callable | None = None,
                           backend_kwargs: dict | None = None) -> tuple[list[PhysicsOutcome], dict]:
    """The physics stage (:func:`retarget.physics_stage.optimize_physics`) of G demos of one
    scene structure, their optimizer passes batched: the first passes in one MuJoCo Warp
    batch, the refinements (of the demos that need one) in a second.

    Args:
        problems, inputs: per demo; opt_cfg: the optimizer config (one for all: one seed,
            one variation set).
        progress: ``progress(g, kind, payload)`` as the pipeline's, with the demo's index.
        backend_kwargs: :class:`retarget.backends.warp.WarpBatch` options (``device``,
            ``status``, ``solver``).

    Returns:
        (one :class:`PhysicsOutcome` per demo, ``{"demos", "launches", "first_pass_s",
        "refined", "refine_s", "wall_s"}``); ``optimize_s`` of each outcome is the group's
        optimizer time (shared).

    Raises:
        ConfigError: the demos cannot share a batch; the first exception a demo's
        optimization raised otherwise.
    """
    from retarget.backends.warp import retarget_batch

    if len(problems) != len(inputs) or not problems:
        raise ConfigError(f"optimize_physics_group: {len(problems)} problems and {len(inputs)} inputs")
    feasibility = FeasibilityConfig() if feasibility is None else feasibility
    kw = dict(backend_kwargs or {})
    G = len(problems)
    t_start = time.perf_counter()
    commits = [inp.commit_filter(p, opt_cfg) for p, inp in zip(problems, inputs, strict=True)]

    def opt_progress(g, ev):
        if progress is not None:
            progress(g, "optimizer", ev)

    results, st = retarget_batch(problems, opt_cfg, commit_filters=commits, progress=opt_progress, **kw)
    t_first = time.perf_counter() - t_start
    firsts = []
    for g, (p, inp, r) in enumerate(zip(problems, inputs, results, strict=True)):
        if progress is not None:
            progress(g, "stage", ("feasibility", None))
        firsts.append(check_first_pass(p, inp, r, feasibility))
    plans = [plan_refinement(p, f, opt_cfg, t_first, refine=refine, refine_guidance=refine_guidance,
                             first_iterations_per_tick=iterations_per_tick(r))
             for p, f, r in zip(problems, firsts, results, strict=True)]
    todo = [g for g, pl in enumerate(plans) if pl is not None]
    refined: list = [None] * G
    launches = int(st["launches"])
    t_refine = 0.0
    if todo:
        t0 = time.perf_counter()
        for g in todo:
            if progress is not None:
                progress(g, "stage", ("refine", tuple(firsts[g].refinement["segment_s"])))
        todo_plans = [pl for pl in plans if pl is not None]
        rcfg = cast("OptimizerConfig", todo_plans[0].config)  # the same for every demo: opt_cfg with the refinement's guidance
        res2, st2 = retarget_batch([pl.problem for pl in todo_plans], rcfg, commit_filters=[commits[g] for g in todo],
                                   progress=lambda i, ev: opt_progress(todo[i], ev), **kw)
        launches += int(st2["launches"])
        t_refine = time.perf_counter() - t0
        for i, g in enumerate(todo):
            refined[g] = res2[i]
            firsts[g].refinement["wall_s"] = t_refine
            firsts[g].refinement.update(record_iterations(res2[i]))
    t_opt = t_first + t_refine
    outcomes = []
    for g in range(G):
        rs = [results[g]] + ([refined[g]] if refined[g] is not None else [])
        outcomes.append(finish_physics(problems[g], inputs[g], firsts[g], plans[g], refined[g], results=rs,
                                       sim_steps=sum(int(r.rollout_steps) for r in rs), optimize_s=t_opt))
    stats = {"demos": G, "launches": launches, "first_pass_s": t_first, "refined": len(todo), "refine_s": t_refine,
             "wall_s": time.perf_counter() - t_start}
    return outcomes, stats


@dataclass
class GroupMember:
    """One demo of :func:`retarget_group`: its output (:class:`retarget.pipeline.RetargetOutput`)
    or the exception that stopped it, and how its physics ran (``launch``: ``mode`` batch or
    single, ``demos`` sharing the launch, ``launches``, ``why`` for a single run)."""

    output: object | None = None
    error: BaseException | None = None
    launch: dict = field(default_factory=dict)


def retarget_group(demos: Sequence, config, *, kinrefs: Sequence | None = None, placements: Sequence | None = None,
                   progress: Callable | None = None, command: str = "",
                   status: Callable[[str], None] | None = None) -> list[GroupMember]:
    """Retarget ``demos`` (:class:`spider_deploy.formats.demo.Demo`) with one
    :class:`retarget.pipeline.PipelineConfig` (backend ``warp``), several per MuJoCo Warp
    launch (see the module docstring). Never raises for one demo: each member holds its
    output or its error.

    Args:
        kinrefs: per demo, a cached kinematic reference to reuse (or None).
        placements: per demo, a placement (or a placement file, or None: searched).
        progress: ``progress(g, kind, payload)`` (the pipeline's events with the demo's index).
        status: one-line messages of the Warp backend (compilation, capture, growth).
    """
    from retarget.pipeline import _backend_kwargs, prepare, retarget

    if config.backend != "warp":
        raise ConfigError(f"retarget_group: backend {config.backend!r}; several demos share a launch on the warp "
                          "backend only")
    G = len(demos)
    kinrefs = list(kinrefs) if kinrefs is not None else [None] * G
    placements = list(placements) if placements is not None else [None] * G
    if len(kinrefs) != G or len(placements) != G:
        raise ConfigError(f"retarget_group: {G} demos, {len(kinrefs)} kinrefs, {len(placements)} placements")
    members = [GroupMember() for _ in range(G)]
    preps: dict[int, Prepared] = {}
    t_start = time.perf_counter()
    for g, d in enumerate(demos):
        try:
            cb = _event(progress, g)
            preps[g] = prepare(d, config, placement=None if kinrefs[g] is not None else placements[g],
                               progress=cb, kinref=kinrefs[g])
        except Exception as err:  # noqa: BLE001 - isolated: reported per demo
            members[g].error = err
    parts: dict[str, list[int]] = {}
    for g, prep in preps.items():
        parts.setdefault(scene_layout_key(prep.problem), []).append(g)
    opt_cfg = config.optimizer_config()
    kw = dict(_backend_kwargs(config))
    if status is not None:
        kw["status"] = status
    physics: dict[int, PhysicsOutcome] = {}
    for key, idx in parts.items():
        probs = [preps[g].problem for g in idx]
        inputs = [PhysicsInputs.from_prepared(preps[g]) for g in idx]
        why = None
        if len(idx) > 1:
            try:
                outs, st = optimize_physics_group(
                    probs, inputs, opt_cfg, feasibility=config.feasibility, refine=config.refine,
                    refine_guidance=config.refine_guidance, backend_kwargs=kw,
                    progress=None if progress is None else (lambda i, k, p, idx=idx: progress(idx[i], k, p)))
            except Exception as err:  # noqa: BLE001 - the part's demos go one by one
                why = f"{type(err).__name__}: {err}"
            else:
                for g, out in zip(idx, outs, strict=True):
                    physics[g] = out
                    members[g].launch = {"mode": "batch", "demos": len(idx), "layout": key,
                                         "launches": st["launches"], "group_optimize_s": round(st["wall_s"], 3)}
                continue
        for g, prob, inp in zip(idx, probs, inputs, strict=True):
            try:
                t0 = time.perf_counter()
                physics[g] = optimize_physics(prob, inp, opt_cfg, backend="warp", backend_kwargs=kw,
                                              feasibility=config.feasibility, refine=config.refine,
                                              refine_guidance=config.refine_guidance,
                                              refine_budget_s=config.refine_budget_s, progress=_event(progress, g))
                members[g].launch = {"mode": "single", "demos": 1, "layout": key,
                                     "group_optimize_s": round(time.perf_counter() - t0, 3),
                                     "why": why or ("alone in its scene structure" if len(idx) == 1 else None)}
            except Exception as err:  # noqa: BLE001 - isolated
                members[g].error = err
    for g, phys in sorted(physics.items()):
        try:
            result = retarget(demos[g], config, kinref=kinrefs[g], progress=_event(progress, g), command=command,
                              prepared=preps[g], physics=phys)
        except Exception as err:  # noqa: BLE001 - isolated
            members[g].error = err
            continue
        result.report["group"] = dict(members[g].launch, wall_s=round(time.perf_counter() - t_start, 3))
        members[g].output = result
    return members
