"""Franka arms: Panda (FER) and FR3, their facts in one place.

Joint limits from the Franka datasheets (via the project's hardware notes); the joint
impedance the robot's internal controller runs when the user sets none; the MJCF builder
is :mod:`spider_deploy.robots.franka.model` (link data: ``franka_arm.json`` here).
"""

from __future__ import annotations

from spider_deploy.robots.spec import ArmSpec, JointSpec

__all__ = ["FR3", "FRANKA_DEFAULT_JOINT_DAMPING", "FRANKA_DEFAULT_JOINT_STIFFNESS", "PANDA"]

#: Stiffness of the Franka's internal joint impedance controller when the user sets none
#: [N·m/rad] (7,): libfranka ``Robot::setJointImpedance`` default.
FRANKA_DEFAULT_JOINT_STIFFNESS = (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)
#: Damping of the emulated controller [N·m·s/rad] (7,) (not published by Franka; about
#: critical damping of the home-pose joint inertia with armature, see the twin-dynamics
#: format).
FRANKA_DEFAULT_JOINT_DAMPING = (150.0, 150.0, 150.0, 100.0, 40.0, 30.0, 30.0)

_MODEL = "spider_deploy.robots.franka.model"

_PANDA_Q = [(-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
            (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973)]
_PANDA_V = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]
_PANDA_A = [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]
_PANDA_J = [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]
_TORQUE = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]

PANDA = ArmSpec(
    name="panda",
    joints=tuple(
        JointSpec(f"panda_joint{i + 1}", lo, hi, v, a, j, t)
        for i, ((lo, hi), v, a, j, t) in enumerate(zip(_PANDA_Q, _PANDA_V, _PANDA_A, _PANDA_J, _TORQUE, strict=True))
    ),
    source="Franka Panda (FER) datasheet limits, via shared/docs/HARDWARE.md",
    model=_MODEL,
)

_FR3_Q = [(-2.7437, 2.7437), (-1.7837, 1.7837), (-2.9007, 2.9007), (-3.0421, -0.1518),
          (-2.8065, 2.8065), (0.5445, 4.5169), (-3.0159, 3.0159)]
_FR3_V = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]

FR3 = ArmSpec(
    name="fr3",
    joints=tuple(
        JointSpec(f"fr3_joint{i + 1}", lo, hi, v, 10.0, 5000.0, t)
        for i, ((lo, hi), v, t) in enumerate(zip(_FR3_Q, _FR3_V, _TORQUE, strict=True))
    ),
    home=(0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398),
    position_dependent_velocity=True,
    source="Franka Research 3 datasheet limits, via shared/docs/HARDWARE.md",
    model=_MODEL,
)

