"""MuJoCo CPU backend: S samples × V variations in one ``mujoco.rollout`` call.

* One persistent :class:`mujoco.rollout.Rollout` thread pool (``nthread`` workers; 0 =
  the calling thread) and one :class:`mujoco.MjData` per worker.
* V model copies (:func:`retarget.robust.apply_variation`) built once; the batch is
  variation-major (row ``v * S + s``), so the model list is V runs of one model.
* Every rollout starts from the committed state **and** its warm-start
  (``initial_warmstart``), so results do not depend on which worker ran which row: same
  inputs → bit-identical outputs, whatever the thread count.
* Rollouts run ``H + 1`` steps: MuJoCo's sensors are evaluated at the start of a step,
  so the palm/fingertip sensors of the state after step ``h`` come out of step
  ``h + 1``. The extra step's state is ignored.
* Divergence: MuJoCo resets a world whose state blows up (time restarts at 0), so a row
  whose recorded time is not ``t0 + (h+1)·dt`` at every step, or that holds a NaN, is
  reported with cost ``inf``.
* Buffer overflow: MuJoCo drops contacts when its arena is full and counts a warning on
  the worker's MjData; the warning counters are compared before/after every rollout
  (``RolloutResult.overflow``; the nominal execution raises instead).

Not thread-safe: use a backend from one thread. Close it (or use ``with``) to stop the
worker threads.
"""

from __future__ import annotations

import mujoco
import mujoco.rollout
import numpy as np

from retarget.backends.base import (
    NominalTrajectory,
    RolloutModel,
    RolloutResult,
    build_rollout_model,
    guidance_gate,
    object_contacts,
)
from retarget.config import OptimizerConfig
from retarget.costs import step_costs, window_cost
from retarget.problem import STATE_SPEC, RetargetProblem, SimState, TickWindow
from retarget.robust import VariationSet, apply_variation, sample_variations
from spider_deploy.errors import ConfigError

__all__ = ["CpuBackend"]


