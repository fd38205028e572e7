"""Typed, frozen configuration of the physics optimizer (SPIDER) and its named presets.

Every constant of the method is a field here, with the paper's value as the default
(see ``shared/docs/METHOD.md``). Build from plain data with
:func:`spider_deploy.config.from_dict` (unknown keys are refused) or start from a preset::

    cfg = preset("cpu")
    cfg = spider_deploy.config.replace(cfg, n_samples=96)

Presets:

* ``paper``: the paper's optimizer (1024 samples, 1.6 s horizon, ≤ 32 iterations per
  0.4 s tick, 4 dynamics variations); meant for the GPU backend.
* ``cpu`` (the default of ``spider-deploy retarget``): domain-randomized, sized for a CPU
  machine: 32 samples × 4 worlds (the nominal one and 3 Latin-hypercube draws of object
  mass, friction, servo stiffness, object start offset and control latency), scored by
  CVaR_0.5 (the mean of each sample's 2 worst worlds), 6 to 12 iterations per tick,
  guidance off. The budget: 128 rollouts per iteration, twice the 64 of the former
  nominal-only preset (now ``quick``); the early stop may end a tick after 6 iterations,
  not 4, and the cap is 12, not 8 (2026-12-25: with 8 / 4, DexMV seed 1 dropped its
  bottle and was refused; with 12 / 6 seeds 0-2 are all strict and the six ManipNet demos
  measured track their objects as well or better, ``docs/retargeting.md``, "Twelve
  iterations"): 1.2-1.5x the first pass's iterations, more in a long refinement (its
  guidance holds off the early stop). Why this split: the plan
  is what the robot executes open loop, so it must hold in worlds it was not made in
  (the paper scores every sample by its worst variation); three drawn worlds give each
  parameter one draw in each third of its range, so every sample is scored against a
  low, a middle and a high value of each; CVaR of the worst half instead of the worst
  case keeps one unlucky combination (heavy, slippery, soft and late at once) from
  deciding alone; and 32 samples still leave 4 elites per iteration (top 10 %, rounded
  up) for the weighted mean.
* ``quick``: for quick looks, the nominal world only (64 samples, ≤ 8 iterations,
  guidance off): about a third of the time of ``cpu``, not robust to the twin's or the robot's
  differences. (The former ``cpu`` preset; the 4.07 s DexMV demo took 183 s on 2 cores.)
* ``ci``: tiny, for tests and smoke runs (16 samples, short horizon, 3 iterations, 2
  worlds, one thread).

Threads: ``n_threads`` None (every preset but ``ci``) runs the CPU backend on every core
the process may use (:func:`usable_cores`); results do not depend on the count.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Literal

from spider_deploy.config import replace
from spider_deploy.errors import ConfigError

__all__ = [
    "PRESETS",
    "CostWeights",
    "FeedforwardConfig",
    "GuidanceConfig",
    "NoiseConfig",
    "OptimizerConfig",
    "VariationConfig",
    "WeightingConfig",
    "preset",
    "usable_cores",
]


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask: a container's or taskset's
    share, not the machine's count), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity API (macOS, Windows)
        return max(1, os.cpu_count() or 1)


def _positive(obj, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not v > 0:
            raise ConfigError(f"{type(obj).__name__}.{n} must be > 0, got {v}")


def _nonneg(obj, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not v >= 0:
            raise ConfigError(f"{type(obj).__name__}.{n} must be >= 0, got {v}")


def _range(obj, name: str, lo_min: float | None = None) -> None:
    lo, hi = getattr(obj, name)
    if not lo <= hi:
        raise ConfigError(f"{type(obj).__name__}.{name}: lower {lo} must be <= upper {hi}")
    if lo_min is not None and lo < lo_min:
        raise ConfigError(f"{type(obj).__name__}.{name}: lower {lo} must be >= {lo_min}")


@dataclass(frozen=True)
class NoiseConfig:
    """Sampling noise: σ = s_k · c_j · g_i (knot scale · component scale · annealing).

    Knots: ``n_knots`` knots at the centres of ``n_knots`` equal segments of the horizon
    (for 160 steps and 4 knots: steps 20, 60, 100, 140), linearly interpolated between
    them and held constant after the last one. With the paper's horizon (4 ticks) each
    knot owns one tick of motion. Before the first knot the noise ramps from zero at the
    last executed control (``anchor_start``): the executed controls stay continuous across
    ticks (a held near-knot noise jumps 0.015 rad on an arm joint and 0.075 rad on a finger
    at every tick start: acceleration spikes of ~100 rad/s² no robot can follow), while
    the first tick stays steerable from its 20th step on.

    Attributes:
        n_knots: K.
        near_scale, far_scale: s_k grows linearly from near (k = 0) to far (k = K-1).
        arm: c_j of each arm joint [rad] (0.03 rad moves a Panda palm ≈ 1-2.5 cm per joint).
        wrist_pos: c_j of the floating wrist translations [m].
        wrist_rot: c_j of the floating wrist rotations [rad].
        finger: c_j of each hand joint [rad].
        final_scale: g at the end of the schedule: β = final_scale^(1/N_iter), g_i = β^i.
        exploit_fraction: share of samples with tiny noise (at least one).
        exploit_scale: their σ relative to the full σ.
        anchor_start: ramp the noise from zero at step −1 instead of holding it before
            the first knot (False: the paper's interpolation).
    """

    n_knots: int = 4
    near_scale: float = 0.5
    far_scale: float = 1.0
    arm: float = 0.03
    wrist_pos: float = 0.03
    wrist_rot: float = 0.03
    finger: float = 0.15
    final_scale: float = 0.1
    exploit_fraction: float = 0.01
    exploit_scale: float = 0.05
    anchor_start: bool = True

    def __post_init__(self) -> None:
        if self.n_knots < 1:
            raise ConfigError(f"NoiseConfig.n_knots must be >= 1, got {self.n_knots}")
        _positive(self, "near_scale", "far_scale", "final_scale")
        _nonneg(self, "arm", "wrist_pos", "wrist_rot", "finger", "exploit_fraction", "exploit_scale")
        if self.final_scale > 1:
            raise ConfigError(f"NoiseConfig.final_scale must be <= 1, got {self.final_scale}")
        if self.exploit_fraction >= 1:
            raise ConfigError(f"NoiseConfig.exploit_fraction must be < 1, got {self.exploit_fraction}")


@dataclass(frozen=True)
class WeightingConfig:
    """Elite weighting: keep the best ``top_fraction`` (at least one sample), z-normalise
    their scores, softmax of ``-z / temperature``."""

    top_fraction: float = 0.1
    temperature: float = 0.1

    def __post_init__(self) -> None:
        _positive(self, "top_fraction", "temperature")
        if self.top_fraction > 1:
            raise ConfigError(f"WeightingConfig.top_fraction must be <= 1, got {self.top_fraction}")


@dataclass(frozen=True)
class CostWeights:
    """Per-step cost: plain L2 norm of the weighted tangent-space error, plus
    ``velocity`` · L2 norm of the velocity error (object twist and robot joint rates).

    Units: weights on positions per metre, on rotations per radian, on joints per rad.
    ``arm_joint`` / ``finger_joint`` / ``wrist_joint`` weight the robot joint errors by
    group (arm = Franka joints, wrist = the floating hand's 6 virtual joints).
    ``contact_tip`` [1/m] (not in the paper): while the demo says fingertip k touches the
    object, the error of the fingertip's position **in the object frame** against the
    reference's enters the norm, so the fingers stay where the grasp needs them even when
    the object moves (0 turns it off).
    ``table_force`` [1/N] (not in the paper): the normal force the table feels beyond the
    object's resting weight — the robot pressing on the table, or pressing the object into
    it — is added to the step cost (a touch sensor over the table top). A position servo
    pushes such contacts with its full gain at no cost to tracking, and on the robot they
    end in a collision reflex (Franka's default Cartesian threshold is 20 N); 0.005 makes
    20 N cost as much as 10 cm of object error. Beyond ``table_force_limit`` [N] each
    newton costs ``table_force_over`` [1/N] more: the push on the object comes back on the
    robot, and the Franka's Cartesian collision reflex (20 N by default) stops a plan that
    presses harder than that mid-grasp (the pre-flight's ``contact_load`` check).
    ``contact_load_over`` [1/N] (not in the paper; 0 turns it off): the net force between
    the robot and the object (a MuJoCo contact sensor, ``netforce`` over the robot's
    subtree, world axes) — what the Franka's external-wrench estimate sees of the grasp —
    costs this much per newton by which its largest axis exceeds ``contact_load_limit``
    [N] (the pre-flight refuses 20 N per axis, the Cartesian reflex threshold; the default
    15 N leaves room for the estimate's filter and the twin's differences). A squeeze is
    internal to the hand and does not count; pushing the object into the table does.
    """

    obj_pos: float = 1.0
    obj_rot: float = 0.3
    palm_pos: float = 1.0
    palm_rot: float = 0.3
    finger_joint: float = 0.003
    arm_joint: float = 0.0
    wrist_joint: float = 0.0
    velocity: float = 1e-4
    contact_tip: float = 0.0
    table_force: float = 0.005
    table_force_over: float = 0.1
    table_force_limit: float = 10.0
    contact_load_over: float = 0.0
    contact_load_limit: float = 15.0

    def __post_init__(self) -> None:
        _nonneg(self, "obj_pos", "obj_rot", "palm_pos", "palm_rot", "finger_joint", "arm_joint",
                "wrist_joint", "velocity", "contact_tip", "table_force", "table_force_over", "table_force_limit",
                "contact_load_over", "contact_load_limit")


@dataclass(frozen=True)
class GuidanceConfig:
    """Virtual contact guidance (:mod:`retarget.guidance`).

    One spatial tendon per fingertip, from its site to the reference contact point on
    the object, driven by an affine actuator: force = -(k_p · length + k_d · length_rate)
    · u, clipped to [-F_max, 0], with u = contact_flag · curriculum. The gains scale with
    the object so the same config suits a 50 g box and a 600 g bottle:
    ``F_max = force_weight_ratio · m_obj · g``, ``k_p = F_max / saturation_length``,
    ``k_d = 2 · damping_ratio · sqrt(k_p · m_obj)``.

    Curriculum over the iterations i = 0..N-1 of a tick: ``start`` at i = 0, falling to 0
    at iteration ``round(release_fraction · (N - 1))`` (and 0 from there on), with the
    given ``shape``; ``"step"`` holds ``start`` until the release iteration. The last
    iteration always runs with guidance off, so the committed plan is chosen on
    guidance-free returns.

    Attributes:
        force_weight_ratio: F_max per tendon in object weights (m g) [1].
        saturation_length: tendon length at which the pull reaches F_max [m].
        damping_ratio: of the tendon spring on the object's mass [1].
        stiffness [N/m], damping [N·s/m], max_force [N]: absolute values; 0 (default)
            means derived from the object's mass as above.
        rest_length: tendon length [m] at which the pull stops (e.g. the fingertip pad
            radius when the tip sites are pad centres: the tendon then brings the pad onto
            the contact point without pressing it in, so the squeeze must come from the
            servos). The force is ``-k_p (L - rest_length) u``, never pushing.
    """

    enabled: bool = True
    force_weight_ratio: float = 2.5
    saturation_length: float = 0.02
    damping_ratio: float = 1.0
    stiffness: float = 0.0
    damping: float = 0.0
    max_force: float = 0.0
    rest_length: float = 0.0
    start: float = 1.0
    release_fraction: float = 0.5
    shape: Literal["linear", "cosine", "step"] = "linear"

    def __post_init__(self) -> None:
        _positive(self, "force_weight_ratio", "saturation_length")
        _nonneg(self, "damping_ratio", "stiffness", "damping", "max_force", "rest_length")
        if not 0 <= self.start <= 1:
            raise ConfigError(f"GuidanceConfig.start must be in [0, 1], got {self.start}")
        if not 0 <= self.release_fraction <= 1:
            raise ConfigError(f"GuidanceConfig.release_fraction must be in [0, 1], got {self.release_fraction}")

    def gains(self, object_mass: float, gravity: float = 9.81) -> tuple[float, float, float]:
        """(k_p [N/m], k_d [N·s/m], F_max [N]) for an object of ``object_mass`` [kg]."""
        if not object_mass > 0:
            raise ConfigError(f"GuidanceConfig.gains: object mass {object_mass} kg must be > 0")
        f = self.max_force or self.force_weight_ratio * object_mass * gravity
        kp = self.stiffness or f / self.saturation_length
        kd = self.damping or 2.0 * self.damping_ratio * (kp * object_mass) ** 0.5
        return kp, kd, f


@dataclass(frozen=True)
class VariationConfig:
    """Dynamics variations (:mod:`retarget.robust`). Row 0 is always the nominal world;
    the other ``n_variations - 1`` rows are drawn uniformly from the ranges with ``seed``.

    Attributes:
        mass_scale: object mass (and inertia) factor range.
        friction_scale: factor on every geom's sliding friction (contacts use the max of
            the two geoms', so scaling one side only would often do nothing).
        kp_scale: factor on every robot position servo's stiffness.
        object_offset: radius [m] of the object's start position offset in the table
            plane (applied only while the object touches no robot geom).
        latency_steps: inclusive range of control latency [sim steps] of the drawn worlds.
        nominal_latency_steps: the nominal world's (row 0's) control latency [sim steps];
            0 unless a fitted twin centres the variations
            (:func:`retarget.twin_centre.centre_latency`: its hand latency in steps, the
            range shifted around it).
        score: how a sample's V costs become one score: worst case, CVaR_α (mean of the
            worst ceil(α V)), or the mean.
    """

    n_variations: int = 4
    mass_scale: tuple[float, float] = (0.7, 1.4)
    friction_scale: tuple[float, float] = (0.6, 1.2)
    kp_scale: tuple[float, float] = (0.8, 1.2)
    object_offset: float = 0.01
    latency_steps: tuple[int, int] = (0, 2)
    nominal_latency_steps: int = 0
    score: Literal["worst", "cvar", "mean"] = "worst"
    cvar_alpha: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_variations < 1:
            raise ConfigError(f"VariationConfig.n_variations must be >= 1, got {self.n_variations}")
        _range(self, "mass_scale", 1e-3)
        _range(self, "friction_scale", 0.0)
        _range(self, "kp_scale", 1e-3)
        _range(self, "latency_steps", 0)
        _nonneg(self, "object_offset", "nominal_latency_steps")
        if not 0 < self.cvar_alpha <= 1:
            raise ConfigError(f"VariationConfig.cvar_alpha must be in (0, 1], got {self.cvar_alpha}")


@dataclass(frozen=True)
class FeedforwardConfig:
    """Servo feed-forward of the nominal controls (:func:`retarget.optimizer.feedforward_controls`).

    Position servos lag: with stiffness k_p and damping k_v a joint trails its target by
    ≈ (k_v q̇ + τ)/k_p (≈ 2 cm at a Panda palm moving 0.5 m/s). The nominal plan is
    therefore the target that makes the servo produce the reference motion in free
    space, from inverse dynamics of the reference (contacts off): u = q + (τ + k_v q̇)/k_p.

    Off by default (the paper's nominal): in free space it cuts the Panda palm's lag from
    13 mm to 1.6 mm mean on the DexMV reference, but in full DexMV runs it did not improve
    object tracking (the grasp timing of the reference assumes the plain servo lag).

    Attributes:
        enabled: False = the nominal is ``ctrl_ref`` as given (the paper).
        smoothing: Gaussian σ [steps] applied to the reference before differentiating.
        max_offset_arm, max_offset_hand: clip of |u − q| [rad or m] per joint group (the
            hand's demo keypoints are noisy; its servos are weak).
    """

    enabled: bool = False
    smoothing: float = 2.0
    max_offset_arm: float = 0.15
    max_offset_hand: float = 0.2

    def __post_init__(self) -> None:
        _nonneg(self, "smoothing", "max_offset_arm", "max_offset_hand")


@dataclass(frozen=True)
class OptimizerConfig:
    """Annealed sampling MPC (receding horizon).

    Attributes:
        n_samples: S, samples per iteration (sample 0 is the current mean).
        horizon: optimisation window [s]; tick: executed part of it per MPC step [s].
            Both must be whole numbers of sim steps, tick <= horizon.
        max_iterations: N_iter per tick; min_iterations before early stop may fire.
        tolerance: early stop once (score of the mean − best score) < tolerance, in the
            cost's units (mean per-step cost ≈ metres of object error), checked only in
            guidance-free iterations.
        seed: noise seed (same seed → same result).
        n_threads: worker threads of the CPU backend; None (default): every core this
            process may run on (:func:`usable_cores`); 0 runs the rollouts on the calling
            thread. The results do not depend on it (bit-identical for any count).
        commit_limit_fraction, commit_cutoff_hz: the tick's committed controls are
            smoothed to within this fraction of the joints' velocity / acceleration / jerk
            limits (continuing the controls already executed; smoothing spline with this
            cutoff [Hz]) before the nominal world executes them, so each tick plans from
            the state the robot can really reach. Needs the limits (``optimize(...,
            limits=)``); 0 commits the sampled controls as they are (the paper).
        reference_sample: in every iteration the second-to-last sample slot holds the
            reference controls of the window (the optimizer's nominal: ``ctrl_ref``, what
            the IK-only baseline plays open loop, with the feed-forward when that is on),
            so the tick can always fall back on the reference from the state it is in.
            Off by default: on four demos it changed no plan's class, and its changes were
            within the seed spread (docs/retargeting.md, "The optimizer's seed").
    """

    n_samples: int = 1024
    horizon: float = 1.6
    tick: float = 0.4
    max_iterations: int = 32
    min_iterations: int = 1
    tolerance: float = 1e-3
    seed: int = 0
    n_threads: int | None = None
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    weighting: WeightingConfig = field(default_factory=WeightingConfig)
    cost: CostWeights = field(default_factory=CostWeights)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    variations: VariationConfig = field(default_factory=VariationConfig)
    feedforward: FeedforwardConfig = field(default_factory=FeedforwardConfig)
    commit_limit_fraction: float = 0.8
    commit_cutoff_hz: float = 8.0
    reference_sample: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.commit_limit_fraction <= 1:
            raise ConfigError(f"OptimizerConfig.commit_limit_fraction {self.commit_limit_fraction} must be in [0, 1]")
        if not self.commit_cutoff_hz > 0:
            raise ConfigError(f"OptimizerConfig.commit_cutoff_hz {self.commit_cutoff_hz} must be > 0")
        if self.n_samples < 2:
            raise ConfigError(f"OptimizerConfig.n_samples must be >= 2, got {self.n_samples}")
        _positive(self, "horizon", "tick")
        _nonneg(self, "tolerance")
        if self.tick > self.horizon + 1e-12:
            raise ConfigError(f"OptimizerConfig.tick {self.tick} s must be <= horizon {self.horizon} s")
        if self.max_iterations < 1:
            raise ConfigError(f"OptimizerConfig.max_iterations must be >= 1, got {self.max_iterations}")
        if not 1 <= self.min_iterations <= self.max_iterations:
            raise ConfigError(
                f"OptimizerConfig.min_iterations {self.min_iterations} must be in 1..max_iterations "
                f"({self.max_iterations})"
            )
        if self.n_threads is not None and self.n_threads < 0:
            raise ConfigError(f"OptimizerConfig.n_threads must be >= 0 (or None: every usable core), "
                              f"got {self.n_threads}")

    @property
    def threads(self) -> int:
        """The CPU backend's worker threads: ``n_threads``, or every usable core when None."""
        return usable_cores() if self.n_threads is None else int(self.n_threads)

    def steps(self, seconds: float, dt: float, what: str) -> int:
        n = round(seconds / dt)
        if n < 1 or abs(n * dt - seconds) > 1e-6:
            raise ConfigError(f"OptimizerConfig.{what} {seconds} s is not a whole number of {dt} s steps")
        return n

    def horizon_steps(self, dt: float) -> int:
        """H, the rollout length [steps]."""
        return self.steps(self.horizon, dt, "horizon")

    def tick_steps(self, dt: float) -> int:
        """Steps executed per MPC tick."""
        return self.steps(self.tick, dt, "tick")


PRESETS: dict[str, OptimizerConfig] = {
    "paper": OptimizerConfig(),
    "cpu": OptimizerConfig(
        n_samples=32,
        max_iterations=12,
        min_iterations=6,
        guidance=GuidanceConfig(enabled=False),
        variations=VariationConfig(n_variations=4, score="cvar", cvar_alpha=0.5),
    ),
    "quick": OptimizerConfig(
        n_samples=64,
        max_iterations=8,
        min_iterations=4,
        guidance=GuidanceConfig(enabled=False),
        variations=VariationConfig(n_variations=1),
    ),
    "ci": OptimizerConfig(
        n_samples=16,
        horizon=0.2,
        tick=0.1,
        max_iterations=3,
        min_iterations=1,
        n_threads=1,
        noise=NoiseConfig(n_knots=2),
        variations=VariationConfig(n_variations=2),
    ),
}


def preset(name: str, **overrides) -> OptimizerConfig:
    """The named preset (``paper``, ``cpu``, ``quick``, ``ci``), optionally with top-level overrides
    (validated like :func:`spider_deploy.config.from_dict`)."""
    try:
        cfg = PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown optimizer preset {name!r}; valid: {sorted(PRESETS)}") from None
    return replace(cfg, **overrides) if overrides else cfg

