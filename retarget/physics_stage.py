"""The pipeline's physics stage, without the kinematics: optimize, replay, check, refine.

:func:`retarget.pipeline.retarget` runs it after the IK, and ``benchmarks/retarget_speed.py``
runs the same function on a bare GPU machine (numpy, mujoco, mujoco_warp and warp only: no
Pinocchio), from a problem file that carries :class:`PhysicsInputs` — so the benchmark's
figures are those of the shipped pipeline, refinement and commit smoothing included::

    inputs = PhysicsInputs.from_prepared(prep)          # workstation (needs the kinematics)
    out = optimize_physics(prep.problem, inputs, opt_cfg, backend="warp")

Stages: the optimizer (:func:`retarget.optimizer.optimize`) with the commit filter (table
clearance of the targets, smoothing within the joint limits, clearance again); a replay of
the committed controls in the plain scene (MuJoCo CPU, float64: what the twin runs), the
feasibility checks on it, and — when the replay's object diverges from the reference — one
re-optimization of the first divergent stretch with stronger guidance, kept only when the
whole trajectory then evaluates better.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from retarget.evaluate import TrackingMetrics, evaluate_tracking
from retarget.feasibility import (
    FeasibilityConfig,
    FeasibilityReport,
    Replay,
    check_feasibility,
    replay,
)
from retarget.problem import RetargetProblem, SimState
from spider_deploy.config import replace as cfg_replace
from spider_deploy.errors import ConfigError, FormatError

__all__ = ["FirstPass", "PhysicsInputs", "PhysicsOutcome", "RefinementPlan", "check_first_pass", "ctrl_range",
           "finish_physics", "iterations_per_tick", "least_iterations_per_tick", "optimize_physics", "plan_refinement",
           "record_iterations", "refinement_config", "score", "state_at", "sub_problem"]

_LIMIT_KEYS = ("lower", "upper", "vel", "acc", "jerk")


def ctrl_range(m: mujoco.MjModel, names) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) ctrlrange of the actuators ``names`` of ``m``."""
    aid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names]
    return m.actuator_ctrlrange[aid, 0], m.actuator_ctrlrange[aid, 1]