class CpuBackend:
    """Batched rollouts on the CPU with ``mujoco.rollout`` (see the module docstring).

    Args:
        problem: the retargeting problem (scene, references, names).
        cfg: optimizer config (horizon, samples, threads, cost, guidance, variations).
        variations: the variation set; default ``sample_variations(cfg.variations)``.
        n_samples: S (default ``cfg.n_samples``); horizon: H in steps (default from cfg).
        nthread: worker threads (default ``cfg.threads``: ``cfg.n_threads``, or every usable
            core when that is None).
    """

    def __init__(
        self,
        problem: RetargetProblem,
        cfg: OptimizerConfig,
        *,
        variations: VariationSet | None = None,
        n_samples: int | None = None,
        horizon: int | None = None,
        nthread: int | None = None,
    ) -> None:
        self.problem = problem
        self.cfg = cfg
        self.rm: RolloutModel = build_rollout_model(problem, cfg.cost, cfg.guidance)
        self.n_samples = int(n_samples if n_samples is not None else cfg.n_samples)
        self.horizon = int(horizon if horizon is not None else cfg.horizon_steps(problem.dt))
        if self.n_samples < 1 or self.horizon < 1:
            raise ConfigError(f"CpuBackend: n_samples {self.n_samples} and horizon {self.horizon} must be >= 1")
        self.nu = problem.nu
        self._vset = variations if variations is not None else sample_variations(cfg.variations)
        self.n_variations = self._vset.n
        m = self.rm.model
        self._models = [
            apply_variation(m, row, object_body_id=self.rm.object_body_id, robot_actuator_ids=self.rm.robot_actuator_ids)
            for row in self._vset.values
        ]
        S, V, H = self.n_samples, self.n_variations, self.horizon
        B = S * V
        self._model_list = [self._models[v] for v in range(V) for _ in range(S)]
        nthread = cfg.threads if nthread is None else nthread
        #: worker threads of the rollout pool (0: the calling thread)
        self.n_threads = int(nthread)
        self._pool: mujoco.rollout.Rollout | None = mujoco.rollout.Rollout(nthread=nthread)
        self._datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
        self._chunk = max(1, B // (max(1, nthread) * 10))
        ns, nsens = self.rm.nstate, m.nsensordata
        self._init = np.empty((B, ns))
        self._warm = np.empty((B, m.nv))
        self._ctrl = np.zeros((B, H + 1, m.nu))
        self._state = np.empty((B, H + 1, ns))
        self._sens = np.empty((B, H + 1, nsens))
        self._latency = self._vset.latency
        self._n_hist = max(1, self._vset.max_latency)
        self._offsets = self._vset.values[:, 3:5]
        self._nominal = mujoco.MjData(m)  # nominal world (variation 0 is the base model)
        self._window: TickWindow | None = None
        self._gate = np.zeros((H, self.rm.n_guides))
        self._state0: SimState  # set by reset()
        self._object_free = True
        self.reset(problem.start_state)

    # --- context manager / lifecycle ----------------------------------------------------

    def __enter__(self) -> CpuBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the worker threads. Idempotent."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    # --- state ----------------------------------------------------------------------------

    @property
    def variation_set(self) -> VariationSet:
        return self._vset

    def reset(self, state: SimState) -> None:
        """Make ``state`` the committed state of every world (warm-start included)."""
        m, d = self.rm.model, self._nominal
        state.apply(m, d)
        hist = np.asarray(state.ctrl_history, dtype=float)
        if hist.shape[1] != self.nu:
            raise ConfigError(f"SimState.ctrl_history has {hist.shape[1]} columns, expected {self.nu}")
        if hist.shape[0] < self._n_hist:
            hist = np.concatenate([np.repeat(hist[:1], self._n_hist - hist.shape[0], axis=0), hist])
        hist = hist[-self._n_hist :]
        self._state0 = state.with_history(hist)
        mujoco.mj_forward(m, d)
        self._object_free = not self._robot_touches_object(d)
        V, S = self.n_variations, self.n_samples
        self._init[:] = state.physics
        self._warm[:] = state.warmstart
        if self._object_free:
            ix = self.rm.obj_qpos_index[:2]
            for v in range(V):
                self._init[v * S : (v + 1) * S, ix] += self._offsets[v]

    def get_state(self) -> SimState:
        """Host copy of the committed state (physics, warm-start, control history)."""
        assert self._state0 is not None
        return self._state0

    def _robot_touches_object(self, d: mujoco.MjData) -> bool:
        if d.ncon == 0:
            return False
        g = d.contact.geom[: d.ncon]
        obj = np.isin(g, self.rm.object_geom_ids)
        rob = np.isin(g, self.rm.robot_geom_ids)
        return bool(np.any((obj[:, 0] & rob[:, 1]) | (obj[:, 1] & rob[:, 0])))

    # --- tick ------------------------------------------------------------------------------

    def set_tick(self, window: TickWindow) -> None:
        """Load the references of this tick."""
        self._gate = guidance_gate(window, self.rm.n_guides, self.horizon)
        self._window = window

    def _fill_controls(self, controls: np.ndarray, guidance_scale: float) -> None:
        S, H = self.n_samples, self.horizon
        hist = self._state0.ctrl_history  # (n_hist, nu), oldest first
        ids = self.rm.robot_actuator_ids
        for v in range(self.n_variations):
            rows = slice(v * S, (v + 1) * S)
            d = int(self._latency[v])
            blk = self._ctrl[rows]
            if d == 0:
                blk[:, :H, ids] = controls
            else:
                blk[:, :d, ids] = hist[-d:][None, :, :]
                blk[:, d:H, ids] = controls[:, : H - d]
            blk[:, H, ids] = blk[:, H - 1, ids]
        if self.rm.n_guides:
            g = self._gate * float(guidance_scale)
            gi = self.rm.guide_actuator_ids
            self._ctrl[:, :H, gi] = g[None]
            self._ctrl[:, H, gi] = g[-1]

    def _tick(self) -> TickWindow:
        """The window of :meth:`set_tick` (rollout and step_nominal check it is set first)."""
        if self._window is None:
            raise ConfigError("CpuBackend: set_tick() first")
        return self._window

    def _step_errors(self, st: np.ndarray, se: np.ndarray, rows: slice = slice(None)):
        """Per-step errors of states ``st`` (..., h, ns) with post-step sensors ``se``."""
        rm = self.rm
        oq = st[..., rm.obj_qpos_index]
        ov = st[..., rm.obj_qvel_index]
        pa, qa = rm.palm_pos_adr, rm.palm_quat_adr
        return step_costs(
            self._tick(),
            self.cfg.cost,
            rm.joint_weights,
            obj_pos=oq[..., :3],
            obj_quat=oq[..., 3:],
            obj_linvel=ov[..., :3],
            obj_angvel_local=ov[..., 3:],
            palm_pos=se[..., pa : pa + 3],
            palm_quat=se[..., qa : qa + 4],
            joint_pos=st[..., rm.qpos_index],
            joint_vel=st[..., rm.qvel_index],
            tip_pos=np.stack([se[..., a : a + 3] for a in rm.tip_pos_adr], axis=-2) if rm.tip_pos_adr.size else None,
            table_force=se[..., rm.table_force_adr] if rm.table_force_adr >= 0 else None,
            table_force_allow=rm.table_force_allow,
            contact_force=se[..., rm.contact_load_adr:rm.contact_load_adr + 3] if rm.contact_load_adr >= 0 else None,
            rows=rows,
        )

    def _costs(self, state: np.ndarray, sens: np.ndarray, t0: float, terms: bool):
        """(B, ...) costs from recorded states (B, H+1, ns) and sensors (B, H+1, nsens)."""
        w, H = self._tick(), self.horizon
        err = self._step_errors(state[:, :H], sens[:, 1 : H + 1])
        cost = window_cost(err.cost, w.valid)
        # MuJoCo resets a diverged world (time restarts): flag those rows
        expect = t0 + self.problem.dt * np.arange(1, H + 2)
        bad = np.any(np.abs(state[:, :, 0] - expect) > 1e-6, axis=1) | ~np.isfinite(cost)
        cost = np.where(bad, np.inf, cost)
        out_terms = {k: window_cost(v, w.valid) for k, v in err.terms().items()} if terms else {}
        return cost, out_terms, bad

    def rollout(self, controls: np.ndarray, guidance_scale: float = 0.0, *, terms: bool = False) -> RolloutResult:
        """Roll out ``controls`` (S, H, nu) in all variations; see the interface."""
        if self._window is None:
            raise ConfigError("CpuBackend.rollout called before set_tick")
        if self._pool is None:
            raise ConfigError("CpuBackend is closed")
        S, H, V = self.n_samples, self.horizon, self.n_variations
        u = np.asarray(controls, dtype=float)
        if u.shape != (S, H, self.nu):
            raise ConfigError(f"controls: expected shape ({S}, {H}, {self.nu}), got {u.shape}")
        if not 0.0 <= guidance_scale <= 1.0:
            raise ConfigError(f"guidance_scale {guidance_scale} must be in [0, 1]")
        self._fill_controls(u, guidance_scale)
        before = self._overflow_count()
        self._pool.rollout(
            self._model_list,
            self._datas,
            self._init,
            self._ctrl,
            control_spec=int(mujoco.mjtState.mjSTATE_CTRL),
            skip_checks=True,
            nstep=H + 1,
            initial_warmstart=self._warm,
            state=self._state,
            sensordata=self._sens,
            chunk_size=self._chunk,
        )
        overflow = self._overflow_count() > before
        cost, tm, _ = self._costs(self._state, self._sens, float(self._state0.physics[0]), terms)
        return RolloutResult(
            costs=cost.reshape(V, S).T.copy(),
            terms={k: v.reshape(V, S).T.copy() for k, v in tm.items()},
            overflow=overflow,
        )

    _OVERFLOW = (int(mujoco.mjtWarning.mjWARN_CONTACTFULL), int(mujoco.mjtWarning.mjWARN_CNSTRFULL))

    def _overflow_count(self, datas=None) -> int:
        """Contact/constraint-buffer-full warnings so far on the worker datas (cumulative)."""
        return sum(int(d.warning[w].number) for d in (datas or self._datas) for w in self._OVERFLOW)

    def step_nominal(self, controls: np.ndarray) -> NominalTrajectory:
        """Execute ``controls`` (h, nu) in the nominal world with guidance off (see interface)."""
        if self._window is None:
            raise ConfigError("CpuBackend.step_nominal called before set_tick")
        u = np.asarray(controls, dtype=float)
        h = u.shape[0] if u.ndim == 2 else -1
        if u.ndim != 2 or u.shape[1] != self.nu or not 1 <= h <= self.horizon:
            raise ConfigError(f"controls: expected shape (1..{self.horizon}, {self.nu}), got {u.shape}")
        rm, m, d = self.rm, self.rm.model, self._nominal
        self._state0.apply(m, d)
        ns = rm.nstate
        states = np.empty((h + 1, ns))
        sens = np.empty((h + 1, m.nsensordata))
        tip_contact = np.zeros((h, len(rm.tip_geom_ids)), dtype=bool)
        force = np.zeros(h)
        d.ctrl[:] = 0.0
        t0 = float(d.time)
        nominal_overflow = self._overflow_count([d])
        for i in range(h):
            d.ctrl[rm.robot_actuator_ids] = u[i]
            mujoco.mj_step(m, d)
            mujoco.mj_getState(m, d, states[i], STATE_SPEC)
            # derived quantities (sensors, contacts) of the new state; state is untouched
            mujoco.mj_forward(m, d)
            sens[i + 1] = d.sensordata
            oc = object_contacts(rm, d)
            force[i], tip_contact[i] = oc.normal_force, oc.tip_contact
        states[h] = states[h - 1]
        final_hist = np.concatenate([self._state0.ctrl_history, u])[-self._n_hist :]
        final = SimState.from_data(m, d, final_hist)
        # costs over the executed rows only
        st, se = states[None, :h], sens[None, 1 : h + 1]
        err = self._step_errors(st, se, rows=slice(0, h))
        oq = st[0][:, rm.obj_qpos_index]
        pa, qa = rm.palm_pos_adr, rm.palm_quat_adr
        if self._overflow_count([d]) > nominal_overflow:
            raise ConfigError(
                f"nominal execution between t={t0:.3f} s and t={t0 + h * self.problem.dt:.3f} s overflowed "
                "MuJoCo's contact/constraint buffer (contacts were dropped): raise the scene's memory"
            )
        expect = t0 + self.problem.dt * np.arange(1, h + 1)
        if np.any(np.abs(states[:h, 0] - expect) > 1e-6) or not np.all(np.isfinite(states[:h])):
            raise ConfigError(
                f"nominal execution diverged between t={t0:.3f} s and t={t0 + h * self.problem.dt:.3f} s "
                "(MuJoCo reset the world): the committed controls are unstable"
            )
        tips = np.stack([se[0, :, a : a + 3] for a in rm.tip_pos_adr], axis=1) if rm.tip_pos_adr.size else np.zeros((h, 0, 3))
        traj = NominalTrajectory(
            ctrl=u.copy(),
            qpos=states[:h, 1 : 1 + m.nq].copy(),
            qvel=states[:h, 1 + m.nq : 1 + m.nq + m.nv].copy(),
            object_pose=oq.copy(),
            palm_pose=np.concatenate([se[0, :, pa : pa + 3], se[0, :, qa : qa + 4]], axis=1),
            tip_pos=tips,
            tip_contact=tip_contact,
            object_contact_force=force,
            costs=err.cost[0],
            terms={k: v[0] for k, v in err.terms().items()},
            final_state=final,
        )
        self.reset(final)
        return traj
