"""Small MJCF-building helpers shared by the robot folders' model builders."""

from __future__ import annotations

import functools
import json
import pathlib
from typing import Any

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.robots.spec import JointSpec

__all__ = ["add_geom_box", "new_spec", "read_asset", "set_joint_limits", "snap"]


@functools.cache
def read_asset(path: pathlib.Path) -> dict[str, Any]:
    """A robot's JSON model data (link offsets, inertias, collision primitives)."""
    try:
        return json.loads(pathlib.Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"robot asset {path} unreadable: {err}") from err


def snap(v: Any) -> list[float]:
    """Round away float noise (cos 90° = 6e-17) so the XML stays readable and stable."""
    a = np.asarray(v, dtype=float)
    a = np.where(np.abs(a) < 1e-12, 0.0, a)
    return [float(x) for x in a.ravel()]


def new_spec(name: str, timestep: float) -> mujoco.MjSpec:
    """An empty spec in radians with autolimits, ``timestep`` [s], implicitfast."""
    spec = mujoco.MjSpec()
    spec.modelname = name
    spec.compiler.degree = False  # every angle here is in radians
    spec.compiler.autolimits = True
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    return spec


def set_joint_limits(joint: mujoco.MjsJoint, js: JointSpec, dyn: dict[str, float], gravcomp: bool) -> None:
    """Name, range and torque limit from the spec; armature, damping, frictionloss from ``dyn``."""
    joint.name = js.name
    joint.range = [js.lower, js.upper]
    joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    joint.actfrcrange = [-js.torque, js.torque]
    joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
    joint.actgravcomp = gravcomp
    joint.armature = dyn["armature"]
    joint.damping = [dyn["damping"], 0.0, 0.0]  # MuJoCo 4: linear term + polynomial terms
    joint.frictionloss = dyn.get("frictionloss", 0.0)


def add_geom_box(body: mujoco.MjsBody, name: str, center: Any, half: Any, rgba: list[float],
                 contact: dict[str, Any]) -> None:
    """A massless collision box (``center``, ``half`` sizes [m]) with ``contact``'s condim/friction."""
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=snap(center), size=snap(half),
                  rgba=rgba, condim=contact["condim"], friction=contact["friction"], mass=0.0)
