"""Allegro joint offsets: the encoders' zero errors from a known pose, with repeatability.

The hand is brought ``n_trials`` times into a reference pose it cannot miss — fingers
straight and together, pressed flat on a plate, the thumb against its base stop (pose
``"flat"``, :data:`REFERENCE_POSES`) — with the servos released (zero torque: the plate,
not the motors, holds the fingers). Each time the driver's positions are averaged over
``window_s`` once ``settle_s`` has passed; the encoder reading is that average plus the
offsets the driver already applies, and a trial's offset is ``encoder − reference``
[rad]. The result is the mean over the trials; its repeatability the trials' standard
deviation per joint, its residual the largest deviation of one trial from the mean.
Refused (ConfigError naming the joints): an offset beyond ``max_offset_rad`` (the hand
was not in the pose), or a repeatability worse than ``max_spread_rad``.

The driver applies the result: ``AllegroDriverConfig(joint_offset_rad=...)`` reports
``q = encoder − offset`` (:func:`driver_offsets`).

Between trials the operator lifts the hand off the plate and puts it back (``place`` and
``remove`` callbacks: prompts on the robot; :class:`calibration.rig.HandFixture` on the
twin). Time passes through ``advance(seconds)``: sleeping while the driver's thread runs,
or stepping the twin in lockstep.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.formats.calibration import JointOffsetCalibration, utc_now

__all__ = ["REFERENCE_POSES", "OffsetConfig", "driver_offsets", "measure_offsets", "reference_pose"]

#: Reference poses by name: joint name → angle [rad]; joints not named are 0.
REFERENCE_POSES: dict[str, dict[str, float]] = {
    # fingers straight and together flat on a plate; thumb turned against its base stop,
    # its other joints straight
    "flat": {"thumb_j0": 0.263},
}


@dataclass(frozen=True)
class OffsetConfig:
    """Timing and refusal thresholds of :func:`measure_offsets` ([s], [rad])."""

    n_trials: int = 3
    settle_s: float = 0.5
    window_s: float = 0.3
    max_offset_rad: float = 0.3
    max_spread_rad: float = 0.01

    def __post_init__(self) -> None:
        if self.n_trials < 1:
            raise ConfigError(f"OffsetConfig.n_trials {self.n_trials} must be >= 1")
        for k in ("settle_s", "window_s", "max_offset_rad", "max_spread_rad"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"OffsetConfig.{k} {v} must be finite and > 0")


def reference_pose(name_or_pose: str | Mapping[str, float], joint_names: Sequence[str],
                   lower: np.ndarray | None = None, upper: np.ndarray | None = None) -> np.ndarray:
    """The reference pose (len(joint_names),) [rad]: a name of :data:`REFERENCE_POSES` or a
    mapping joint name → angle (joints not named are 0). Unknown names are refused; with
    ``lower``/``upper`` a pose outside the joint limits is too."""
    if isinstance(name_or_pose, str):
        if name_or_pose not in REFERENCE_POSES:
            raise ConfigError(f"unknown reference pose {name_or_pose!r}; valid: {sorted(REFERENCE_POSES)} "
                              "(or give the joint angles)")
        pose = REFERENCE_POSES[name_or_pose]
    else:
        pose = dict(name_or_pose)
    bad = sorted(set(pose) - set(joint_names))
    if bad:
        raise ConfigError(f"reference pose: unknown joint(s) {bad}; valid: {list(joint_names)}")
    q = np.array([float(pose.get(n, 0.0)) for n in joint_names])
    if lower is not None and upper is not None:
        out = [f"{n} {v:.3f} outside [{lo:.3f}, {hi:.3f}]" for n, v, lo, hi in zip(joint_names, q, lower, upper, strict=True)
               if not lo - 1e-9 <= v <= hi + 1e-9]
        if out:
            raise ConfigError(f"reference pose outside the joint limits: {', '.join(out)}")
    return q


def sample_positions(hand: Any, seconds: float, advance: Callable[[float], None], step_s: float = 0.001) -> np.ndarray:
    """The driver's accepted positions (``state().q_raw``) [rad] of every position cycle in
    the next ``seconds``: (n, 16)."""
    out = []
    last = hand.state().cycle
    for _ in range(max(1, int(round(seconds / step_s)))):
        advance(step_s)
        st = hand.state()
        if st.cycle != last:
            last = st.cycle
            out.append(st.q_raw)
    if not out:
        raise ConfigError(f"no position cycle from the hand in {seconds:.3f} s")
    return np.array(out)


def measure_offsets(hand: Any, reference: np.ndarray, *, place: Callable[[int], None],
                    remove: Callable[[int], None], advance: Callable[[float], None],
                    config: OffsetConfig | None = None, reference_name: str = "custom",
                    applied_offsets: np.ndarray | None = None) -> JointOffsetCalibration:
    """Encoder zero offsets of the hand driven by ``hand`` (:class:`AllegroDriver`, running).

    Args:
        hand: the driver (its ``release``, ``hold``, ``state``, ``joint_names``).
        reference: the reference pose [rad] (16,) in the driver's joint order.
        place, remove: called with the trial index to put the hand into / take it out of
            the reference pose (an operator's prompt, or the twin's fixture).
        advance: let this many seconds pass.
        config: trials, timing, thresholds.
        reference_name: stored in the result.
        applied_offsets: the offsets the driver already applies (default its config's).

    Returns:
        The calibration file's ``joint_offsets`` section.

    Raises:
        ConfigError: an offset beyond ``max_offset_rad`` or a repeatability beyond
            ``max_spread_rad`` (naming the joints); the driver's fault if it faults.
    """
    cfg = config or OffsetConfig()
    names = tuple(hand.joint_names)
    ref = np.asarray(reference, float)
    if ref.shape != (len(names),):
        raise ConfigError(f"reference pose has shape {ref.shape}, expected ({len(names)},)")
    if applied_offsets is None:
        applied_offsets = np.asarray(hand.config.joint_offset_rad or np.zeros(len(names)), float)
    trials = []
    for k in range(cfg.n_trials):
        place(k)
        hand.release()
        advance(cfg.settle_s)
        q = sample_positions(hand, cfg.window_s, advance)
        trials.append(q.mean(axis=0) + applied_offsets - ref)
        hand.hold()
        remove(k)
    t = np.array(trials)
    mean = t.mean(axis=0)
    spread = t.std(axis=0, ddof=1) if len(t) > 1 else np.zeros(len(names))
    resid = np.max(np.abs(t - mean), axis=0)
    big = [f"{n} {v:+.3f} rad" for n, v in zip(names, mean, strict=True) if abs(v) > cfg.max_offset_rad]
    if big:
        raise ConfigError(f"encoder offset(s) beyond {cfg.max_offset_rad} rad: {', '.join(big)}; was the hand in "
                          f"the '{reference_name}' pose?")
    loose = [f"{n} {v:.4f} rad" for n, v in zip(names, spread, strict=True) if v > cfg.max_spread_rad]
    if loose:
        raise ConfigError(f"offsets not repeatable over {cfg.n_trials} trials (limit {cfg.max_spread_rad} rad): "
                          f"{', '.join(loose)}; seat the hand on the plate the same way each time")
    return JointOffsetCalibration(joint_names=names, offsets_rad=tuple(float(x) for x in mean),
                                  repeatability_rad=tuple(float(x) for x in spread),
                                  residuals_rad=tuple(float(x) for x in resid), reference=reference_name,
                                  n_trials=cfg.n_trials, created_utc=utc_now())


def driver_offsets(cal: JointOffsetCalibration, joint_names: Sequence[str]) -> tuple[float, ...]:
    """``AllegroDriverConfig.joint_offset_rad`` for a driver with ``joint_names`` (CAN order)."""
    return tuple(float(x) for x in cal.offsets_for(joint_names))
