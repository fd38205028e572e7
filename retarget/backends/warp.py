"""MuJoCo Warp backend: S samples × V dynamics variations (× G demos) in ONE batch.

The same rollout interface as :class:`retarget.backends.cpu.CpuBackend`
(:class:`retarget.backends.base.RolloutBackend`), on ``mujoco_warp`` with
``nworld = S · G · V``:

* **Per-world model fields, not a loop.** The V variation models
  (:func:`retarget.robust.apply_variation`) of each of the G demos are compared field by
  field after ``mujoco_warp.put_model``; every field that differs becomes a batched model
  field with a leading dimension of ``G·V`` (MuJoCo Warp reads ``field[world % (G V)]``).
  World ``w = s·(G V) + g·V + v``. A field that differs but that MuJoCo Warp cannot batch
  raises :class:`~spider_deploy.errors.ConfigError` naming it. Control latency shifts each
  world's controls on the device; the object start offset is added to the broadcast state.
* **Whole-horizon graphs.** One rollout = one graph launch (a CUDA graph on a GPU, an
  APIC replay graph on the Warp CPU device): clear the overflow flags, broadcast the
  committed state to every world (``mujoco_warp.set_state`` with every component of
  ``mjSTATE_INTEGRATION``: time, qpos, qvel, act, history, plastic, warm-start, ctrl,
  applied forces, equality flags, mocap, userdata), then H × (controls kernel,
  ``mujoco_warp.step``, cost kernel), a final kinematics pass and the last cost row. The
  cost (:mod:`retarget.costs`) is accumulated on the device by Warp kernels
  (:mod:`retarget.backends.warp_kernels`); only the (S, V) returns, the reduced overflow
  bits and, when asked, the (S, V, 5) diagnostics come back.
* **Overflow → grow and retry.** Contact and constraint buffers are sized for a closed
  grasp (:func:`buffer_sizes`); the overflow bits of every world are OR-reduced on the
  device after every rollout, and on a physics overflow the buffers are doubled, the
  graphs re-captured and the rollout re-run (up to ``max_grow`` times), so no wrong
  physics is ever returned.
* **No device sensors.** MuJoCo Warp's sensor stage is disabled on the device model
  (``DisableBit.SENSOR``): the cost kernels read the poses directly, and the nominal
  execution evaluates the cost sensors on the host.
* **Nominal execution** (:meth:`WarpBackend.step_nominal`) runs on MuJoCo Warp too (a
  small ``G·V``-world data whose world ``g·V`` is demo g's nominal world), so the committed
  trajectory is the physics the optimizer planned with; contacts, sensors and forces of
  each executed state are evaluated on the host with ``mujoco.mj_forward``.
* **First-run compilation** (≈ 2-3 min on a fresh GPU machine, ≈ 1.5 min on a 2-core CPU)
  is announced through ``status`` and cached by Warp (``~/.cache/warp`` or
  ``WARP_CACHE_PATH``).

Precision: MuJoCo Warp computes in float32, the CPU backend in float64; see
``tests/test_backend_warp.py`` for the agreement actually measured.

Imports only numpy, mujoco, warp, mujoco_warp and the project's pure-numpy modules, so it
runs on a bare GPU machine. Not thread-safe, except through :func:`retarget_batch`,
which serialises its threads' device work.
"""

from __future__ import annotations

import copy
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
from retarget.config import OptimizerConfig
from retarget.costs import step_costs
from retarget.problem import RetargetProblem, SimState, TickWindow
from retarget.robust import VariationSet, apply_variation, sample_variations
from spider_deploy.errors import ConfigError, SpiderDeployError

__all__ = [
    "PHYSICS_OVERFLOW",
    "STATE_SIG",
    "BufferSizes",
    "DeviceSolver",
    "WarpBackend",
    "WarpBatch",
    "batched_model",
    "buffer_sizes",
    "retarget_batch",
]

log = logging.getLogger(__name__)

#: State components broadcast to every world: all of ``mjSTATE_INTEGRATION`` (MuJoCo's
#: definition of "everything a step depends on") except plugin state (unsupported by
#: MuJoCo Warp; scenes have no plugins).
STATE_SIG: int = int(mujoco.mjtState.mjSTATE_INTEGRATION) & ~int(mujoco.mjtState.mjSTATE_PLUGIN)