@dataclass(frozen=True, eq=False)
class PhysicsInputs:
    """What the physics stage needs besides the problem (plain arrays: storable in a file).

    Attributes:
        control_names: the problem's control order (joint names, = actuator order) (nu,).
        hand_joint_names: the hand's joints among them (the clearance moves only these).
        control_limits: ``lower``, ``upper`` [rad or m], ``vel``, ``acc``, ``jerk`` (nu,) in
            control order: the commit filter's limits.
        torque_limits: (n,) [N·m or N] in ``problem.robot_joint_names`` order.
        table_height: table top height in the robot base frame [m].
        demo_times: (T,) [s]; demo_object_pose: (T, 7) object pose of the demo in the robot
            base frame (position, wxyz); object_vertices: (V, 3) object mesh vertices [m] (or
            None): the tracking metrics' reference.
        flange_site: the arm's flange site ("" without an arm): kept
            ``DEPLOY_MARGINS.flange_clearance_m`` above the table by the clearance.

    ``control_limits`` ``lower`` / ``upper`` are the spec's position limits less the
    deployment margins (:func:`retarget.deployable.position_bounds`), within the
    actuators' ctrlrange: what the optimizer commits and the export writes stays where
    the pre-flight accepts it.
    """

    control_names: tuple[str, ...]
    hand_joint_names: tuple[str, ...]
    control_limits: dict[str, np.ndarray]
    torque_limits: np.ndarray
    table_height: float
    demo_times: np.ndarray
    demo_object_pose: np.ndarray
    object_vertices: np.ndarray | None = None
    flange_site: str = ""

    def __post_init__(self) -> None:
        nu = len(self.control_names)
        missing = [k for k in _LIMIT_KEYS if k not in self.control_limits]
        if missing:
            raise ConfigError(f"PhysicsInputs.control_limits lacks {missing}")
        for k in _LIMIT_KEYS:
            v = np.asarray(self.control_limits[k], dtype=float)
            if v.shape != (nu,) or not np.all(np.isfinite(v)):
                raise ConfigError(f"PhysicsInputs.control_limits[{k!r}] must be ({nu},) finite, got shape {v.shape}")
        bad = set(self.hand_joint_names) - set(self.control_names)
        if bad:
            raise ConfigError(f"PhysicsInputs.hand_joint_names {sorted(bad)} are not controls")
        if not math.isfinite(self.table_height):
            raise ConfigError(f"PhysicsInputs.table_height {self.table_height} must be finite")
        if self.demo_object_pose.shape != (len(self.demo_times), 7):
            raise ConfigError(f"PhysicsInputs.demo_object_pose must be ({len(self.demo_times)}, 7), "
                              f"got {self.demo_object_pose.shape}")

    @classmethod
    def from_prepared(cls, prep) -> PhysicsInputs:
        """From the pipeline's :class:`retarget.pipeline.Prepared` (kinematics, demo, scene)."""
        from retarget.deployable import position_bounds

        kin, m = prep.kin, prep.problem.model
        if tuple(kin.names) != tuple(kin.spec.joint_names):
            raise ConfigError(f"control order {kin.names} is not the spec's joint order {kin.spec.joint_names}")
        lim = kin.spec.limits()
        lo, hi = ctrl_range(m, kin.names)
        plo, phi = position_bounds(kin.spec)
        limits = {"lower": np.maximum(plo, lo), "upper": np.minimum(phi, hi),
                  "vel": lim["vel"], "acc": lim["acc"], "jerk": lim["jerk"]}
        dr = prep.demo_robot
        return cls(control_names=tuple(kin.names), hand_joint_names=tuple(kin.spec.hand.joint_names),
                   control_limits={k: np.asarray(v, dtype=float) for k, v in limits.items()},
                   torque_limits=np.asarray(lim["torque"], dtype=float), table_height=float(dr.table_height),
                   demo_times=np.asarray(dr.times, dtype=float), demo_object_pose=np.asarray(dr.object_pose, dtype=float),
                   object_vertices=None if dr.object_vertices is None else np.asarray(dr.object_vertices, dtype=float),
                   flange_site=(kin.spec.flange_site or "") if kin.spec.arm is not None else "")

    def to_arrays(self, prefix: str = "phys_") -> dict[str, np.ndarray]:
        """Flat arrays for an npz (strings as unicode arrays; no objects)."""
        out = {f"{prefix}control_names": np.array(self.control_names),
               f"{prefix}hand_joint_names": np.array(self.hand_joint_names, dtype="<U64"),
               f"{prefix}torque_limits": self.torque_limits, f"{prefix}table_height": np.array(self.table_height),
               f"{prefix}demo_times": self.demo_times, f"{prefix}demo_object_pose": self.demo_object_pose}
        for k in _LIMIT_KEYS:
            out[f"{prefix}limit_{k}"] = np.asarray(self.control_limits[k], dtype=float)
        if self.object_vertices is not None:
            out[f"{prefix}object_vertices"] = self.object_vertices
        if self.flange_site:
            out[f"{prefix}flange_site"] = np.array(self.flange_site)
        return out

    @classmethod
    def from_arrays(cls, z, prefix: str = "phys_", where: str = "file") -> PhysicsInputs:
        """Inverse of :meth:`to_arrays` (``z``: an npz opened with ``allow_pickle=False``)."""
        need = [f"{prefix}{k}" for k in ("control_names", "hand_joint_names", "torque_limits", "table_height",
                                         "demo_times", "demo_object_pose")] + [f"{prefix}limit_{k}" for k in _LIMIT_KEYS]
        missing = [k for k in need if k not in z]
        if missing:
            raise FormatError(f"{where}: missing {missing}")
        vk = f"{prefix}object_vertices"
        fk = f"{prefix}flange_site"
        return cls(control_names=tuple(str(s) for s in z[f"{prefix}control_names"]),
                   hand_joint_names=tuple(str(s) for s in z[f"{prefix}hand_joint_names"]),
                   control_limits={k: np.asarray(z[f"{prefix}limit_{k}"], dtype=float) for k in _LIMIT_KEYS},
                   torque_limits=np.asarray(z[f"{prefix}torque_limits"], dtype=float),
                   table_height=float(z[f"{prefix}table_height"]), demo_times=np.asarray(z[f"{prefix}demo_times"]),
                   demo_object_pose=np.asarray(z[f"{prefix}demo_object_pose"]),
                   object_vertices=np.asarray(z[vk]) if vk in z else None,
                   flange_site=str(z[fk]) if fk in z else "")

    def evaluate(self, rep: Replay) -> TrackingMetrics:
        """Tracking metrics of a replay against the demo."""
        return evaluate_tracking(rep.times - rep.times[0], rep.object_pose, self.demo_times - self.demo_times[0],
                                 self.demo_object_pose, vertices=self.object_vertices)

    def clearance(self, model: mujoco.MjModel, tip_sites, *, pad: float = 0.0, arm_assist: bool = False):
        """The table-clearance projection of controls (:class:`retarget.clearance.TableClearance`):
        finger geoms 2 mm (at least ``DEPLOY_MARGINS.tip_clearance_m``) above the table, the
        flange ``DEPLOY_MARGINS.flange_clearance_m`` + ``pad`` [m] above it, the arm links'
        geoms ``DEPLOY_MARGINS.arm_link_clearance_m`` + ``pad``; ``arm_assist``: see
        :class:`~retarget.clearance.TableClearance`."""
        from retarget.clearance import TableClearance
        from spider_deploy.margins import DEPLOY_MARGINS

        arm = {self.flange_site: DEPLOY_MARGINS.flange_clearance_m + pad} if self.flange_site else None
        return TableClearance(model, self.control_names, tip_sites, self.table_height, self.hand_joint_names,
                              clearance=max(0.002, DEPLOY_MARGINS.tip_clearance_m), arm_sites=arm,
                              arm_link_clearance=DEPLOY_MARGINS.arm_link_clearance_m + pad if self.flange_site else None,
                              arm_assist=arm_assist)

    def commit_filter(self, problem: RetargetProblem, opt_cfg) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """The optimizer's commit filter: clearance, smoothing within the limits continuing
        the executed controls (when ``opt_cfg.commit_limit_fraction`` > 0), clearance."""
        from retarget.optimizer import smooth_commit

        clr = self.clearance(problem.model, problem.tip_site_names)
        limits, dt = self.control_limits, problem.dt

        def f(executed: np.ndarray, plan: np.ndarray) -> np.ndarray:
            plan = clr.project(plan)[0]
            if opt_cfg.commit_limit_fraction > 0:
                plan = smooth_commit(executed, plan, dt, opt_cfg, limits)
            return clr.project(plan)[0]

        return f


