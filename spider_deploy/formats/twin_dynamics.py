"""Twin-dynamics file: the twin's dynamics parameters (JSON), e.g. fitted by calibration.

``{"format": "spider-twin-dynamics/1", "comment": "...", <TwinDynamics fields>}``; a field
left out keeps the model's value. Read by ``dry-run --twin-calibration`` and written by
calibration (:func:`save_twin_dynamics`). Unknown keys are refused, naming them.

The file is at most 1 MiB of UTF-8 JSON (no NaN / Infinity); it is written atomically
(:func:`spider_deploy.files.write_json_atomic`: a new temporary file, never through a
link, then a rename).
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from dataclasses import dataclass

from spider_deploy.config import from_dict
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.robots.franka import FRANKA_DEFAULT_JOINT_DAMPING, FRANKA_DEFAULT_JOINT_STIFFNESS

__all__ = [
    "TWIN_DYNAMICS_FORMAT",
    "TwinDynamics",
    "load_twin_dynamics",
    "save_twin_dynamics",
]

TWIN_DYNAMICS_FORMAT = "spider-twin-dynamics/1"

@dataclass(frozen=True)
class TwinDynamics:
    """Dynamics parameters of the twin (e.g. fitted by calibration); ``None`` keeps the model's.

    Arm arrays have 7 entries (arm joint order of the spec), hand arrays 16 (CAN order).
    ``impedance_*`` are the gains of the emulated Franka joint-impedance controller, by
    default what the robot's internal controller does when the user sets nothing: stiffness
    Franka's default joint impedance (libfranka ``Robot::setJointImpedance`` default,
    :data:`FRANKA_DEFAULT_JOINT_STIFFNESS`); Franka publishes no damping, so
    :data:`FRANKA_DEFAULT_JOINT_DAMPING` is about critical damping of the home-pose joint
    inertia with armature (2·√(K·M_ii) ≈ 88, 141, 114, 106, 42, 39, 29 N·m·s/rad on the
    Panda twin; the values are those the retargeting's arm servos use, so the twin's arm and
    the plan's differ only where the robot's controller does: ``M q̈_c``). Under a grasp
    load the arm then deflects as the real one (0.33–0.5 mrad per N·m of joint load), not the
    0.025 rad of libfranka's example gains (600…50 N·m/rad, a user torque controller's).
    ``inertia_feedforward`` adds the commanded acceleration through the mass matrix.
    """

    arm_damping: tuple[float, ...] | None = None  # physical joint damping [N·m·s/rad]
    arm_frictionloss: tuple[float, ...] | None = None  # dry friction [N·m]
    arm_armature: tuple[float, ...] | None = None  # reflected rotor inertia [kg·m²]
    hand_damping: tuple[float, ...] | None = None
    hand_frictionloss: tuple[float, ...] | None = None
    hand_armature: tuple[float, ...] | None = None
    object_mass: float | None = None  # [kg]; inertia scaled with it
    object_friction: tuple[float, float, float] | None = None  # sliding, torsional, rolling
    impedance_stiffness: tuple[float, ...] = FRANKA_DEFAULT_JOINT_STIFFNESS  # [N·m/rad]
    impedance_damping: tuple[float, ...] = FRANKA_DEFAULT_JOINT_DAMPING  # [N·m·s/rad]
    inertia_feedforward: bool = True  # the Franka controller's M(q) q̈_c term (tracking precision)

    def __post_init__(self) -> None:
        for name, n in (("arm_damping", 7), ("arm_frictionloss", 7), ("arm_armature", 7),
                        ("hand_damping", 16), ("hand_frictionloss", 16), ("hand_armature", 16),
                        ("impedance_stiffness", 7), ("impedance_damping", 7)):
            v = getattr(self, name)
            if v is None:
                continue
            if len(v) != n:
                raise ConfigError(f"TwinDynamics.{name}: expected {n} values, got {len(v)}")
            bad = [x for x in v if not (math.isfinite(x) and x >= 0)]
            if bad:
                raise ConfigError(f"TwinDynamics.{name}: values must be finite and >= 0, got {bad}")
        if self.object_mass is not None and not self.object_mass > 0:
            raise ConfigError(f"TwinDynamics.object_mass {self.object_mass} must be > 0 kg")


def load_twin_dynamics(path: str | pathlib.Path) -> TwinDynamics:
    """Read a twin calibration file (JSON): ``{"format": "spider-twin-dynamics/1", ...fields}``.

    Unknown keys are refused (naming them). Raises FormatError for a missing file, bad JSON
    or a wrong format tag; ConfigError for a bad field.
    """
    from spider_deploy.files import read_json_file

    p = pathlib.Path(path)
    data = read_json_file(p, what="twin calibration file")
    if not isinstance(data, dict):
        raise FormatError(f"twin calibration file {p}: expected a JSON object")
    fmt = data.pop("format", None)
    if fmt != TWIN_DYNAMICS_FORMAT:
        raise FormatError(f"twin calibration file {p}: format {fmt!r}, expected {TWIN_DYNAMICS_FORMAT!r}")
    data.pop("comment", None)
    return from_dict(TwinDynamics, data)


def save_twin_dynamics(dynamics: TwinDynamics, path: str | os.PathLike, *, comment: str = "") -> pathlib.Path:
    """Write ``dynamics`` as a twin-dynamics file atomically (a new temporary file in the
    folder, never through a link, fsync, rename). Returns the path."""
    from spider_deploy.files import write_json_atomic

    data = {"format": TWIN_DYNAMICS_FORMAT, "comment": comment, **dataclasses.asdict(dynamics)}
    return write_json_atomic(path, data, sort_keys=True)
