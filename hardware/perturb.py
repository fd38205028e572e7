"""Perturbed twins: one episode dry-run on K twins whose dynamics are drawn from a
distribution WIDER than the one the plan was optimized against.

The optimizer (``retarget``'s default variations, ``VariationConfig``, recorded in every
episode's ``variations.distribution``) plans against object mass × [0.7, 1.4], every
geom's sliding friction × [0.6, 1.2], servo stiffness × [0.8, 1.2], an object start
offset of up to 1 cm in the table plane and 0–2 steps (0–10 ms at its 5 ms step) of
control latency. A plan that holds only inside that box is fragile; the perturbed twins
(:class:`PerturbationDistribution`, its defaults) draw, per twin, independently and
uniformly:

=============================== ==================== ======================================
parameter                        twins draw           optimizer plans against
=============================== ==================== ======================================
``object_mass_scale``            × [0.5, 2.0]         × [0.7, 1.4]
``friction_scale`` (every geom)  × [0.4, 1.5]         × [0.6, 1.2]
``hand_servo_scale``             × [0.6, 1.6]         × [0.8, 1.2] (servo stiffness)
``arm_stiffness_scale``          × [0.6, 1.5]         × [0.8, 1.2] (servo stiffness)
``hand_gear_friction_scale``     × [0.5, 2.0]         none (× 1)
``object_offset_m`` (radius)     ≤ 0.02 m, uniform    ≤ 0.01 m
                                 in the disc
``object_yaw_rad``               ± 0.1 rad            none (0)
``hand_latency_s``               [0, 20] ms           [0, 10] ms (control latency)
=============================== ==================== ======================================

How a draw becomes a twin (:func:`perturbed_twin`): the object's mass (and inertia)
scales from the episode's (``metrics.scene.object_mass_kg``, else the twin's mesh at the
project's density); every geom's sliding friction in the twin's scene scales (contacts use
the larger of the two geoms', so scaling the object's alone would often change nothing,
as the optimizer does); the hand's torque per PWM (the emulated firmware's
``hand_torque_scale``, i.e. the effective servo gain) scales; the Franka's joint
impedance stiffness scales, its damping with the square root (the same damping ratio);
the hand's gear friction (Coulomb and viscous) scales against the firmware's prior — the
driver's compensation keeps the prior, so the mismatch is what is tested; the hand's
frames reach the host ``hand_latency_s`` late; the object starts offset in the table
plane and turned about the vertical from the episode's first pose. A given base
``dynamics`` (a calibration) is the nominal the factors apply to.

Each twin is drawn from its own seed (:func:`sample_perturbations`: the K seeds come from
the run's seed by :class:`numpy.random.SeedSequence`, the first K of a larger K are the
same), so one twin can be rerun alone (:func:`draw_perturbation`). Each twin runs through
:func:`hardware.session.dry_run` — the real drivers, lockstep, the same pre-flight report
— without an execution log and without injected faults (:func:`run_perturbed`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError

if TYPE_CHECKING:
    import mujoco

    from hardware.safety import PreflightReport
    from hardware.stream_types import StreamConfig
    from spider_deploy.formats.episode import Episode
    from spider_deploy.formats.twin_dynamics import TwinDynamics

__all__ = [
    "OPTIMIZER_DEFAULT_RANGES",
    "Perturbation",
    "PerturbationDistribution",
    "PerturbedRuns",
    "draw_perturbation",
    "optimizer_ranges",
    "perturbed_twin",
    "run_perturbed",
    "sample_perturbations",
    "wider_than",
]

#: the most perturbed twins one call runs
MAX_TWINS = 100

#: the optimizer's default variation ranges (``retarget.config.VariationConfig``'s defaults,
#: at the retargeting's 5 ms step) in this module's fields: what an episode that records no
#: distribution was planned against (``tests/test_dry_run_perturb.py`` pins them to the
#: optimizer's). Fields the optimizer does not vary are its nominal (factor 1, offset 0).
OPTIMIZER_DEFAULT_RANGES: dict[str, tuple[float, float]] = {
    "object_mass_scale": (0.7, 1.4), "friction_scale": (0.6, 1.2), "hand_servo_scale": (0.8, 1.2),
    "arm_stiffness_scale": (0.8, 1.2), "hand_gear_friction_scale": (1.0, 1.0), "object_offset_m": (0.0, 0.01),
    "object_yaw_rad": (0.0, 0.0), "hand_latency_s": (0.0, 0.01),
}

_SCALES = ("object_mass_scale", "friction_scale", "hand_servo_scale", "arm_stiffness_scale",
           "hand_gear_friction_scale")


@dataclass(frozen=True)
class PerturbationDistribution:
    """The perturbed twins' distribution (see the module docstring). Factors are of the
    nominal twin's value; ``object_offset_m`` [m] is the radius of the start offset in the
    table plane, ``object_yaw_rad`` [rad] the half-range of the start turn about the
    vertical, ``hand_latency_s`` [s] the range of the hand's frame delay (at most 50 ms)."""

    object_mass_scale: tuple[float, float] = (0.5, 2.0)
    friction_scale: tuple[float, float] = (0.4, 1.5)
    hand_servo_scale: tuple[float, float] = (0.6, 1.6)
    arm_stiffness_scale: tuple[float, float] = (0.6, 1.5)
    hand_gear_friction_scale: tuple[float, float] = (0.5, 2.0)
    object_offset_m: float = 0.02
    object_yaw_rad: float = 0.1
    hand_latency_s: tuple[float, float] = (0.0, 0.02)

    def __post_init__(self) -> None:
        for name in _SCALES + ("hand_latency_s",):
            lo, hi = (float(x) for x in getattr(self, name))
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ConfigError(f"PerturbationDistribution.{name} ({lo}, {hi}): expected finite low <= high")
            if name in _SCALES and not 0.05 <= lo:
                raise ConfigError(f"PerturbationDistribution.{name} low {lo} must be >= 0.05")
            if name in _SCALES and hi > 10.0:
                raise ConfigError(f"PerturbationDistribution.{name} high {hi} exceeds 10")
            object.__setattr__(self, name, (lo, hi))
        if not (0.0 <= self.hand_latency_s[0] and self.hand_latency_s[1] <= 0.05):
            raise ConfigError(f"PerturbationDistribution.hand_latency_s {self.hand_latency_s} must lie in [0, 0.05] s")
        if not 0.0 <= self.object_offset_m <= 0.1:
            raise ConfigError(f"PerturbationDistribution.object_offset_m {self.object_offset_m} must be in [0, 0.1] m")
        if not 0.0 <= self.object_yaw_rad <= math.pi:
            raise ConfigError(f"PerturbationDistribution.object_yaw_rad {self.object_yaw_rad} must be in [0, pi] rad")

    def ranges(self) -> dict[str, tuple[float, float]]:
        """Every field as a (low, high) range (offset: radius from 0; yaw: ± the half-range)."""
        out = {k: getattr(self, k) for k in _SCALES + ("hand_latency_s",)}
        out["object_offset_m"] = (0.0, self.object_offset_m)
        out["object_yaw_rad"] = (-self.object_yaw_rad, self.object_yaw_rad)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class Perturbation:
    """One twin's draw: ``index`` among the run's twins, ``seed`` it was drawn from, the
    factors, the object's start offset ``object_offset_xy_m`` (2,) [m] and turn
    ``object_yaw_rad`` [rad], the hand's frame delay ``hand_latency_s`` [s]."""

    index: int
    seed: int
    object_mass_scale: float
    friction_scale: float
    hand_servo_scale: float
    arm_stiffness_scale: float
    hand_gear_friction_scale: float
    object_offset_xy_m: tuple[float, float]
    object_yaw_rad: float
    hand_latency_s: float

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["object_offset_xy_m"] = list(self.object_offset_xy_m)
        return d


