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
