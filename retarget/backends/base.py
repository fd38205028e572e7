"""The one interface every batched-rollout backend implements (MuJoCo CPU, MuJoCo Warp).

The optimizer (:mod:`retarget.optimizer`) is numpy-only and talks to physics solely
through :class:`RolloutBackend`. A backend owns:

* the **committed state** (one :class:`~retarget.problem.SimState`): the nominal world's
  state at the start of the current tick. Every rollout starts from it in every world.
* the **variation set** (:class:`~retarget.robust.VariationSet`, V rows, row 0 = the
  nominal world): per-world model parameters, object start offsets, control latency.
* the **reference window** of the current tick (:class:`~retarget.problem.TickWindow`)
  and the cost weights: costs are computed *inside* the backend (on device for Warp),
  so only per-sample returns travel back to the host, never state trajectories.

Call sequence per tick::

    backend.set_tick(window)                       # references for this window, once
    for it in iterations:
        res = backend.rollout(controls, guidance_scale=g)   # (S, H, nu) -> costs (S, V)
    traj = backend.step_nominal(best[:tick])       # nominal world, guidance off; the
                                                   # final state becomes the committed one

Units and shapes: controls are the robot actuators' position targets [rad / m], shape
``(S, H, nu)`` with ``H == window.horizon``; costs are the **mean per-step cost** over
the window's valid rows (see :mod:`retarget.costs`), shape ``(S, V)``, float64, NaN or
inf where a rollout diverged. A backend never mutates the controls it is given.

Threading: a backend is used from one thread; it may run its own worker threads (which
must be stopped by :meth:`RolloutBackend.close`). Backends are context managers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from retarget.problem import SimState, TickWindow

__all__ = [
    "COST_TERMS",
    "NominalTrajectory",
    "RolloutBackend",
    "RolloutResult",
]

#: Names of the unweighted per-term diagnostics a backend reports (means over valid rows):
#: object position error [m], object rotation error [rad], palm position error [m],
#: palm rotation error [rad], robot joint error (RMS over joints) [rad or m].
COST_TERMS: tuple[str, ...] = ("obj_pos", "obj_rot", "palm_pos", "palm_rot", "joint")


@dataclass(frozen=True, eq=False)
class RolloutResult:
    """What one batched rollout returns to the optimizer.

    Attributes:
        costs: (S, V) mean per-step cost of sample s in variation v (lower is better);
            NaN/inf where the rollout diverged.
        terms: {name: (S, V)} unweighted diagnostics, names from :data:`COST_TERMS`
            (a backend may return an empty dict if asked not to compute them).
        overflow: True if any world hit a contact/constraint buffer limit in this
            rollout (its results are then suspect; the optimizer treats those samples
            as diverged via ``costs`` and reports the flag).
    """

    costs: np.ndarray
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    overflow: bool = False


@dataclass(frozen=True, eq=False)
class NominalTrajectory:
    """The committed execution of ``h`` steps in the nominal world, guidance off.

    Row ``i`` holds the state **after** step ``i`` (time ``(start + i + 1) * dt``).

    Attributes:
        ctrl: (h, nu) robot controls applied [rad / m].
        qpos: (h, nq), qvel: (h, nv) full joint state of the scene.
        object_pose: (h, 7) object body pose (xyz, wxyz) in the world.
        palm_pose: (h, 7) palm site pose (xyz, wxyz).
        tip_pos: (h, n_tips, 3) fingertip site positions [m].
        tip_contact: (h, n_tips) bool: the fingertip's body touches an object geom.
        object_contact_force: (h,) total normal force between robot and object [N].
        costs: (h,) per-step cost (same definition as rollouts).
        terms: {name: (h,)} per-step unweighted errors (:data:`COST_TERMS`).
        final_state: the committed state after the last step.
    """

    ctrl: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    object_pose: np.ndarray
    palm_pose: np.ndarray
    tip_pos: np.ndarray
    tip_contact: np.ndarray
    object_contact_force: np.ndarray
    costs: np.ndarray
    terms: dict[str, np.ndarray]
    final_state: SimState


@runtime_checkable
class RolloutBackend(Protocol):
    """Batched rollouts of S control sequences in V dynamics variations (S·V worlds).

    Attributes (read-only):
        nu: number of optimised robot controls (guidance actuators are internal).
        n_variations: V, the rows of the variation set (row 0 = nominal world).
        n_samples: S, the batch size :meth:`rollout` accepts (fixed at construction,
            so a GPU backend can size its worlds and capture graphs once).
        horizon: H, the steps per rollout (fixed at construction).
        variation_set: the :class:`~retarget.robust.VariationSet` in use (names + values),
            for the episode record.
    """

    nu: int
    n_variations: int
    n_samples: int
    horizon: int

    @property
    def variation_set(self): ...  # retarget.robust.VariationSet

    def reset(self, state: SimState) -> None:
        """Make ``state`` the committed state (copied to every world, warm-start included)."""

    def get_state(self) -> SimState:
        """A host copy of the committed state."""

    def set_tick(self, window: TickWindow) -> None:
        """Load the references of this tick (``window.horizon == horizon``)."""

    def rollout(self, controls: np.ndarray, guidance_scale: float = 0.0, *, terms: bool = False) -> RolloutResult:
        """Roll out ``controls`` (S, H, nu) from the committed state in all V variations.

        ``guidance_scale`` in [0, 1] multiplies the window's ``guidance_gate`` to drive
        the virtual contact guidance actuators (0: guidance off, bit-identical physics
        to a scene without guidance). ``terms`` asks for the per-term diagnostics.
        The committed state is not changed.
        """

    def step_nominal(self, controls: np.ndarray) -> NominalTrajectory:
        """Execute ``controls`` (h, nu), 1 <= h <= H, in the nominal world, guidance off.

        Uses the window loaded by :meth:`set_tick` for the per-step costs. The final
        state becomes the committed state (and the control history is updated).
        """

    def close(self) -> None:
        """Release threads and device memory. Idempotent."""

    def __enter__(self): ...

    def __exit__(self, *exc) -> None: ...