def draw_perturbation(dist: PerturbationDistribution, seed: int, index: int = 0) -> Perturbation:
    """One twin's draw from ``dist`` with ``seed`` (>= 0): every factor and the latency
    uniform in its range, the offset uniform in the disc, the turn uniform in ± its range."""
    if int(seed) < 0:
        raise ConfigError(f"draw_perturbation: seed {seed} must be >= 0")
    rng = np.random.default_rng(int(seed))
    f = {k: float(rng.uniform(*getattr(dist, k))) for k in _SCALES}
    r = dist.object_offset_m * math.sqrt(float(rng.uniform()))
    a = float(rng.uniform(0.0, 2.0 * math.pi))
    yaw = float(rng.uniform(-dist.object_yaw_rad, dist.object_yaw_rad))
    lat = float(rng.uniform(*dist.hand_latency_s))
    return Perturbation(index=int(index), seed=int(seed), object_offset_xy_m=(r * math.cos(a), r * math.sin(a)),
                        object_yaw_rad=yaw, hand_latency_s=lat, **f)


def sample_perturbations(dist: PerturbationDistribution, k: int, seed: int = 0) -> list[Perturbation]:
    """K twins' draws from ``dist``: twin i from its own seed, the i-th child of
    ``SeedSequence(seed)`` (so the first K of a larger K are the same draws)."""
    if not 1 <= int(k) <= MAX_TWINS:
        raise ConfigError(f"perturbed twins: K {k} must be in [1, {MAX_TWINS}]")
    if int(seed) < 0:
        raise ConfigError(f"perturbed twins: seed {seed} must be >= 0")
    children = np.random.SeedSequence(int(seed)).spawn(int(k))
    return [draw_perturbation(dist, int(c.generate_state(1)[0]), i) for i, c in enumerate(children)]