@dataclass(frozen=True, eq=False)
class PhysicsOutcome:
    """What :func:`optimize_physics` returns.

    ``ctrl`` (N−1, nu): the plan (the refined splice when it was kept); ``replay`` and
    ``metrics``: its replay in the plain scene and the tracking metrics of that replay;
    ``feasibility``: the checks on the first plan's replay; ``refinement``: what the
    refinement did (``attempted``, ``kept``, segment, metrics before/after);
    ``sim_steps``: physics steps of every rollout; ``optimize_s``: wall time of the
    optimizer runs [s]; ``results``: the optimizer results (first run, then the refinement).
    """

    ctrl: np.ndarray
    replay: Replay
    metrics: TrackingMetrics
    feasibility: FeasibilityReport
    refinement: dict
    sim_steps: int
    optimize_s: float
    results: list = field(default_factory=list)

    @property
    def result(self):
        """The first optimizer result (:class:`retarget.optimizer.RetargetResult`)."""
        return self.results[0]


def score(m: TrackingMetrics) -> float:
    """Lower is better: the strict rule's quantities, NaN worst."""
    v = m.object_pos_err_mean_m + 0.1 * m.object_rot_err_mean_rad + 0.5 * m.object_pos_err_final_m
    return v if math.isfinite(v) else math.inf


