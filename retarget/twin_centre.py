"""A fitted twin as the centre of retargeting's world: the nominal scene takes the
twin-dynamics file's values (``spider-deploy calibrate twin``) and the dynamics variations
(:mod:`retarget.robust`) are drawn around them.

What each :class:`~spider_deploy.formats.twin_dynamics.TwinDynamics` field does to the
retargeting scene (:func:`apply_twin_dynamics`; the twin's meaning of each field is
``hardware.twin.twin.Twin._apply_dynamics`` and ``hardware.twin.allegro_firmware.firmware_for``):

=========================  ==============================================================
field                      the scene
=========================  ==============================================================
``hand_damping``           each hand joint's damping [N·m·s/rad], plus the gear's viscous
                           friction the driver leaves (below)
``hand_frictionloss``      each hand joint's ``frictionloss`` [N·m], plus the gear's dry
                           friction the driver leaves (below)
``hand_armature``          each hand joint's armature [kg·m²]
``hand_gear_coulomb_nm``   added to every hand joint's ``frictionloss``: the fitted gear
                           friction less the driver's friction compensation, ≥ 0
``hand_gear_viscous_nm_s`` added to every hand joint's damping, the same way
``hand_torque_scale``      the hand's position servos: gain, damping and force range × s,
                           the hand joints' actuator-force range × s
``arm_damping``            each arm joint's (physical) damping [N·m·s/rad]
``arm_frictionloss``       each arm joint's ``frictionloss`` [N·m]
``arm_armature``           each arm joint's armature [kg·m²]
``impedance_stiffness``    the arm's position servos' stiffness k_p [N·m/rad] (where it
                           differs from the scene's, Franka's default)
``impedance_damping``      the arm's position servos' damping k_v [N·m·s/rad] (likewise)
``object_mass``            the object body's mass [kg], its inertia scaled with it
``object_friction``        every object geom's friction (sliding, torsional, rolling)
``hand_latency_s``         not a model field: the variations' latency, centred on
                           ``round(latency / dt)`` steps (:func:`centre_latency`)
``inertia_feedforward``    not applied (the scene's arm servo has no M q̈ term)
=========================  ==============================================================

Approximations, stated:

* **Servo strength.** On the robot the driver's PD runs in PWM and the motor turns PWM into
  torque, ``tau = s · clip(kp_pwm e − kd_pwm q̇, ±cap) · 0.7 N·m / 1200``; the scene's
  servo is ``clip(k_p e − k_v q̇, ±f_max)`` with ``k_p, k_v, f_max`` the same figures in
  N·m. A torque scale ``s`` is therefore exactly ``k_p, k_v, f_max`` all × s; what stays
  approximate is what the scene never had: the host loop's 333 Hz sampling and velocity
  filter, the firmware's thermal throttling.
* **Gear friction.** The firmware applies ``c · tanh(q̇ / v_s) + b · q̇``; MuJoCo's
  ``frictionloss`` is dry friction solved as a constraint (no smoothing velocity) and its
  damping is exact for ``b``. The robot's driver adds a friction compensation
  (``AllegroDriverConfig.friction_coulomb_nm`` / ``friction_viscous_nm_s``, the prior by
  default): what the plan's joints feel is the fitted friction less that,
  ``max(0, c − c_comp)`` (a driver that over-compensates pushes the joint along, which a
  friction cannot: clipped to 0, the record says where). :class:`TwinCentre` carries the
  compensation (``spider-deploy retarget`` passes the driver's defaults; 0 in the library
  unless given).
* **Latency.** The twin's ``hand_latency_s`` delays the hand's position reports to the
  host's servo loop; the variations' latency delays every control of the scene (arm and
  hand) by whole sim steps. Both are a loop delay; the centre is the nearest whole step.

The edit is made on the scene's :class:`mujoco.MjSpec` before it is compiled, since every
rollout model is compiled from that spec again (cost sensors, guidance actuators added,
:func:`retarget.backends.base.build_rollout_model`): an edit of the compiled model alone
would not reach the optimizer's worlds.
"""

from __future__ import annotations

import hashlib
import math
import pathlib
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.formats.twin_dynamics import TwinDynamics, TwinDynamicsRecord
from spider_deploy.robots.spec import RobotSpec

__all__ = ["TwinCentre", "apply_twin_dynamics", "centre_latency", "centred_variations", "describe", "load_twin_centre"]


