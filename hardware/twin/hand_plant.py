"""The hand as a plant for the emulated firmware: joint positions, velocities, torques.

:class:`HandPlant` is the small protocol the firmware needs. :class:`MujocoHandPlant`
implements it on any MjModel holding the 16 named hand joints (CAN order, names from
:data:`spider_deploy.robots.spec.ALLEGRO_V4_RIGHT`):

* if every hand joint is driven by exactly one *motor* actuator (``gaintype fixed``,
  ``biastype none``, joint transmission), torques go through ``data.ctrl`` as
  ``tau / gear`` (a ``ctrlrange`` narrower than 0.7 N·m will clip them);
* otherwise torques are written to ``data.qfrc_applied`` at the joints' dofs (the plant
  owns those 16 entries and overwrites them on every call).

The plant does not step the physics: its owner calls ``mj_step``.

:func:`build_hand_model` builds a hand-only model (palm fixed in the world, 16 hinges,
Allegro link lengths and masses, joint armature for the reflected rotor inertia); the
CLI's ``--can twin`` and the tests use it where no project model is available.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, Protocol, runtime_checkable

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT, FINGERS, FINGERTIP_SITES, as_allegro
from spider_deploy.robots.spec import HandSpec

__all__ = ["HandPlant", "MujocoHandPlant", "build_hand_model", "default_hand_model", "hand_spec"]


@runtime_checkable
class HandPlant(Protocol):
    """What the firmware reads and drives. Arrays are (16,) in CAN order."""

    joint_names: tuple[str, ...]

    def q(self) -> np.ndarray:
        """Joint positions [rad]."""
        ...

    def qd(self) -> np.ndarray:
        """Joint velocities [rad/s]."""
        ...

    def apply_torque(self, tau: np.ndarray) -> None:
        """Joint torques [N·m] held until the next call."""
        ...


class MujocoHandPlant:
    """:class:`HandPlant` on the named hand joints of a MuJoCo model.

    Args:
        model, data: the twin's model and data (the plant reads and writes ``data``).
        joint_names: the 16 hand joints in CAN order.
        actuation: ``"auto"`` (motor actuators when all 16 have one, else
            ``qfrc_applied``), ``"actuator"`` or ``"qfrc_applied"``.
        base_body: body whose orientation :meth:`orientation` reports (IMU); default the
            parent of the first joint's body.
        accumulate: add the torques to ``qfrc_applied`` instead of overwriting the hand's
            entries, for an owner that zeroes ``qfrc_applied`` before every step and lets
            several devices add to it (:class:`hardware.twin.twin.Twin` does).

    Threading: call from the thread that steps the physics.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData,
                 joint_names: Sequence[str] = ALLEGRO_V4_RIGHT.joint_names,
                 actuation: Literal["auto", "actuator", "qfrc_applied"] = "auto",
                 base_body: str | None = None, accumulate: bool = False) -> None:
        self.model, self.data = model, data
        self.accumulate = accumulate
        self.joint_names = tuple(joint_names)
        jids = []
        for name in self.joint_names:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                valid = [model.joint(i).name for i in range(model.njnt)]
                raise ConfigError(f"hand plant: joint {name!r} not in the model; joints: {valid}")
            if model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ConfigError(f"hand plant: joint {name!r} is not a hinge")
            jids.append(jid)
        self._jids = np.array(jids)
        self._qadr = model.jnt_qposadr[self._jids].copy()
        self._dadr = model.jnt_dofadr[self._jids].copy()
        motors = self._find_motors()
        if actuation == "actuator" and motors is None:
            raise ConfigError("hand plant: actuation='actuator' but not every hand joint has one motor actuator")
        self.actuation = "actuator" if (actuation != "qfrc_applied" and motors is not None) else "qfrc_applied"
        if self.actuation == "actuator":
            self._act, self._gear = motors  # type: ignore[misc]
        base = (int(model.body_parentid[model.jnt_bodyid[jids[0]]]) if base_body is None
                else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base_body))
        if base < 0:
            raise ConfigError(f"hand plant: body {base_body!r} not in the model")
        self._base = base

    def _find_motors(self) -> tuple[np.ndarray, np.ndarray] | None:
        m = self.model
        act, gear = [], []
        for jid in self._jids:
            hits = [a for a in range(m.nu)
                    if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and m.actuator_trnid[a, 0] == jid
                    and m.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
                    and m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE]
            if len(hits) != 1 or m.actuator_gear[hits[0], 0] == 0:
                return None
            act.append(hits[0])
            gear.append(m.actuator_gear[hits[0], 0] * m.actuator_gainprm[hits[0], 0])
        return np.array(act), np.array(gear)

    def q(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    def qd(self) -> np.ndarray:
        return self.data.qvel[self._dadr].copy()

    def apply_torque(self, tau: np.ndarray) -> None:
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (len(self._jids),):
            raise ConfigError(f"hand plant: torque shape {tau.shape}, expected ({len(self._jids)},)")
        if self.actuation == "actuator":
            self.data.ctrl[self._act] = tau / self._gear
        elif self.accumulate:
            self.data.qfrc_applied[self._dadr] += tau
        else:
            self.data.qfrc_applied[self._dadr] = tau

    def set_q(self, q: np.ndarray) -> None:
        """Place the hand at ``q`` [rad] with zero velocity (then ``mj_forward`` by the owner)."""
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._dadr] = 0.0

    def orientation(self) -> np.ndarray:
        """Orientation (w, x, y, z) of the hand's base body in the world (IMU)."""
        return self.data.xquat[self._base].copy()


