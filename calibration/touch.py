"""Touch check of the placed object: before an episode moves, a fingertip touches the top of
the object where the plan expects it.

:func:`predicted_top` is the object's top surface above the centre of its mesh at the
episode's start pose (robot base frame). :func:`touch_check` brings the tool (a fingertip
pad, :class:`~calibration.probe.Tool`) through the Franka driver
(:class:`~calibration.probe.ArmProbe`, the same on the robot and the twin) to
``approach_m`` above that point — up first, then across, then down, as the table
registration's ``approach`` does —, then down in ``step_m`` rest-to-rest steps until the
arm's estimate of the external force (``O_F_ext_hat_K``, upward) exceeds ``force_n``; the
measured touching point (from the measured joints: the pad resting on the surface) is the
touch. The check passes when it lies within ``tolerance_m`` of the predicted top
(vertically, and horizontally within the same tolerance of where it was aimed); no contact
down to ``overshoot_m`` below the prediction (the object is elsewhere, or lower) fails it.
The tool then goes back up to the approach height.

What one touch from above sees: the object's top height at the aimed point. An object
shifted less than its top's half width, or turned, is not noticed; one missing, lower (lying
on another face), higher, or shifted so that the finger meets an edge or the table is.

:func:`touch_check_twin` runs it on the twin (:class:`~calibration.rig.TwinRig`) with the
episode's object at its start pose (``object_shift``: placed that far off, to rehearse a
refusal), the hand in :data:`~calibration.rig.POINTING_HAND_Q`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.probe import ArmProbe, JogConfig, ToolKinematics, tool_for
from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError, SafetyError

__all__ = ["TouchCheckConfig", "TouchCheckResult", "predicted_top", "touch_check", "touch_check_twin"]


@dataclass(frozen=True)
class TouchCheckConfig:
    """Settings of :func:`touch_check`. Lengths [m], force [N].

    ``approach_m``: height above the predicted top the descent starts from; ``near_m``:
    where the fine steps start; ``step_m``: the fine step; ``overshoot_m``: how far below
    the prediction the descent goes before it gives up; ``force_n``: the upward external
    force that is a touch; ``tolerance_m``: the largest distance of the touch from the
    prediction that passes; ``travel``: the jogs to the approach point, ``fine``: the steps
    down."""

    tool: str = "index_tip"
    approach_m: float = 0.03
    near_m: float = 0.008
    step_m: float = 0.001
    overshoot_m: float = 0.012
    force_n: float = 2.0
    tolerance_m: float = 0.005
    travel: JogConfig = field(default_factory=lambda: JogConfig(tool_speed_m_s=0.1, limit_fraction=0.3, settle_s=0.1,
                                                                measure_cycles=20))
    fine: JogConfig = field(default_factory=lambda: JogConfig(tool_speed_m_s=0.01, min_duration_s=0.15,
                                                              settle_s=0.1, measure_cycles=20))

    def __post_init__(self) -> None:
        for k, lo, hi in (("approach_m", 0.005, 0.2), ("near_m", 0.001, 0.1), ("step_m", 1e-4, 0.005),
                          ("overshoot_m", 0.001, 0.05), ("force_n", 0.2, 15.0), ("tolerance_m", 1e-4, 0.05)):
            v = getattr(self, k)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"TouchCheckConfig.{k} {v} must be in [{lo:g}, {hi:g}]")
        if self.near_m > self.approach_m:
            raise ConfigError(f"TouchCheckConfig.near_m {self.near_m} must be <= approach_m {self.approach_m}")


@dataclass(frozen=True)
class TouchCheckResult:
    """What the touch found. ``predicted_m`` (3,) [m] base frame; ``touched_m`` (3,) or None
    (no contact); ``error_m``: touched − predicted height [m] (None: no contact);
    ``offset_m``: horizontal distance of the touch from the aim [m]; ``force_n``: the
    upward force at the touch [N]; ``message``: one line for the operator."""

    ok: bool
    predicted_m: tuple[float, float, float]
    touched_m: tuple[float, float, float] | None
    error_m: float | None
    offset_m: float | None
    force_n: float
    tolerance_m: float
    message: str

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "predicted_m": list(self.predicted_m),
                "touched_m": None if self.touched_m is None else list(self.touched_m), "error_m": self.error_m,
                "offset_m": self.offset_m, "force_n": self.force_n, "tolerance_m": self.tolerance_m,
                "message": self.message}


def predicted_top(vertices: np.ndarray, faces: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """The top surface point [m] (3,) of a mesh (``vertices`` (V, 3) [m] object frame,
    ``faces`` (F, 3)) at ``pose`` (7,) (base frame), above the centre of its bounding box:
    the highest crossing of the vertical line there with a face. Raises ConfigError when
    the line meets no face (a ring-shaped top)."""
    v = geo.pose_apply(np.asarray(pose, float), np.asarray(vertices, float))
    f = np.asarray(faces, int)
    c = 0.5 * (v[:, :2].min(axis=0) + v[:, :2].max(axis=0))
    a, b, d = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # barycentric coordinates of c in each face's xy projection
    e1, e2, r = b[:, :2] - a[:, :2], d[:, :2] - a[:, :2], c - a[:, :2]
    den = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.abs(den) > 1e-14
    den = np.where(ok, den, 1.0)
    u = (r[:, 0] * e2[:, 1] - r[:, 1] * e2[:, 0]) / den
    w = (e1[:, 0] * r[:, 1] - e1[:, 1] * r[:, 0]) / den
    inside = ok & (u >= -1e-12) & (w >= -1e-12) & (u + w <= 1 + 1e-12)
    if not inside.any():
        raise ConfigError("the object's mesh has no surface above the centre of its footprint: no point to touch")
    z = a[:, 2] + u * (b[:, 2] - a[:, 2]) + w * (d[:, 2] - a[:, 2])
    return np.array([c[0], c[1], float(z[inside].max())])


def _force_up(probe: ArmProbe, cycles: int) -> float:
    """Mean upward external force on the end effector [N] over ``cycles`` idle reads."""
    fz = []
    for _ in range(cycles):
        st = probe.arm.read_idle()
        if probe.on_cycle is not None:
            probe.on_cycle()
        fz.append(float(np.asarray(st.O_F_ext_hat_K, float)[2]))
    return float(np.mean(fz))


def _jog_to(probe: ArmProbe, target: np.ndarray) -> np.ndarray:
    """Up, across, down to ``target`` [m] in steps of at most ``max_step_m``."""
    here = probe.measure(1)[0]
    legs = [np.array([0.0, 0.0, max(0.0, target[2] - here[2])]),
            np.array([target[0] - here[0], target[1] - here[1], 0.0]),
            np.array([0.0, 0.0, min(0.0, target[2] - here[2])])]
    p = here
    for leg in legs:
        n = int(math.ceil(float(np.linalg.norm(leg)) / probe.config.max_step_m - 1e-9))
        for _ in range(n):
            p = probe.jog(leg / n)
    return p


def touch_check(arm: Any, kinematics: ToolKinematics, top: np.ndarray, config: TouchCheckConfig = TouchCheckConfig(),
                *, on_cycle: Any = None) -> TouchCheckResult:
    """Touch the object's predicted ``top`` [m] (3,) from above (see the module docstring).

    ``arm``: an open :class:`~hardware.franka.driver.FrankaArm`; ``kinematics``: its tool
    (a fingertip pad); ``on_cycle``: called after every robot cycle (the twin's hand).
    Never raises for a touch that is off (the result says so); a fault of the robot raises
    DriverError, an unreachable point SafetyError.
    """
    cfg = config
    top = np.asarray(top, float)
    travel = ArmProbe(arm, kinematics, cfg.travel, on_cycle=on_cycle)
    fine = ArmProbe(arm, kinematics, cfg.fine, on_cycle=on_cycle)
    up = np.array([0.0, 0.0, 1.0])
    _jog_to(travel, top + cfg.approach_m * up)
    f0 = _force_up(fine, 50)  # the estimate's offset in free space
    _jog_to(travel, top + cfg.near_m * up)
    touched, force = None, 0.0
    n = int(math.ceil((cfg.near_m + cfg.overshoot_m) / cfg.step_m))
    for _ in range(n):
        force = _force_up(fine, cfg.fine.measure_cycles) - f0
        if force > cfg.force_n:
            touched = fine.measure()[0]
            break
        fine.jog(-cfg.step_m * up)  # a fault of the robot raises DriverError
    else:
        force = _force_up(fine, cfg.fine.measure_cycles) - f0
        if force > cfg.force_n:
            touched = fine.measure()[0]
    # back up to the approach height
    here = fine.measure(1)[0]
    _jog_to(travel, np.array([here[0], here[1], top[2] + cfg.approach_m]))
    pred = (float(top[0]), float(top[1]), float(top[2]))
    if touched is None:
        return TouchCheckResult(False, pred, None, None, None, force, cfg.tolerance_m,
                                f"no touch down to {cfg.overshoot_m * 1e3:.0f} mm below the predicted top of the "
                                f"object at ({pred[0]:.4f}, {pred[1]:.4f}, {pred[2]:.4f}) m: the object is not where "
                                "the plan expects it")
    err = float(touched[2] - top[2])
    off = float(np.hypot(*(touched[:2] - top[:2])))
    ok = abs(err) <= cfg.tolerance_m and off <= cfg.tolerance_m
    tp = (float(touched[0]), float(touched[1]), float(touched[2]))
    msg = (f"touched the object's top {err * 1e3:+.1f} mm from the predicted height ({off * 1e3:.1f} mm from the aim, "
           f"{force:.1f} N; tolerance {cfg.tolerance_m * 1e3:g} mm)")
    if not ok:
        msg = "touch check OFF: " + msg + ": the object is not placed as the plan expects"
    return TouchCheckResult(ok, pred, tp, err, off, force, cfg.tolerance_m, msg)


def touch_check_twin(episode: Any, *, mount: Any = None, object_shift: np.ndarray | None = None,
                     config: TouchCheckConfig = TouchCheckConfig()) -> TouchCheckResult:
    """:func:`touch_check` on the twin: the episode's scene (its table, object mesh and mass;
    the hand on ``mount``), the object at the episode's start pose moved by
    ``object_shift`` [m] (3,) (base frame; None: where the plan has it), the arm at home."""
    from calibration.rig import POINTING_HAND_Q, TwinRig
    from hardware.session import episode_twin_model
    from spider_deploy.robots import get_robot_spec

    robot = get_robot_spec(episode.robot_name)
    start = np.asarray(episode.object_pose[0], float)
    placed = start.copy()
    if object_shift is not None:
        placed[:3] += np.asarray(object_shift, float)
    if episode.object_mesh_vertices is None or episode.object_mesh_faces is None:
        raise ConfigError("touch check: the episode carries no object mesh; nothing to predict the touch from")
    top = predicted_top(episode.object_mesh_vertices, episode.object_mesh_faces, start)
    model = episode_twin_model(episode, object_pose=placed, mount=mount)
    with TwinRig(robot.name, hand_q=np.array(POINTING_HAND_Q), model=model) as rig:
        rig.twin.set_state(object_pose=placed)
        rig.hold(0.3)
        kin = ToolKinematics(robot, tool_for(robot, config.tool), mount=mount, hand_q=rig.hand_q)
        try:
            return touch_check(rig.arm, kin, top, config, on_cycle=rig.spin)
        except SafetyError as err:
            raise SafetyError(f"touch check: {err}") from err
