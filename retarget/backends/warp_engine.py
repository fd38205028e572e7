"""MuJoCo Warp backend, its engine: :class:`WarpBatch`, S samples × V variations × G demos.

One batch owns the device model and data of all its worlds, the whole-horizon graphs
(rollout and nominal execution), the host mirrors and the grow-and-retry on overflow;
:class:`~retarget.backends.warp.WarpBackend` is one demo's view of it. The design is in
:mod:`retarget.backends.warp`'s docstring; the setup (buffer sizes, batched model) in
:mod:`retarget.backends.warp_model`. Not thread-safe (see
:func:`~retarget.backends.warp.retarget_batch`).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Sequence

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

from retarget.backends import warp_kernels as K
from retarget.backends.base import (
    COST_TERMS,
    NominalTrajectory,
    RolloutModel,
    RolloutResult,
    build_rollout_model,
    guidance_gate,
    object_contacts,
)
from retarget.backends.warp_model import (
    PHYSICS_OVERFLOW,
    STATE_SIG,
    BufferSizes,
    DeviceSolver,
    batched_model,
    buffer_sizes,
)
from retarget.config import OptimizerConfig
from retarget.costs import step_costs
from retarget.problem import RetargetProblem, SimState, TickWindow
from retarget.robust import VariationSet, apply_variation, sample_variations
from spider_deploy.errors import ConfigError, SpiderDeployError

__all__ = ["WarpBatch"]

log = logging.getLogger("retarget.backends.warp")


# --- the batch engine -------------------------------------------------------------------


@dataclasses.dataclass
class _Group:
    """One demo of a batch. ``host`` is its own MjData for host-side work (state
    conversion, contacts and sensors of the nominal execution): demos run in their own
    threads in :func:`retarget_batch`, and an MjData must never be shared between threads."""

    problem: RetargetProblem
    rm: RolloutModel
    committed: SimState = dataclasses.field(init=False)  # set by WarpBatch._reset before any use
    window: TickWindow | None = None  # None until set_tick
    object_free: bool = True
    host: mujoco.MjData = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        self.host = mujoco.MjData(self.rm.model)


class WarpBatch:
    """G demos that share one scene structure, S samples and V variations each, in one
    MuJoCo Warp batch of ``S·G·V`` worlds. :class:`WarpBackend` is the G = 1 case.

    Args:
        problems: G retargeting problems (same scene structure; objects, references and
            guidance contact points may differ).
        cfg: optimizer config (samples, horizon, cost, guidance, variations).
        variations: the variation set (default ``sample_variations(cfg.variations)``).
        n_samples: S (default ``cfg.n_samples``); horizon: H steps (default from cfg).
        device: Warp device (``"cuda:0"``, ``"cpu"``); default Warp's default device.
        sizes: contact/constraint buffers (default :func:`buffer_sizes`).
        max_grow: how many times an overflowing rollout may double the buffers.
        status: called with one-line progress messages (compilation, capture, growth);
            default: the module logger at INFO level.
        solver: :class:`DeviceSolver` settings of the device model (default: the scene's).
    """

    def __init__(
        self,
        problems: Sequence[RetargetProblem],
        cfg: OptimizerConfig,
        *,
        variations: VariationSet | None = None,
        n_samples: int | None = None,
        horizon: int | None = None,
        device: str | None = None,
        sizes: BufferSizes | None = None,
        max_grow: int = 4,
        status: Callable[[str], None] | None = None,
        solver: DeviceSolver | None = None,
    ) -> None:
        if not problems:
            raise ConfigError("WarpBatch needs at least one problem")
        self.cfg = cfg
        self._say = status or log.info
        dt = problems[0].dt
        self.n_samples = int(n_samples if n_samples is not None else cfg.n_samples)
        self.horizon = int(horizon if horizon is not None else cfg.horizon_steps(dt))
        if self.n_samples < 1 or self.horizon < 1:
            raise ConfigError(f"WarpBatch: n_samples {self.n_samples} and horizon {self.horizon} must be >= 1")
        self._vset = variations if variations is not None else sample_variations(cfg.variations)
        self.n_variations = self._vset.n
        self._groups = [_Group(p, build_rollout_model(p, cfg.cost, cfg.guidance)) for p in problems]
        self._check_same_layout()
        rm = self._groups[0].rm
        self.rm = rm
        self.nu = problems[0].nu
        self.n_groups = len(self._groups)
        G, S, V = self.n_groups, self.n_samples, self.n_variations
        self._gv = G * V
        self.nworld = S * G * V
        self._n_hist = max(1, self._vset.max_latency)
        self._latency = self._vset.latency.astype(np.int32)
        self._offsets = self._vset.values[:, 3:5]
        self._sizes = sizes or buffer_sizes(rm, problems[0].palm_site_name)
        self._max_grow = int(max_grow)
        self._closed = False
        self._lock = threading.RLock()
        self._mjm = rm.model
        self._nsig = int(mujoco.mj_stateSize(self._mjm, STATE_SIG))
        self._device = wp.get_device(device)
        self._pinned = self._device.is_cuda
        self.timings: dict[str, float] = {}
        #: times a rollout or nominal execution overflowed and the buffers were grown
        self.grow_events = 0
        models = [
            apply_variation(g.rm.model, row, object_body_id=g.rm.object_body_id,
                            robot_actuator_ids=g.rm.robot_actuator_ids)
            for g in self._groups
            for row in self._vset.values
        ]
        with wp.ScopedDevice(self._device):
            t0 = time.perf_counter()
            self._m, self.batched_fields = batched_model(models)
            self._m.opt.warn_overflow = 0  # the flags are read back instead of printed
            self.solver = solver or DeviceSolver()
            self.solver.apply(self._m)
            # The device path reads poses straight from site_xpos / site_xmat / xpos (cost
            # kernels) and states through get_state; the cost sensors are evaluated on the
            # host (nominal execution). Sensors never act on the dynamics, so skipping them
            # on the device changes no physics and saves 8 kernel launches per step.
            # The table-force and contact-load costs read their sensors on the device: then sensors stay on.
            if not self.rm.uses_sensors_on_device:
                self._m.opt.disableflags |= int(mjw.DisableBit.SENSOR)
            self.timings["put_model_s"] = time.perf_counter() - t0
            self._alloc_static()
            for g, grp in enumerate(self._groups):
                self._reset(g, grp.problem.start_state)
            self._build()

    # --- layout checks and static device arrays -------------------------------------------

    def _check_same_layout(self) -> None:
        a = self._groups[0].rm
        for grp in self._groups[1:]:
            b = grp.rm
            for name in ("robot_actuator_ids", "guide_actuator_ids", "qpos_index", "qvel_index",
                         "obj_qpos_index", "obj_qvel_index", "object_geom_ids", "robot_geom_ids"):
                if not np.array_equal(getattr(a, name), getattr(b, name)):
                    raise ConfigError(f"WarpBatch: demo {grp.problem.name!r} differs from the first in {name}")
            for dim in ("nq", "nv", "nu", "na", "nbody", "ngeom", "nsite", "ntendon"):
                if getattr(a.model, dim) != getattr(b.model, dim):
                    raise ConfigError(f"WarpBatch: demo {grp.problem.name!r} has {dim} {getattr(b.model, dim)}, "
                                      f"the first {getattr(a.model, dim)}")
            if grp.problem.dt != self._groups[0].problem.dt:
                raise ConfigError("WarpBatch: every demo must use the same time step")

    def _host_array(self, shape, dtype=np.float32) -> wp.array:
        return wp.zeros(shape, dtype=wp.dtype_from_numpy(np.dtype(dtype)), device="cpu", pinned=self._pinned)

    def _alloc_static(self) -> None:
        G, S, V, H, nu = self.n_groups, self.n_samples, self.n_variations, self.horizon, self.nu
        rm = self.rm
        nj = rm.qpos_index.size
        nt = rm.n_guides
        f = float
        self._ctrl_h = self._host_array((G * S, H, nu))
        self._ctrl = wp.zeros((G * S, H, nu), dtype=f)
        self._hist_h = self._host_array((G, self._n_hist, nu))
        self._hist = wp.zeros((G, self._n_hist, nu), dtype=f)
        self._committed_h = self._host_array((G, self._nsig))
        self._committed = wp.zeros((G, self._nsig), dtype=f)
        self._offon_h = self._host_array((G,), np.int32)
        self._offon = wp.zeros(G, dtype=int)
        self._gscale_h = self._host_array((G,))
        self._gscale = wp.zeros(G, dtype=f)
        self._lat: wp.array = wp.array(self._latency, dtype=int)
        self._offs: wp.array = wp.array(np.concatenate([self._offsets, np.zeros((V, 1))], axis=1), dtype=f)
        self._act_ids: wp.array = wp.array(rm.robot_actuator_ids.astype(np.int32), dtype=int)
        self._guide_ids: wp.array = wp.array(rm.guide_actuator_ids.astype(np.int32), dtype=int)
        w = self.cfg.cost
        self._contact_tip = float(getattr(w, "contact_tip", 0.0))
        self._weights: wp.array = wp.array([w.obj_pos, w.obj_rot, w.palm_pos, w.palm_rot, w.velocity, self._contact_tip,
                                  float(getattr(w, "table_force", 0.0)), float(getattr(w, "table_force_over", 0.0)),
                                  float(getattr(w, "table_force_limit", 0.0)),
                                  float(getattr(w, "contact_load_over", 0.0)),
                                  float(getattr(w, "contact_load_limit", 0.0))], dtype=f)
        tips = self._groups[0].problem.tip_site_names
        self._tip_sites: wp.array = wp.array(np.array([mujoco.mj_name2id(self._mjm, mujoco.mjtObj.mjOBJ_SITE, t)
                                             for t in tips], dtype=np.int32), dtype=int)
        self._obj_body = int(rm.object_body_id)
        self._term_names = COST_TERMS + (("tip",) if self._contact_tip > 0 and tips else ())
        self._jnt_w: wp.array = wp.array(rm.joint_weights, dtype=f)
        self._jnt_q: wp.array = wp.array((rm.qpos_index - 1).astype(np.int32), dtype=int)
        self._jnt_d: wp.array = wp.array((rm.qvel_index - 1 - self._mjm.nq).astype(np.int32), dtype=int)
        self._obj_qadr = int(rm.obj_qpos_index[0] - 1)
        self._obj_dadr = int(rm.obj_qvel_index[0] - 1 - self._mjm.nq)
        self._palm_site = mujoco.mj_name2id(self._mjm, mujoco.mjtObj.mjOBJ_SITE,
                                            self._groups[0].problem.palm_site_name)
        self._ref_shapes = {
            "object_pos": 3, "object_quat": 4, "object_vel": 6, "palm_pos": 3, "palm_quat": 4,
            "joint_pos": nj, "joint_vel": nj, "guidance_gate": nt,
            "tip_pos_obj": 3 * len(tips), "tip_gate": len(tips),
        }
        self._ref_h = {k: self._host_array((G, H, n)) for k, n in self._ref_shapes.items()}
        self._ref = {k: wp.zeros((G, H, n), dtype=f) for k, n in self._ref_shapes.items()}
        self._valid_h = self._host_array((G, H))
        self._valid = wp.zeros((G, H), dtype=f)
        self._invn_h = self._host_array((G,))
        self._invn = wp.zeros(G, dtype=f)
        self._flag = wp.zeros(1, dtype=int)
        self._flag_h = self._host_array((1,), np.int32)
        self._cost_h = self._host_array((self.nworld,))
        self._terms_h = self._host_array((self.nworld, K.N_TERMS))

    # --- device data and graphs -------------------------------------------------------------

    def _build(self) -> None:
        """(Re)allocate the batched and nominal data for the current buffer sizes and capture
        the rollout graph (compiling the kernels on first use)."""
        mjm, sz = self._mjm, self._sizes
        nw = self.nworld
        t0 = time.perf_counter()
        self._d = mjw.make_data(mjm, nworld=nw, nconmax=sz.nconmax, njmax=sz.njmax)
        self._dn = mjw.make_data(mjm, nworld=self._gv, nconmax=sz.nconmax, njmax=sz.njmax)
        self._state_all = wp.zeros((nw, self._nsig), dtype=float)
        self._state_nom = wp.zeros((self._gv, self._nsig), dtype=float)
        self._nom_out = wp.zeros((self._gv, self._nsig), dtype=float)
        self._nom_out_h = self._host_array((self._gv, self._nsig))
        self._nom_ctrl_h = self._host_array((self._gv, mjm.nu))
        self._ones = wp.ones(nw, dtype=bool)
        self._ones_nom = wp.ones(self._gv, dtype=bool)
        self._cost = wp.zeros(nw, dtype=float)
        self._terms = wp.zeros((nw, K.N_TERMS), dtype=float)
        self._pending = wp.zeros((nw, 2), dtype=float)
        self.timings["alloc_s"] = time.perf_counter() - t0
        if "compile_s" not in self.timings:
            cache = wp.config.kernel_cache_dir
            self._say(f"compiling MuJoCo Warp kernels for {self._device.name} (first run on a machine: "
                      f"1-3 min; cached in {cache})")
            t0 = time.perf_counter()
            self._rollout_ops(h_steps=1)  # uncaptured: loads / compiles every module
            self._nominal_ops()
            wp.synchronize_device(self._device)
            self.timings["compile_s"] = time.perf_counter() - t0
            self._say(f"kernels ready in {self.timings['compile_s']:.1f} s")
        t0 = time.perf_counter()
        with wp.ScopedCapture(device=self._device) as cap:
            self._rollout_ops(self.horizon)
        self._graph = cap.graph
        with wp.ScopedCapture(device=self._device) as cap:
            self._nominal_ops()
        self._graph_nom = cap.graph
        self.timings["capture_s"] = time.perf_counter() - t0
        self._say(f"captured a {self.horizon}-step rollout graph for {nw} worlds in "
                  f"{self.timings['capture_s']:.1f} s (nconmax {sz.nconmax}, njmax {sz.njmax})")

    def _rollout_ops(self, h_steps: int) -> None:
        """The device work of one rollout (captured into the graph)."""
        m, d = self._m, self._d
        nw, gv, V, S = self.nworld, self._gv, self.n_variations, self.n_samples
        r = self._ref
        wp.launch(K.clear_overflow, dim=nw, inputs=[d.overflow, self._flag])
        wp.launch(K.broadcast_state, dim=nw,
                  inputs=[gv, V, self._committed, self._obj_qadr, self._offs, self._offon],
                  outputs=[self._state_all, self._cost, self._terms, self._pending])
        mjw.set_state(m, d, self._state_all, STATE_SIG, active=self._ones)
        ncol = self.nu + self.rm.n_guides
        for h in range(h_steps):
            wp.launch(K.set_controls, dim=(nw, ncol),
                      inputs=[h, gv, V, self._ctrl, self._hist, self._lat, self._act_ids,
                              r["guidance_gate"], self._guide_ids, self._gscale, S],
                      outputs=[d.ctrl])
            mjw.step(m, d)
            wp.launch(K.cost_step, dim=nw,
                      inputs=[h, gv, V, d.qpos, d.qvel, d.site_xpos, d.site_xmat, d.xpos, d.xquat,
                              self._palm_site, self._obj_body, self._tip_sites, r["tip_pos_obj"], r["tip_gate"],
                              self._obj_qadr, self._obj_dadr, self._jnt_q, self._jnt_d, self._jnt_w,
                              self._weights, r["object_pos"], r["object_quat"], r["object_vel"],
                              r["palm_pos"], r["palm_quat"], r["joint_pos"], r["joint_vel"],
                              self._valid, self._invn, d.sensordata, self.rm.table_force_adr,
                              float(self.rm.table_force_allow), self.rm.contact_load_adr],
                      outputs=[self._pending, self._cost, self._terms])
        if self.rm.uses_sensors_on_device:
            mjw.forward(m, d)  # the last row's cost sensors too
        else:
            mjw.kinematics(m, d)
        wp.launch(K.cost_finish, dim=nw,
                  inputs=[h_steps - 1, gv, V, d.site_xpos, d.site_xmat, d.xpos, d.xquat, self._palm_site,
                          self._obj_body, self._tip_sites, r["tip_pos_obj"], r["tip_gate"], self._weights,
                          r["palm_pos"], r["palm_quat"], self._valid, self._invn, self._pending,
                          d.overflow, PHYSICS_OVERFLOW, d.sensordata, self.rm.table_force_adr,
                          float(self.rm.table_force_allow), self.rm.contact_load_adr],
                  outputs=[self._cost, self._terms, self._flag])

    def _nominal_ops(self) -> None:
        """One nominal step of every (group, variation) world, then its state (captured)."""
        mjw.step(self._m, self._dn)
        mjw.get_state(self._m, self._dn, self._nom_out, STATE_SIG, active=self._ones_nom)

    # --- committed state ------------------------------------------------------------------------

    def _reset(self, g: int, state: SimState) -> None:
        grp = self._groups[g]
        m, d = grp.rm.model, grp.host
        state.apply(m, d)
        hist = np.asarray(state.ctrl_history, dtype=float)
        if hist.shape[1] != self.nu:
            raise ConfigError(f"SimState.ctrl_history has {hist.shape[1]} columns, expected {self.nu}")
        if hist.shape[0] < self._n_hist:
            hist = np.concatenate([np.repeat(hist[:1], self._n_hist - hist.shape[0], axis=0), hist])
        hist = hist[-self._n_hist:]
        grp.committed = state.with_history(hist)
        d.ctrl[:] = 0.0
        d.ctrl[self.rm.robot_actuator_ids] = hist[-1]
        mujoco.mj_forward(m, d)
        grp.object_free = not self._robot_touches_object(d)
        vec = np.empty(self._nsig)
        mujoco.mj_getState(m, d, vec, STATE_SIG)
        self._committed_h.numpy()[g] = vec
        self._hist_h.numpy()[g] = hist
        self._offon_h.numpy()[g] = int(grp.object_free)
        wp.copy(self._committed, self._committed_h)
        wp.copy(self._hist, self._hist_h)
        wp.copy(self._offon, self._offon_h)

    def _robot_touches_object(self, d: mujoco.MjData) -> bool:
        return object_contacts(self.rm, d, force=False).n_pairs > 0

    def reset(self, g: int, state: SimState) -> None:
        """Make ``state`` demo g's committed state (every world of g, warm-start included)."""
        with self._lock, wp.ScopedDevice(self._device):
            self._check_open()
            self._reset(g, state)

    def get_state(self, g: int) -> SimState:
        """Host copy of demo g's committed state."""
        st = self._groups[g].committed
        assert st is not None  # set in __init__
        return st

    def set_tick(self, g: int, window: TickWindow) -> None:
        """Load demo g's references of this tick."""
        gate = guidance_gate(window, self.rm.n_guides, self.horizon)
        with self._lock, wp.ScopedDevice(self._device):
            self._check_open()
            self._groups[g].window = window
            for k, n in self._ref_shapes.items():
                src = gate if k == "guidance_gate" else getattr(window, k, None)
                if src is None:
                    src = np.zeros((self.horizon, n))
                self._ref_h[k].numpy()[g] = np.asarray(src).reshape(self.horizon, n)
                wp.copy(self._ref[k], self._ref_h[k])
            self._valid_h.numpy()[g] = window.valid
            self._invn_h.numpy()[g] = 1.0 / max(float(np.sum(window.valid)), 1.0)
            wp.copy(self._valid, self._valid_h)
            wp.copy(self._invn, self._invn_h)

    # --- rollouts ------------------------------------------------------------------------------

    def rollout_all(
        self,
        controls: np.ndarray,
        guidance_scale: np.ndarray | float = 0.0,
        *,
        terms: bool = False,
    ) -> list[RolloutResult]:
        """Roll out ``controls`` (G, S, H, nu) of every demo in all V variations at once.

        ``guidance_scale``: (G,) or a scalar in [0, 1]. Returns one
        :class:`RolloutResult` per demo, costs (S, V). On a contact/constraint overflow the
        buffers grow and the rollout runs again (counted in :attr:`grow_events`), so the
        results never hold dropped contacts (``overflow`` is always False).
        """
        G, S, V, H = self.n_groups, self.n_samples, self.n_variations, self.horizon
        u = np.asarray(controls)
        if u.dtype not in (np.float32, np.float64):
            u = u.astype(np.float64)
        if u.shape != (G, S, H, self.nu):
            raise ConfigError(f"controls: expected shape ({G}, {S}, {H}, {self.nu}), got {u.shape}")
        gs = np.broadcast_to(np.asarray(guidance_scale, dtype=float), (G,))
        if np.any(gs < 0.0) or np.any(gs > 1.0):
            raise ConfigError(f"guidance_scale {gs.tolist()} must be in [0, 1]")
        for g, grp in enumerate(self._groups):
            if grp.window is None:
                raise ConfigError(f"rollout called before set_tick (demo {g})")
        with self._lock, wp.ScopedDevice(self._device):
            self._check_open()
            np.copyto(self._ctrl_h.numpy(), u.reshape(G * S, H, self.nu), casting="same_kind")
            np.copyto(self._gscale_h.numpy(), gs, casting="same_kind")
            wp.copy(self._ctrl, self._ctrl_h)
            wp.copy(self._gscale, self._gscale_h)
            for attempt in range(self._max_grow + 1):
                wp.capture_launch(self._graph)
                wp.copy(self._flag_h, self._flag)
                wp.synchronize_device(self._device)
                bits = int(self._flag_h.numpy()[0])
                if not bits:
                    break
                if attempt == self._max_grow:
                    raise SpiderDeployError(
                        f"MuJoCo Warp buffers still overflow (bits {mjw.OverflowType(bits)!r}) at nconmax "
                        f"{self._sizes.nconmax}, njmax {self._sizes.njmax} after {attempt} doublings"
                    )
                self._grow(bits, "rollout")
            wp.copy(self._cost_h, self._cost)
            if terms:
                wp.copy(self._terms_h, self._terms)
            wp.synchronize_device(self._device)
            cost = self._cost_h.numpy().astype(np.float64).reshape(S, G, V)
            cost = np.where(np.isfinite(cost), cost, np.inf)
            tm = self._terms_h.numpy().astype(np.float64).reshape(S, G, V, K.N_TERMS) if terms else np.zeros(0)
        out = []
        for g in range(G):
            t = {name: tm[:, g, :, i].copy() for i, name in enumerate(self._term_names)} if terms else {}
            # a rollout that overflowed was re-run with larger buffers: these results are valid
            out.append(RolloutResult(costs=cost[:, g, :].copy(), terms=t, overflow=False))
        return out

    # --- nominal execution -------------------------------------------------------------------

    def step_nominal(self, g: int, controls: np.ndarray) -> NominalTrajectory:
        """Execute ``controls`` (h, nu) in demo g's nominal world, guidance off, on MuJoCo Warp.

        The executed states are copied to the host after every step; sensors, contacts
        and contact forces of each state are evaluated there with ``mujoco.mj_forward``.
        The final state becomes demo g's committed state.
        """
        grp = self._groups[g]
        if grp.window is None:
            raise ConfigError("step_nominal called before set_tick")
        u = np.asarray(controls, dtype=float)
        h = u.shape[0] if u.ndim == 2 else -1
        if u.ndim != 2 or u.shape[1] != self.nu or not 1 <= h <= self.horizon:
            raise ConfigError(f"controls: expected shape (1..{self.horizon}, {self.nu}), got {u.shape}")
        world = g * self.n_variations
        with self._lock, wp.ScopedDevice(self._device):
            self._check_open()
            for attempt in range(self._max_grow + 1):
                vecs, bits = self._run_nominal(world, u)
                if not bits:
                    break
                if attempt == self._max_grow:
                    raise SpiderDeployError(
                        f"MuJoCo Warp buffers still overflow in the nominal execution (bits "
                        f"{mjw.OverflowType(bits)!r}) at nconmax {self._sizes.nconmax}, njmax {self._sizes.njmax}"
                    )
                self._grow(bits, "nominal execution")
        return self._nominal_trajectory(g, u, vecs)

    def _run_nominal(self, world: int, u: np.ndarray) -> tuple[np.ndarray, int]:
        """Nominal steps from the committed states; (executed state vectors, overflow bits)."""
        rm, dn = self.rm, self._dn
        vecs = np.empty((u.shape[0], self._nsig))
        wp.launch(K.tile_groups, dim=self._gv, inputs=[self.n_variations, self._committed],
                  outputs=[self._state_nom])
        mjw.set_state(self._m, dn, self._state_nom, STATE_SIG, active=self._ones_nom)
        dn.overflow.zero_()
        ctrl = self._nom_ctrl_h.numpy()
        base = self._committed_h.numpy()[:, self._ctrl_slice()]
        for i in range(u.shape[0]):
            ctrl[:] = np.repeat(base, self.n_variations, axis=0)
            ctrl[:, rm.guide_actuator_ids] = 0.0
            ctrl[world, rm.robot_actuator_ids] = u[i]
            wp.copy(dn.ctrl, self._nom_ctrl_h)
            wp.capture_launch(self._graph_nom)
            wp.copy(self._nom_out_h, self._nom_out)
            wp.synchronize_device(self._device)
            vecs[i] = self._nom_out_h.numpy()[world]
        bits = int(dn.overflow.numpy()[world]) & PHYSICS_OVERFLOW
        return vecs, bits

    def _grow(self, bits: int, what: str) -> None:
        new = self._sizes.grown(bits)
        self._say(f"MuJoCo Warp overflow {mjw.OverflowType(bits)!r} in a {what}: growing buffers to "
                  f"nconmax {new.nconmax}, njmax {new.njmax} and running it again")
        self._sizes = new
        self.grow_events += 1
        self._build()

    def _ctrl_slice(self) -> slice:
        """Columns of ctrl in a ``STATE_SIG`` vector."""
        m = self._mjm
        start = 0
        for bit in range(int(mujoco.mjtState.mjNSTATE)):
            el = 1 << bit
            if el == int(mujoco.mjtState.mjSTATE_CTRL):
                return slice(start, start + m.nu)
            if STATE_SIG & el:
                start += int(mujoco.mj_stateSize(m, el))
        raise AssertionError("STATE_SIG has no ctrl")  # pragma: no cover

    def _nominal_trajectory(self, g: int, u: np.ndarray, vecs: np.ndarray) -> NominalTrajectory:
        grp = self._groups[g]
        rm, m, d = grp.rm, grp.rm.model, grp.host
        h = u.shape[0]
        ns = rm.nstate
        states = np.empty((h, ns))
        sens = np.empty((h, m.nsensordata))
        tip_contact = np.zeros((h, len(rm.tip_geom_ids)), dtype=bool)
        force = np.zeros(h)
        t0 = float(grp.committed.physics[0])
        for i in range(h):
            mujoco.mj_setState(m, d, vecs[i], STATE_SIG)
            mujoco.mj_forward(m, d)
            mujoco.mj_getState(m, d, states[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
            sens[i] = d.sensordata
            oc = object_contacts(rm, d)
            force[i], tip_contact[i] = oc.normal_force, oc.tip_contact
        if not np.all(np.isfinite(vecs)):
            raise ConfigError(
                f"nominal execution diverged between t={t0:.3f} s and t={t0 + h * grp.problem.dt:.3f} s: "
                "the committed controls are unstable"
            )
        final_hist = np.concatenate([grp.committed.ctrl_history, u])[-self._n_hist:]
        final = SimState.from_data(m, d, final_hist)
        oq = states[:, rm.obj_qpos_index]
        ov = states[:, rm.obj_qvel_index]
        pa, qa = rm.palm_pos_adr, rm.palm_quat_adr
        if grp.window is None:  # step_nominal checks it first
            raise ConfigError("WarpBatch: set_tick() before step_nominal")
        err = step_costs(
            grp.window, self.cfg.cost, rm.joint_weights,
            obj_pos=oq[None, :, :3], obj_quat=oq[None, :, 3:], obj_linvel=ov[None, :, :3],
            obj_angvel_local=ov[None, :, 3:], palm_pos=sens[None, :, pa:pa + 3],
            palm_quat=sens[None, :, qa:qa + 4], joint_pos=states[None, :, rm.qpos_index],
            joint_vel=states[None, :, rm.qvel_index],
            table_force=sens[None, :, rm.table_force_adr] if rm.table_force_adr >= 0 else None,
            table_force_allow=rm.table_force_allow,
            contact_force=sens[None, :, rm.contact_load_adr:rm.contact_load_adr + 3] if rm.contact_load_adr >= 0 else None,
            rows=slice(0, h),
        )
        tips = (np.stack([sens[:, a:a + 3] for a in rm.tip_pos_adr], axis=1)
                if rm.tip_pos_adr.size else np.zeros((h, 0, 3)))
        traj = NominalTrajectory(
            ctrl=u.copy(),
            qpos=states[:, 1:1 + m.nq].copy(),
            qvel=states[:, 1 + m.nq:1 + m.nq + m.nv].copy(),
            object_pose=oq.copy(),
            palm_pose=np.concatenate([sens[:, pa:pa + 3], sens[:, qa:qa + 4]], axis=1),
            tip_pos=tips,
            tip_contact=tip_contact,
            object_contact_force=force,
            costs=err.cost[0],
            terms={k: v[0] for k, v in err.terms().items()},
            final_state=final,
        )
        with self._lock, wp.ScopedDevice(self._device):
            self._reset(g, final)
        return traj

    # --- lifecycle -------------------------------------------------------------------------------

    @property
    def variation_set(self) -> VariationSet:
        return self._vset

    @property
    def sizes(self) -> BufferSizes:
        """Current contact/constraint buffer sizes (after any growth)."""
        return self._sizes

    def _check_open(self) -> None:
        if self._closed:
            raise ConfigError("WarpBatch is closed")

    def close(self) -> None:
        """Drop the device data and graphs. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for name in ("_graph", "_graph_nom", "_d", "_dn", "_m"):
                if hasattr(self, name):
                    delattr(self, name)

    def __enter__(self) -> WarpBatch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