def optimizer_ranges(episode: Episode) -> tuple[dict[str, tuple[float, float]], str]:
    """The ranges the episode's plan was optimized against, in this module's fields, and
    where they come from: the episode's ``variations.distribution`` (retargeting's record;
    latency steps × the episode's step), else :data:`OPTIMIZER_DEFAULT_RANGES`."""
    try:
        d = (episode.variations_data or {}).get("distribution")
    except (AttributeError, ValueError):
        d = None
    need = ("mass_scale", "friction_scale", "kp_scale", "object_offset", "latency_steps")
    if not isinstance(d, dict) or not all(k in d for k in need):
        return dict(OPTIMIZER_DEFAULT_RANGES), "defaults (the episode records no distribution)"
    if int(d.get("n_variations", 2)) <= 1:  # the nominal world only ('quick'): nothing varied
        return {k: ((1.0, 1.0) if k in _SCALES else (0.0, 0.0)) for k in OPTIMIZER_DEFAULT_RANGES}, \
            "the episode (nominal world only)"
    dt = float(episode.dt)

    def pair(key: str) -> tuple[float, float]:
        lo, hi = d[key]  # (low, high) of the recorded distribution
        return float(lo), float(hi)

    kp = pair("kp_scale")
    return {"object_mass_scale": pair("mass_scale"),
            "friction_scale": pair("friction_scale"), "hand_servo_scale": kp,
            "arm_stiffness_scale": kp, "hand_gear_friction_scale": (1.0, 1.0),
            "object_offset_m": (0.0, float(d["object_offset"])), "object_yaw_rad": (0.0, 0.0),
            "hand_latency_s": (float(d["latency_steps"][0]) * dt, float(d["latency_steps"][1]) * dt)}, "the episode"


def wider_than(dist: PerturbationDistribution, ranges: dict[str, tuple[float, float]]) -> dict[str, bool]:
    """Per field: does ``dist`` cover ``ranges`` and reach beyond it on at least one side?"""
    own = dist.ranges()
    out = {}
    for k, (lo, hi) in ranges.items():
        a, b = own[k]
        out[k] = bool(a <= lo and b >= hi and (a < lo or b > hi))
    return out


