"""The hardware of each registered hand and arm: its driver and its twin plant, by name.

The robot facts live in :mod:`spider_deploy.robots` (one folder per robot); this module
adds, under the same names, what moves them:

* a :class:`HandHardware` per hand: ``driver(interface, channel, config, clock)`` opens the
  real hand; ``twin(twin, dynamics=None, driver_config=None)`` puts the hand's emulated
  firmware (or plant) on the twin and returns the same driver talking to it, as
  ``(driver, firmware, close)``;
* an :class:`ArmHardware` per arm: ``robot(host, realtime)`` connects to the real arm's
  controller, ``twin(twin, robot_spec)`` serves the arm from the twin with the same calls,
  ``driver(backend, config)`` is the arm driver the streamer ticks, over either.

The drivers meet the interfaces :class:`Hand` and :class:`Arm` (what the streamer, the
session and calibration call). :func:`hardware.dry_run` and :func:`hardware.play` look
the robot's parts up here, so a new hand is its spec folder plus one
:func:`register_hand_hardware` (see ``docs/howto/add-a-hand.md``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from spider_deploy.errors import ConfigError

__all__ = [
    "Arm",
    "ArmHardware",
    "Hand",
    "HandHardware",
    "arm_hardware",
    "hand_hardware",
    "hardware_names",
    "register_arm_hardware",
    "register_hand_hardware",
]


@runtime_checkable
class Hand(Protocol):
    """A hand driver: connect (``open``), read (``state``), command (``set_target``: joint
    targets [rad] in the spec's order with optional velocity feed-forward [rad/s]), stop
    (``hold``: keep the measured pose; ``release``: no torque; ``close``: shut down, always
    safe), and the host loop's step (``spin_once``) with its ``fault`` (None while healthy).
    Calibration offsets go in through the driver's config."""

    @property
    def fault(self) -> Any: ...

    def open(self, timeout: float | None = None) -> Any: ...

    def spin_once(self, timeout: float = 0.0) -> int: ...

    def set_target(self, q: np.ndarray, qd_ff: np.ndarray | None = None) -> Any: ...

    def state(self) -> Any: ...

    def hold(self) -> None: ...

    def release(self) -> None: ...

    def close(self, raise_fault: bool = True) -> None: ...


@runtime_checkable
class Arm(Protocol):
    """An arm driver: connect (``open``), read (``read_idle`` before motion, ``read`` in the
    1 kHz loop), command (``start`` the joint-position motion from the measured state,
    ``write`` a target [rad]; ``finished=True`` ends the motion), stop (``close``: the
    motion ends and the robot holds), ``active`` while a motion runs. A context manager:
    leaving the ``with`` block closes it."""

    def __enter__(self) -> Arm: ...

    def __exit__(self, *exc: object) -> None: ...

    def open(self) -> Any: ...

    def read_idle(self) -> Any: ...

    def start(self) -> Any: ...

    def read(self) -> int: ...

    def write(self, q: np.ndarray, finished: bool = False) -> int: ...

    def close(self) -> None: ...

    @property
    def active(self) -> bool: ...


@dataclass(frozen=True)
class HandHardware:
    """How to drive hand ``name`` (a registered :class:`~spider_deploy.robots.spec.HandSpec`)."""

    name: str
    driver: Callable[..., Hand]  # (interface, channel, config, clock) -> the real hand's driver
    twin: Callable[..., tuple[Hand, Any, Callable[[], None]]]  # (twin, dynamics=, driver_config=)


@dataclass(frozen=True)
class ArmHardware:
    """How to drive arm ``name`` (a registered :class:`~spider_deploy.robots.spec.ArmSpec`)."""

    name: str
    robot: Callable[..., Any]  # (host, realtime) -> the real arm's controller connection
    twin: Callable[..., Any]  # (twin, robot_spec) -> the twin's server with the same calls
    driver: Callable[..., Arm]  # (backend, config or None) -> the arm driver


_HANDS: dict[str, HandHardware] = {}
_ARMS: dict[str, ArmHardware] = {}
_LOADED = False


def register_hand_hardware(hw: HandHardware) -> None:
    """Make the driver and twin of hand ``hw.name`` known (the spec must be registered)."""
    from spider_deploy.robots import registry

    registry.hand(hw.name)
    _HANDS[hw.name] = hw


def register_arm_hardware(hw: ArmHardware) -> None:
    """Make the driver and twin of arm ``hw.name`` known (the spec must be registered)."""
    from spider_deploy.robots import registry

    registry.arm(hw.name)
    _ARMS[hw.name] = hw


def _builtin() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    register_hand_hardware(HandHardware("allegro_v4_right", driver=_allegro_driver, twin=allegro_twin))
    for arm in ("panda", "fr3"):
        register_arm_hardware(ArmHardware(arm, robot=_libfranka_robot, twin=_franka_twin, driver=_franka_driver))


def hand_hardware(name: str) -> HandHardware:
    """The driver and twin of hand ``name``; unknown names list the valid ones."""
    _builtin()
    try:
        return _HANDS[name]
    except KeyError:
        raise ConfigError(f"no driver or twin for hand {name!r}; registered: {list(_HANDS)}") from None


def arm_hardware(name: str) -> ArmHardware:
    """The driver and twin of arm ``name``; unknown names list the valid ones."""
    _builtin()
    try:
        return _ARMS[name]
    except KeyError:
        raise ConfigError(f"no driver or twin for arm {name!r}; registered: {list(_ARMS)}") from None


def hardware_names() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(hands, arms) that have hardware registered."""
    _builtin()
    return tuple(_HANDS), tuple(_ARMS)


# --- Allegro v4: the real driver on CAN, the emulated firmware on a virtual bus ----------------


def _allegro_driver(interface: str, channel: str, config: Any, clock: Any) -> Hand:
    from hardware.allegro.config import AllegroDriverConfig
    from hardware.allegro.driver import AllegroDriver

    cfg = config or AllegroDriverConfig(interface=interface, channel=channel)
    return AllegroDriver(cfg, clock)


class _FirmwareDevice:
    """Runs the emulated Allegro firmware inside each twin step (before mj_step)."""

    def __init__(self, firmware: Any) -> None:
        self.firmware = firmware

    def pre_step(self, twin: Any) -> None:
        self.firmware.step(twin.dt)

    def post_step(self, twin: Any) -> None:
        pass


_channel_counter = [0]


def allegro_twin(twin: Any, *, dynamics: Any = None, driver_config: Any = None) -> tuple[Hand, Any, Callable[[], None]]:
    """The emulated Allegro firmware on the twin's hand joints + the real driver on a fresh
    virtual CAN channel. ``dynamics`` (a
    :class:`~spider_deploy.formats.twin_dynamics.TwinDynamics`): its hand servo fields
    (torque scale, gear friction, latency) set the firmware
    (:func:`hardware.twin.allegro_firmware.firmware_for`). Returns ``(driver, firmware,
    close)``; the streamer starts the driver (``begin()``, then spins it while the arm
    ticks the twin)."""
    import can

    from hardware.allegro.config import AllegroDriverConfig
    from hardware.allegro.driver import AllegroDriver
    from hardware.twin.allegro_firmware import AllegroFirmware, firmware_for
    from hardware.twin.hand_plant import MujocoHandPlant

    _channel_counter[0] += 1
    channel = f"spider-twin-{id(twin):x}-{_channel_counter[0]}"
    fw_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    plant = MujocoHandPlant(twin.model, twin.data, twin.hand_joint_names)
    fw_cfg, fw_faults = firmware_for(dynamics)
    firmware = AllegroFirmware(fw_bus, plant, twin.clock, fw_cfg, fw_faults)
    device = _FirmwareDevice(firmware)
    twin.add_device(device)
    cfg = driver_config or AllegroDriverConfig(interface="virtual", channel=channel)
    if cfg.channel != channel or cfg.interface != "virtual":
        cfg = dataclasses.replace(cfg, interface="virtual", channel=channel)
    driver = AllegroDriver(cfg, twin.clock)

    def close() -> None:
        try:
            driver.close(raise_fault=False)
        finally:
            twin.remove_device(device)
            fw_bus.shutdown()

    return driver, firmware, close


# --- Franka: pylibfranka on the robot, the twin's server with the same calls ------------------


def _libfranka_robot(host: str, realtime: str = "enforce") -> Any:
    from hardware.franka.libfranka_backend import LibfrankaRobot

    return LibfrankaRobot(host, realtime=realtime)


def _franka_twin(twin: Any, robot: Any) -> Any:
    from hardware.twin.franka_server import TwinFrankaServer

    return TwinFrankaServer(twin, flange_site=robot.flange_site)


def _franka_driver(backend: Any, config: Any = None) -> Arm:
    from hardware.franka.driver import FrankaArm, FrankaArmConfig

    return FrankaArm(backend, config or FrankaArmConfig())
