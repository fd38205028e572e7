"""The robots the project knows, by name: hands, arms and the robots made of them.

One folder per robot holds its facts (:mod:`spider_deploy.robots.allegro`,
:mod:`spider_deploy.robots.franka`): a :class:`~spider_deploy.robots.spec.HandSpec` or
:class:`~spider_deploy.robots.spec.ArmSpec` whose ``model`` names the module that builds
its MJCF. That module provides, for a hand::

    build_own(spec, robot, parent, pos, quat) -> palm body   # own MJCF under ``parent``
    own_masses() -> (hand mass [kg], palm mass [kg])
    build_menagerie(robot) -> (hand MjSpec, name prefix)     # optional reference build

and for an arm::

    build_own(spec, arm) -> last link (with site ``flange``)
    mount_frame(mount) -> (pos, quat) of the hand base frame in the last link
    servo_gains(arm) -> [(kp, kv, force limit)] per joint
    add_excludes(spec, arm)
    build_menagerie(robot, timestep, mount) -> (MjSpec, frame for the hand)   # optional

The hardware side registers the drivers and twin plants of the same names
(:mod:`hardware.robots`). ``docs/howto/add-a-hand.md`` and ``add-an-arm.md`` list the files
to touch. Robots register when their folder is imported; the built-in ones load on the
first lookup.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from spider_deploy.errors import ConfigError
from spider_deploy.robots.spec import VIRTUAL_WRIST, ArmSpec, HandSpec, RobotSpec

__all__ = [
    "arm",
    "arm_names",
    "hand",
    "hand_names",
    "model_module",
    "register_arm",
    "register_hand",
    "get_robot_spec",
    "register_robot",
    "robot_names",
]

_HANDS: dict[str, HandSpec] = {}
_ARMS: dict[str, ArmSpec] = {}
_ROBOTS: dict[str, RobotSpec] = {}
_LOADED = False


def _builtin() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT
    from spider_deploy.robots.franka import FR3, PANDA

    register_hand(ALLEGRO_V4_RIGHT)
    register_arm(PANDA)
    register_arm(FR3)
    register_robot(RobotSpec(name="franka_allegro", arm=PANDA, hand=ALLEGRO_V4_RIGHT))
    register_robot(RobotSpec(name="fr3_allegro", arm=FR3, hand=ALLEGRO_V4_RIGHT))
    register_robot(RobotSpec(name="allegro_floating", hand=ALLEGRO_V4_RIGHT, wrist_joints=VIRTUAL_WRIST,
                             flange_site=None))


def _add(table: dict, kind: str, name: str, value: object) -> None:
    old = table.get(name)
    if old is not None and old != value:
        raise ConfigError(f"{kind} {name!r} is registered already, with other facts")
    table[name] = value


def register_hand(spec: HandSpec) -> None:
    """Make the hand ``spec.name`` known (its ``model`` module must exist)."""
    if not spec.model:
        raise ConfigError(f"hand {spec.name}: its spec names no model module")
    _add(_HANDS, "hand", spec.name, spec)


def register_arm(spec: ArmSpec) -> None:
    """Make the arm ``spec.name`` known (its ``model`` module must exist)."""
    if not spec.model:
        raise ConfigError(f"arm {spec.name}: its spec names no model module")
    _add(_ARMS, "arm", spec.name, spec)


def register_robot(spec: RobotSpec) -> None:
    """Make the robot ``spec.name`` known; its hand and arm are registered with it."""
    register_hand(spec.hand)
    if spec.arm is not None:
        register_arm(spec.arm)
    if spec.arm is None and not spec.wrist_joints:
        raise ConfigError(f"robot {spec.name}: a hand needs an arm or a virtual wrist")
    _add(_ROBOTS, "robot", spec.name, spec)


def _get(table: dict, kind: str, name: str):
    _builtin()
    try:
        return table[name]
    except KeyError:
        raise ConfigError(f"unknown {kind} {name!r}; valid: {list(table)}") from None


def get_robot_spec(name: str) -> RobotSpec:
    """The registered robot ``name``; unknown names list the valid ones."""
    return _get(_ROBOTS, "robot", name)


def hand(name: str) -> HandSpec:
    return _get(_HANDS, "hand", name)


def arm(name: str) -> ArmSpec:
    return _get(_ARMS, "arm", name)


def robot_names() -> tuple[str, ...]:
    _builtin()
    return tuple(_ROBOTS)


def hand_names() -> tuple[str, ...]:
    _builtin()
    return tuple(_HANDS)


def arm_names() -> tuple[str, ...]:
    _builtin()
    return tuple(_ARMS)


def model_module(spec: HandSpec | ArmSpec) -> ModuleType:
    """The module that builds ``spec``'s MJCF (see the module docstring)."""
    try:
        return importlib.import_module(spec.model)
    except ImportError as err:
        raise ConfigError(f"{spec.name}: model module {spec.model!r} cannot be imported ({err})") from err
