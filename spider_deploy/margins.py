"""How far inside the robot's limits a deployable episode stays: one source of the numbers.

The pre-flight (``hardware.safety.PreflightConfig``, run by ``spider-deploy check``,
``dry-run`` and ``play``) refuses an episode that leaves these margins, and the
retargeting export (:mod:`retarget.pipeline`) builds its episodes inside them, so that
what ``retarget`` writes passes ``check`` by construction. Both read them from here.

Units: fractions of the spec's limits (:mod:`spider_deploy.robots.spec`), radians,
metres above the table top.
"""

from __future__ import annotations

from dataclasses import dataclass

from spider_deploy.errors import ConfigError

__all__ = ["DEPLOY_MARGINS", "DeployMargins"]


@dataclass(frozen=True)
class DeployMargins:
    """The margins a deployable episode keeps.

    Attributes:
        limit_fraction: share of the joint velocity / acceleration / jerk limits the
            streamer's interpolation of the episode may use (its filters run at these).
        position_margin_rad: arm (and virtual wrist) joint targets stay this far inside
            their position limits [rad or m].
        hand_position_margin_rad: the same for the hand's joints (0: the Allegro has no
            soft limits and its driver clamps targets to the range).
        tip_clearance_m: fingertip sites above the table top by at least this [m].
        flange_clearance_m: the arm's flange site above the table top by at least this [m]
            (the hand mount and cabling hang below the flange frame).
        arm_link_clearance_m: the lowest point of every arm link's collision geometry
            (the first link, on the mount, excepted) above the table top by at least this [m].
        smoothing_s, arm_period_s, hand_period_s: how the streamer plays an episode, on
            which the rate limits are checked: its Gaussian smoothing of the samples (σ [s])
            and its command periods [s] (Franka 1 kHz, Allegro host loop 333 Hz).
    """

    limit_fraction: float = 0.9
    position_margin_rad: float = 0.02
    hand_position_margin_rad: float = 0.0
    tip_clearance_m: float = 0.0
    flange_clearance_m: float = 0.05
    arm_link_clearance_m: float = 0.005
    smoothing_s: float = 0.01
    arm_period_s: float = 0.001
    hand_period_s: float = 0.003

    def __post_init__(self) -> None:
        if not 0 < self.limit_fraction <= 1:
            raise ConfigError(f"DeployMargins.limit_fraction {self.limit_fraction} must be in (0, 1]")
        for k in ("arm_period_s", "hand_period_s"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"DeployMargins.{k} {getattr(self, k)} must be > 0")
        for k in ("position_margin_rad", "hand_position_margin_rad", "tip_clearance_m", "flange_clearance_m",
                  "arm_link_clearance_m", "smoothing_s"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"DeployMargins.{k} {getattr(self, k)} must be >= 0")


#: The project's margins (the pre-flight's defaults).
DEPLOY_MARGINS = DeployMargins()