#: Overflow bits that mean dropped contacts / constraint rows (wrong physics). Solver
#: iteration limits (ITERATIONS, LS_ITERATIONS) and sensor buffers are not included.
PHYSICS_OVERFLOW: int = int(
    mjw.OverflowType.NEFC
    | mjw.OverflowType.NJMAX_NNZ
    | mjw.OverflowType.BROADPHASE
    | mjw.OverflowType.NARROWPHASE
    | mjw.OverflowType.CCD
    | mjw.OverflowType.NVMAX
    | mjw.OverflowType.EPA_HORIZON
)
_CONTACT_BITS = int(mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE | mjw.OverflowType.CCD)
_ROW_BITS = int(mjw.OverflowType.NEFC | mjw.OverflowType.NJMAX_NNZ)


# --- buffer sizing ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BufferSizes:
    """Per-world contact and constraint capacity of a MuJoCo Warp data.

    Attributes:
        nconmax: contacts per world (the pool holds ``nconmax · nworld``; worlds share it).
        njmax: constraint rows per world (hard per-world limit).
    """

    nconmax: int
    njmax: int

    def grown(self, bits: int) -> BufferSizes:
        """Doubled where the overflow ``bits`` say so (both if unknown)."""
        grow_c = bool(bits & _CONTACT_BITS) or not bits & (_CONTACT_BITS | _ROW_BITS)
        grow_j = bool(bits & _ROW_BITS) or grow_c  # more contacts need more rows
        return BufferSizes(self.nconmax * (2 if grow_c else 1), self.njmax * (2 if grow_j else 1))


@dataclasses.dataclass(frozen=True)
class DeviceSolver:
    """Constraint-solver settings of the device model only (the host model, the CPU replay
    and the twin keep the scene's own): a speed lever measured by ``benchmarks/``.

    MuJoCo Warp runs the Newton iterations of a batch in one conditional graph loop until
    its slowest world has converged, so a step costs ≈ 10 graph nodes per iteration of the
    batch's worst world; a cap or a looser tolerance shortens that loop and changes the
    physics of the worlds it cuts. Both are runtime values of MuJoCo Warp (no new kernels);
    the line-search iteration count is a compile-time constant there and is not offered.

    Attributes:
        iterations: Newton iterations per step at most (None: the scene's, 100).
        tolerance: solver tolerance (None: the scene's; MuJoCo Warp raises anything below
            1e-6 to 1e-6, its float32 floor).
    """

    iterations: int | None = None
    tolerance: float | None = None

    def __post_init__(self) -> None:
        if self.iterations is not None and not (isinstance(self.iterations, int) and 1 <= self.iterations <= 1000):
            raise ConfigError(f"DeviceSolver.iterations {self.iterations!r} must be an integer in [1, 1000]")
        if self.tolerance is not None and not (np.isfinite(self.tolerance) and 0.0 < self.tolerance <= 1e-1):
            raise ConfigError(f"DeviceSolver.tolerance {self.tolerance!r} must be in (0, 0.1]")

    @classmethod
    def parse(cls, text: str) -> DeviceSolver:
        """From ``"iterations=6,tolerance=1e-4"`` (either key may be left out)."""
        kw: dict = {}
        for part in filter(None, (x.strip() for x in text.split(","))):
            key, sep, val = part.partition("=")
            key = key.strip()
            if not sep or key not in ("iterations", "tolerance"):
                raise ConfigError(f"device solver setting {part!r}: expected iterations=N or tolerance=X")
            try:
                kw[key] = int(val) if key == "iterations" else float(val)
            except ValueError as exc:
                raise ConfigError(f"device solver setting {part!r}: {val!r} is not a number") from exc
        return cls(**kw)

    def label(self) -> str:
        """Short tag for benchmark rows, e.g. ``it6+tol1e-04`` ('' when nothing is set)."""
        parts = ([f"it{self.iterations}"] if self.iterations is not None else []) + (
            [f"tol{self.tolerance:.0e}"] if self.tolerance is not None else [])
        return "+".join(parts)

    def applied_to(self, m: mujoco.MjModel) -> mujoco.MjModel:
        """A copy of the host model ``m`` with these values (``mujoco_warp.put_model``
        carries them to a device model, the tolerance floored there)."""
        out = copy.copy(m)
        if self.iterations is not None:
            out.opt.iterations = int(self.iterations)
        if self.tolerance is not None:
            out.opt.tolerance = float(self.tolerance)
        return out

    def apply(self, m) -> None:
        """Set these values on the MuJoCo Warp model ``m`` (every world)."""
        if self.iterations is not None:
            m.opt.iterations = int(self.iterations)
        if self.tolerance is not None:
            m.opt.tolerance.fill_(max(float(self.tolerance), 1e-6))