def perturbed_twin(episode: Episode, p: Perturbation,
                   dynamics: TwinDynamics | None = None) -> tuple[mujoco.MjModel, TwinDynamics, np.ndarray]:
    """The twin of ``episode`` under draw ``p``: (model, dynamics, object start pose (7,)).

    ``dynamics``: the nominal twin's :class:`~spider_deploy.formats.twin_dynamics.TwinDynamics`
    (a calibration; None: the model's and the firmware's defaults) the factors apply to."""
    import mujoco

    from hardware.allegro.config import GEAR_COULOMB_FRICTION_NM, GEAR_VISCOUS_FRICTION_NM_S
    from hardware.session import episode_twin_model
    from spider_deploy.formats.twin_dynamics import TwinDynamics

    base = dynamics if dynamics is not None else TwinDynamics()
    q0 = np.asarray(episode.object_pose[0], dtype=float)
    turn = geo.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), p.object_yaw_rad)
    pose = np.concatenate([q0[:3] + np.array([p.object_offset_xy_m[0], p.object_offset_xy_m[1], 0.0]),
                           geo.quat_normalize(geo.quat_multiply(turn, q0[3:]))])
    model = episode_twin_model(episode, object_pose=pose)
    model.geom_friction[:, 0] *= p.friction_scale
    if model.npair:
        model.pair_friction[:, :2] *= p.friction_scale
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")
    mass0 = base.object_mass if base.object_mass is not None else (float(model.body_mass[body]) if body >= 0 else None)
    fr = None if base.object_friction is None else \
        (base.object_friction[0] * p.friction_scale, *base.object_friction[1:])
    s = p.arm_stiffness_scale
    dyn = dataclasses.replace(
        base,
        object_mass=None if mass0 is None else mass0 * p.object_mass_scale,
        object_friction=fr,
        impedance_stiffness=tuple(float(k) * s for k in base.impedance_stiffness),
        impedance_damping=tuple(float(d) * math.sqrt(s) for d in base.impedance_damping),
        hand_torque_scale=float(np.clip((base.hand_torque_scale or 1.0) * p.hand_servo_scale, 0.2, 5.0)),
        hand_gear_coulomb_nm=(base.hand_gear_coulomb_nm if base.hand_gear_coulomb_nm is not None
                              else GEAR_COULOMB_FRICTION_NM) * p.hand_gear_friction_scale,
        hand_gear_viscous_nm_s=(base.hand_gear_viscous_nm_s if base.hand_gear_viscous_nm_s is not None
                                else GEAR_VISCOUS_FRICTION_NM_S) * p.hand_gear_friction_scale,
        hand_latency_s=min(0.05, (base.hand_latency_s or 0.0) + p.hand_latency_s),
    )
    return model, dyn, pose


@dataclass
class PerturbedRuns:
    """The perturbed twins' dry-runs: the draws, each twin's result, the distributions."""

    seed: int
    distribution: PerturbationDistribution
    perturbations: list[Perturbation]
    twins: list[dict[str, Any]]
    optimizer: dict[str, tuple[float, float]]
    optimizer_source: str
    wall_s: float

    @property
    def completion_rate(self) -> float:
        return sum(1 for t in self.twins if t["completed"]) / len(self.twins)

    def report(self) -> dict[str, Any]:
        """The dry-run report's ``perturbed`` section (JSON-ready): ``completion_rate``,
        ``object_pos_err_final_m`` (one per twin [m]), ``twins`` (per twin: seed, drawn
        values, completed, stop reason, errors), ``distribution`` and the optimizer's
        ranges it is wider than (``wider_than_optimizer``: per field)."""
        errs = [t["object_pos_err_final_m"] for t in self.twins]
        fin = [e for e in errs if e is not None and math.isfinite(e)]
        return {
            "k": len(self.twins), "seed": self.seed, "completion_rate": self.completion_rate,
            "completed": sum(1 for t in self.twins if t["completed"]),
            "object_pos_err_final_m": errs,
            "object_pos_err_final_median_m": float(np.median(fin)) if fin else None,
            "object_pos_err_final_max_m": float(np.max(fin)) if fin else None,
            "twins": self.twins, "distribution": self.distribution.to_dict(),
            "optimizer_distribution": {k: list(v) for k, v in self.optimizer.items()},
            "optimizer_distribution_source": self.optimizer_source,
            "wider_than_optimizer": wider_than(self.distribution, self.optimizer), "wall_s": self.wall_s,
        }