def sub_problem(problem: RetargetProblem, a: int, e: int, state: SimState) -> RetargetProblem:
    """Rows ``a .. e - 1`` of ``problem``, starting from ``state``."""
    rows = slice(a, e)
    return RetargetProblem(
        model=problem.model, spec=problem.spec, ctrl_ref=problem.ctrl_ref[rows],
        qpos_robot_ref=problem.qpos_robot_ref[rows], object_ref=problem.object_ref[rows],
        palm_ref=problem.palm_ref[rows], robot_joint_names=problem.robot_joint_names,
        palm_site_name=problem.palm_site_name, object_body_name=problem.object_body_name,
        object_joint_name=problem.object_joint_name, tip_site_names=problem.tip_site_names,
        tip_ref=None if problem.tip_ref is None else problem.tip_ref[rows],
        contact_flags=None if problem.contact_flags is None else problem.contact_flags[rows],
        contact_points_obj=problem.contact_points_obj, initial_state=state, actuator_names=problem.actuator_names,
        dt=problem.dt, name=problem.name + f"[{a}:{e}]",
    )


def state_at(rep: Replay, problem: RetargetProblem, row: int) -> SimState:
    """The replay's state at ``row`` as a start state (ctrl = the control applied before it)."""
    ctrl = rep.ctrl[row - 1] if row > 0 else problem.ctrl_ref[0]
    return SimState.from_qpos(problem.model, rep.qpos[row], rep.qvel[row], ctrl=ctrl)


def _run(problem, cfg, backend: str, progress, commit_filter, backend_kwargs: dict, wrap):
    from retarget.backends import make_backend
    from retarget.optimizer import optimize

    cb = None if progress is None else (lambda ev: progress("optimizer", ev))
    with make_backend(backend, problem, cfg, **backend_kwargs) as be:
        return optimize(problem, cfg, backend=be if wrap is None else wrap(be), progress=cb,
                        commit_filter=commit_filter)


def optimize_physics(problem: RetargetProblem, inputs: PhysicsInputs, opt_cfg, *, backend: str = "cpu",
                     feasibility: FeasibilityConfig | None = None, refine: bool = True, refine_guidance: float = 2.0,
                     refine_budget_s: float | None = None, started: float | None = None,
                     progress: Callable | None = None, backend_kwargs: dict | None = None,
                     wrap_backend: Callable | None = None) -> PhysicsOutcome:
    """Optimize ``problem``, replay, check, and refine the first divergent stretch.

    Args:
        opt_cfg: :class:`retarget.config.OptimizerConfig`.
        backend: rollout backend name (``cpu``, ``warp``); ``backend_kwargs`` go to its
            constructor (e.g. ``device``, ``status`` for Warp).
        feasibility: the checks' thresholds (defaults: :class:`FeasibilityConfig`).
        refine, refine_guidance, refine_budget_s: see :class:`retarget.pipeline.PipelineConfig`
            (``refine_guidance`` > 0: the refinement runs WITH guidance at that factor on the
            preset's force, whether or not the preset enables it; 0: without guidance);
            ``started``: ``time.perf_counter()`` of the whole run, for the budget.
        progress: ``progress(kind, payload)``: ``("stage", (name, detail))`` and
            ``("optimizer", ProgressEvent)``.
        wrap_backend: ``wrap(backend) -> backend`` the optimizer sees (e.g. a timer).
    """
    feasibility = FeasibilityConfig() if feasibility is None else feasibility
    started = time.perf_counter() if started is None else started
    kw = dict(backend_kwargs or {})
    stage = (lambda name, detail=None: None) if progress is None else (lambda n, d=None: progress("stage", (n, d)))
    commit = inputs.commit_filter(problem, opt_cfg)
    t0 = time.perf_counter()
    result = _run(problem, opt_cfg, backend, progress, commit, kw, wrap_backend)
    results = [result]
    sim_steps = int(result.rollout_steps)
    t_opt = time.perf_counter() - t0
    stage("feasibility")
    first = check_first_pass(problem, inputs, result, feasibility)
    elapsed = time.perf_counter() - started
    plan = plan_refinement(problem, first, opt_cfg, t_opt, refine=refine, refine_guidance=refine_guidance,
                           refine_budget_s=refine_budget_s, elapsed_s=elapsed,
                           first_iterations_per_tick=iterations_per_tick(result))
    res2 = None
    if plan is not None:
        t0 = time.perf_counter()
        stage("refine", tuple(first.refinement["segment_s"]))
        res2 = _run(plan.problem, plan.config, backend, progress, commit, kw, wrap_backend)
        results.append(res2)
        sim_steps += int(res2.rollout_steps)
        t_opt += time.perf_counter() - t0
        first.refinement["wall_s"] = time.perf_counter() - t0
        first.refinement.update(record_iterations(res2))
    return finish_physics(problem, inputs, first, plan, res2, results=results, sim_steps=sim_steps, optimize_s=t_opt)