def _can_collide(m: mujoco.MjModel, g1: int, g2: int) -> bool:
    b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
    if b1 == b2:
        return False
    if not ((m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1])):
        return False
    return True


def _subtree(m: mujoco.MjModel, root: int) -> set[int]:
    out = {root}
    for b in range(root + 1, m.nbody):
        if int(m.body_parentid[b]) in out:
            out.add(b)
    return out


def buffer_sizes(rm: RolloutModel, palm_site: str | None = None) -> BufferSizes:
    """Buffers for a closed grasp.

    Contacts: every hand geom (the geoms below the palm site's body; all robot geoms if no
    palm is given) that can touch the object does, with 2 contacts each, the object rests
    on up to 2 other geoms with 4 contacts each, plus 8 spare. Rows per world: contacts ×
    rows per contact (pyramidal: 2 (condim − 1), elliptic: condim) + every joint limit,
    tendon limit, equality and friction-loss row. Both are rounded up to a multiple of 16;
    overflows beyond this grow the buffers at run time.
    """
    m = rm.model
    obj = [int(g) for g in rm.object_geom_ids]
    robot = [int(g) for g in rm.robot_geom_ids]
    if palm_site is not None:
        hand_bodies = _subtree(m, int(m.site_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, palm_site)]))
        hand = [g for g in robot if int(m.geom_bodyid[g]) in hand_bodies] or robot
    else:
        hand = robot
    touching = sum(1 for g in hand if any(_can_collide(m, g, o) for o in obj))
    others = [g for g in range(m.ngeom) if g not in set(robot) and g not in set(obj)]
    support = min(2, sum(1 for g in others if any(_can_collide(m, g, o) for o in obj)))
    ncon = 2 * touching + 4 * support + 8
    condim = int(m.geom_condim.max()) if m.ngeom else 3
    rows = max(1, 2 * (condim - 1)) if m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL else condim
    limits = int(np.sum(m.jnt_limited)) + (int(np.sum(m.tendon_limited)) if m.ntendon else 0)
    njmax = ncon * rows + limits + 6 * m.neq + int(np.sum(m.dof_frictionloss > 0))
    r16 = lambda n: int(-(-n // 16) * 16)  # noqa: E731
    return BufferSizes(nconmax=r16(ncon), njmax=r16(njmax))


# --- batched model ------------------------------------------------------------------------


def _array_fields(obj) -> dict[str, wp.array]:
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, wp.array):
            out[f.name] = v
    return out


_UNUSED_PREFIXES = ("key_",)


def _batchable(cls, name: str) -> bool:
    for f in dataclasses.fields(cls):
        if f.name == name:
            shape = getattr(f.type, "shape", ())
            return bool(shape) and shape[0] == "*"
    return False


def batched_model(models: Sequence[mujoco.MjModel]) -> tuple[mjw.Model, tuple[str, ...]]:
    """One MuJoCo Warp model whose fields that differ between ``models`` are batched.

    ``models[i]`` becomes batch row ``i`` (worlds ``w`` with ``w % len(models) == i``).
    Must be called inside the target ``wp.ScopedDevice``.

    Returns:
        (model, names of the batched fields, ``opt.`` prefixed for options).

    Raises:
        ConfigError: the models differ in a field MuJoCo Warp cannot batch (names it).
    """
    base = mjw.put_model(models[0])
    if len(models) == 1:
        return base, ()
    puts = [base] + [mjw.put_model(mm) for mm in models[1:]]
    differ: dict[str, list[np.ndarray]] = {}
    for scope in ("", "opt."):
        objs = [p if not scope else p.opt for p in puts]
        fields0 = _array_fields(objs[0])
        for name, arr in fields0.items():
            vals = [arr.numpy()] + [_array_fields(o)[name].numpy() for o in objs[1:]]
            if all(v.shape == vals[0].shape and np.array_equal(v, vals[0]) for v in vals[1:]):
                continue
            if not scope and name.startswith(_UNUSED_PREFIXES):
                continue  # keyframes: only for resets, never read by a step
            cls = type(objs[0])
            if not _batchable(cls, name) or vals[0].shape[:1] != (1,):
                raise ConfigError(
                    f"model field {scope}{name} differs between worlds (variations or demos) but "
                    "MuJoCo Warp cannot batch it per world; the demos must share the scene structure"
                )
            differ[scope + name] = vals
    for key, vals in differ.items():
        scope, _, name = key.rpartition(".")
        target = base.opt if scope else base
        dtype = getattr(target, name).dtype
        stacked = np.concatenate(vals, axis=0)
        setattr(target, name, wp.array(stacked, dtype=dtype))
    return base, tuple(sorted(differ))


# --- the batch engine -------------------------------------------------------------------


@dataclasses.dataclass
class _Group:
    """One demo of a batch. ``host`` is its own MjData for host-side work (state
    conversion, contacts and sensors of the nominal execution): demos run in their own
    threads in :func:`retarget_batch`, and an MjData must never be shared between threads."""

    problem: RetargetProblem
    rm: RolloutModel
    committed: SimState | None = None
    window: TickWindow | None = None
    object_free: bool = True
    host: mujoco.MjData | None = None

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
            # The table-force cost reads its touch sensor on the device: then sensors stay on.
            if self.rm.table_force_adr < 0:
                self._m.opt.disableflags |= int(mjw.DisableBit.SENSOR)
            self.timings["put_model_s"] = time.perf_counter() - t0
            self._alloc_static()
            for g, grp in enumerate(self._groups):
                self._reset(g, grp.problem.initial_state)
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
        self._lat = wp.array(self._latency, dtype=int)
        self._offs = wp.array(np.concatenate([self._offsets, np.zeros((V, 1))], axis=1), dtype=f)
        self._act_ids = wp.array(rm.robot_actuator_ids.astype(np.int32), dtype=int)
        self._guide_ids = wp.array(rm.guide_actuator_ids.astype(np.int32), dtype=int)
        w = self.cfg.cost
        self._contact_tip = float(getattr(w, "contact_tip", 0.0))
        self._weights = wp.array([w.obj_pos, w.obj_rot, w.palm_pos, w.palm_rot, w.velocity, self._contact_tip,
                                  float(getattr(w, "table_force", 0.0)), float(getattr(w, "table_force_over", 0.0)),
                                  float(getattr(w, "table_force_limit", 0.0))], dtype=f)
        tips = self._groups[0].problem.tip_site_names
        self._tip_sites = wp.array(np.array([mujoco.mj_name2id(self._mjm, mujoco.mjtObj.mjOBJ_SITE, t)
                                             for t in tips], dtype=np.int32), dtype=int)
        self._obj_body = int(rm.object_body_id)
        self._term_names = COST_TERMS + (("tip",) if self._contact_tip > 0 and tips else ())
        self._jnt_w = wp.array(rm.joint_weights, dtype=f)
        self._jnt_q = wp.array((rm.qpos_index - 1).astype(np.int32), dtype=int)
        self._jnt_d = wp.array((rm.qvel_index - 1 - self._mjm.nq).astype(np.int32), dtype=int)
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
                              float(self.rm.table_force_allow)],
                      outputs=[self._pending, self._cost, self._terms])
        if self.rm.table_force_adr >= 0:
            mjw.forward(m, d)  # the last row's touch sensor too
        else:
            mjw.kinematics(m, d)
        wp.launch(K.cost_finish, dim=nw,
                  inputs=[h_steps - 1, gv, V, d.site_xpos, d.site_xmat, d.xpos, d.xquat, self._palm_site,
                          self._obj_body, self._tip_sites, r["tip_pos_obj"], r["tip_gate"], self._weights,
                          r["palm_pos"], r["palm_quat"], self._valid, self._invn, self._pending,
                          d.overflow, PHYSICS_OVERFLOW, d.sensordata, self.rm.table_force_adr,
                          float(self.rm.table_force_allow)],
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
            tm = self._terms_h.numpy().astype(np.float64).reshape(S, G, V, K.N_TERMS) if terms else None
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
        err = step_costs(
            grp.window, self.cfg.cost, rm.joint_weights,
            obj_pos=oq[None, :, :3], obj_quat=oq[None, :, 3:], obj_linvel=ov[None, :, :3],
            obj_angvel_local=ov[None, :, 3:], palm_pos=sens[None, :, pa:pa + 3],
            palm_quat=sens[None, :, qa:qa + 4], joint_pos=states[None, :, rm.qpos_index],
            joint_vel=states[None, :, rm.qvel_index],
            table_force=sens[None, :, rm.table_force_adr] if rm.table_force_adr >= 0 else None,
            table_force_allow=rm.table_force_allow, rows=slice(0, h),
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


class WarpBackend:
    """The :class:`~retarget.backends.base.RolloutBackend` on MuJoCo Warp for one demo.

    Args: as :class:`WarpBatch` with one problem (``problem``, ``cfg``, ``variations``,
    ``n_samples``, ``horizon``, ``device``, ``sizes``, ``max_grow``, ``status``).
    """

    #: MuJoCo Warp simulates in float32: controls in it are copied to the device as they are
    control_dtype = np.float32

    def __init__(self, problem: RetargetProblem, cfg: OptimizerConfig, **kwargs) -> None:
        self._batch = WarpBatch([problem], cfg, **kwargs)
        self._g = 0
        self._own = True
        self._sync(self._batch)

    @classmethod
    def _view(cls, batch: WarpBatch, g: int) -> WarpBackend:
        self = cls.__new__(cls)
        self._batch, self._g, self._own = batch, g, False
        self._sync(batch)
        return self

    def _sync(self, b: WarpBatch) -> None:
        self.problem = b._groups[self._g].problem
        self.cfg = b.cfg
        self.rm = b.rm
        self.nu = b.nu
        self.n_samples = b.n_samples
        self.horizon = b.horizon
        self.n_variations = b.n_variations

    @property
    def variation_set(self) -> VariationSet:
        return self._batch.variation_set

    @property
    def batch(self) -> WarpBatch:
        return self._batch

    def reset(self, state: SimState) -> None:
        self._batch.reset(self._g, state)

    def get_state(self) -> SimState:
        return self._batch.get_state(self._g)

    def set_tick(self, window: TickWindow) -> None:
        self._batch.set_tick(self._g, window)

    def rollout(self, controls: np.ndarray, guidance_scale: float = 0.0, *, terms: bool = False) -> RolloutResult:
        """Roll out ``controls`` (S, H, nu) in all V variations; see the interface."""
        u = np.asarray(controls)  # rollout_all converts a dtype other than float32/64
        if u.shape != (self.n_samples, self.horizon, self.nu):
            raise ConfigError(f"controls: expected shape ({self.n_samples}, {self.horizon}, {self.nu}), got {u.shape}")
        if not 0.0 <= guidance_scale <= 1.0:
            raise ConfigError(f"guidance_scale {guidance_scale} must be in [0, 1]")
        return self._batch.rollout_all(u[None], guidance_scale, terms=terms)[0]

    def step_nominal(self, controls: np.ndarray) -> NominalTrajectory:
        return self._batch.step_nominal(self._g, controls)

    def close(self) -> None:
        if self._own:
            self._batch.close()

    def __enter__(self) -> WarpBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- batch mode: several demos in one launch -----------------------------------------------


class _Gather:
    """Collects one rollout request per active demo thread, launches them as one batch."""

    def __init__(self, batch: WarpBatch) -> None:
        self.batch = batch
        self.cond = threading.Condition(batch._lock)
        self.active = set(range(batch.n_groups))
        self.pending: dict[int, tuple[np.ndarray, float, bool]] = {}
        self.results: dict[int, RolloutResult | BaseException] = {}
        self.launches = 0
        G, S, H, nu = batch.n_groups, batch.n_samples, batch.horizon, batch.nu
        self._u = np.zeros((G, S, H, nu), dtype=WarpBackend.control_dtype)
        self._g = np.zeros(G)

    def _launch_if_ready(self) -> None:
        if not self.pending or not set(self.pending) >= self.active:
            return
        terms = any(t for _, _, t in self.pending.values())
        for g, (u, gs, _) in self.pending.items():
            self._u[g] = u
            self._g[g] = gs
        try:
            res = self.batch.rollout_all(self._u, self._g, terms=terms)
            for g in self.pending:
                self.results[g] = res[g]
        except BaseException as err:  # handed to every waiting thread
            for g in self.pending:
                self.results[g] = err
        self.launches += 1
        self.pending.clear()
        self.cond.notify_all()

    def submit(self, g: int, u: np.ndarray, gs: float, terms: bool) -> RolloutResult:
        with self.cond:
            self.pending[g] = (u, gs, terms)
            self._launch_if_ready()
            while g not in self.results:
                self.cond.wait()
            out = self.results.pop(g)
        if isinstance(out, BaseException):
            raise out
        return out

    def leave(self, g: int) -> None:
        with self.cond:
            self.active.discard(g)
            self._launch_if_ready()


class _BatchedView(WarpBackend):
    """A per-demo backend whose rollouts wait for the other demos' and launch together."""

    _gather: _Gather

    def rollout(self, controls: np.ndarray, guidance_scale: float = 0.0, *, terms: bool = False) -> RolloutResult:
        u = np.asarray(controls)
        if u.shape != (self.n_samples, self.horizon, self.nu):
            raise ConfigError(f"controls: expected shape ({self.n_samples}, {self.horizon}, {self.nu}), got {u.shape}")
        if not 0.0 <= guidance_scale <= 1.0:
            raise ConfigError(f"guidance_scale {guidance_scale} must be in [0, 1]")
        return self._gather.submit(self._g, u, float(guidance_scale), terms)  # copied into float32


def retarget_batch(
    problems: Sequence[RetargetProblem],
    cfg: OptimizerConfig,
    *,
    progress: Callable[[int, object], None] | None = None,
    tail: str = "residual",
    commit_filters: Sequence[Callable[[np.ndarray, np.ndarray], np.ndarray] | None] | None = None,
    **batch_kwargs,
):
    """Retarget several demos that share one scene structure in ONE MuJoCo Warp batch.

    Each demo runs :func:`retarget.optimizer.optimize` in its own thread; every rollout
    waits until all unfinished demos have submitted theirs, and the G · S · V worlds are
    launched as one graph. A demo that finishes early leaves the batch (its worlds keep
    running with stale controls, results unused).

    Args:
        problems: the demos; cfg: the optimizer config (one for all).
        progress: called with (demo index, :class:`~retarget.optimizer.ProgressEvent`).
        tail: as :func:`~retarget.optimizer.optimize`.
        commit_filters: one ``commit_filter`` per demo (or None), as
            :func:`~retarget.optimizer.optimize` takes it (the pipeline's commit filter:
            :meth:`retarget.physics_stage.PhysicsInputs.commit_filter`).
        batch_kwargs: passed to :class:`WarpBatch` (device, sizes, status, ...).

    Returns:
        ``(results, stats)``: one :class:`~retarget.optimizer.RetargetResult` per demo, in
        order, and ``{"launches": batched rollout launches, "wall_time": s}``.

    Raises:
        The first exception any demo's optimization raised (after all threads stopped).
    """
    from retarget.optimizer import optimize

    if commit_filters is not None and len(commit_filters) != len(problems):
        raise ConfigError(f"retarget_batch: {len(commit_filters)} commit filters for {len(problems)} demos")
    t0 = time.perf_counter()
    batch = WarpBatch(problems, cfg, **batch_kwargs)
    gather = _Gather(batch)
    results: list = [None] * len(problems)
    errors: list[BaseException | None] = [None] * len(problems)

    def run(g: int) -> None:
        view = _BatchedView._view(batch, g)
        view._gather = gather
        try:
            cb = (lambda ev: progress(g, ev)) if progress is not None else None
            results[g] = optimize(problems[g], cfg, backend=view, progress=cb, tail=tail,
                                  commit_filter=None if commit_filters is None else commit_filters[g])
        except BaseException as err:
            errors[g] = err
        finally:
            gather.leave(g)

    threads = [threading.Thread(target=run, args=(g,), name=f"warp-batch-{g}") for g in range(len(problems))]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        batch.close()
    for err in errors:
        if err is not None:
            raise err
    return results, {"launches": gather.launches, "wall_time": time.perf_counter() - t0}