def run_perturbed(episode: Episode, k: int, *, seed: int = 0, distribution: PerturbationDistribution | None = None,
                  dynamics: TwinDynamics | None = None, config: StreamConfig | None = None,
                  preflight_report: PreflightReport | None = None,
                  demo_object: tuple[np.ndarray, np.ndarray] | None = None,
                  progress: Callable[[Perturbation, dict[str, Any]], None] | None = None,
                  jobs: int = 1) -> PerturbedRuns:
    """Dry-run ``episode`` on ``k`` perturbed twins (:func:`sample_perturbations` with
    ``seed``), each through :func:`hardware.session.dry_run` in lockstep with the stream
    settings ``config`` and the pre-flight report ``preflight_report`` (checked there as
    for the nominal run: an episode that fails it moves on no twin), no log, no faults.
    ``dynamics``: the nominal twin's (the draws' factors apply to it); ``demo_object``: the
    demo's object trajectory for each twin's ``twin_vs_demo``; ``progress(p, twin_record)``
    after each twin, in draw order. ``jobs`` > 1: that many twins at once, each in its own
    process (spawned: a fresh interpreter, no state shared with this one; the lockstep runs
    are deterministic, so the records are those of ``jobs=1``, wall times aside)."""
    if jobs < 1:
        raise ConfigError(f"run_perturbed: jobs {jobs} must be >= 1")
    dist = distribution or PerturbationDistribution()
    draws = sample_perturbations(dist, k, seed)
    opt, src = optimizer_ranges(episode)
    twins = []
    t0 = time.perf_counter()
    args = (episode, dynamics, config, preflight_report, demo_object)
    if jobs > 1 and len(draws) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(jobs, len(draws)),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_one_twin, p, *args) for p in draws]
            for p, f in zip(draws, futures, strict=True):
                twins.append(f.result())
                if progress is not None:
                    progress(p, twins[-1])
    else:
        for p in draws:
            twins.append(_one_twin(p, *args))
            if progress is not None:
                progress(p, twins[-1])
    return PerturbedRuns(int(seed), dist, draws, twins, opt, src, time.perf_counter() - t0)


def _one_twin(p: Perturbation, episode: Episode, dynamics: TwinDynamics | None, config: StreamConfig | None,
              preflight_report: PreflightReport | None,
              demo_object: tuple[np.ndarray, np.ndarray] | None) -> dict[str, Any]:
    """One perturbed twin's dry-run record (module level: a worker process runs it)."""
    from hardware.session import dry_run

    model, dyn, pose = perturbed_twin(episode, p, dynamics)
    res = dry_run(episode, log_path=None, config=config, dynamics=dyn, model=model, object_start_pose=pose,
                  preflight_report=preflight_report, demo_object=demo_object)
    s = res.stream
    return {**p.to_dict(), "completed": bool(s.completed), "stop_reason": s.stop_reason,
            "object_pos_err_final_m": res.object_pos_err_final_m, "object_err_episode_s": res.object_err_episode_s,
            "arm_track_err_max_rad": s.arm_track_err_max_rad, "hand_track_err_max_rad": s.hand_track_err_max_rad,
            "twin_vs_plan": res.twin_vs_plan, "twin_vs_demo": res.twin_vs_demo,
            "faults": [f.get("text") for f in s.faults], "object_mass_kg": dyn.object_mass,
            "wall_s": res.wall_s}
