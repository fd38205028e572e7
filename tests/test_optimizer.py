"""Annealed sampling MPC: building blocks, a toy problem with a known optimum, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_backend_cpu import pinch_problem

import spider_deploy.config as C
from retarget.backends.base import NominalTrajectory, RolloutBackend, RolloutResult
from retarget.config import NoiseConfig, VariationConfig, WeightingConfig, preset
from retarget.optimizer import (
    anneal_schedule,
    component_scales,
    elite_weights,
    interpolation_matrix,
    knot_positions,
    knot_scales,
    n_exploit,
    optimize,
    sample_controls,
)
from retarget.problem import SimState
from retarget.robust import VariationSet, aggregate, sample_variations
from spider_deploy.errors import ConfigError

# --- building blocks -----------------------------------------------------------------------


def test_elite_weights_sum_to_one_top_k_and_ignore_nonfinite():
    rng = np.random.default_rng(0)
    s = rng.random(100)
    s[[3, 7]] = np.nan
    s[11] = np.inf
    s[12] = -np.inf  # -inf is not "best": non-finite is worst
    w = elite_weights(s, WeightingConfig(top_fraction=0.1, temperature=0.1))
    assert w.sum() == pytest.approx(1.0)
    assert np.count_nonzero(w) == 10
    assert np.all(w[[3, 7, 11, 12]] == 0)
    finite = np.where(np.isfinite(s), s, np.inf)
    top = np.argsort(finite)[:10]
    assert set(np.flatnonzero(w)) == set(top)
    assert np.argmax(w) == np.argmin(finite)  # the best gets the most weight
    # softmax of z-scores at temperature 0.1
    e = s[top]
    z = (e - e.mean()) / e.std()
    p = np.exp(-z / 0.1)
    np.testing.assert_allclose(w[top], p / p.sum())


def test_elite_weights_degenerate_cases():
    cfg = WeightingConfig()
    w = elite_weights(np.full(10, np.nan), cfg)
    np.testing.assert_array_equal(w, np.eye(10)[0])  # keep the mean
    w = elite_weights(np.full(30, 2.0), cfg)  # equal scores: uniform over the top-k
    assert np.count_nonzero(w) == 3 and w.sum() == pytest.approx(1.0)
    w = elite_weights(np.array([np.nan, 5.0, np.nan]), cfg)  # fewer finite than top-k
    np.testing.assert_array_equal(w, [0, 1, 0])


def test_knots_interpolate_linearly_and_hold_at_the_ends():
    H, K = 160, 4
    pos = knot_positions(H, K)
    np.testing.assert_allclose(pos, [19.5, 59.5, 99.5, 139.5])
    assert np.allclose(np.diff(pos), 40)  # one 0.4 s tick per knot
    W = interpolation_matrix(H, K)
    assert W.shape == (H, K)
    np.testing.assert_allclose(W.sum(axis=1), 1.0)
    knots = np.array([1.0, -2.0, 3.0, 0.5])
    dense = W @ knots
    np.testing.assert_allclose(dense[:20], 1.0)  # held before the first knot
    np.testing.assert_allclose(dense[140:], 0.5)  # held after the last knot
    h = np.arange(H)
    np.testing.assert_allclose(dense, np.interp(h, pos, knots))
    np.testing.assert_allclose(interpolation_matrix(10, 1), 1.0)


def test_anchored_knots_continue_the_executed_controls():
    # with anchor_start the noise ramps from 0 at step -1: no jump at the tick start
    H, K = 160, 4
    pos = knot_positions(H, K)
    W = interpolation_matrix(H, K, anchor_start=True)
    knots = np.array([1.0, -2.0, 3.0, 0.5])
    dense = W @ knots
    h = np.arange(H)
    np.testing.assert_allclose(dense, np.interp(h, np.r_[-1.0, pos], np.r_[0.0, knots]))
    assert abs(dense[0]) == pytest.approx(1.0 / 20.5)
    assert np.abs(np.diff(np.r_[0.0, dense])).max() <= np.abs(np.diff(knots)).max() / 40 + 1e-12
    np.testing.assert_allclose(W[pos[0] <= h].sum(axis=1), 1.0)  # unchanged from the first knot on
    np.testing.assert_allclose(W[pos[0] <= h], interpolation_matrix(H, K)[pos[0] <= h])


def test_noise_scales_and_annealing():
    cfg = NoiseConfig()
    np.testing.assert_allclose(knot_scales(cfg), [0.5, 2 / 3, 5 / 6, 1.0])
    g = anneal_schedule(cfg, 32)
    beta = 0.1 ** (1 / 32)
    np.testing.assert_allclose(g, beta ** np.arange(32))
    assert g[0] == 1.0 and g[-1] == pytest.approx(0.1 / beta)
    names = ("panda_joint1", "wrist_x", "wrist_rx", "index_j0")
    np.testing.assert_allclose(component_scales(names, cfg), [0.03, 0.03, 0.03, 0.15])


@pytest.mark.parametrize("S", [3, 16, 64, 99, 100, 1024])
def test_exploit_count_at_least_one(S):
    n = n_exploit(S, 0.01)
    assert 1 <= n <= S - 2
    assert n == max(1, round(0.01 * S))


def test_sample_controls_mean_first_clipped_exploit_small():
    rng = np.random.default_rng(1)
    H, nu, S = 40, 3, 50
    mean = np.zeros((H, nu))
    lo, hi = np.array([-0.1, -1, -1]), np.array([0.1, 1, 1])
    U = sample_controls(rng, mean, np.full((4, nu), 0.3), interpolation_matrix(H, 4), S, 2, 0.01, lo, hi)
    assert U.shape == (S, H, nu)
    np.testing.assert_array_equal(U[0], mean)
    assert np.all(U >= lo) and np.all(U <= hi)
    assert np.abs(U[1:3]).max() < 0.05 < np.abs(U[3:]).max()


def test_sample_controls_in_float32_are_the_same_draws_rounded():
    H, nu, S = 40, 3, 50
    mean = np.linspace(-0.05, 0.05, H * nu).reshape(H, nu)
    lo, hi = np.array([-0.1, -1, -1]), np.array([0.1, 1, 1])
    args = (mean, np.full((4, nu), 0.3), interpolation_matrix(H, 4), S, 2, 0.01, lo, hi)
    u64 = sample_controls(np.random.default_rng(7), *args)
    u32 = sample_controls(np.random.default_rng(7), *args, np.float32)
    assert u64.dtype == np.float64 and u32.dtype == np.float32
    np.testing.assert_allclose(u32, u64, rtol=0, atol=1e-6)
    assert np.all(u32 >= lo.astype(np.float32)) and np.all(u32 <= hi.astype(np.float32))
    assert np.abs(u32 - u64).max() > 0  # really computed in float32


def test_config_validation():
    with pytest.raises(ConfigError, match="tick"):
        C.replace(preset("paper"), tick=2.0)
    with pytest.raises(ConfigError, match="unknown key"):
        C.from_dict(type(preset("paper")), {"samples": 3})
    with pytest.raises(ConfigError, match="preset"):
        preset("fast")
    with pytest.raises(ConfigError, match="whole number"):
        preset("paper").horizon_steps(0.003)
    p = preset("paper")
    assert (p.n_samples, p.horizon, p.max_iterations, p.tick) == (1024, 1.6, 32, 0.4)


# --- variations ------------------------------------------------------------------------------


def test_variation_sampling_is_deterministic_and_in_range():
    cfg = VariationConfig(n_variations=6, seed=3)
    a, b = sample_variations(cfg), sample_variations(cfg)
    np.testing.assert_array_equal(a.values, b.values)
    assert not np.array_equal(a.values, sample_variations(VariationConfig(n_variations=6, seed=4)).values)
    np.testing.assert_array_equal(a.values[0], [1, 1, 1, 0, 0, 0])
    v = a.values[1:]
    assert np.all((v[:, 0] >= 0.7) & (v[:, 0] <= 1.4))
    assert np.all((v[:, 1] >= 0.6) & (v[:, 1] <= 1.2))
    assert np.all(np.hypot(v[:, 3], v[:, 4]) <= 0.01 + 1e-12)
    assert set(a.latency[1:]) <= {0, 1, 2}
    rec = a.to_dict()
    assert rec["names"][0] == "mass_scale" and len(rec["values"]) == 6
    with pytest.raises(ConfigError, match="nominal"):
        VariationSet(np.array([[2.0, 1, 1, 0, 0, 0]]))


def test_aggregate_worst_cvar_mean():
    c = np.array([[1.0, 4.0, 2.0, 3.0], [1.0, np.nan, 0.0, 0.0]])
    np.testing.assert_allclose(aggregate(c, VariationConfig(score="worst")), [4.0, np.inf])
    np.testing.assert_allclose(aggregate(c[:1], VariationConfig(score="cvar", cvar_alpha=0.5)), [3.5])
    np.testing.assert_allclose(aggregate(c[:1], VariationConfig(score="cvar", cvar_alpha=0.25)), [4.0])
    np.testing.assert_allclose(aggregate(c[:1], VariationConfig(score="mean")), [2.5])
    assert np.isinf(aggregate(c, VariationConfig(score="cvar"))[1])


# --- a toy backend with a known optimum --------------------------------------------------------


class PointMassBackend:
    """Analytic stand-in implementing :class:`RolloutBackend`: every robot joint is a
    first-order point mass ``x ← x + a (u − x)``; the cost is the mean distance of the
    joint vector from ``target`` (the optimum: controls that hold x at the target)."""

    def __init__(self, problem, cfg, target, a=0.2):
        self.problem, self.cfg = problem, cfg
        self.nu = problem.nu
        self.n_samples = cfg.n_samples
        self.horizon = cfg.horizon_steps(problem.dt)
        self.n_variations = 1
        self.target, self.a = np.asarray(target, float), a
        self.calls = 0

    @property
    def variation_set(self):
        return VariationSet.nominal()

    def reset(self, state):
        self._state = state
        self._x = state.qpos(self.problem.model)[self.problem.qpos_adr]

    def get_state(self):
        return self._state

    def set_tick(self, window):
        self._w = window

    def _run(self, u):  # u (..., H, nu) -> x (..., H, nu)
        x = np.broadcast_to(self._x, u.shape[:-2] + (self.nu,)).copy()
        out = np.empty_like(u)
        for h in range(u.shape[-2]):
            x = x + self.a * (u[..., h, :] - x)
            out[..., h, :] = x
        return out

    def rollout(self, controls, guidance_scale=0.0, *, terms=False):
        self.calls += 1
        x = self._run(controls)
        c = np.linalg.norm(x - self.target, axis=-1).mean(axis=-1)
        return RolloutResult(costs=c[:, None])

    def step_nominal(self, controls):
        x = self._run(controls)
        m, p = self.problem.model, self.problem
        q = np.tile(self._state.qpos(m), (len(x), 1))
        q[:, p.qpos_adr] = x
        phys = self._state.physics.copy()
        phys[0] += len(x) * p.dt
        phys[1 : 1 + m.nq] = q[-1]
        final = SimState(phys, self._state.warmstart, controls[-1:])
        h, nt = len(x), p.n_tips
        self.reset(final)
        err = np.linalg.norm(x - self.target, axis=-1)
        return NominalTrajectory(
            ctrl=controls.copy(), qpos=q, qvel=np.zeros((h, m.nv)), object_pose=q[:, p.object_qpos_adr : p.object_qpos_adr + 7],
            palm_pose=np.tile([0, 0, 0, 1, 0, 0, 0.0], (h, 1)), tip_pos=np.zeros((h, nt, 3)),
            tip_contact=np.zeros((h, nt), bool), object_contact_force=np.zeros(h), costs=err,
            terms={k: err for k in ("obj_pos", "obj_rot", "palm_pos", "palm_rot", "joint")}, final_state=final,
        )

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def toy_setup(**kw):
    p = pinch_problem(n_rows=241, guidance=False)
    target = p.qpos_robot_ref[0] + np.array([0.03, -0.02, 0.04, 0.02, 0.015])
    args = dict(n_samples=64, max_iterations=12, min_iterations=3, tolerance=2e-4, feedforward={"enabled": False})
    args.update(kw)
    return p, C.replace(preset("cpu"), **args), target


def test_toy_backend_satisfies_the_protocol():
    p, cfg, target = toy_setup()
    assert isinstance(PointMassBackend(p, cfg, target), RolloutBackend)


def test_optimizer_converges_on_toy_problem():
    p, cfg, target = toy_setup(max_iterations=24, tolerance=0.0)
    be = PointMassBackend(p, cfg, target)
    res = optimize(p, cfg, backend=be)
    first = res.ticks[0]
    assert first.best_scores[-1] < 0.5 * first.best_scores[0]  # cost falls within a tick
    assert np.all(np.diff(first.best_scores) < 0.002)  # and (almost) monotonically
    initial_err = np.linalg.norm(p.qpos_robot_ref[0] - target)
    final_q = res.qpos[-1, p.qpos_adr]
    assert np.linalg.norm(final_q - target) < 0.2 * initial_err  # near the optimum
    assert res.costs[-20:].mean() < 0.2 * res.costs[:5].mean()
    # committed score is never worse than the incoming mean's (sample 0 is evaluated)
    for t in res.ticks:
        assert t.committed_score <= t.mean_scores[0] + 1e-12
        assert not t.early_stop and t.iterations == 24
    assert res.ctrl.shape == (p.n_steps, p.nu) and res.qpos.shape == (p.n_rows, p.model.nq)
    assert be.calls == 24 * len(res.ticks)


def test_early_stop_fires_when_no_sample_beats_the_mean():
    p, cfg, target = toy_setup(max_iterations=12, min_iterations=2, tolerance=2e-3)
    res = optimize(p, cfg, backend=PointMassBackend(p, cfg, target))
    stopped = [t for t in res.ticks if t.early_stop]
    assert stopped and all(2 <= t.iterations < 12 for t in stopped)
    for t in stopped:
        assert t.mean_scores[-1] - t.best_scores[-1] < 2e-3
        assert np.all(t.mean_scores[1 : t.iterations - 1] - t.best_scores[1 : t.iterations - 1] >= 2e-3)
    # reference controls already optimal (hold the start): every tick stops at min_iterations
    p2, cfg2, _ = toy_setup(max_iterations=12, min_iterations=2, tolerance=1e-3)
    p2 = dataclasses.replace(p2, ctrl_ref=np.tile(p2.qpos_robot_ref[0], (p2.n_rows, 1)))
    res2 = optimize(p2, cfg2, backend=PointMassBackend(p2, cfg2, p2.qpos_robot_ref[0]))
    assert all(t.iterations == 2 and t.early_stop for t in res2.ticks)


def test_optimizer_is_deterministic_by_seed_toy():
    p, cfg, target = toy_setup(max_iterations=3, min_iterations=3)
    r1 = optimize(p, cfg, backend=PointMassBackend(p, cfg, target))
    r2 = optimize(p, cfg, backend=PointMassBackend(p, cfg, target))
    np.testing.assert_array_equal(r1.ctrl, r2.ctrl)
    cfg3 = C.replace(cfg, seed=1)
    r3 = optimize(p, cfg3, backend=PointMassBackend(p, cfg3, target))
    assert not np.array_equal(r1.ctrl, r3.ctrl)


def test_progress_callback_reports_every_iteration():
    p, cfg, target = toy_setup(max_iterations=3, min_iterations=3)
    events = []
    optimize(p, cfg, backend=PointMassBackend(p, cfg, target), progress=events.append)
    n_ticks = -(-p.n_steps // cfg.tick_steps(p.dt))
    done = [e for e in events if e.tick_done]
    assert len(done) == n_ticks and done[-1].step == p.n_steps
    iters = [e for e in events if not e.tick_done]
    assert len(iters) == 3 * n_ticks
    assert all(e.n_ticks == n_ticks and e.n_iterations == 3 for e in events)


def test_committed_controls_continue_the_executed_ones_within_limits():
    from retarget.config import OptimizerConfig
    from retarget.optimizer import smooth_commit
    from spider_deploy.trajectory import _peaks

    dt, H, nu = 0.01, 80, 2
    lim = {"lower": np.full(nu, -2.0), "upper": np.full(nu, 2.0), "vel": np.full(nu, 2.0),
           "acc": np.full(nu, 10.0), "jerk": np.full(nu, 1000.0)}
    t = np.arange(-20, H) * dt
    smooth = np.stack([0.3 * np.sin(2 * t), 0.1 * t], axis=1)
    executed, plan = smooth[:20], smooth[20:].copy()
    rng = np.random.default_rng(0)
    plan += np.repeat(rng.normal(0, 0.03, (8, nu)), 10, axis=0)  # step noise: 3 rad/s jumps every 0.1 s
    cfg = OptimizerConfig(commit_limit_fraction=0.8)
    out = smooth_commit(executed, plan, dt, cfg, lim)
    assert out.shape == plan.shape
    seq = np.concatenate([executed, out])
    v, a, j, _ = _peaks(seq, dt, 10)
    assert np.abs(v).max() <= 0.8 * 2.0 + 1e-9 and np.abs(a).max() <= 0.8 * 10.0 + 1e-9
    assert np.abs(j).max() <= 0.8 * 1000.0 + 1e-6
    assert np.abs(out - plan).mean() < 0.03  # follows the plan, less its steps
    with pytest.raises(ConfigError, match="commit_limit_fraction"):
        OptimizerConfig(commit_limit_fraction=1.5)


class RecordingBackend(PointMassBackend):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.seen = []

    def rollout(self, controls, guidance_scale=0.0, *, terms=False):
        self.seen.append(np.array(controls))
        return super().rollout(controls, guidance_scale, terms=terms)


def test_reference_sample_holds_the_window_reference_and_wins_when_it_is_best():
    p, cfg, target = toy_setup(max_iterations=2, min_iterations=2, n_samples=8, reference_sample=True)
    # the reference is the optimum from row 40 on: before, it holds the start
    ref = np.tile(p.qpos_robot_ref[0], (p.n_rows, 1))
    ref[40:] = target
    p = dataclasses.replace(p, ctrl_ref=ref)
    be = RecordingBackend(p, cfg, target)
    res = optimize(p, cfg, backend=be)
    H, T = cfg.horizon_steps(p.dt), cfg.tick_steps(p.dt)
    for i, U in enumerate(be.seen):
        start = (i // 2) * T
        rows = np.minimum(np.arange(start, start + H), p.n_rows - 1)
        np.testing.assert_array_equal(U[-2], ref[rows])
    # from the second tick on the reference (at the target) beats 8 noisy samples: committed
    np.testing.assert_allclose(res.ctrl[2 * T :], target[None].repeat(p.n_steps - 2 * T, 0), atol=1e-12)
    # off: the slot holds an ordinary sample
    p2, cfg2, _ = toy_setup(max_iterations=2, min_iterations=2, n_samples=8)
    p2 = dataclasses.replace(p2, ctrl_ref=ref)
    be2 = RecordingBackend(p2, cfg2, target)
    optimize(p2, cfg2, backend=be2)
    assert not np.array_equal(be2.seen[-1][-2], be.seen[-1][-2])
