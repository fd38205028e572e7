"""Robots: the spec types, the registry of robots by name, and the project's own MJCF models.

* :mod:`~spider_deploy.robots.spec` -- :class:`JointSpec`, :class:`ArmSpec`,
  :class:`HandSpec`, :class:`RobotSpec`, :class:`MountTransform`;
* :mod:`~spider_deploy.robots.registry` -- hands, arms and robots by name;
* one folder per robot with its facts and MJCF builder: :mod:`~spider_deploy.robots.allegro`
  (Allegro v4 right), :mod:`~spider_deploy.robots.franka` (Panda, FR3);
* :mod:`~spider_deploy.robots.models` -- a registered robot as MJCF / MjModel / Pinocchio
  model, its identity hash (imports MuJoCo; names below load it lazily).
"""

from __future__ import annotations

import importlib
from typing import Any

from spider_deploy.robots.registry import get_robot_spec, robot_names
from spider_deploy.robots.spec import (
    VIRTUAL_WRIST,
    ArmSpec,
    HandSpec,
    JointSpec,
    MountTransform,
    RobotSpec,
)

_LAZY = {
    "kinematic_fidelity": "spider_deploy.robots.fidelity",
    "load_model": "spider_deploy.robots.models",
    "model_identity": "spider_deploy.robots.models",
    "palm_pose_to_wrist_qpos": "spider_deploy.robots.models",
    "pinocchio_model": "spider_deploy.robots.models",
    "pinocchio_q_indices": "spider_deploy.robots.models",
    "robot_mjspec": "spider_deploy.robots.models",
    "wrist_qpos_to_palm_pose": "spider_deploy.robots.models",
}

__all__ = [
    "VIRTUAL_WRIST",
    "ArmSpec",
    "HandSpec",
    "JointSpec",
    "MountTransform",
    "RobotSpec",
    "get_robot_spec",
    "kinematic_fidelity",
    "load_model",
    "model_identity",
    "palm_pose_to_wrist_qpos",
    "pinocchio_model",
    "pinocchio_q_indices",
    "robot_mjspec",
    "robot_names",
    "wrist_qpos_to_palm_pose",
]


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'spider_deploy.robots' has no attribute {name!r}")
    return getattr(importlib.import_module(mod), name)
