"""Twin-dynamics file: the twin's dynamics parameters (JSON), e.g. fitted by calibration.

``{"format": "spider-twin-dynamics/1", "comment": "...", <TwinDynamics fields>}``; a field
left out keeps the model's value. Optional record keys (:class:`TwinDynamicsRecord`):
``robot_name``, ``created_utc`` and ``fit`` (what an identification found and how well it
predicts; written by ``calibrate twin``). Read by ``dry-run --twin-calibration`` and written by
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
    "TwinDynamicsRecord",
    "load_twin_dynamics",
    "load_twin_dynamics_record",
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
    # the hand's servo path (the emulated firmware, :func:`hardware.twin.allegro_firmware.firmware_for`):
    hand_torque_scale: float | None = None  # joint torque per PWM over the spec's (0.7 N·m at full scale)
    hand_gear_coulomb_nm: float | None = None  # gear dry friction [N·m]
    hand_gear_viscous_nm_s: float | None = None  # gear viscous friction [N·m·s/rad]
    hand_latency_s: float | None = None  # delay of the hand's frames to the host [s]

    def __post_init__(self) -> None:
        for name in ("hand_torque_scale", "hand_gear_coulomb_nm", "hand_gear_viscous_nm_s", "hand_latency_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"TwinDynamics.{name} {v} must be finite and >= 0")
        if self.hand_torque_scale is not None and not 0.2 <= self.hand_torque_scale <= 5.0:
            raise ConfigError(f"TwinDynamics.hand_torque_scale {self.hand_torque_scale} outside [0.2, 5]")
        if self.hand_latency_s is not None and self.hand_latency_s > 0.05:
            raise ConfigError(f"TwinDynamics.hand_latency_s {self.hand_latency_s} s exceeds 0.05 s")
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


_META_KEYS = ("comment", "robot_name", "created_utc", "fit")


@dataclass(frozen=True)
class TwinDynamicsRecord:
    """A twin-dynamics file: the parameters and what the file says about them.

    ``robot_name``: the robot the parameters were measured on; ``created_utc``: when
    (``YYYY-MM-DDTHH:MM:SSZ``); ``fit``: the identification's record (parameters with their
    start values, standard errors and 95 % intervals, which were identifiable, the
    prediction errors before and after on the fit and held-out logs, the logs' names) —
    plain JSON of finite numbers, strings and booleans. All three are None / empty in a
    hand-written file.
    """

    dynamics: TwinDynamics
    robot_name: str | None = None
    created_utc: str | None = None
    comment: str = ""
    fit: dict = dataclasses.field(default_factory=dict)


def _check_plain(where: str, v: object, depth: int = 0) -> None:
    if depth > 6:
        raise FormatError(f"{where}: nested too deep")
    if isinstance(v, bool) or isinstance(v, str) or v is None:
        return
    if isinstance(v, (int, float)):
        if not math.isfinite(v):
            raise FormatError(f"{where}: {v!r} is not a finite number")
        return
    if isinstance(v, list):
        for i, x in enumerate(v):
            _check_plain(f"{where}[{i}]", x, depth + 1)
        return
    if isinstance(v, dict):
        for k, x in v.items():
            if not isinstance(k, str):
                raise FormatError(f"{where}: key {k!r} is not a string")
            _check_plain(f"{where}.{k}", x, depth + 1)
        return
    raise FormatError(f"{where}: {type(v).__name__} is not plain JSON")


def _check_meta(where: str, data: dict) -> None:
    rn = data.get("robot_name")
    if rn is not None:
        from spider_deploy.robots import get_robot_spec

        if not isinstance(rn, str):
            raise FormatError(f"{where}: robot_name must be a string, got {rn!r}")
        try:
            get_robot_spec(rn)
        except ConfigError as err:
            raise FormatError(f"{where}: robot_name: {err}") from err
    cu = data.get("created_utc")
    if cu is not None:
        import datetime as dt

        try:
            dt.datetime.strptime(cu, "%Y-%m-%dT%H:%M:%SZ")
        except (TypeError, ValueError) as err:
            raise FormatError(f"{where}: created_utc {cu!r} is not a date 'YYYY-MM-DDTHH:MM:SSZ' (UTC)") from err
    if not isinstance(data.get("comment", ""), str):
        raise FormatError(f"{where}: comment must be a string")
    fit = data.get("fit", {})
    if not isinstance(fit, dict):
        raise FormatError(f"{where}: fit must be a JSON object")
    _check_plain(f"{where}: fit", fit)


def load_twin_dynamics_record(path: str | pathlib.Path) -> TwinDynamicsRecord:
    """Read a twin-dynamics file with its record (robot, date, fit); see :func:`load_twin_dynamics`."""
    from spider_deploy.files import read_json_file

    p = pathlib.Path(path)
    data = read_json_file(p, what="twin calibration file")
    if not isinstance(data, dict):
        raise FormatError(f"twin calibration file {p}: expected a JSON object")
    fmt = data.pop("format", None)
    if fmt != TWIN_DYNAMICS_FORMAT:
        raise FormatError(f"twin calibration file {p}: format {fmt!r}, expected {TWIN_DYNAMICS_FORMAT!r}")
    _check_meta(f"twin calibration file {p}", data)
    meta = {k: data.pop(k) for k in _META_KEYS if k in data}
    return TwinDynamicsRecord(from_dict(TwinDynamics, data), meta.get("robot_name"), meta.get("created_utc"),
                              meta.get("comment", ""), meta.get("fit", {}))


def load_twin_dynamics(path: str | pathlib.Path) -> TwinDynamics:
    """Read a twin calibration file (JSON): ``{"format": "spider-twin-dynamics/1", ...fields}``.

    Optional record keys: ``comment``, ``robot_name``, ``created_utc``, ``fit``
    (:class:`TwinDynamicsRecord`). Unknown keys are refused (naming them). Raises
    FormatError for a missing file, bad JSON, a wrong format tag or a bad record;
    ConfigError for a bad field.
    """
    return load_twin_dynamics_record(path).dynamics


def save_twin_dynamics(dynamics: TwinDynamics, path: str | os.PathLike, *, comment: str = "",
                       robot_name: str | None = None, created_utc: str | None = None,
                       fit: dict | None = None) -> pathlib.Path:
    """Write ``dynamics`` (and its record, when given) as a twin-dynamics file atomically (a
    new temporary file in the folder, never through a link, fsync, rename). Returns the path."""
    from spider_deploy.files import write_json_atomic

    data: dict = {"format": TWIN_DYNAMICS_FORMAT, "comment": comment, **dataclasses.asdict(dynamics)}
    for k, v in (("robot_name", robot_name), ("created_utc", created_utc), ("fit", fit)):
        if v is not None:
            data[k] = v
    _check_meta("twin dynamics", data)
    return write_json_atomic(path, data, sort_keys=True)
