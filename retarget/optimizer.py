"""Annealed sampling MPC (SPIDER's physics optimizer), numpy only and backend-agnostic.

Per tick (receding horizon): optimise the controls of the next ``horizon`` seconds,
execute the first ``tick`` seconds in the nominal world (guidance off), make its final
state (warm-start included) the state of every world, shift the plan, append the tail,
repeat until the demo ends.

Per iteration ``i`` of a tick (``N`` = ``max_iterations``):

1. **Noise** on ``K`` knots, linearly interpolated to every step and added to the dense
   mean: ``σ[k, j] = s_k · c_j · g_i`` with ``s_k`` growing linearly from
   ``near_scale`` (k = 0) to ``far_scale`` (k = K−1), ``c_j`` per control component
   (arm joints, wrist translation/rotation, fingers) and ``g_i = β^i``, ``β =
   final_scale^(1/N)``. Knots sit at the centres of K equal segments of the horizon
   (:func:`knot_positions`); before the first knot the noise ramps from 0 at the last
   executed control (``anchor_start``, so plans continue the executed controls without a
   jump), after the last knot it is held. Sample 0 is the mean itself; ``max(1, round(exploit_fraction · S))``
   exploit samples get ``exploit_scale`` × σ; the rest full σ. Controls are clipped to
   the actuators' ctrlrange.
2. **Rollout** of all S samples in all V variations (one backend call), guidance scale
   from the curriculum (:mod:`retarget.guidance`); scores = worst case / CVaR over V.
3. **Weighting**: top ``top_fraction`` (at least one), z-normalised, softmax with
   ``temperature``; NaN/inf scores are the worst and never weighted (unless every
   sample diverged: then the mean is kept). New mean = weighted average of samples.
4. **Early stop** (only in guidance-free iterations, after ``min_iterations``): when
   ``score(mean) − best score < tolerance``.

The committed plan is the best guidance-free candidate of the tick: per guidance-free
iteration the candidate is the mean (sample 0) unless a sample beats it by at least
``tolerance`` (then that sample). In guidance-free iterations the last sample slot holds
the incumbent (the best guidance-free plan so far; at first the tick's incoming plan),
so the commitment is never worse than the incoming plan even when the guided iterations
led the mean astray. With ``reference_sample`` the slot before it holds the window's
reference controls, so it is never worse than replaying the reference from this state
either. Preferring the evaluated mean keeps the executed
controls free of single-sample noise; evaluating every candidate guidance-free keeps
the commitment honest (never worse than the incoming plan under guidance-free physics).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from retarget.backends.base import COST_TERMS, RolloutBackend
from retarget.config import FeedforwardConfig, NoiseConfig, OptimizerConfig, WeightingConfig
from retarget.costs import joint_groups
from retarget.guidance import curriculum, release_iteration
from retarget.problem import RetargetProblem, SimState
from retarget.robust import VariationSet, aggregate
from spider_deploy.errors import ConfigError
from spider_deploy.trajectory import gaussian_smooth

__all__ = [
    "ProgressEvent",
    "RetargetResult",
    "TickStats",
    "anneal_schedule",
    "component_scales",
    "elite_weights",
    "feedforward_controls",
    "interpolation_matrix",
    "knot_positions",
    "smooth_commit",
    "knot_scales",
    "n_exploit",
    "optimize",
    "sample_controls",
]


# --- building blocks (pure numpy, tested one by one) ---------------------------------------


def knot_positions(horizon: int, n_knots: int) -> np.ndarray:
    """(K,) knot positions [steps, float]: centres of K equal segments of steps 0..H−1.

    E.g. H = 160, K = 4 → 19.5, 59.5, 99.5, 139.5 (spacing H/K = one 0.4 s tick).
    """
    if horizon < 1 or n_knots < 1:
        raise ConfigError(f"knot_positions: horizon {horizon} and n_knots {n_knots} must be >= 1")
    return (np.arange(n_knots) + 0.5) * horizon / n_knots - 0.5


def interpolation_matrix(horizon: int, n_knots: int, anchor_start: bool = False) -> np.ndarray:
    """(H, K) weights: dense[h] = Σ_k W[h, k] · knot[k]; linear between knots, constant
    after the last one.

    Before the first knot the noise is held constant (rows sum to 1), or with
    ``anchor_start`` it ramps linearly from 0 at step −1 (the last executed control) to the
    first knot, so every sample continues the executed controls without a jump: a jump of
    the near-knot noise (σ = 0.015 rad on an arm joint) at each 0.4 s tick start is a
    velocity step of 1.5 rad/s at dt = 0.01 s, which no robot can follow.
    """
    pos = knot_positions(horizon, n_knots)
    h = np.arange(horizon, dtype=float)
    W = np.zeros((horizon, n_knots))
    if n_knots == 1:
        W[:, 0] = 1.0
    else:
        x = np.clip(h, pos[0], pos[-1])
        k = np.clip(np.searchsorted(pos, x, side="right") - 1, 0, n_knots - 2)
        a = (x - pos[k]) / (pos[k + 1] - pos[k])
        W[np.arange(horizon), k] = 1.0 - a
        W[np.arange(horizon), k + 1] += a
    if anchor_start:
        before = h < pos[0]
        W[before, 0] = (h[before] + 1.0) / (pos[0] + 1.0)
    return W


def knot_scales(cfg: NoiseConfig) -> np.ndarray:
    """(K,) s_k, linear from ``near_scale`` (nearest knot) to ``far_scale``."""
    if cfg.n_knots == 1:
        return np.array([cfg.far_scale])
    return np.linspace(cfg.near_scale, cfg.far_scale, cfg.n_knots)


def anneal_schedule(cfg: NoiseConfig, n_iterations: int) -> np.ndarray:
    """(N,) g_i = β^i with β = final_scale^(1/N): 1 at i = 0, final_scale^((N−1)/N) last."""
    if n_iterations < 1:
        raise ConfigError(f"n_iterations must be >= 1, got {n_iterations}")
    beta = cfg.final_scale ** (1.0 / n_iterations)
    return beta ** np.arange(n_iterations)


def component_scales(actuator_names: tuple[str, ...], cfg: NoiseConfig) -> np.ndarray:
    """(nu,) c_j by control group (:func:`retarget.costs.joint_groups`)."""
    table = {"arm": cfg.arm, "wrist_pos": cfg.wrist_pos, "wrist_rot": cfg.wrist_rot, "finger": cfg.finger}
    return np.array([table[g] for g in joint_groups(actuator_names)], dtype=float)


def n_exploit(n_samples: int, fraction: float) -> int:
    """Exploit samples: ``max(1, round(fraction · S))``, at most S − 2 (sample 0 is the
    mean, at least one explores); 0 only if S < 3."""
    if n_samples < 3:
        return 0
    return int(min(max(1, round(fraction * n_samples)), n_samples - 2))


def elite_weights(scores: np.ndarray, cfg: WeightingConfig) -> np.ndarray:
    """(S,) weights summing to 1 over the top ``top_fraction`` finite scores (lower is
    better): z-normalised, softmax(−z / temperature). Non-finite scores get 0. If every
    score is non-finite, all weight goes to sample 0 (keep the mean)."""
    s = np.asarray(scores, dtype=float)
    w = np.zeros(s.shape[0])
    finite = np.isfinite(s)
    nf = int(finite.sum())
    if nf == 0:
        w[0] = 1.0
        return w
    k = min(nf, max(1, int(np.ceil(cfg.top_fraction * s.shape[0]))))
    ranked = np.where(finite, s, np.inf)
    top = np.argsort(ranked, kind="stable")[:k]
    e = s[top]
    sd = e.std()
    z = (e - e.mean()) / sd if sd > 0 else np.zeros(k)
    logits = -z / cfg.temperature
    p = np.exp(logits - logits.max())
    w[top] = p / p.sum()
    return w


def sample_controls(
    rng: np.random.Generator,
    mean: np.ndarray,
    sigma_knots: np.ndarray,
    interp: np.ndarray,
    n_samples: int,
    n_exploit_samples: int,
    exploit_scale: float,
    lower: np.ndarray,
    upper: np.ndarray,
    dtype: type = np.float64,
) -> np.ndarray:
    """(S, H, nu) samples: row 0 = ``mean``, then exploit rows, then full-noise rows.

    Args:
        mean: (H, nu) current mean (inside the bounds).
        sigma_knots: (K, nu) σ per knot and component.
        interp: (H, K) :func:`interpolation_matrix`.
        lower, upper: (nu,) bounds (±inf allowed).
        dtype: of the returned samples: float32 for a backend that simulates in float32
            (half the host memory traffic of this, the largest host step of an iteration:
            1024 × 320 × 23 values), float64 otherwise. The random draws are the same.
    """
    H, nu = mean.shape
    K = sigma_knots.shape[0]
    eps = rng.standard_normal((n_samples, K, nu)) * sigma_knots
    eps[0] = 0.0
    eps[1 : 1 + n_exploit_samples] *= exploit_scale
    out = np.einsum("hk,skj->shj", interp.astype(dtype), eps.astype(dtype), optimize=True)
    out += mean.astype(dtype)[None]
    np.clip(out, np.asarray(lower, dtype), np.asarray(upper, dtype), out=out)
    out[0] = mean
    return out


def feedforward_controls(problem: RetargetProblem, cfg: FeedforwardConfig) -> np.ndarray:
    """(N, nu) servo targets that make the robot follow ``qpos_robot_ref`` in free space.

    For each position-servo actuator on joint j (gain k_p, bias ``[0, −k_p, −k_v]``):
    ``u = q + (τ + k_v q̇)/k_p`` where τ is the joint force of the reference motion from
    ``mj_inverse`` (contacts disabled, object at its reference pose), minus the gravity
    compensation the actuator already adds. ``q̇``, ``q̈`` are central differences of the
    Gaussian-smoothed reference. Offsets are clipped per group, the result to ctrlrange.
    Actuators that are not position servos keep ``ctrl_ref``. Disabled: ``ctrl_ref``.
    """
    ctrl = problem.ctrl_ref.copy()
    if not cfg.enabled:
        return ctrl
    m = problem.model.__copy__()
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    d = mujoco.MjData(m)
    problem.start_state.apply(m, d)
    ids = problem.actuator_ids
    # actuator i drives robot joint i (RetargetProblem's convention) - check it's a servo on it
    trn = m.actuator_trnid[ids, 0]
    servo = (
        (m.actuator_trntype[ids] == int(mujoco.mjtTrn.mjTRN_JOINT))
        & (trn == problem.joint_ids)
        & (m.actuator_gaintype[ids] == int(mujoco.mjtGain.mjGAIN_FIXED))
        & (m.actuator_biastype[ids] == int(mujoco.mjtBias.mjBIAS_AFFINE))
        & np.isclose(m.actuator_biasprm[ids, 1], -m.actuator_gainprm[ids, 0])
        & (m.actuator_gainprm[ids, 0] > 0)
    )
    if not servo.any():
        return ctrl
    kp = m.actuator_gainprm[ids, 0]
    kv = -m.actuator_biasprm[ids, 2]
    q = problem.qpos_robot_ref
    qs = gaussian_smooth(q, cfg.smoothing)
    qd = np.gradient(qs, problem.dt, axis=0)
    qdd = np.gradient(qd, problem.dt, axis=0)
    dof = problem.dof_adr
    actgc = m.jnt_actgravcomp[problem.joint_ids] > 0
    oa = problem.object_qpos_adr
    tau = np.empty_like(q)
    for t in range(q.shape[0]):
        d.qpos[problem.qpos_adr] = q[t]
        d.qpos[oa : oa + 7] = problem.object_ref[t]
        d.qvel[:] = 0.0
        d.qacc[:] = 0.0
        d.qvel[dof] = qd[t]
        d.qacc[dof] = qdd[t]
        mujoco.mj_inverse(m, d)
        tau[t] = d.qfrc_inverse[dof] - np.where(actgc, d.qfrc_gravcomp[dof], 0.0)
    off = (tau + kv * qd) / np.where(servo, kp, 1.0)
    groups = np.array(joint_groups(problem.actuator_names or ()))
    lim = np.where(groups == "finger", cfg.max_offset_hand, cfg.max_offset_arm)
    off = np.clip(off, -lim, lim)
    u = np.where(servo, q + off, ctrl)
    lo, hi = problem.ctrl_range
    return np.clip(u, lo, hi)


# --- results and progress -------------------------------------------------------------------


@dataclass(frozen=True)
class ProgressEvent:
    """Reported after every iteration (``iteration`` 0-based) and at the end of each tick
    (``tick_done``). Scores are mean per-step costs (≈ metres of object error)."""

    tick: int
    n_ticks: int
    iteration: int
    n_iterations: int
    step: int
    n_steps: int
    best_score: float
    mean_score: float
    guidance: float
    elapsed: float
    tick_done: bool = False


@dataclass(frozen=True, eq=False)
class TickStats:
    """One MPC tick: window start row, iterations run, score histories (per iteration:
    score of the mean (sample 0) and best score), guidance scales, committed score,
    wall time [s], whether early stop fired, terms of the committed plan (mean over V
    of the window-mean unweighted errors), iterations whose rollouts overflowed a
    contact/constraint buffer (results suspect; should be 0)."""

    start: int
    iterations: int
    mean_scores: np.ndarray
    best_scores: np.ndarray
    guidance: np.ndarray
    committed_score: float
    wall_time: float
    early_stop: bool
    committed_terms: dict[str, float] = field(default_factory=dict)
    overflow_iterations: int = 0


@dataclass(frozen=True, eq=False)
class RetargetResult:
    """The optimised trajectory on the sim clock (N rows: row 0 = initial state).

    Attributes:
        ctrl: (N−1, nu) committed robot controls (row t held during step t).
        qpos: (N, nq), qvel: (N, nv) scene state; time: (N,) [s].
        object_pose, palm_pose: (N, 7); tip_pos: (N, n_tips, 3).
        tip_contact: (N−1, n_tips) bool; object_contact_force: (N−1,) [N] (after step t).
        costs: (N−1,) per-step cost; terms: {name: (N−1,)} unweighted errors.
        ticks: per-tick statistics; variation_set: the variations used.
        final_state: state after the last step; wall_time [s]; rollout_steps: physics
            steps simulated by the backend (all worlds).
    """

    ctrl: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    time: np.ndarray
    object_pose: np.ndarray
    palm_pose: np.ndarray
    tip_pos: np.ndarray
    tip_contact: np.ndarray
    object_contact_force: np.ndarray
    costs: np.ndarray
    terms: dict[str, np.ndarray]
    ticks: tuple[TickStats, ...]
    variation_set: VariationSet
    config: OptimizerConfig
    final_state: SimState
    wall_time: float
    rollout_steps: int
    actuator_names: tuple[str, ...] = ()


# --- the optimizer ------------------------------------------------------------------------------


def _initial_site_poses(problem: RetargetProblem) -> tuple[np.ndarray, np.ndarray]:
    m = problem.model
    d = mujoco.MjData(m)
    problem.start_state.apply(m, d)
    mujoco.mj_forward(m, d)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, problem.palm_site_name)
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, d.site_xmat[sid])
    palm = np.concatenate([d.site_xpos[sid], q])
    tips = np.array([d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, t)] for t in problem.tip_site_names]).reshape(-1, 3)
    return palm, tips


def optimize(
    problem: RetargetProblem,
    cfg: OptimizerConfig,
    *,
    backend: RolloutBackend | None = None,
    progress: Callable[[ProgressEvent], None] | None = None,
    tail: str = "residual",
    commit_filter: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> RetargetResult:
    """Retarget ``problem`` with annealed sampling MPC; see the module docstring.

    Args:
        problem: scene + references.
        cfg: optimizer config (e.g. :func:`retarget.config.preset`).
        backend: a :class:`~retarget.backends.base.RolloutBackend` built for this problem
            and config (default: a :class:`~retarget.backends.cpu.CpuBackend`, closed
            on return). Its committed state is reset to ``problem.initial_state``.
        progress: called with a :class:`ProgressEvent` after every iteration.
        tail: how the shifted plan is extended by one tick: ``"reference"`` appends the
            reference controls (the paper); ``"residual"`` appends the reference plus the
            committed plan's last offset from its reference (no jump at the horizon end
            when the plan compensates, e.g., servo sag or grip squeeze).
        commit_filter: ``commit_filter(executed, plan) -> plan``: makes the tick's plan
            (H, nu) something the robot can execute, continuing the last executed controls
            (k, nu) — e.g. :func:`smooth_commit` (joint limits) and table clearance; it runs
            before the nominal world executes the tick. None commits the sampled controls
            as they are (the paper).

    Returns:
        :class:`RetargetResult`. Deterministic: same problem, config and seed → the same
        result bit for bit (on the same backend and thread-count-independent).
    """
    if tail not in ("reference", "residual"):
        raise ConfigError(f"optimize: tail {tail!r} must be 'reference' or 'residual'")
    own_backend = backend is None
    if backend is None:
        from retarget.backends.cpu import CpuBackend

        backend = CpuBackend(problem, cfg)
    try:
        return _optimize(problem, cfg, backend, progress, tail, commit_filter)
    finally:
        if own_backend:
            backend.close()


_HISTORY_ROWS = 20  # executed controls the committed smoothing continues (0.2 s at 10 ms)


def smooth_commit(executed: np.ndarray, plan: np.ndarray, dt: float, cfg: OptimizerConfig,
                  limits: dict) -> np.ndarray:
    """``plan`` (H, nu) smoothed to within ``cfg.commit_limit_fraction`` of the joint
    limits (``limits``: ``lower``, ``upper``, ``vel``, ``acc``, ``jerk``, arrays (nu,)) as
    the continuation of the last rows of ``executed`` (k, nu), which are kept."""
    from spider_deploy.trajectory import smooth_within_limits

    hist = executed[-_HISTORY_ROWS:]
    seq = np.concatenate([hist, plan])
    xs, _ = smooth_within_limits(seq, dt, lower=limits["lower"], upper=limits["upper"], vel=limits["vel"],
                                 acc=limits["acc"], jerk=limits["jerk"], fraction=cfg.commit_limit_fraction,
                                 cutoff_hz=cfg.commit_cutoff_hz, pin_rows=len(hist), max_rounds=12)
    return xs[len(hist):]


def _optimize(problem, cfg, backend, progress, tail, commit_filter=None) -> RetargetResult:
    t_start = time.perf_counter()
    dt = problem.dt
    H = cfg.horizon_steps(dt)
    T = cfg.tick_steps(dt)
    S = cfg.n_samples
    N_iter = cfg.max_iterations
    if backend.horizon != H or backend.n_samples != S or backend.nu != problem.nu:
        raise ConfigError(
            f"backend sized for S={backend.n_samples}, H={backend.horizon}, nu={backend.nu}; "
            f"the config needs S={S}, H={H}, nu={problem.nu}"
        )
    lo, hi = problem.ctrl_range
    interp = interpolation_matrix(H, cfg.noise.n_knots, cfg.noise.anchor_start)
    sk = knot_scales(cfg.noise)
    cj = component_scales(problem.actuator_names, cfg.noise)
    gi = anneal_schedule(cfg.noise, N_iter)
    n_exp = n_exploit(S, cfg.noise.exploit_fraction)
    guided = problem.has_guidance_inputs and cfg.guidance.enabled
    r_iter = release_iteration(cfg.guidance, N_iter) if guided else 0
    rng = np.random.default_rng(cfg.seed)
    udtype = getattr(backend, "control_dtype", np.float64)
    n_steps = problem.n_steps
    n_ticks = -(-n_steps // T)
    ctrl_ref = feedforward_controls(problem, cfg.feedforward)

    def ref_rows(a: int, b: int) -> np.ndarray:
        return ctrl_ref[np.minimum(np.arange(a, b), problem.n_rows - 1)]

    backend.reset(problem.initial_state)
    plan = ref_rows(0, H).copy()
    executed = np.asarray(problem.initial_state.ctrl_history, float)[-1:].copy()  # the control held at t = 0
    ticks: list[TickStats] = []
    trajs = []
    rollout_steps = 0
    V = backend.n_variations
    for tick in range(n_ticks):
        t_tick = time.perf_counter()
        start = tick * T
        h_exec = min(T, n_steps - start)
        window = problem.window(start, H)
        backend.set_tick(window)
        mean = np.clip(plan, lo, hi)
        best_u, best_score, best_terms = mean.copy(), np.inf, {}  # best_u: incumbent
        ref_window = np.clip(ref_rows(start, start + H), lo, hi) if cfg.reference_sample else None
        mean_hist, best_hist, g_hist = [], [], []
        early = False
        it = 0
        n_overflow = 0
        for it in range(N_iter):
            g = curriculum(cfg.guidance, it, N_iter) if guided else 0.0
            sigma = sk[:, None] * cj[None, :] * gi[it]
            U = sample_controls(rng, mean, sigma, interp, S, n_exp, cfg.noise.exploit_scale, lo, hi, udtype)
            if cfg.reference_sample and S >= 4:
                U[-2] = ref_window
            if g == 0.0 and S >= 3:
                # incumbent: the best guidance-free plan so far (at first: the incoming plan,
                # which guided iterations never scored without guidance) takes the last slot
                U[-1] = best_u
            res = backend.rollout(U, guidance_scale=g, terms=(g == 0.0))
            rollout_steps += S * V * H
            n_overflow += int(res.overflow)
            scores = aggregate(res.costs, cfg.variations)
            b = int(np.argmin(np.where(np.isfinite(scores), scores, np.inf)))
            mean_hist.append(float(scores[0]))
            best_hist.append(float(scores[b]))
            g_hist.append(g)
            if g == 0.0:
                # candidate: the mean (sample 0, smooth) unless a sample beats it by >= tol
                c = 0 if scores[0] <= scores[b] + cfg.tolerance else b
                if scores[c] < best_score:
                    best_score, best_u = float(scores[c]), U[c].astype(np.float64)
                    best_terms = {k: float(np.mean(v[c])) for k, v in res.terms.items()}
            w = elite_weights(scores, cfg.weighting)
            mean = np.einsum("s,shj->hj", w, U)
            if progress is not None:
                progress(
                    ProgressEvent(tick, n_ticks, it, N_iter, start, n_steps, float(scores[b]), float(scores[0]),
                                  g, time.perf_counter() - t_start)
                )
            improvement = scores[0] - scores[b]
            if g == 0.0 and it + 1 >= cfg.min_iterations and it >= r_iter and improvement < cfg.tolerance:
                early = it + 1 < N_iter
                break
        if not np.isfinite(best_score):
            # every guidance-free sample diverged: fall back to the incoming mean
            best_u = np.clip(plan, lo, hi)
        if commit_filter is not None:
            best_u = np.asarray(commit_filter(executed, best_u), dtype=float)
        executed = np.concatenate([executed, best_u[:h_exec]])[-_HISTORY_ROWS:]
        traj = backend.step_nominal(best_u[:h_exec])
        trajs.append(traj)
        ticks.append(
            TickStats(
                start=start,
                iterations=it + 1,
                mean_scores=np.array(mean_hist),
                best_scores=np.array(best_hist),
                guidance=np.array(g_hist),
                committed_score=best_score,
                wall_time=time.perf_counter() - t_tick,
                early_stop=early,
                committed_terms=best_terms,
                overflow_iterations=n_overflow,
            )
        )
        if progress is not None:
            progress(
                ProgressEvent(tick, n_ticks, it, N_iter, start + h_exec, n_steps, best_score,
                              mean_hist[0], 0.0, time.perf_counter() - t_start, tick_done=True)
            )
        # shift the plan and extend it by one tick
        new_tail = ref_rows(start + H, start + H + T)
        if tail == "residual":
            new_tail = new_tail + (best_u[-1] - ref_rows(start + H - 1, start + H)[0])
        plan = np.clip(np.concatenate([best_u[T:], new_tail])[:H], lo, hi)

    return _assemble(problem, cfg, backend, trajs, ticks, rollout_steps, time.perf_counter() - t_start)


def _assemble(problem, cfg, backend, trajs, ticks, rollout_steps, wall) -> RetargetResult:
    st0 = problem.initial_state
    m = problem.model
    palm0, tips0 = _initial_site_poses(problem)
    q0 = st0.qpos(m)
    v0 = st0.physics[1 + m.nq : 1 + m.nq + m.nv]
    oa = problem.object_qpos_adr
    cat = np.concatenate
    names = list(COST_TERMS) + [k for k in trajs[0].terms if k not in COST_TERMS]
    terms = {k: cat([t.terms[k] for t in trajs]) for k in names}
    return RetargetResult(
        ctrl=cat([t.ctrl for t in trajs]),
        qpos=cat([q0[None], *[t.qpos for t in trajs]]),
        qvel=cat([v0[None], *[t.qvel for t in trajs]]),
        time=st0.physics[0] + problem.dt * np.arange(problem.n_rows),
        object_pose=cat([q0[None, oa : oa + 7], *[t.object_pose for t in trajs]]),
        palm_pose=cat([palm0[None], *[t.palm_pose for t in trajs]]),
        tip_pos=cat([tips0[None], *[t.tip_pos for t in trajs]]),
        tip_contact=cat([t.tip_contact for t in trajs]),
        object_contact_force=cat([t.object_contact_force for t in trajs]),
        costs=cat([t.costs for t in trajs]),
        terms=terms,
        ticks=tuple(ticks),
        variation_set=backend.variation_set,
        config=cfg,
        final_state=trajs[-1].final_state,
        wall_time=wall,
        rollout_steps=rollout_steps,
        actuator_names=problem.actuator_names,
    )
