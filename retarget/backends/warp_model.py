"""MuJoCo Warp backend, its setup: buffer sizes, device solver settings, the batched model.

:func:`buffer_sizes` (contact and constraint buffers for a closed grasp, grown on
overflow: :meth:`BufferSizes.grown`), :class:`DeviceSolver` (the device model's solver
settings), :func:`batched_model` (one ``mujoco_warp`` model whose differing fields carry a
leading ``G·V`` dimension), :data:`STATE_SIG` and :data:`PHYSICS_OVERFLOW`. Used by
:mod:`retarget.backends.warp_engine`; re-exported by :mod:`retarget.backends.warp`
(see its docstring for the design).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

from retarget.backends.base import (
    RolloutModel,
)
from spider_deploy.errors import ConfigError

__all__ = ['PHYSICS_OVERFLOW', 'STATE_SIG', 'BufferSizes', 'DeviceSolver', 'batched_model', 'buffer_sizes']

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
            shape: tuple = getattr(f.type, "shape", ())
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