# --- hand-only model ----------------------------------------------------------------------

# Allegro v4 geometry (public model numbers) [m]: finger base offsets on the palm and link
# lengths base / proximal / medial / distal (thumb: its own chain).
_FINGER_BASE = {
    "index": ((0.0, 0.0435, -0.001542), (0.999048, -0.0436194, 0.0, 0.0)),
    "middle": ((0.0, 0.0, 0.0007), (1.0, 0.0, 0.0, 0.0)),
    "ring": ((0.0, -0.0435, -0.001542), (0.999048, 0.0436194, 0.0, 0.0)),
    "thumb": ((-0.0182, 0.019333, -0.045987), (0.477714, -0.521334, -0.521334, -0.477714)),
}
_LINKS = (0.0164, 0.054, 0.0384, 0.0267)  # base, proximal, medial, distal (+ tip)
_THUMB_OFFSETS = ((-0.027, 0.005, 0.0399), (0.0, 0.0, 0.0177), (0.0, 0.0, 0.0514))
_THUMB_DISTAL = 0.0423
# Link masses [kg]: base, proximal, medial, distal incl. tip (phalanges 0.03..0.05 kg).
_MASS = {"finger": (0.012, 0.045, 0.035, 0.030), "thumb": (0.018, 0.012, 0.038, 0.040)}
_AXES = {"finger": ((0, 0, 1), (0, 1, 0), (0, 1, 0), (0, 1, 0)),
         "thumb": ((-1, 0, 0), (0, 0, 1), (0, 1, 0), (0, 1, 0))}


def build_hand_model(spec: HandSpec = ALLEGRO_V4_RIGHT, *, timestep: float = 0.001,
                     armature: float = 1.0e-3, damping: float = 0.0,
                     palm_quat: Sequence[float] = (0.7071068, 0.0, 0.7071068, 0.0),
                     gravity: Sequence[float] = (0.0, 0.0, -9.81)) -> mujoco.MjModel:
    """:func:`hand_spec` compiled (same arguments)."""
    return hand_spec(spec, timestep=timestep, armature=armature, damping=damping, palm_quat=palm_quat,
                     gravity=gravity).compile()