@dataclass(frozen=True)
class TwinCentre:
    """What a retargeting run takes from a twin-dynamics file (``PipelineConfig.twin_dynamics``).

    Attributes:
        dynamics: the file's parameters.
        robot_name: the robot they were measured on (None: the file names none).
        sha256: the file's content hash; ``created_utc``: its date (None: not dated);
            ``source``: the path it was read from (for the record only).
        gear_compensation_nm: the robot driver's dry-friction compensation of each hand
            joint [N·m] (subtracted from ``hand_gear_coulomb_nm``, see the module docstring).
        gear_compensation_nm_s: its viscous compensation [N·m·s/rad] (subtracted from
            ``hand_gear_viscous_nm_s``).
    """

    dynamics: TwinDynamics
    robot_name: str | None = None
    sha256: str = ""
    created_utc: str | None = None
    source: str = ""
    gear_compensation_nm: float = 0.0
    gear_compensation_nm_s: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.dynamics, TwinDynamics):
            raise ConfigError(f"TwinCentre.dynamics: expected TwinDynamics, got {type(self.dynamics).__name__}")
        for k in ("gear_compensation_nm", "gear_compensation_nm_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"TwinCentre.{k} {v} must be finite and >= 0")

    def check_robot(self, robot: str, what: str = "PipelineConfig.twin_dynamics") -> None:
        """Refuse a file measured on another robot than ``robot`` (ConfigError naming both)."""
        if self.robot_name is not None and self.robot_name != robot:
            src = f" {self.source}" if self.source else ""
            raise ConfigError(f"{what}{src}: the file's robot_name is {self.robot_name!r}, the run's robot {robot!r} "
                              "(identify this robot's twin, or retarget for that one)")

    def latency_steps(self, dt: float) -> int | None:
        """The hand latency as whole sim steps of ``dt`` [s] (None: the file gives none)."""
        lat = self.dynamics.hand_latency_s
        return None if lat is None else int(round(lat / dt))

    def record(self) -> dict[str, Any]:
        """JSON-ready identity of the file: hash, robot, date, source, the compensation."""
        return {"sha256": self.sha256, "robot_name": self.robot_name, "created_utc": self.created_utc,
                "source": self.source, "gear_compensation_nm": self.gear_compensation_nm,
                "gear_compensation_nm_s": self.gear_compensation_nm_s}


def load_twin_centre(path: str | pathlib.Path, *, robot: str, gear_compensation: tuple[float, float] = (0.0, 0.0),
                what: str = "--twin-dynamics") -> TwinCentre:
    """Read a twin-dynamics file as the centre of a retargeting run for ``robot``.

    ``gear_compensation``: the robot driver's friction compensation (dry [N·m], viscous
    [N·m·s/rad]). Raises FormatError / ConfigError for a bad file (naming the field) and
    ConfigError when the file names another robot (naming both).
    """
    from spider_deploy.formats.twin_dynamics import load_twin_dynamics_record

    p = pathlib.Path(path)
    rec: TwinDynamicsRecord = load_twin_dynamics_record(p)
    c = TwinCentre(rec.dynamics, rec.robot_name, hashlib.sha256(p.read_bytes()).hexdigest(), rec.created_utc,
                   str(p), float(gear_compensation[0]), float(gear_compensation[1]))
    c.check_robot(robot, what)
    return c


def centre_latency(vc: Any, steps: int) -> Any:
    """``vc`` (:class:`retarget.config.VariationConfig`) with its latency centred on
    ``steps`` [sim steps]: the nominal world's latency is ``steps`` and the drawn worlds'
    range keeps its width, shifted so that ``steps`` is its centre (for an odd width, one
    step more above), clipped at 0 below. E.g. (0, 2) around 1 stays (0, 2); around 3 it is
    (2, 4); around 0 it is (0, 1)."""
    from spider_deploy.config import replace as cfg_replace

    if steps < 0:
        raise ConfigError(f"centre_latency: steps {steps} must be >= 0")
    lo, hi = vc.latency_steps
    below = (hi - lo) // 2
    above = (hi - lo) - below
    return cfg_replace(vc, latency_steps=(max(0, steps - below), steps + above), nominal_latency_steps=int(steps))


def centred_variations(vc: Any, centre: TwinCentre | None, dt: float) -> Any:
    """``vc`` centred on the twin's hand latency (:func:`centre_latency`); unchanged
    without a centre or when the file gives no latency."""
    steps = None if centre is None else centre.latency_steps(dt)
    return vc if steps is None else centre_latency(vc, steps)


def _joints(spec: mujoco.MjSpec, names: tuple[str, ...], field: str) -> list[Any]:
    out, missing = [], []
    for n in names:
        j = spec.joint(n)
        (missing.append(n) if j is None else out.append(j))
    if missing:
        raise ConfigError(f"TwinDynamics.{field}: the scene has no joint(s) {missing}")
    return out


def _servos(spec: mujoco.MjSpec, names: tuple[str, ...], field: str) -> list[Any]:
    out = []
    for n in names:
        a = spec.actuator(n)
        if a is None or a.biastype != mujoco.mjtBias.mjBIAS_AFFINE or a.gaintype != mujoco.mjtGain.mjGAIN_FIXED:
            raise ConfigError(f"TwinDynamics.{field}: actuator {n!r} is not a position servo in the scene "
                              "(build it with position actuation)")
        out.append(a)
    return out


def _r(v: Any) -> Any:
    return [round(float(x), 9) for x in v] if np.ndim(v) else round(float(v), 9)


def apply_twin_dynamics(spec: mujoco.MjSpec, centre: TwinCentre | TwinDynamics, robot: RobotSpec, *,
                        object_body: str | None = "object", latency_dt: float | None = None) -> dict[str, Any]:
    """Put the twin's dynamics into the scene ``spec`` (in place, before it is compiled);
    see the module docstring for what each field does and what is approximate.

    Args:
        spec: the retargeting scene (:func:`spider_deploy.scene.build_scene`), robot joints
            and actuators named per ``robot``, hand and arm actuators position servos.
        centre: the file (:class:`TwinCentre`) or bare parameters (no compensation).
        robot: the robot's spec (arm joints: 7, hand joints: 16, the file's orders).
        object_body: the object's body (None: the scene has none; object fields ignored
            and listed under ``not_applied``).
        latency_dt: the sim step [s] of a run whose variations are centred on the hand
            latency (:func:`centred_variations`), for the record (None: not centred).

    Returns:
        JSON-ready record: ``applied`` (field → the values the scene now has: per joint
        lists in the file's order; for the gear fields the friction added to each joint
        after the compensation; the hand servo scale, the object's mass and friction; the
        latency in seconds and nominal steps),
        ``not_applied`` (field → why), ``clipped`` (where the compensation exceeded the
        fitted gear friction), and the file's identity (:meth:`TwinCentre.record`).
    Raises:
        ConfigError: arm fields for a robot without an arm, a joint or servo missing.
    """
    c = centre if isinstance(centre, TwinCentre) else TwinCentre(centre)
    dyn = c.dynamics
    applied: dict[str, Any] = {}
    not_applied: dict[str, str] = {}
    clipped: dict[str, float] = {}
    hand_names = tuple(robot.hand.joint_names)
    hand = _joints(spec, hand_names, "hand_*")

    def residual(fitted: float | None, comp: float, name: str) -> float:
        if fitted is None:
            return 0.0
        if fitted < comp:
            clipped[name] = round(comp - fitted, 9)
        return max(0.0, fitted - comp)

    coul = residual(dyn.hand_gear_coulomb_nm, c.gear_compensation_nm, "hand_gear_coulomb_nm")
    visc = residual(dyn.hand_gear_viscous_nm_s, c.gear_compensation_nm_s, "hand_gear_viscous_nm_s")
    if dyn.hand_damping is not None or dyn.hand_gear_viscous_nm_s is not None:
        base = dyn.hand_damping or [float(j.damping[0]) for j in hand]
        for j, v in zip(hand, base, strict=True):
            d = np.array(j.damping, dtype=float)
            d[0] = float(v) + visc
            j.damping = d
        if dyn.hand_damping is not None:
            applied["hand_damping"] = _r([j.damping[0] for j in hand])
        if dyn.hand_gear_viscous_nm_s is not None:
            applied["hand_gear_viscous_nm_s"] = _r(visc)
    if dyn.hand_frictionloss is not None or dyn.hand_gear_coulomb_nm is not None:
        base = dyn.hand_frictionloss or [float(j.frictionloss) for j in hand]
        for j, v in zip(hand, base, strict=True):
            j.frictionloss = float(v) + coul
        if dyn.hand_frictionloss is not None:
            applied["hand_frictionloss"] = _r([j.frictionloss for j in hand])
        if dyn.hand_gear_coulomb_nm is not None:
            applied["hand_gear_coulomb_nm"] = _r(coul)
    if dyn.hand_armature is not None:
        for j, v in zip(hand, dyn.hand_armature, strict=True):
            j.armature = float(v)
        applied["hand_armature"] = _r(dyn.hand_armature)
    if dyn.hand_torque_scale is not None:
        s = float(dyn.hand_torque_scale)
        for a in _servos(spec, hand_names, "hand_torque_scale"):
            g, b = np.array(a.gainprm, dtype=float), np.array(a.biasprm, dtype=float)
            g[0] *= s
            b[1:3] *= s
            a.gainprm, a.biasprm = g, b
            a.forcerange = np.asarray(a.forcerange, dtype=float) * s
        for j in hand:
            j.actfrcrange = np.asarray(j.actfrcrange, dtype=float) * s
        applied["hand_torque_scale"] = _r(s)
    _apply_arm(spec, dyn, robot, applied, not_applied)
    _apply_object(spec, dyn, object_body, applied, not_applied)
    if dyn.hand_latency_s is not None:
        if latency_dt is None:
            not_applied["hand_latency_s"] = "not a model field, and no variations to centre (no optimization)"
        else:
            applied["hand_latency_s"] = {"s": _r(dyn.hand_latency_s), "nominal_steps": c.latency_steps(latency_dt),
                                         "dt": _r(latency_dt)}
    if not dyn.inertia_feedforward:
        not_applied["inertia_feedforward"] = "the scene's arm servo has no M q̈ term either way"
    return {**c.record(), "applied": applied, "not_applied": not_applied, "clipped": clipped}


def _apply_arm(spec: mujoco.MjSpec, dyn: TwinDynamics, robot: RobotSpec, applied: dict[str, Any],
               not_applied: dict[str, str]) -> None:
    fields = {"arm_damping": dyn.arm_damping, "arm_frictionloss": dyn.arm_frictionloss, "arm_armature": dyn.arm_armature}
    default = TwinDynamics()
    imp = {k: getattr(dyn, k) for k in ("impedance_stiffness", "impedance_damping") if getattr(dyn, k) != getattr(default, k)}
    if robot.arm is None:
        bad = [k for k, v in {**fields, **imp}.items() if v is not None]
        if bad:
            raise ConfigError(f"TwinDynamics.{bad[0]}: robot {robot.name} has no arm (fields {bad})")
        return
    names = tuple(robot.arm.joint_names)
    arm = _joints(spec, names, "arm_*")
    for k, vals in fields.items():
        if vals is None:
            continue
        for j, v in zip(arm, vals, strict=True):
            if k == "arm_damping":
                d = np.array(j.damping, dtype=float)
                d[0] = float(v)
                j.damping = d
            else:
                setattr(j, k[4:], float(v))
        applied[k] = _r(vals)
    servos = _servos(spec, names, "impedance_*")
    for k, vals in (("impedance_stiffness", dyn.impedance_stiffness), ("impedance_damping", dyn.impedance_damping)):
        now = [float(a.gainprm[0]) if k == "impedance_stiffness" else -float(a.biasprm[2]) for a in servos]
        if np.allclose(now, vals, rtol=1e-12, atol=0.0):
            continue  # the scene's servos already have them (Franka's default joint impedance)
        for a, v in zip(servos, vals, strict=True):
            g, b = np.array(a.gainprm, dtype=float), np.array(a.biasprm, dtype=float)
            if k == "impedance_stiffness":
                g[0], b[1] = float(v), -float(v)
            else:
                b[2] = -float(v)
            a.gainprm, a.biasprm = g, b
        applied[k] = _r(vals)


def _apply_object(spec: mujoco.MjSpec, dyn: TwinDynamics, object_body: str | None, applied: dict[str, Any],
                  not_applied: dict[str, str]) -> None:
    if dyn.object_mass is None and dyn.object_friction is None:
        return
    body = None if object_body is None else spec.body(object_body)
    if body is None:
        for k in ("object_mass", "object_friction"):
            if getattr(dyn, k) is not None:
                not_applied[k] = "the scene has no object"
        return
    if dyn.object_mass is not None:
        scale = float(dyn.object_mass) / float(body.mass)
        body.mass = float(dyn.object_mass)
        body.inertia = np.asarray(body.inertia, dtype=float) * scale
        applied["object_mass"] = _r(dyn.object_mass)
    if dyn.object_friction is not None:
        for g in body.geoms:
            g.friction = np.asarray(dyn.object_friction, dtype=float)
        applied["object_friction"] = _r(dyn.object_friction)


def describe(record: dict[str, Any]) -> str:
    """One line for a terminal: the file's hash, robot and the fields applied."""
    fields = sorted(record.get("applied", {}))
    return (f"twin dynamics {record.get('source') or '-'} (sha256 {str(record.get('sha256', ''))[:12]}, robot "
            f"{record.get('robot_name') or 'not named'}, {record.get('created_utc') or 'undated'}): "
            f"{', '.join(fields) or 'no model field'}")

