"""The pipeline's configuration and the records its stages pass on.

* :class:`PipelineConfig` -- everything :func:`retarget.pipeline.retarget` needs besides the
  demo, with :class:`ObjectConfig` (the demo object in the scene);
* :class:`Prepared` -- what stages 1–4 (:func:`retarget.pipeline.prepare`: contacts,
  placement, scene, IK reference, the problem) hand to the physics stage;
* :class:`RetargetOutput` -- what :func:`retarget.pipeline.retarget` returns.

:mod:`retarget.pipeline` re-exports every name (``from retarget.pipeline import
PipelineConfig`` is the usual spelling); the report (:mod:`retarget.report`) reads them too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from retarget.contacts import ContactConfig, GraspConfig, HumanContacts, RobotContacts
from retarget.evaluate import TrackingMetrics
from retarget.feasibility import FeasibilityConfig, FeasibilityReport, Replay
from retarget.kinematic import IKConfig, IKReference, RobotKinematics, TargetConfig
from retarget.placement import PlacementConfig
from retarget.problem import RetargetProblem
from retarget.retime import RetimeConfig
from retarget.twin_centre import TwinCentre, centred_variations
from spider_deploy.config import replace as cfg_replace
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.demo import Demo
from spider_deploy.formats.placement import Placement
from spider_deploy.margins import DEPLOY_MARGINS
from spider_deploy.objects import DEFAULT_CONVEX, OBJECT_DENSITY, OBJECT_FRICTION
from spider_deploy.robots import get_robot_spec
from spider_deploy.table_frame import CalibrationRef

__all__ = ["MIN_RETARGET_S", "ObjectConfig", "PipelineConfig", "Prepared", "RetargetOutput", "check_demo_length",
           "check_duration"]

#: the shortest stretch of a demo retargeting takes [s]: shorter ones (a demo of a few
#: frames, ``--duration 0.001``; ``batch --duration 0.2`` raised a ValueError deep in the
#: pipeline) break inside its 0.1-0.3 s contact and feasibility windows, so every entry
#: point (``retarget``, ``batch``, the library) refuses them before any work
MIN_RETARGET_S = 0.5


def check_duration(seconds: float | None, what: str) -> None:
    """Refuse a requested stretch (``what``: the field or option that asked for it) shorter
    than :data:`MIN_RETARGET_S`; None (the whole demo) passes."""
    if seconds is not None and not seconds >= MIN_RETARGET_S:
        raise ConfigError(f"{what} {seconds:g} s: retargeting needs at least {MIN_RETARGET_S:g} s of the demo")


def check_demo_length(demo: Demo, where: str) -> None:
    """Refuse a demo shorter than :data:`MIN_RETARGET_S` (``where`` leads the message)."""
    if demo.duration < MIN_RETARGET_S:
        raise FormatError(f"{where}: the demo lasts {demo.duration:.3g} s ({demo.n_frames} frames at {demo.fps:g} Hz); "
                          f"retargeting needs at least {MIN_RETARGET_S:g} s")


@dataclass(frozen=True)
class ObjectConfig:
    """The demo object in the scene: ``density`` [kg/m³] or total ``mass`` [kg] (mass wins),
    friction (sliding, torsional, rolling) and the convex decomposition settings.

    Demo files carry no mass: the defaults are the project's one record of them
    (:mod:`spider_deploy.objects`, which the twin reads too). Give ``mass`` when the real
    object's mass is known.
    """

    density: float = OBJECT_DENSITY
    mass: float | None = None
    friction: tuple[float, float, float] = OBJECT_FRICTION
    convex_threshold: float = DEFAULT_CONVEX.threshold
    max_hulls: int = DEFAULT_CONVEX.max_hulls
    max_hull_vertices: int = DEFAULT_CONVEX.max_hull_vertices

    def __post_init__(self) -> None:
        if not self.density > 0:
            raise ConfigError(f"ObjectConfig.density {self.density} kg/m^3 must be > 0")
        if self.mass is not None and not self.mass > 0:
            raise ConfigError(f"ObjectConfig.mass {self.mass} kg must be > 0")


@dataclass(frozen=True)
class PipelineConfig:
    """Everything the pipeline needs besides the demo.

    Attributes:
        robot: robot name; backend: rollout backend name; preset: optimizer preset name;
        seed: optimizer (and variation) seed; dt: sim step and control period [s].
            5 ms, not the paper's 10 ms: plans optimized at 10 ms exploited the coarse step
            (the default demo's box grasp lifted at 10 ms and dropped when the same controls
            ran at 5 ms or at the twin's 1 ms); plans made at 5 ms replay at 1 ms with the
            object within 1 mm.
        optimizer_overrides: top-level overrides of the preset (e.g. ``{"n_samples": 32}``).
        duration: only the first ``duration`` seconds of the demo (None: all).
        refine: re-optimize the first divergent stretch (from one tick before it to two
            ticks after it) with stronger guidance; kept only when the whole trajectory
            then evaluates better.
        refine_guidance: the refinement runs with contact guidance (also where the preset
            leaves it off) at this factor on the guidance force (and stiffness), released a
            quarter of the iterations later; 0 refines without guidance.
        refine_budget_s: skip the refinement when the run so far plus its estimated cost
            would exceed this [s]. None (default): always refine a divergent stretch, so the
            result never depends on the machine's speed (determinism by seed).
        optimize: False runs only the IK-only baseline (the episode then holds it).
        threads: worker threads of the CPU backend (None: the preset's ``n_threads``,
            which is every usable core unless the preset fixes it); the report's
            ``threads`` records what ran. The result does not depend on it.
        device: the Warp device of the ``warp`` backend (``"cpu"``, ``"cuda:0"``; None:
            Warp's default device). Only ``None`` or ``"cpu"`` with the ``cpu`` backend.
        export_limit_fraction, export_cutoff_hz: the optimized controls are what the
            robot is sent, and sampled controls are noisy: before export they are smoothed
            to within this fraction of the joint velocity / acceleration / jerk limits
            (:func:`spider_deploy.trajectory.smooth_within_limits`, cutoff in Hz) and
            simulated again; the episode and every reported metric are of that smoothed,
            re-simulated trajectory (the report's ``export`` entry gives the metrics before
            it). 0 exports the controls as optimized. The smoothing changes the grasp a
            little; when its re-simulation loses the optimized plan's strict success (a plan
            that was not strict: scores worse than the plan by more than
            :data:`retarget.pipeline.EXPORT_KEEP_SCORE`), the cutoff is doubled (at most
            twice: 2x, 4x) — the least smoothing that keeps the result, still within the
            limits; when none keeps it, the deployable candidate whose re-simulation scores
            best (the report's ``export.tries``). At most
            :data:`spider_deploy.margins.DEPLOY_MARGINS` ``.limit_fraction`` (the pre-flight's).
            Every candidate is checked with the pre-flight's numbers and the streamer's
            interpolation (:func:`retarget.deployable.check_deployable`: positions within the
            margins, rates, table and flange clearance); where it fails, it is smoothed again
            to 0.85x and 0.7x the fraction; a deployable candidate is always preferred
            (report ``export.deployable``).
            ``export_rest_s``: the episode starts and ends at rest (its first and last
            samples held that long).
        calibration: the robot set-up's calibration (:func:`spider_deploy.table_frame.calibration_ref`):
            its hand mount goes into every model build (scene, kinematics, the recorded
            model identity), its table frame decides the table height — the searched
            placement's, under the object's start; a given placement must agree with it
            within 5 mm — and the report (``calibration``, ``placement_table``: the
            object's start in table coordinates) records the file's hash and dates.
        twin_dynamics: a fitted twin of this robot as the world's centre (:mod:`retarget.twin_centre`);
            ``twin_dynamics`` in the report's scene and variations (and the episode's) records it.
        retime: the demo played slower where its IK reference needs more than the joints'
            limits (:mod:`retarget.retime`); the report's ``retime`` says where and how much.
    """

    robot: str = "franka_allegro"
    backend: str = "cpu"
    preset: str = "cpu"
    seed: int = 0
    dt: float = 0.005
    optimizer_overrides: dict = field(default_factory=dict)
    duration: float | None = None
    object: ObjectConfig = field(default_factory=ObjectConfig)
    contacts: ContactConfig = field(default_factory=ContactConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    feasibility: FeasibilityConfig = field(default_factory=FeasibilityConfig)
    refine: bool = True
    refine_guidance: float = 2.0
    refine_budget_s: float | None = None
    optimize: bool = True
    threads: int | None = None
    device: str | None = None
    export_limit_fraction: float = 0.8
    export_cutoff_hz: float = 8.0
    export_rest_s: float = 0.1
    calibration: CalibrationRef | None = None
    twin_dynamics: TwinCentre | None = None
    retime: RetimeConfig = field(default_factory=RetimeConfig)

    def __post_init__(self) -> None:
        spec = get_robot_spec(self.robot)
        if self.twin_dynamics is not None:
            self.twin_dynamics.check_robot(self.robot)
        if self.calibration is not None and self.calibration.robot_name != self.robot:
            raise ConfigError(f"PipelineConfig.calibration is for robot {self.calibration.robot_name!r}, "
                              f"not {self.robot!r}")
        if self.mount is not None and spec.arm is None:
            raise ConfigError(f"PipelineConfig.calibration: robot {self.robot} has no arm; a hand mount "
                              "applies to arm robots only")
        if not self.dt > 0:
            raise ConfigError(f"PipelineConfig.dt {self.dt} s must be > 0")
        check_duration(self.duration, "PipelineConfig.duration")
        if self.seed < 0:
            raise ConfigError(f"PipelineConfig.seed {self.seed} must be >= 0")
        if not self.refine_guidance >= 0:
            raise ConfigError(f"PipelineConfig.refine_guidance {self.refine_guidance} must be >= 0")
        if not 0 <= self.export_limit_fraction <= DEPLOY_MARGINS.limit_fraction:
            raise ConfigError(f"PipelineConfig.export_limit_fraction {self.export_limit_fraction} must be in [0, "
                              f"{DEPLOY_MARGINS.limit_fraction}] (the pre-flight's share of the limits)")
        if not self.export_rest_s >= 0:
            raise ConfigError(f"PipelineConfig.export_rest_s {self.export_rest_s} must be >= 0")
        if not self.export_cutoff_hz > 0:
            raise ConfigError(f"PipelineConfig.export_cutoff_hz {self.export_cutoff_hz} must be > 0")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"PipelineConfig.threads {self.threads} must be >= 1 (or None: every usable core)")
        if self.backend == "cpu" and self.device not in (None, "cpu"):
            raise ConfigError(f"PipelineConfig.device {self.device!r}: the cpu backend runs on the host only "
                              f"(a device is for the warp backend)")

    @property
    def mount(self):
        """The hand mount every model build takes (None: the spec's default)."""
        return None if self.calibration is None else self.calibration.mount

    def optimizer_config(self):
        """The optimizer config: the preset with the seed and overrides applied."""
        from retarget.config import preset

        cfg = preset(self.preset)
        changes = dict(self.optimizer_overrides)
        changes.setdefault("seed", self.seed)
        if self.threads is not None:
            changes["n_threads"] = self.threads
        cfg = cfg_replace(cfg, **changes)
        var = centred_variations(cfg_replace(cfg.variations, seed=self.seed), self.twin_dynamics, self.dt)
        return cfg_replace(cfg, variations=var)


@dataclass(frozen=True, eq=False)
class Prepared:
    """Everything before the physics optimization (also the IK-only baseline)."""

    demo: Demo  # in the demo frame (possibly truncated)
    demo_robot: Demo  # the same demo in the robot base frame
    placement: Placement
    contacts: HumanContacts
    robot_contacts: RobotContacts
    kin: RobotKinematics
    reference: IKReference
    problem: RetargetProblem
    scene_info: dict
    timings: dict
    retiming: Any = None  # retarget.retime.Retiming (None: the demo's own clock)


@dataclass(frozen=True, eq=False)
class RetargetOutput:
    """What :func:`retarget` returns: the episode, the report, and the intermediate records."""

    episode: object  # spider_deploy.formats.episode.Episode
    report: dict
    kinref: object  # spider_deploy.formats.kinref.KinematicReference
    prepared: Prepared
    result: object | None  # retarget.optimizer.RetargetResult
    ik_only: Replay
    final: Replay
    ik_only_metrics: TrackingMetrics
    metrics: TrackingMetrics
    feasibility: FeasibilityReport
    plan: np.ndarray | None = None  # (N-1, nu) scene controls before the export (optimized or given)
