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

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import cast

import numpy as np

from retarget.backends.base import (
    NominalTrajectory,
    RolloutResult,
)
from retarget.backends.warp_engine import WarpBatch
from retarget.backends.warp_model import (
    PHYSICS_OVERFLOW,
    STATE_SIG,
    BufferSizes,
    DeviceSolver,
    batched_model,
    buffer_sizes,
)
from retarget.config import OptimizerConfig
from retarget.problem import RetargetProblem, SimState, TickWindow
from retarget.robust import VariationSet
from spider_deploy.errors import ConfigError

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

    _gather: _Gather  # set by retarget_batch before the view is used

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
        view = cast(_BatchedView, _BatchedView._view(batch, g))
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
