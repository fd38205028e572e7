"""A two-finger, two-joint test hand with its own MJCF builder: registering it must be all
it takes for every robot-generic stage (models, scene, pre-flight limits) to use it."""

from __future__ import annotations

import mujoco

from spider_deploy.robots._mjcf import add_geom_box, set_joint_limits
from spider_deploy.robots.spec import HandSpec, JointSpec, RobotSpec


class PincerSpec(HandSpec):
    def servo_gains(self) -> list[tuple[float, float, float]]:
        return [(2.0, 0.05, j.torque) for j in self.joints]


PINCER = PincerSpec(
    name="test_pincer",
    joints=(JointSpec("left_j0", -0.2, 1.2, 3.0, 50.0, 2000.0, 1.5),
            JointSpec("right_j0", -0.2, 1.2, 3.0, 50.0, 2000.0, 1.5)),
    fingers=("left", "right"),
    source="test hand",
    model="tests.robots.pincer",
)
_CONTACT = {"condim": 4, "friction": [1.0, 0.005, 0.0001]}


def build_own(spec: mujoco.MjSpec, rs: RobotSpec, parent: mujoco.MjsBody, pos, quat) -> mujoco.MjsBody:
    palm = parent.add_body(name="palm", pos=pos, quat=quat)
    palm.explicitinertial, palm.mass, palm.ipos, palm.inertia = True, 0.3, [0, 0, 0.02], [1e-4, 1e-4, 1e-4]
    add_geom_box(palm, "palm_box", [0, 0, 0.02], [0.03, 0.04, 0.02], [0.3, 0.3, 0.3, 1], _CONTACT)
    palm.add_site(name=rs.palm_site, pos=[0, 0, 0])
    for k, finger in enumerate(rs.hand.fingers):
        y = 0.03 if k == 0 else -0.03
        body = palm.add_body(name=f"{finger}_link", pos=[0, y, 0.04])
        body.explicitinertial, body.mass, body.ipos, body.inertia = True, 0.05, [0, 0, 0.03], [1e-5, 1e-5, 1e-5]
        joint = body.add_joint(type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1.0 if k == 0 else -1.0, 0, 0])
        set_joint_limits(joint, rs.hand.joints[k], {"armature": 0.001, "damping": 0.05}, gravcomp=False)
        add_geom_box(body, f"{finger}_box", [0, 0, 0.03], [0.008, 0.008, 0.03], [0.8, 0.8, 0.8, 1], _CONTACT)
        body.add_geom(name=rs.hand.fingertip_geoms[k], type=mujoco.mjtGeom.mjGEOM_SPHERE, pos=[0, 0, 0.06],
                      size=[0.01, 0, 0], condim=4, mass=0.0)
        body.add_site(name=rs.fingertip_sites[k], pos=[0, 0, 0.06])
    return palm


def own_masses() -> tuple[float, float]:
    return 0.4, 0.3
