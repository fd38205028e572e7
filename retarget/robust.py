"""Dynamics variations: score every sample across a crossed set of perturbed worlds.

A :class:`VariationSet` has V rows; row 0 is always the nominal world (all factors 1,
no offset; its latency is ``VariationConfig.nominal_latency_steps``, 0 unless a fitted twin
centres the variations, :mod:`retarget.twin_centre`). The other rows are drawn deterministically from
``VariationConfig.seed`` by Latin-hypercube sampling of the configured ranges (each
parameter's range is cut into V − 1 strata, one draw per stratum, strata shuffled per
parameter), so even a handful of rows spans every range.

Per row:

* ``mass_scale``: object body mass and inertia × factor;
* ``friction_scale``: every geom's (and contact pair's) sliding friction × factor;
* ``kp_scale``: every robot position servo's stiffness × factor (gain and bias);
* ``offset_x``, ``offset_y`` [m]: object start position offset in the table plane,
  applied to the rollout's initial state only while the object touches no robot geom;
* ``latency`` [steps]: the row's controls are delayed by d steps; during the first d
  steps the world still applies the last executed controls (the state's history). A
  latency is a world's delay in scoring only: the committed (nominal) execution, the
  replays and the export apply the controls on time (the episode is the command).

The backend evaluates all S × V worlds in one batch and :func:`aggregate` turns the
(S, V) costs into one score per sample (worst case, CVaR_α or mean).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from retarget.config import VariationConfig
from spider_deploy.errors import ConfigError

__all__ = [
    "VARIATION_FIELDS",
    "VariationSet",
    "aggregate",
    "apply_variation",
    "sample_variations",
]

VARIATION_FIELDS: tuple[str, ...] = ("mass_scale", "friction_scale", "kp_scale", "offset_x", "offset_y", "latency")
_NOMINAL = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True, eq=False)
class VariationSet:
    """V dynamics variations: ``values[v, i]`` is field ``names[i]`` of row v.

    Row 0 is the nominal world: factors 1 and no offset; its latency may be any whole
    number of steps (a fitted twin's, :func:`retarget.twin_centre.centre_latency`).
    """

    values: np.ndarray
    names: tuple[str, ...] = VARIATION_FIELDS

    def __post_init__(self) -> None:
        v = np.array(self.values, dtype=float, copy=True)
        if v.ndim != 2 or v.shape[1] != len(self.names) or v.shape[0] < 1:
            raise ConfigError(f"VariationSet.values: expected shape (V >= 1, {len(self.names)}), got {v.shape}")
        if tuple(self.names) != VARIATION_FIELDS:
            raise ConfigError(f"VariationSet.names must be {VARIATION_FIELDS}, got {self.names}")
        if not np.allclose(v[0, :5], _NOMINAL[:5]):
            raise ConfigError(f"VariationSet row 0 must be the nominal world {_NOMINAL[:5].tolist()} "
                              f"(+ a latency), got {v[0].tolist()}")
        if np.any(v[:, 0] <= 0) or np.any(v[:, 2] <= 0) or np.any(v[:, 1] < 0):
            raise ConfigError("VariationSet: mass/kp scales must be > 0 and friction scale >= 0")
        lat = v[:, 5]
        if np.any(lat < 0) or np.any(lat != np.round(lat)):
            raise ConfigError(f"VariationSet.latency must be whole steps >= 0, got {lat.tolist()}")
        v.setflags(write=False)
        object.__setattr__(self, "values", v)

    @property
    def n(self) -> int:
        return int(self.values.shape[0])

    def column(self, name: str) -> np.ndarray:
        try:
            return self.values[:, self.names.index(name)]
        except ValueError:
            raise ConfigError(f"unknown variation field {name!r}; valid: {list(self.names)}") from None

    @property
    def latency(self) -> np.ndarray:
        """(V,) int control latency [steps]."""
        return self.column("latency").astype(int)

    @property
    def max_latency(self) -> int:
        return int(self.latency.max())

    def to_dict(self) -> dict:
        """JSON-ready record for the episode: names and (V, n_fields) values."""
        return {"names": list(self.names), "values": self.values.tolist()}

    @staticmethod
    def nominal(latency: int = 0) -> VariationSet:
        """The nominal world alone, with ``latency`` [steps]."""
        row = _NOMINAL.copy()
        row[5] = latency
        return VariationSet(row[None, :])


def _lhs(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    u = (rng.permutation(n) + rng.random(n)) / n
    return lo + (hi - lo) * u


def sample_variations(cfg: VariationConfig) -> VariationSet:
    """The variation set of ``cfg`` (row 0 nominal, with ``cfg.nominal_latency_steps``),
    deterministic in ``cfg.seed``."""
    n = cfg.n_variations - 1
    rows = [VariationSet.nominal(cfg.nominal_latency_steps).values[0]]
    if n > 0:
        rng = np.random.default_rng(cfg.seed)
        mass = _lhs(rng, n, *cfg.mass_scale)
        fric = _lhs(rng, n, *cfg.friction_scale)
        kp = _lhs(rng, n, *cfg.kp_scale)
        r = cfg.object_offset * np.sqrt(_lhs(rng, n, 0.0, 1.0))  # uniform in the disk
        ang = rng.uniform(0.0, 2.0 * math.pi, n)
        lo, hi = cfg.latency_steps
        lat = np.minimum(np.floor(_lhs(rng, n, lo, hi + 1)), hi)
        rows += list(np.stack([mass, fric, kp, r * np.cos(ang), r * np.sin(ang), lat], axis=1))
    return VariationSet(np.array(rows))


def apply_variation(
    model: mujoco.MjModel,
    values: np.ndarray,
    *,
    object_body_id: int,
    robot_actuator_ids: np.ndarray,
) -> mujoco.MjModel:
    """A copy of ``model`` with the model-side fields of one variation row applied.

    ``values`` is one row of :attr:`VariationSet.values`. The offsets and latency are
    not model fields (the backend applies them to states and controls).
    """
    m = copy.copy(model)
    mass, fric, kp = float(values[0]), float(values[1]), float(values[2])
    m.body_mass[object_body_id] *= mass
    m.body_inertia[object_body_id] *= mass
    m.geom_friction[:, 0] *= fric
    if m.npair:
        m.pair_friction[:, :2] *= fric
    ids = np.asarray(robot_actuator_ids, dtype=int)
    is_pos = (m.actuator_biastype[ids] == mujoco.mjtBias.mjBIAS_AFFINE) & (m.actuator_gaintype[ids] == mujoco.mjtGain.mjGAIN_FIXED)
    ids = ids[is_pos]
    m.actuator_gainprm[ids, 0] *= kp
    m.actuator_biasprm[ids, 1] *= kp
    if mass != 1.0:
        # Recompute the mass-derived constants (dof_M0, invweights, subtree masses) as if the
        # scene had been compiled with this mass: MuJoCo's CPU dynamics use the stale
        # dof_M0 otherwise, MuJoCo Warp has no such field, and the two would disagree.
        mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def aggregate(costs: np.ndarray, cfg: VariationConfig) -> np.ndarray:
    """Scores (S,) from costs (S, V): worst case, CVaR_α or mean; NaN counts as +inf."""
    c = np.asarray(costs, dtype=float)
    if c.ndim != 2:
        raise ConfigError(f"aggregate: expected costs of shape (S, V), got {c.shape}")
    c = np.where(np.isfinite(c), c, np.inf)
    if cfg.score == "worst" or c.shape[1] == 1:
        return c.max(axis=1)
    if cfg.score == "mean":
        with np.errstate(invalid="ignore"):
            return c.mean(axis=1)
    k = max(1, math.ceil(cfg.cvar_alpha * c.shape[1]))
    worst = -np.sort(-c, axis=1)[:, :k]
    with np.errstate(invalid="ignore"):
        return worst.mean(axis=1)