@dataclass(frozen=True, eq=False)
class FirstPass:
    """The first optimizer pass replayed and checked (:func:`check_first_pass`)."""

    ctrl: np.ndarray
    replay: Replay
    metrics: TrackingMetrics
    feasibility: FeasibilityReport
    refinement: dict


@dataclass(frozen=True, eq=False)
class RefinementPlan:
    """The re-optimization of the first divergent stretch (:func:`plan_refinement`):
    rows ``start`` .. ``end`` − 1 of the problem as ``problem`` (starting from the first
    pass's replayed state), optimized with ``config`` (stronger guidance)."""

    problem: RetargetProblem
    config: object  # retarget.config.OptimizerConfig
    start: int
    end: int


def check_first_pass(problem: RetargetProblem, inputs: PhysicsInputs, result, feasibility: FeasibilityConfig) -> FirstPass:
    """Replay the first pass's controls in the plain scene, evaluate and check them."""
    rep = replay(problem, result.ctrl)
    metrics = inputs.evaluate(rep)
    obj_err = np.linalg.norm(rep.object_pose[:, :3] - problem.object_ref[:, :3], axis=1)
    feas = check_feasibility(rep, problem, inputs.torque_limits, obj_err, feasibility)
    refinement: dict = {"attempted": False,
                        "replay_object_deviation_m": float(np.abs(rep.object_pose[:, :3]
                                                                  - result.object_pose[:, :3]).max())}
    return FirstPass(ctrl=result.ctrl, replay=rep, metrics=metrics, feasibility=feas, refinement=refinement)


def iterations_per_tick(result) -> float | None:
    """The mean iterations per tick of an optimizer result (None without ticks)."""
    ticks = getattr(result, "ticks", ())
    return sum(t.iterations for t in ticks) / len(ticks) if ticks else None


def record_iterations(result) -> dict:
    """What a refinement's optimizer result ran: ticks, iterations, early stops and the
    seconds per iteration (the report's ``refinement`` keys)."""
    ticks = result.ticks
    n_it = int(sum(t.iterations for t in ticks))
    wall = float(sum(t.wall_time for t in ticks))
    return {"ticks": len(ticks), "iterations": n_it, "early_stops": int(sum(t.early_stop for t in ticks)),
            "seconds_per_iteration": wall / n_it if n_it else None}


def refinement_config(opt_cfg, refine_guidance: float):
    """The refinement's optimizer config: guidance at ``refine_guidance`` × the preset's
    force, released a quarter of the iterations later (on also where the preset leaves it
    off); ``refine_guidance`` 0: without guidance."""
    g = opt_cfg.guidance
    k = refine_guidance
    if k > 0:
        strong = cfg_replace(g, enabled=True, force_weight_ratio=g.force_weight_ratio * k,
                             stiffness=g.stiffness * k, max_force=g.max_force * k,
                             release_fraction=min(1.0, g.release_fraction + 0.25))
    else:
        strong = cfg_replace(g, enabled=False)
    return cfg_replace(opt_cfg, guidance=strong)


