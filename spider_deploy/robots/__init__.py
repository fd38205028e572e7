"""Robot specs (joint names, limits, CAN order) and the project's own MJCF models."""

from spider_deploy.robots.spec import (
    ALLEGRO_V4_RIGHT,
    FINGERS,
    FINGERTIP_SITES,
    FR3,
    PANDA,
    ArmSpec,
    HandSpec,
    JointSpec,
    MountTransform,
    RobotSpec,
    get_robot_spec,
    robot_names,
)

__all__ = [
    "ALLEGRO_V4_RIGHT",
    "FINGERS",
    "FINGERTIP_SITES",
    "FR3",
    "PANDA",
    "ArmSpec",
    "HandSpec",
    "JointSpec",
    "MountTransform",
    "RobotSpec",
    "get_robot_spec",
    "robot_names",
]

# The project's own MJCF models (imports MuJoCo; Pinocchio only when asked for).
from spider_deploy.robots.models import (  # noqa: E402
    FINGERTIP_GEOMS,
    kinematic_fidelity,
    load_model,
    model_identity,
    palm_pose_to_wrist_qpos,
    pinocchio_model,
    pinocchio_q_indices,
    robot_mjspec,
    wrist_qpos_to_palm_pose,
)

__all__ += [
    "FINGERTIP_GEOMS",
    "kinematic_fidelity",
    "load_model",
    "model_identity",
    "palm_pose_to_wrist_qpos",
    "pinocchio_model",
    "pinocchio_q_indices",
    "robot_mjspec",
    "wrist_qpos_to_palm_pose",
]
