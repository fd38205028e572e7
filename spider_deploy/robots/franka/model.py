"""MJCF of the Franka arms (Panda / FR3): the project's own model and Menagerie's.

``flange``: Franka's flange frame F — link7 moved 0.107 m along its z axis, no rotation
(Franka's DH table). MuJoCo Menagerie's panda ``attachment_site`` is the same point,
rotated by :data:`MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE` (135° about z). Links are
``<arm>_link0..7``; kinematics, inertias, joint dynamics and collision capsules come from
``franka_arm.json``; position servos use Franka's default joint impedance.
"""

from __future__ import annotations

import math
import pathlib

import mujoco
import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError
from spider_deploy.robots._mjcf import add_geom_box, read_asset, set_joint_limits, snap
from spider_deploy.robots.spec import ArmSpec, MountTransform, RobotSpec

__all__ = ["ASSET", "MENAGERIE", "MENAGERIE_ATTACHMENT", "MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE",
           "add_excludes", "build_menagerie", "build_own", "flange_in_last_link", "mount_frame",
           "servo_gains"]

ASSET = pathlib.Path(__file__).resolve().with_name("franka_arm.json")

#: Orientation (w, x, y, z) of Menagerie panda's ``attachment_site`` in the ``flange`` frame
#: (same origin): a rotation of 135° about z.
MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE: tuple[float, float, float, float] = (
    math.cos(3 * math.pi / 8), 0.0, 0.0, math.sin(3 * math.pi / 8))

#: Menagerie's model of each arm (package folder, entry).
MENAGERIE = {"panda": ("franka_emika_panda", "panda_nohand"), "fr3": ("franka_fr3", "fr3")}
#: Orientation of each Menagerie arm's attachment_site in the flange frame (FR3's has none).
MENAGERIE_ATTACHMENT = {"panda": MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE, "fr3": (1.0, 0.0, 0.0, 0.0)}


def _arm_data(arm_spec: ArmSpec) -> dict:
    data = read_asset(ASSET)
    if arm_spec.name not in data["arms"]:
        raise ConfigError(f"no model data for arm {arm_spec.name!r} in franka_arm.json; known: {list(data['arms'])}")
    return data


def build_own(spec: mujoco.MjSpec, arm_spec: ArmSpec) -> mujoco.MjsBody:
    """Arm links ``<arm>_link0..7`` under the worldbody; returns link7 (with site ``flange``)."""
    data = _arm_data(arm_spec)
    arm = data["arms"][arm_spec.name]
    col = data["collision"]
    white, grey = [0.95, 0.95, 0.95, 1.0], [0.35, 0.35, 0.37, 1.0]
    contact = {"condim": 3, "friction": col["friction"]}
    parent = spec.worldbody
    body = parent  # then each link in turn: the last is the flange's
    for i in range(8):
        if i == 0:
            pos, quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        else:
            a, d, alpha = data["kinematics"]["dh_a_d_alpha"][i - 1]
            pos = snap([a, -d * math.sin(alpha), d * math.cos(alpha)])
            quat = snap([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])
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
            set_joint_limits(joint, arm_spec.joints[i - 1], dyn, gravcomp=True)
        prims = col["links"][i]
        for k, (p0, p1, r) in enumerate(prims.get("capsules", [])):
            body.add_geom(name=f"{body.name}_capsule{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                          fromto=snap(list(p0) + list(p1)), size=[r, 0.0, 0.0],
                          rgba=white if i else grey, mass=0.0, **contact)
        for k, (c, h) in enumerate(prims.get("boxes", [])):
            add_geom_box(body, f"{body.name}_box{k}", c, h, grey if i == 0 else white, contact)
        parent = body
    fpos, fquat = flange_in_last_link()
    body.add_site(name="flange", pos=snap(fpos), quat=snap(fquat))
    return body


def flange_in_last_link() -> tuple[np.ndarray, np.ndarray]:
    """Position [m] and quaternion (w, x, y, z) of the flange in link7."""
    a, d, alpha = read_asset(ASSET)["kinematics"]["flange_a_d_alpha"]
    return (np.array([a, -d * math.sin(alpha), d * math.cos(alpha)]),
            np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0]))


def mount_frame(mount: MountTransform) -> tuple[list[float], list[float]]:
    """Pose (pos, quat) of the hand base frame in link7: flange ∘ ``mount``."""
    fpos, fquat = flange_in_last_link()
    pos = fpos + geo.quat_to_matrix(fquat) @ np.asarray(mount.pos, float)
    quat = geo.quat_multiply(fquat, np.asarray(mount.quat, float))
    return snap(pos), snap(quat / np.linalg.norm(quat))


def servo_gains(arm_spec: ArmSpec) -> list[tuple[float, float, float]]:
    """Franka's default joint impedance as position servos: (kp, kv, torque limit) per joint."""
    imp = read_asset(ASSET)["joint_impedance"]
    return [(imp["kp"][i], imp["kv"][i], js.torque) for i, js in enumerate(arm_spec.joints)]


def add_excludes(spec: mujoco.MjSpec, arm_spec: ArmSpec) -> None:
    """The link pairs whose contacts the model turns off."""
    for a, b in read_asset(ASSET).get("exclude", []):
        spec.add_exclude(bodyname1=f"{arm_spec.name}_{a}", bodyname2=f"{arm_spec.name}_{b}")


def build_menagerie(rs: RobotSpec, timestep: float, mount: MountTransform) -> tuple[mujoco.MjSpec, mujoco.MjsFrame]:
    """Menagerie's arm with this project's joint names, limits, dynamics, links renamed
    ``<arm>_link0..7`` and the ``flange`` site; returns the spec and the frame for the hand."""
    from spider_deploy.robots.models import menagerie_spec, strip_menagerie

    assert rs.arm is not None
    if rs.arm.name not in MENAGERIE:
        raise ConfigError(f"no Menagerie model for arm {rs.arm.name!r}; known: {list(MENAGERIE)}")
    spec = menagerie_spec(*MENAGERIE[rs.arm.name])
    strip_menagerie(spec)
    spec.modelname = f"{rs.name}_menagerie"
    spec.compiler.degree = False
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.impratio = 1.0  # as the own model; scenes choose their solver settings
    arm_dyn = _arm_data(rs.arm)["arms"][rs.arm.name]
    joints = list(spec.joints)
    if len(joints) != len(rs.arm.joints):
        raise ConfigError(f"Menagerie arm {rs.arm.name}: expected {len(rs.arm.joints)} joints, found {len(joints)}")
    for i, joint in enumerate(joints):
        dyn = {k: arm_dyn[k][i] for k in ("armature", "damping", "frictionloss")}
        set_joint_limits(joint, rs.arm.joints[i], dyn, gravcomp=True)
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
    fpos, fquat = flange_in_last_link()
    links[7].add_site(name="flange", pos=snap(fpos), quat=snap(fquat))
    pos, quat = mount_frame(mount)
    return spec, links[7].add_frame(pos=pos, quat=quat)