def least_iterations_per_tick(cfg, guided: bool) -> int:
    """The fewest iterations a tick of ``cfg`` can run: the early stop fires from
    ``min_iterations`` on, and with guidance only once it is released."""
    from retarget.guidance import release_iteration

    r = release_iteration(cfg.guidance, cfg.max_iterations) if guided and cfg.guidance.enabled else 0
    return min(cfg.max_iterations, max(cfg.min_iterations, r + 1))


def plan_refinement(problem: RetargetProblem, first: FirstPass, opt_cfg, optimize_s: float, *, refine: bool = True,
                    refine_guidance: float = 2.0, refine_budget_s: float | None = None,
                    elapsed_s: float = 0.0, first_iterations_per_tick: float | None = None) -> RefinementPlan | None:
    """The refinement of the first divergent stretch of ``first`` (from one tick before it
    to two ticks after it), or None (``refine`` off, nothing diverges, the stretch is too
    short, or the run so far ``elapsed_s`` plus its estimated cost exceeds
    ``refine_budget_s``). Records what it decided in ``first.refinement``.

    The estimate is the stretch's share of the first pass's ``optimize_s``, scaled by the
    iterations per tick the refinement runs at least (:func:`least_iterations_per_tick`:
    with guidance, 9 of 12 where the first pass stops at 6) over the first pass's
    ``first_iterations_per_tick`` (unscaled when that is not given)."""
    feas = first.feasibility
    if not (refine and feas.divergent_segments):
        return None
    a_s, b_s = feas.divergent_segments[0]
    tick_rows = opt_cfg.tick_steps(problem.dt)
    a = max(0, int(round(a_s / problem.dt)) - tick_rows)
    e = min(problem.n_rows, int(round(b_s / problem.dt)) + 2 * tick_rows)
    rcfg = refinement_config(opt_cfg, refine_guidance)
    factor = 1.0
    if first_iterations_per_tick:
        least = least_iterations_per_tick(rcfg, problem.has_guidance_inputs)
        factor = max(1.0, least / first_iterations_per_tick)
    estimate = optimize_s * (e - a) / max(problem.n_rows, 1) * factor
    first.refinement.update(segment_s=[a_s, b_s], rows=[a, e], estimate_s=estimate, estimate_iteration_factor=factor)
    budget_ok = refine_budget_s is None or elapsed_s + estimate <= refine_budget_s
    if not (a < e - 2 and budget_ok):
        return None
    first.refinement.update(attempted=True)
    sub = sub_problem(problem, a, e, state_at(first.replay, problem, a))
    return RefinementPlan(problem=sub, config=rcfg, start=a, end=e)


def finish_physics(problem: RetargetProblem, inputs: PhysicsInputs, first: FirstPass, plan: RefinementPlan | None,
                   refined, *, results: list, sim_steps: int, optimize_s: float) -> PhysicsOutcome:
    """The outcome: the refined splice (the first plan up to the stretch, the refined one,
    the first plan after it) when ``refined`` (the refinement's optimizer result) makes the
    whole trajectory evaluate better, else the first pass."""
    ctrl, rep, metrics, refinement = first.ctrl, first.replay, first.metrics, first.refinement
    if plan is not None and refined is not None:
        t0 = time.perf_counter()
        a = plan.start
        ctrl2 = np.concatenate([ctrl[:a], refined.ctrl, ctrl[a + len(refined.ctrl):]])
        rep2 = replay(problem, ctrl2)
        m2 = inputs.evaluate(rep2)
        better = score(m2) < score(metrics)
        refinement.update(kept=bool(better), before=metrics.to_dict(), after=m2.to_dict(),
                          wall_s=refinement.get("wall_s", 0.0) + time.perf_counter() - t0)
        if better:
            ctrl, rep, metrics = ctrl2, rep2, m2
    return PhysicsOutcome(ctrl=ctrl, replay=rep, metrics=metrics, feasibility=first.feasibility,
                          refinement=refinement, sim_steps=sim_steps, optimize_s=optimize_s, results=results)
