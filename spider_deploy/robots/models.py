"""The project's own robot models: MJCF built from :mod:`spider_deploy.robots.spec` + JSON.

Three robots (names from :func:`spider_deploy.robots.spec.robot_names`):

``franka_allegro`` / ``fr3_allegro``
    A Franka Panda (FER) or FR3 arm, 7 joints, with an Allegro v4 right hand on the flange.
``allegro_floating``
    The Allegro hand on a 6-DoF virtual wrist (see *Virtual wrist* below).

Every joint limit, torque limit and hand servo gain is read from ``spec.py``; link offsets,
inertias and collision primitives come from the JSON files in ``robots/assets`` (each says
where its numbers come from). Joint ``i``, actuator ``i`` and ``RobotSpec.joint_names[i]``
are the same thing, in the same order, with the same name.

Frames and sites (all models)
-----------------------------
``flange`` (arm robots)
    Franka's flange frame F: link7 moved 0.107 m along its z axis, no rotation (Franka's
    DH table). MuJoCo Menagerie's panda ``attachment_site`` is the same point, rotated
    by :data:`MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE` (135° about z).
``palm``
    The *hand base frame*: origin on the palm's wrist (mounting) face, on the line through
    the finger bases; +z along the palm toward the fingers, +x out of the palm's front (the
    side the fingers flex to), +y toward the index finger and thumb. The public Allegro URDF
    ``base_link`` frame (= Menagerie's ``palm`` body) sits at :data:`HAND_BASE_TO_BASE_LINK`
    in this frame. The body called ``palm`` has this frame too.
``index_tip``, ``middle_tip``, ``ring_tip``, ``thumb_tip``
    The centre of the fingertip sphere (radius 0.012 m), oriented like the distal link. The
    contact point on an object is 0.012 m from it along the contact normal.

Mount
-----
On an arm the hand base frame is placed in the flange frame by a
:class:`~spider_deploy.robots.spec.MountTransform` (``pos`` [m], ``quat`` w, x, y, z): the palm
body sits at ``flange ∘ mount``. ``None`` takes the robot spec's default mount.

Virtual wrist (``allegro_floating``)
------------------------------------
The body ``palm`` sits at the world origin and carries six joints, applied in this order:
slides ``wrist_x, wrist_y, wrist_z`` along the *world* x, y, z axes, then hinges
``wrist_rx, wrist_ry, wrist_rz`` about the palm's own x, then y, then z axis. With
``q = qpos[0:6]`` the palm (hand base frame) pose in the world is exactly::

    p_palm = (q0, q1, q2)                       [m]
    R_palm = Rx(q3) @ Ry(q4) @ Rz(q5)           (intrinsic x-y-z Euler angles) [rad]

No hidden offset or rotated frame: :func:`wrist_qpos_to_palm_pose` and
:func:`palm_pose_to_wrist_qpos` convert both ways (the public SPIDER code's virtual wrist
lives in a rotated frame, so its raw qpos is not a world pose; this one is).

Actuation and dynamics
----------------------
``hand_actuation="position"``: position servos with the host loop's public gains
(``kp_pwm_per_rad``, ``kd_pwm_s_per_rad`` converted to N·m through 0.70 N·m per 1200 PWM),
force limited per joint to the public driver's PWM cap in N·m. ``"torque"``: motors, ctrl in
N·m, ctrlrange ±``max_joint_torque`` (the twin's emulated firmware turns PWM into torque).
``arm_actuation="position"``: servos with Franka's default joint impedance stiffness,
forcerange ± the spec torque limit; ``"torque"``: motors, ctrl in N·m, ±torque limit. For
``allegro_floating`` ``arm_actuation`` selects the virtual wrist's actuators.

Gravity: the arm's own controller compensates the arm's links and its configured load, so
arm links get ``gravcomp=1`` and the palm gets ``gravcomp = M_hand / m_palm`` (the whole hand's
weight, applied at the palm's centre of mass, like Franka's point-mass load model), both
routed through the arm (or virtual wrist) joints' actuators (``actuatorgravcomp``), so they
count against the joint torque limits. The fingers themselves feel gravity, as on the robot.
In ``"torque"`` mode ctrl is therefore the torque *on top of* gravity compensation, as in
libfranka's torque interface.

Collision geometry is primitives only: capsules (arm), boxes (palm, phalanges) and spheres
(fingertips), ~34 geoms. Fingertips: condim 4, μ 1.0 (see ``allegro_v4_right.json``). Contacts
between a body and its parent are off (MuJoCo default); other excluded pairs are listed in
the JSON files.

Attaching into a scene
----------------------
:func:`robot_mjspec` returns a standalone ``MjSpec`` whose worldbody holds one root body
(``panda_link0`` / ``fr3_link0`` / ``palm``). A scene can either add its bodies to this spec
(names and the option block stay as built), or ``scene.attach(robot_spec, frame=..., prefix="")``
(names stay unprefixed; the *scene's* option block then applies).

Reference models
----------------
``source="menagerie"`` builds the same robot from MuJoCo Menagerie's panda (or FR3) and
wonik_allegro right hand, via the ``mujoco-menagerie`` package (which reads
``MENAGERIE_ROOT``): Menagerie meshes and inertias, this module's joint names, limits,
joint dynamics, actuators, gravity compensation, sites and mount. Hand bodies, geoms and
assets carry the prefix ``allegro_``; arm links are renamed ``<arm>_link0..7``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import pathlib
import re
import tempfile
import xml.etree.ElementTree as ET
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.robots.spec import (
    FINGERS,
    ArmSpec,
    HandSpec,
    JointSpec,
    MountTransform,
    RobotSpec,
    get_robot_spec,
)

if TYPE_CHECKING:  # pragma: no cover
    import pinocchio

__all__ = [
    "ACTUATIONS",
    "FINGERTIP_GEOMS",
    "HAND_BASE_TO_BASE_LINK",
    "MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE",
    "SOURCES",
    "Actuation",
    "Source",
    "kinematic_fidelity",
    "load_model",
    "model_identity",
    "palm_pose_to_wrist_qpos",
    "pinocchio_model",
    "pinocchio_q_indices",
    "robot_mjspec",
    "wrist_qpos_to_palm_pose",
]

Actuation = Literal["position", "torque"]
Source = Literal["own", "menagerie"]
ACTUATIONS: tuple[str, ...] = ("position", "torque")
SOURCES: tuple[str, ...] = ("own", "menagerie")

ASSETS = pathlib.Path(__file__).resolve().with_name("assets")

#: Position [m] of the Allegro URDF ``base_link`` (Menagerie ``palm`` body) frame in the
#: hand base frame; the two frames have the same orientation.
HAND_BASE_TO_BASE_LINK: tuple[float, float, float] = (0.0, 0.0, 0.095)

#: Orientation (w, x, y, z) of Menagerie panda's ``attachment_site`` in the ``flange`` frame
#: (same origin): a rotation of 135° about z.
MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE: tuple[float, float, float, float] = (
    math.cos(3 * math.pi / 8), 0.0, 0.0, math.sin(3 * math.pi / 8))

#: Names of the fingertip collision geoms (spheres in the own model), FINGERS order.
FINGERTIP_GEOMS: tuple[str, ...] = tuple(f"{f}_tip_pad" for f in FINGERS)

_MENAGERIE_ARM = {"panda": ("franka_emika_panda", "panda_nohand"), "fr3": ("franka_fr3", "fr3")}
# Orientation of each Menagerie arm's attachment_site in the flange frame (FR3's has none).
_MENAGERIE_ATTACHMENT = {"panda": MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE, "fr3": (1.0, 0.0, 0.0, 0.0)}
_MENAGERIE_HAND = ("wonik_allegro", "right_hand")
_MENAGERIE_FINGER = {"ff": "index", "mf": "middle", "rf": "ring", "th": "thumb"}
_MENAGERIE_PREFIX = "allegro_"
_PWM_SCALE_KEY = "v4"  # ALLEGRO_V4_RIGHT is a v4 hand: full scale 1200 PWM


# --- small maths ------------------------------------------------------------------------


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def _axis_quat(angle: np.ndarray, axis: int) -> np.ndarray:
    q = np.zeros(np.shape(angle) + (4,))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., 1 + axis] = np.sin(0.5 * angle)
    return q


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _snap(v: Any) -> list[float]:
    """Round away float noise (cos 90° = 6e-17) so the XML stays readable and stable."""
    a = np.asarray(v, dtype=float)
    a = np.where(np.abs(a) < 1e-12, 0.0, a)
    return [float(x) for x in a.ravel()]


# --- virtual wrist ----------------------------------------------------------------------


def wrist_qpos_to_palm_pose(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World pose of the palm (hand base frame) of ``allegro_floating`` from its wrist qpos.

    ``q``: (..., 6) = ``wrist_x, wrist_y, wrist_z`` [m], ``wrist_rx, wrist_ry, wrist_rz`` [rad].
    Returns ``pos`` (..., 3) [m] and ``quat`` (..., 4) (w, x, y, z) with
    ``R = Rx(q3) Ry(q4) Rz(q5)``.
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (6,):
        raise ConfigError(f"wrist qpos must have shape (..., 6), got {q.shape}")
    quat = _quat_mul(_quat_mul(_axis_quat(q[..., 3], 0), _axis_quat(q[..., 4], 1)), _axis_quat(q[..., 5], 2))
    return q[..., :3].copy(), quat


def _wrap_near(angle: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return angle + 2 * np.pi * np.round((ref - angle) / (2 * np.pi))


def palm_pose_to_wrist_qpos(
    pos: np.ndarray,
    quat: np.ndarray,
    *,
    reference: np.ndarray | None = None,
    continuous: bool = False,
) -> np.ndarray:
    """Wrist qpos (..., 6) of ``allegro_floating`` that puts the palm at a world pose.

    ``pos`` (..., 3) [m], ``quat`` (..., 4) (w, x, y, z; normalised here). The angles solve
    ``R = Rx(a) Ry(b) Rz(c)``. Without ``reference`` the principal solution is returned
    (``b`` in [-π/2, π/2], ``a``, ``c`` in (-π, π]). With ``reference`` (..., 6) or (6,),
    the solution (of the two Euler branches, each shifted by multiples of 2π) nearest to it
    is returned. ``continuous=True`` treats the leading axis as time and makes each frame
    nearest to the previous one (the first nearest to ``reference`` if given), so a
    trajectory has no 2π jumps. Results can leave the joints' ±2π range only if the
    reference or the motion does; range checks belong to the safety checks.
    Near ``b = ±π/2`` (gimbal lock) only ``a + c`` (or ``a - c``) is determined.
    """
    pos = np.asarray(pos, dtype=float)
    quat = np.asarray(quat, dtype=float)
    if pos.shape[-1:] != (3,) or quat.shape[-1:] != (4,) or pos.shape[:-1] != quat.shape[:-1]:
        raise ConfigError(f"pos must be (..., 3) and quat (..., 4) with the same leading shape; got {pos.shape} and {quat.shape}")
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if np.any(~np.isfinite(norm)) or np.any(norm < 1e-9):
        raise ConfigError("quat contains a zero-norm or non-finite quaternion")
    R = _quat_to_mat(quat / norm)
    a = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    b = np.arctan2(R[..., 0, 2], np.hypot(R[..., 1, 2], R[..., 2, 2]))
    c = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    e1 = np.stack([a, b, c], axis=-1)
    e2 = np.stack([a + np.pi, np.pi - b, c + np.pi], axis=-1)

    def nearest(ang1: np.ndarray, ang2: np.ndarray, ref: np.ndarray) -> np.ndarray:
        c1, c2 = _wrap_near(ang1, ref), _wrap_near(ang2, ref)
        d1 = np.linalg.norm(c1 - ref, axis=-1, keepdims=True)
        d2 = np.linalg.norm(c2 - ref, axis=-1, keepdims=True)
        return np.where(d1 <= d2, c1, c2)

    if continuous:
        if pos.ndim < 2:
            raise ConfigError("continuous=True needs a leading time axis: pos (T, ..., 3)")
        out = np.empty_like(e1)
        prev = None if reference is None else np.broadcast_to(np.asarray(reference, float)[..., 3:], e1.shape[1:])
        for t in range(e1.shape[0]):
            out[t] = e1[t] if prev is None else nearest(e1[t], e2[t], prev)
            prev = out[t]
        ang = out
    elif reference is not None:
        ref = np.asarray(reference, dtype=float)
        if ref.shape[-1:] != (6,):
            raise ConfigError(f"reference must have shape (..., 6), got {ref.shape}")
        ang = nearest(e1, e2, np.broadcast_to(ref[..., 3:], e1.shape))
    else:
        ang = e1
    return np.concatenate([pos, ang], axis=-1)


# --- assets -----------------------------------------------------------------------------


@functools.cache
def _asset(name: str) -> dict[str, Any]:
    path = ASSETS / name
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"robot asset {path} unreadable: {err}") from err


def _box_inertia(m: float, half: np.ndarray) -> np.ndarray:
    a, b, c = (2 * np.asarray(half, float)) ** 2
    return m / 12.0 * np.array([b + c, a + c, a + b])


def _combine(parts: list[tuple[float, np.ndarray, np.ndarray]]) -> tuple[float, np.ndarray, list[float]]:
    """Mass, COM and full inertia [ixx iyy izz ixy ixz iyz] about the COM of rigid parts.

    Each part: (mass, COM (3,), principal moments (3,) about its COM, axes = body axes).
    """
    mass = sum(p[0] for p in parts)
    com = sum(p[0] * np.asarray(p[1], float) for p in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, diag in parts:
        d = np.asarray(c, float) - com
        inertia += np.diag(diag) + m * (d @ d * np.eye(3) - np.outer(d, d))
    return mass, com, [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]


# --- building blocks --------------------------------------------------------------------


def _check_choice(field: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ConfigError(f"{field}={value!r} is not one of {list(valid)}")


def _new_spec(name: str, timestep: float) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = name
    spec.compiler.degree = False  # every angle here is in radians
    spec.compiler.autolimits = True
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    return spec


def _set_joint_limits(joint: mujoco.MjsJoint, js: JointSpec, dyn: dict[str, float], gravcomp: bool) -> None:
    joint.name = js.name
    joint.range = [js.lower, js.upper]
    joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    joint.actfrcrange = [-js.torque, js.torque]
    joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
    joint.actgravcomp = gravcomp
    joint.armature = dyn["armature"]
    joint.damping = [dyn["damping"], 0.0, 0.0]  # MuJoCo 4: linear term + polynomial terms
    joint.frictionloss = dyn.get("frictionloss", 0.0)


def _add_geom_box(body: mujoco.MjsBody, name: str, center: Any, half: Any, rgba: list[float], contact: dict[str, Any]) -> None:
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=_snap(center), size=_snap(half),
                  rgba=rgba, condim=contact["condim"], friction=contact["friction"], mass=0.0)


def _add_arm(spec: mujoco.MjSpec, arm_spec: ArmSpec) -> mujoco.MjsBody:
    """Arm links ``<arm>_link0..7`` under the worldbody; returns link7 (with site ``flange``)."""
    data = _asset("franka_arm.json")
    if arm_spec.name not in data["arms"]:
        raise ConfigError(f"no model data for arm {arm_spec.name!r} in franka_arm.json; known: {list(data['arms'])}")
    arm = data["arms"][arm_spec.name]
    col = data["collision"]
    white, grey = [0.95, 0.95, 0.95, 1.0], [0.35, 0.35, 0.37, 1.0]
    contact = {"condim": 3, "friction": col["friction"]}
    parent = spec.worldbody
    body = None
    for i in range(8):
        if i == 0:
            pos, quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        else:
            a, d, alpha = data["kinematics"]["dh_a_d_alpha"][i - 1]
            pos = _snap([a, -d * math.sin(alpha), d * math.cos(alpha)])
            quat = _snap([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])
        body = parent.add_body(name=f"{arm_spec.name}_link{i}", pos=pos, quat=quat)
        link = arm["links"][i]
        body.explicitinertial = True
        body.mass = link["mass"]
        body.ipos = link["pos"]
        if "fullinertia" in link:
            body.fullinertia = link["fullinertia"]
        else:
            body.inertia = link["diaginertia"]
            body.iquat = link["iquat"]
        if i > 0:
            body.gravcomp = 1.0
            joint = body.add_joint(type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.0, 0.0, 1.0])
            dyn = {k: arm[k][i - 1] for k in ("armature", "damping", "frictionloss")}
            _set_joint_limits(joint, arm_spec.joints[i - 1], dyn, gravcomp=True)
        prims = col["links"][i]
        for k, (p0, p1, r) in enumerate(prims.get("capsules", [])):
            body.add_geom(name=f"{body.name}_capsule{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                          fromto=_snap(list(p0) + list(p1)), size=[r, 0.0, 0.0],
                          rgba=white if i else grey, mass=0.0, **contact)
        for k, (c, h) in enumerate(prims.get("boxes", [])):
            _add_geom_box(body, f"{body.name}_box{k}", c, h, grey if i == 0 else white, contact)
        parent = body
    a, d, alpha = data["kinematics"]["flange_a_d_alpha"]
    body.add_site(name="flange", pos=_snap([a, -d * math.sin(alpha), d * math.cos(alpha)]),
                  quat=_snap([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0]))
    return body


def _flange_in_link7() -> tuple[np.ndarray, np.ndarray]:
    a, d, alpha = _asset("franka_arm.json")["kinematics"]["flange_a_d_alpha"]
    return (np.array([a, -d * math.sin(alpha), d * math.cos(alpha)]),
            np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0]))


def _mount_in_link7(mount: MountTransform) -> tuple[list[float], list[float]]:
    fpos, fquat = _flange_in_link7()
    pos = fpos + _quat_to_mat(fquat) @ np.asarray(mount.pos, float)
    quat = _quat_mul(fquat, np.asarray(mount.quat, float))
    return _snap(pos), _snap(quat / np.linalg.norm(quat))


def _add_hand(spec: mujoco.MjSpec, rs: RobotSpec, parent: mujoco.MjsBody, pos: list[float], quat: list[float]) -> mujoco.MjsBody:
    """Own Allegro model under ``parent``; body ``palm`` = hand base frame at pos/quat."""
    data = _asset("allegro_v4_right.json")
    dyn = data["joint"]
    black, white = [0.2, 0.2, 0.2, 1.0], [0.9, 0.9, 0.9, 1.0]
    c_link, c_tip = data["contact"]["link"], data["contact"]["tip"]
    palm = parent.add_body(name="palm", pos=pos, quat=quat)
    center, half = data["palm"]["box"]
    m, com, inertia = _combine([(data["palm"]["mass"], np.array(center), _box_inertia(data["palm"]["mass"], half))])
    palm.explicitinertial, palm.mass, palm.ipos, palm.fullinertia = True, m, _snap(com), inertia
    _add_geom_box(palm, "palm_box", center, half, black, c_link)
    palm.add_site(name=rs.palm_site, pos=[0.0, 0.0, 0.0])
    tip = data["fingertip"]
    for f, finger in enumerate(FINGERS):
        fd = data["fingers"][finger]
        body = palm
        for j, part in enumerate(("base", "proximal", "medial", "distal")):
            if j == 0:
                body = body.add_body(name=f"{finger}_{part}", pos=fd["base_pos"], quat=fd["base_quat"])
            else:
                body = body.add_body(name=f"{finger}_{part}", pos=fd["offsets"][j - 1])
            joint = body.add_joint(type=mujoco.mjtJoint.mjJNT_HINGE, axis=[float(x) for x in fd["axes"][j]])
            _set_joint_limits(joint, rs.hand.joints[rs.hand.can_index(f, j)], dyn, gravcomp=False)
            center, half = fd["boxes"][j]
            _add_geom_box(body, f"{finger}_{part}_box", center, half, black, c_link)
            parts = [(fd["masses"][j], np.array(center, float), _box_inertia(fd["masses"][j], half))]
            if part == "distal":
                r = tip["radius"]
                body.add_geom(name=FINGERTIP_GEOMS[f], type=mujoco.mjtGeom.mjGEOM_SPHERE, pos=fd["tip"],
                              size=[r, 0.0, 0.0], rgba=white, condim=c_tip["condim"],
                              friction=c_tip["friction"], mass=0.0)
                body.add_site(name=rs.fingertip_sites[f], pos=fd["tip"])
                parts.append((tip["mass"], np.array(fd["tip"], float), np.full(3, 0.4 * tip["mass"] * r * r)))
            m, com, inertia = _combine(parts)
            body.explicitinertial, body.mass, body.ipos, body.fullinertia = True, m, _snap(com), inertia
    for a, b in data.get("exclude", []):
        spec.add_exclude(bodyname1=a, bodyname2=b)
    return palm


def _add_wrist_joints(palm: mujoco.MjsBody, rs: RobotSpec) -> None:
    gains = _asset("virtual_wrist.json")
    for k, js in enumerate(rs.wrist_joints):
        kind = "slide" if k < 3 else "hinge"
        joint = palm.add_joint(type=mujoco.mjtJoint.mjJNT_SLIDE if k < 3 else mujoco.mjtJoint.mjJNT_HINGE,
                               axis=[float(i == k % 3) for i in range(3)])
        _set_joint_limits(joint, js, gains[kind], gravcomp=True)


def _servo_gains(rs: RobotSpec) -> list[tuple[float, float, float]]:
    """(kp, kv, force limit) per joint in ``rs.joint_names`` order, for position servos."""
    out: list[tuple[float, float, float]] = []
    wrist = _asset("virtual_wrist.json")
    for k, js in enumerate(rs.wrist_joints):
        g = wrist["slide" if k < 3 else "hinge"]
        out.append((g["kp"], g["kv"], js.torque))
    if rs.arm:
        imp = _asset("franka_arm.json")["joint_impedance"]
        out += [(imp["kp"][i], imp["kv"][i], js.torque) for i, js in enumerate(rs.arm.joints)]
    out += _hand_servo_gains(rs.hand)
    return out


def _hand_servo_gains(hand: HandSpec) -> list[tuple[float, float, float]]:
    nm_per_pwm = hand.max_joint_torque / hand.pwm_full_scale[_PWM_SCALE_KEY]
    return [(hand.kp_pwm_per_rad * nm_per_pwm, hand.kd_pwm_s_per_rad * nm_per_pwm,
             min(js.torque, cap * nm_per_pwm)) for js, cap in zip(hand.joints, hand.pwm_caps, strict=True)]


def _finish(spec: mujoco.MjSpec, rs: RobotSpec, palm: mujoco.MjsBody, hand_mass: float, palm_mass: float,
            hand_actuation: str, arm_actuation: str) -> None:
    """Actuators (one per joint, same name, spec order), load compensation, home keyframe."""
    palm.gravcomp = hand_mass / palm_mass
    n_hand = len(rs.hand.joints)
    gains = _servo_gains(rs)
    home = rs.home
    ctrl_home = np.zeros(rs.n_joints)
    for i, js in enumerate(rs.joints):
        is_hand = i >= rs.n_joints - n_hand
        mode = hand_actuation if is_hand else arm_actuation
        act = spec.add_actuator(name=js.name, target=js.name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        kp, kv, fmax = gains[i]
        if mode == "position":
            act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
            act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
            act.gainprm = [kp] + [0.0] * 9
            act.biasprm = [0.0, -kp, -kv] + [0.0] * 7
            act.ctrlrange = [js.lower, js.upper]
            act.forcerange = [-fmax, fmax]
            ctrl_home[i] = home[i]
        else:
            tmax = rs.hand.max_joint_torque if is_hand else js.torque
            act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
            act.biastype = mujoco.mjtBias.mjBIAS_NONE
            act.gainprm = [1.0] + [0.0] * 9
            act.ctrlrange = [-tmax, tmax]
            act.forcerange = [-tmax, tmax]
    spec.add_key(name="home", qpos=_snap(home), ctrl=_snap(ctrl_home))


def _own_hand_masses() -> tuple[float, float]:
    data = _asset("allegro_v4_right.json")
    palm = data["palm"]["mass"]
    total = palm + sum(sum(fd["masses"]) + data["fingertip"]["mass"] for fd in data["fingers"].values())
    return total, palm


def _build_own(rs: RobotSpec, mount: MountTransform, hand_actuation: str, arm_actuation: str, timestep: float) -> mujoco.MjSpec:
    spec = _new_spec(rs.name, timestep)
    if rs.arm:
        link7 = _add_arm(spec, rs.arm)
        pos, quat = _mount_in_link7(mount)
        palm = _add_hand(spec, rs, link7, pos, quat)
        for a, b in _asset("franka_arm.json").get("exclude", []):
            spec.add_exclude(bodyname1=f"{rs.arm.name}_{a}", bodyname2=f"{rs.arm.name}_{b}")
    else:
        palm = _add_hand(spec, rs, spec.worldbody, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
        _add_wrist_joints(palm, rs)
    total, palm_mass = _own_hand_masses()
    _finish(spec, rs, palm, total, palm_mass, hand_actuation, arm_actuation)
    return spec


# --- Menagerie-based reference build ------------------------------------------------------


def _menagerie_spec(robot: str, entry: str) -> mujoco.MjSpec:
    try:
        import mujoco_menagerie
    except ImportError as err:
        raise ConfigError("source='menagerie' needs the mujoco-menagerie package (pip install mujoco-menagerie)") from err
    try:
        path = mujoco_menagerie.get(robot).xml(entry)
        spec = mujoco.MjSpec.from_file(str(path))
    except (mujoco_menagerie.MenagerieError, OSError, ValueError) as err:
        raise ConfigError(
            f"Menagerie model {robot}/{entry} unavailable ({err}); set MENAGERIE_ROOT to a "
            "mujoco_menagerie checkout that contains it") from err
    # Absolute asset paths, so the spec compiles wherever it is attached or written.
    base = pathlib.Path(path).parent / (spec.meshdir or "")
    for mesh in spec.meshes:
        if mesh.file and not os.path.isabs(mesh.file):
            mesh.file = str((base / mesh.file).resolve())
    spec.meshdir = ""
    return spec


def _strip_menagerie(spec: mujoco.MjSpec) -> None:
    for act in list(spec.actuators):
        spec.delete(act)
    for key in list(spec.keys):
        spec.delete(key)


def _build_menagerie(rs: RobotSpec, mount: MountTransform, hand_actuation: str, arm_actuation: str, timestep: float) -> mujoco.MjSpec:
    hand = _menagerie_spec(*_MENAGERIE_HAND)
    _strip_menagerie(hand)
    hand_dyn = _asset("allegro_v4_right.json")["joint"]
    hand_joints = [j for j in hand.joints]
    if len(hand_joints) != 16:
        raise ConfigError(f"Menagerie {_MENAGERIE_HAND}: expected 16 joints, found {len(hand_joints)}")
    for joint in hand_joints:
        m = re.fullmatch(r"(ff|mf|rf|th)j([0-3])", joint.name)
        if not m:
            raise ConfigError(f"Menagerie {_MENAGERIE_HAND}: unexpected joint {joint.name!r}")
        f = FINGERS.index(_MENAGERIE_FINGER[m.group(1)])
        _set_joint_limits(joint, rs.hand.joints[rs.hand.can_index(f, int(m.group(2)))], hand_dyn, gravcomp=False)
    # Re-frame the palm body onto the hand base frame: move its contents by HAND_BASE_TO_BASE_LINK.
    palm = hand.body("palm")
    off = np.asarray(HAND_BASE_TO_BASE_LINK)
    palm.pos, palm.quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
    for child in list(palm.geoms) + list(palm.bodies):
        child.pos = _snap(np.asarray(child.pos) + off)
    palm.add_site(name=rs.palm_site, pos=[0.0, 0.0, 0.0])
    tip = _asset("allegro_v4_right.json")
    for short, finger in _MENAGERIE_FINGER.items():
        f = FINGERS.index(finger)
        tip_body = hand.body(f"{short}_tip")
        tip_body.add_site(name=rs.fingertip_sites[f], pos=tip["fingers"][finger]["tip"])
        pads = [g for g in tip_body.geoms if g.contype or g.conaffinity]
        if len(pads) != 1:
            raise ConfigError(f"Menagerie {_MENAGERIE_HAND}: expected one fingertip collision geom in {tip_body.name}")
        pads[0].name = FINGERTIP_GEOMS[f]

    if rs.arm:
        if rs.arm.name not in _MENAGERIE_ARM:
            raise ConfigError(f"no Menagerie model for arm {rs.arm.name!r}; known: {list(_MENAGERIE_ARM)}")
        spec = _menagerie_spec(*_MENAGERIE_ARM[rs.arm.name])
        _strip_menagerie(spec)
        spec.modelname = f"{rs.name}_menagerie"
        spec.compiler.degree = False
        spec.option.timestep = timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.impratio = 1.0  # as the own model; scenes choose their solver settings
        arm_dyn = _asset("franka_arm.json")["arms"][rs.arm.name]
        joints = list(spec.joints)
        if len(joints) != 7:
            raise ConfigError(f"Menagerie arm {rs.arm.name}: expected 7 joints, found {len(joints)}")
        for i, joint in enumerate(joints):
            dyn = {k: arm_dyn[k][i] for k in ("armature", "damping", "frictionloss")}
            _set_joint_limits(joint, rs.arm.joints[i], dyn, gravcomp=True)
            joint.parent.gravcomp = 1.0
        links = [joints[0].parent.parent] + [j.parent for j in joints]
        old = [b.name for b in links]
        for i, b in enumerate(links):
            b.name = f"{rs.arm.name}_link{i}"
        for ex in spec.excludes:
            if ex.bodyname1 in old:
                ex.bodyname1 = f"{rs.arm.name}_link{old.index(ex.bodyname1)}"
            if ex.bodyname2 in old:
                ex.bodyname2 = f"{rs.arm.name}_link{old.index(ex.bodyname2)}"
        fpos, fquat = _flange_in_link7()
        links[7].add_site(name="flange", pos=_snap(fpos), quat=_snap(fquat))
        pos, quat = _mount_in_link7(mount)
        hand_frame = links[7].add_frame(pos=pos, quat=quat)
    else:
        spec = _new_spec(f"{rs.name}_menagerie", timestep)
        hand_frame = spec.worldbody.add_frame()
    spec.attach(hand, frame=hand_frame, prefix=_MENAGERIE_PREFIX)
    # attach prefixes every name of the hand; give joints and sites their spec names back.
    for el in list(spec.joints) + list(spec.sites) + list(spec.geoms):
        if el.name.startswith(_MENAGERIE_PREFIX) and (
            el.name[len(_MENAGERIE_PREFIX):] in rs.joint_names
            or el.name[len(_MENAGERIE_PREFIX):] in (rs.palm_site, *rs.fingertip_sites, *FINGERTIP_GEOMS)):
            el.name = el.name[len(_MENAGERIE_PREFIX):]
    palm = spec.body(_MENAGERIE_PREFIX + "palm")
    if not rs.arm:
        _add_wrist_joints(palm, rs)
    model = spec.compile()
    pid = model.body(palm.name).id
    _finish(spec, rs, palm, float(model.body_subtreemass[pid]), float(model.body_mass[pid]), hand_actuation, arm_actuation)
    return spec


# --- public API -------------------------------------------------------------------------


def robot_mjspec(
    robot: str,
    *,
    mount: MountTransform | None = None,
    hand_actuation: Actuation = "position",
    arm_actuation: Actuation = "position",
    timestep: float = 0.01,
    source: Source = "own",
) -> mujoco.MjSpec:
    """The robot alone as an editable, attachable ``MjSpec`` (see the module docstring).

    ``robot``: a name from :func:`~spider_deploy.robots.spec.robot_names`. ``mount``: hand
    base frame in the flange frame (arm robots; ``None`` = the spec's default). ``timestep``
    [s] (retargeting 0.01, twin 0.001), integrator ``implicitfast``. ``source``: ``"own"``
    (this project's MJCF) or ``"menagerie"`` (Menagerie meshes; raises ``ConfigError`` when
    the Menagerie models are not available).
    """
    rs = get_robot_spec(robot)
    _check_choice("hand_actuation", hand_actuation, ACTUATIONS)
    _check_choice("arm_actuation", arm_actuation, ACTUATIONS)
    _check_choice("source", source, SOURCES)
    if not (isinstance(timestep, (int, float)) and 0.0 < timestep <= 0.05):
        raise ConfigError(f"timestep {timestep!r} s must be in (0, 0.05]")
    if mount is not None and rs.arm is None:
        raise ConfigError(f"robot {robot}: mount applies to arm robots only (this hand is on a virtual wrist)")
    if mount is not None and not isinstance(mount, MountTransform):
        raise ConfigError(f"mount must be a MountTransform, got {type(mount).__name__}")
    mount = mount or rs.mount
    build = _build_own if source == "own" else _build_menagerie
    return build(rs, mount, hand_actuation, arm_actuation, float(timestep))


def load_model(robot: str, **kw: Any) -> mujoco.MjModel:
    """Compiled ``MjModel`` of :func:`robot_mjspec` ``(robot, **kw)``."""
    return robot_mjspec(robot, **kw).compile()


def _as_spec(model: mujoco.MjSpec | str | os.PathLike[str]) -> mujoco.MjSpec:
    if isinstance(model, mujoco.MjSpec):
        return model.copy()
    if isinstance(model, str) and model.lstrip().startswith("<"):
        return mujoco.MjSpec.from_string(model)
    if isinstance(model, (str, os.PathLike)):
        path = pathlib.Path(model)
        if not path.is_file():
            raise ConfigError(f"model file {path} not found")
        return mujoco.MjSpec.from_file(str(path))
    raise ConfigError(f"expected an MjSpec, MJCF text or a path, got {type(model).__name__}")


_PATH_ATTR = re.compile(r'\s(meshdir|texturedir|assetdir)="[^"]*"')
_FILE_ATTR = re.compile(r'\sfile="([^"]*)"')
# Round-off MuJoCo leaves in compiled mesh offsets (|x| ~ 1e-16) differs between compiles.
_TINY = re.compile(r"(?<![\w.])-?\d(?:\.\d+)?e-(?:1\d|[2-9]\d)\b")


def model_identity(model: mujoco.MjSpec | str | os.PathLike[str]) -> dict[str, str]:
    """``{"name", "sha256"}`` identifying a robot (or scene) model by content.

    ``model``: an ``MjSpec``, MJCF text, or an MJCF file path. The hash is over the
    canonical MJCF MuJoCo writes for the compiled model after one save/load round trip (so
    a spec and the XML saved from it hash the same), with asset directories removed and
    file names reduced to their base name (so it does not depend on where files live), plus
    the compiled mesh vertices and faces (so it does depend on what the meshes contain).
    Stable across runs and machines for one MuJoCo version.
    """
    spec = _as_spec(model)
    try:
        spec.compile()
        spec = mujoco.MjSpec.from_string(_TINY.sub("0", spec.to_xml()))
        compiled = spec.compile()
        xml = _TINY.sub("0", spec.to_xml())
    except ValueError as err:
        raise ConfigError(f"model {spec.modelname!r} does not compile: {err}") from err
    xml = _PATH_ATTR.sub("", xml)
    xml = _FILE_ATTR.sub(lambda mt: f' file="{os.path.basename(mt.group(1))}"', xml)
    h = hashlib.sha256(xml.encode())
    h.update(np.ascontiguousarray(compiled.mesh_vert, dtype="<f4").tobytes())
    h.update(np.ascontiguousarray(compiled.mesh_face, dtype="<i4").tobytes())
    return {"name": spec.modelname, "sha256": h.hexdigest()}


def pinocchio_model(robot: str, **kw: Any) -> pinocchio.Model:
    """Pinocchio model parsed from the same MJCF as :func:`robot_mjspec` ``(robot, **kw)``.

    Inertias are written explicitly from the compiled MuJoCo model first, so both engines
    see identical kinematics and inertia. Every MJCF site is a Pinocchio frame of the same
    name (``flange``, ``palm``, ``*_tip``). The 6 wrist joints of ``allegro_floating`` share
    one body and so become one Pinocchio composite joint; use :func:`pinocchio_q_indices`
    rather than joint ids.
    """
    try:
        import pinocchio as pin
    except ImportError as err:
        raise ConfigError("pinocchio_model needs the 'pin' package") from err
    spec = robot_mjspec(robot, **kw)
    compiled = spec.compile()
    for body in spec.bodies:
        if body.name == "world" or not body.name:
            continue
        b = compiled.body(body.name)
        body.explicitinertial = True
        body.mass = float(b.mass[0])
        body.ipos = _snap(b.ipos)
        body.iquat = _snap(b.iquat)
        body.inertia = [float(x) for x in b.inertia]
        body.fullinertia = [float("nan")] + [0.0] * 5
    spec.compile()
    xml = _flatten_frames(spec.to_xml())
    with tempfile.TemporaryDirectory(prefix="spider_pin_") as tmp:
        path = pathlib.Path(tmp) / f"{spec.modelname}.xml"
        path.write_text(xml)
        return pin.buildModelFromMJCF(str(path))


def _flatten_frames(xml: str) -> str:
    """Fold every MJCF ``<frame>`` into the poses of its children (Pinocchio skips frames)."""
    root = ET.fromstring(xml)

    def floats(el: ET.Element, key: str, default: list[float]) -> np.ndarray:
        return np.array([float(x) for x in el.get(key, " ".join(map(str, default))).split()])

    def fold(parent: ET.Element) -> None:
        for i, el in enumerate(list(parent)):
            fold(el)
            if el.tag != "frame":
                continue
            if set(el.attrib) - {"pos", "quat", "name", "childclass"}:
                raise ConfigError(f"cannot fold MJCF frame with attributes {sorted(el.attrib)}")
            fpos, fquat = floats(el, "pos", [0, 0, 0]), floats(el, "quat", [1, 0, 0, 0])
            fquat = fquat / np.linalg.norm(fquat)
            R = _quat_to_mat(fquat)
            for k, child in enumerate(list(el)):
                if child.tag not in ("body", "site", "geom", "camera", "light"):
                    raise ConfigError(f"cannot fold an MJCF frame holding <{child.tag}>")
                if set(child.attrib) & {"euler", "axisangle", "xyaxes", "zaxis"}:
                    raise ConfigError(f"cannot fold frame child {child.get('name')!r}: give it a quat")
                if child.tag != "body" and "class" in child.attrib and "pos" not in child.attrib:
                    raise ConfigError(f"cannot fold frame child {child.get('name')!r}: its pos comes from a class")
                if "fromto" in child.attrib:
                    ft = floats(child, "fromto", [0] * 6)
                    child.set("fromto", " ".join(repr(float(x)) for x in np.concatenate([fpos + R @ ft[:3], fpos + R @ ft[3:]])))
                else:
                    child.set("pos", " ".join(repr(float(x)) for x in fpos + R @ floats(child, "pos", [0, 0, 0])))
                    child.set("quat", " ".join(repr(float(x)) for x in _quat_mul(fquat, floats(child, "quat", [1, 0, 0, 0]))))
                if "childclass" in el.attrib and "class" not in child.attrib and "childclass" not in child.attrib:
                    child.set("childclass", el.get("childclass"))
                parent.insert(i + k, child)
            parent.remove(el)

    fold(root)
    return ET.tostring(root, encoding="unicode")


def pinocchio_q_indices(model: pinocchio.Model, robot: str, names: tuple[str, ...] | list[str] | None = None) -> np.ndarray:
    """Indices into Pinocchio's ``q`` of spec joints ``names`` (default: all, spec order).

    ``model`` must come from :func:`pinocchio_model` for ``robot``. Every joint here has one
    coordinate. A composite joint (several MJCF joints in one body) is named
    ``Composite_<first joint>`` and holds the next joints of the spec order.
    """
    rs = get_robot_spec(robot)
    names = list(rs.joint_names if names is None else names)
    order = list(rs.joint_names)
    lut: dict[str, int] = {}
    for jid in range(1, model.njoints):
        jm, jname = model.joints[jid], model.names[jid]
        if jname.startswith("Composite_"):
            first = jname[len("Composite_"):]
            if first not in order:
                raise ConfigError(f"pinocchio composite joint {jname}: {first!r} is not a joint of {robot}")
            k = order.index(first)
            for s in range(jm.nq):
                lut[order[k + s]] = jm.idx_q + s
        else:
            if jm.nq != 1:
                raise ConfigError(f"pinocchio joint {jname} has nq={jm.nq}; expected 1")
            lut[jname] = jm.idx_q
    missing = [n for n in names if n not in lut]
    if missing:
        raise ConfigError(f"joint(s) {missing} not in the pinocchio model; it has {sorted(lut)}")
    return np.array([lut[n] for n in names], dtype=int)


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle [rad] of Ra^T Rb for (..., 3, 3) rotation matrices."""
    cos = (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def kinematic_fidelity(robot: str = "franka_allegro", *, n_configs: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Compare the own model's kinematics with MuJoCo Menagerie's, at random configurations.

    Draws ``n_configs`` joint vectors uniformly within the spec limits (``seed``) and
    compares, loading the Menagerie files directly (not through ``source="menagerie"``):

    * arm robots: the ``flange`` site against Menagerie's ``attachment_site`` of the same arm
      (orientation corrected by the documented constant; a robot whose Menagerie arm is not
      installed, e.g. FR3, is compared with the Panda's, whose DH table it shares);
    * every robot: each fingertip site in the ``palm`` frame against the Menagerie right
      hand's fingertip point (the origin of its fingertip visual geom, 0.0267 m / 0.0423 m
      along the distal link) in Menagerie's palm frame moved by :data:`HAND_BASE_TO_BASE_LINK`.

    Returns ``n_configs``, ``flange_pos_max`` [m], ``flange_rot_max_deg`` [°],
    ``fingertip_max`` [m], ``fingertip_max_by_site`` {site: m}, ``arm_reference``,
    ``hand_reference``. Raises ``ConfigError`` when the Menagerie models are unavailable.
    """
    if not (isinstance(n_configs, int) and n_configs > 0):
        raise ConfigError(f"n_configs {n_configs!r} must be a positive integer")
    rs = get_robot_spec(robot)
    own = load_model(robot)
    od = mujoco.MjData(own)
    lim = rs.limits()
    rng = np.random.default_rng(seed)
    q = rng.uniform(lim["lower"], lim["upper"], size=(n_configs, rs.n_joints))
    out: dict[str, Any] = {"robot": robot, "n_configs": n_configs}

    if rs.arm:
        arm_name = rs.arm.name
        try:
            ref_spec = _menagerie_spec(*_MENAGERIE_ARM[arm_name])
        except ConfigError:
            arm_name = "panda"
            ref_spec = _menagerie_spec(*_MENAGERIE_ARM["panda"])
        ref = ref_spec.compile()
        rd = mujoco.MjData(ref)
        site = ref.site("attachment_site").id
        fix = _quat_to_mat(np.asarray(_MENAGERIE_ATTACHMENT[arm_name]))
        flange = own.site("flange").id
        arm_q = own.jnt_qposadr[[own.joint(n).id for n in rs.arm.joint_names]]
        ref_q = ref.jnt_qposadr[[ref.joint(i).id for i in range(7)]]
        dpos, drot = np.zeros(n_configs), np.zeros(n_configs)
        for k in range(n_configs):
            od.qpos[:] = q[k]
            rd.qpos[ref_q] = q[k, : len(arm_q)]
            mujoco.mj_kinematics(own, od)
            mujoco.mj_kinematics(ref, rd)
            dpos[k] = np.linalg.norm(od.site_xpos[flange] - rd.site_xpos[site])
            drot[k] = _rot_angle(od.site_xmat[flange].reshape(3, 3) @ fix, rd.site_xmat[site].reshape(3, 3))
        out.update(flange_pos_max=float(dpos.max()), flange_rot_max_deg=float(np.degrees(drot.max())),
                   arm_reference="/".join(_MENAGERIE_ARM[arm_name]))

    hand_spec = _menagerie_spec(*_MENAGERIE_HAND)
    tips = {}
    for short, finger in _MENAGERIE_FINGER.items():
        body = hand_spec.body(f"{short}_tip")
        meshes = [g for g in body.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH]
        if len(meshes) != 1:
            raise ConfigError(f"Menagerie {_MENAGERIE_HAND}: expected one fingertip visual mesh in {body.name}")
        tips[finger] = (body.name, np.array(meshes[0].pos, dtype=float))
    ref = hand_spec.compile()
    rd = mujoco.MjData(ref)
    palm_ref = ref.body("palm").id
    ref_adr, own_adr = [], []
    for f, finger in enumerate(FINGERS):
        short = [k for k, v in _MENAGERIE_FINGER.items() if v == finger][0]
        for j in range(4):
            ref_adr.append(ref.jnt_qposadr[ref.joint(f"{short}j{j}").id])
            own_adr.append(own.jnt_qposadr[own.joint(rs.hand.joints[rs.hand.can_index(f, j)].name).id])
    palm_own = own.site(rs.palm_site).id
    offset = np.asarray(HAND_BASE_TO_BASE_LINK)
    worst = dict.fromkeys(rs.fingertip_sites, 0.0)
    for k in range(n_configs):
        od.qpos[:] = q[k]
        rd.qpos[ref_adr] = q[k, own_adr]
        mujoco.mj_kinematics(own, od)
        mujoco.mj_kinematics(ref, rd)
        Rp, pp = od.site_xmat[palm_own].reshape(3, 3), od.site_xpos[palm_own]
        Rr, pr = rd.xmat[palm_ref].reshape(3, 3), rd.xpos[palm_ref]
        for f, finger in enumerate(FINGERS):
            site = rs.fingertip_sites[f]
            mine = Rp.T @ (od.site_xpos[own.site(site).id] - pp)
            bid = ref.body(tips[finger][0]).id
            point = rd.xpos[bid] + rd.xmat[bid].reshape(3, 3) @ tips[finger][1]
            theirs = Rr.T @ (point - pr) + offset
            worst[site] = max(worst[site], float(np.linalg.norm(mine - theirs)))
    out.update(fingertip_max=max(worst.values()), fingertip_max_by_site=worst,
               hand_reference="/".join(_MENAGERIE_HAND))
    return out