def hand_spec(spec: HandSpec = ALLEGRO_V4_RIGHT, *, timestep: float = 0.001,
              armature: float = 1.0e-3, damping: float = 0.0,
              palm_quat: Sequence[float] = (0.7071068, 0.0, 0.7071068, 0.0),
              gravity: Sequence[float] = (0.0, 0.0, -9.81)) -> mujoco.MjSpec:
    """A hand-only MjSpec: palm fixed in the world, 16 hinges named and limited per ``spec``.

    Args:
        timestep: physics step [s].
        armature: joint armature [kg·m²], standing for the motor's rotor inertia seen
            through the 1:369 gear (a 10 mm DC motor's ~5e-9 kg·m² times 369² is ~7e-4).
            The host loop's public gains are only stable at 333 Hz with such an inertia.
        damping: joint viscous damping [N·m·s/rad] in MuJoCo (the firmware adds its own
            gear friction on top).
        palm_quat: palm orientation in the world (w, x, y, z). The default turns the
            fingers horizontal (along world +x), the worst case for gravity.
        gravity: [m/s²].

    Links are capsules without collisions (``contype = 0``); the inertia of each link is
    explicit (a rod of the link's length and mass). Sites ``<finger>_tip`` at the tips.
    """
    s = mujoco.MjSpec()
    s.compiler.degree = False
    s.option.timestep = timestep
    s.option.gravity = list(gravity)
    s.modelname = "allegro_hand_only"
    palm = s.worldbody.add_body(name="palm", quat=list(palm_quat))
    palm.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.0204, 0.0565, 0.0475], pos=[-0.0093, 0, -0.0475],
                  contype=0, conaffinity=0, mass=0.4154)
    names = iter(spec.joint_names)
    for fi, finger in enumerate(FINGERS):
        kind = "thumb" if finger == "thumb" else "finger"
        pos, quat = _FINGER_BASE[finger]
        parent = palm.add_body(name=f"{finger}_base", pos=list(pos), quat=list(quat))
        if kind == "thumb":
            offsets = (*_THUMB_OFFSETS, None)
            lengths = (0.0399, 0.0177, 0.0514, _THUMB_DISTAL)
        else:
            offsets = ((0, 0, _LINKS[0]), (0, 0, _LINKS[1]), (0, 0, _LINKS[2]), None)
            lengths = _LINKS
        body = parent
        for j in range(4):
            jspec = spec.joints[as_allegro(spec, "hand plant").can_index(fi, j)]
            name = next(names)
            if name != jspec.name:  # pragma: no cover - spec order is CAN order
                raise ConfigError(f"joint order mismatch: {name} vs {jspec.name}")
            body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(_AXES[kind][j]),
                           range=[jspec.lower, jspec.upper], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                           armature=armature, damping=damping)
            length, mass = lengths[j], _MASS[kind][j]
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, length], size=[0.009, 0, 0],
                          contype=0, conaffinity=0, rgba=[0.2, 0.2, 0.2, 1])
            body.explicitinertial = True
            body.mass = mass
            body.ipos = [0.0, 0.0, 0.5 * length]
            i_perp = mass * (length**2 / 12.0 + 0.009**2 / 4.0)
            body.inertia = [i_perp, i_perp, 0.5 * mass * 0.009**2]
            offset = offsets[j]
            if offset is None:
                body.add_site(name=FINGERTIP_SITES[fi], pos=[0, 0, length])
            else:
                body = body.add_body(name=f"{finger}_link{j + 1}", pos=list(offset))
    return s


def default_hand_model(timestep: float = 0.001) -> tuple[mujoco.MjModel, str]:
    """The twin's hand model and where it came from.

    The project's ``allegro_floating`` model (``spider_deploy.robots.models``) when it is
    available, else :func:`build_hand_model`.
    """
    try:
        from spider_deploy.robots import models
    except ImportError:
        return build_hand_model(timestep=timestep), "hand_only (hardware.twin.hand_plant.build_hand_model)"
    model = models.load_model("allegro_floating", hand_actuation="torque", timestep=timestep)
    return model, "allegro_floating (spider_deploy.robots.models)"
