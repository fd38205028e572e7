"""Allegro Hand v4 over CAN: protocol codec, driver with the host position loop.

* :mod:`hardware.allegro.protocol`: encode/decode every v4 message.
* :mod:`hardware.allegro.config`: :class:`AllegroDriverConfig`.
* :mod:`hardware.allegro.driver`: :class:`AllegroDriver` (start-up, 333 Hz host loop,
  monitoring, watchdog, shutdown, CAN log); it re-exports the two below.
* :mod:`hardware.allegro.records`: its status codes, faults and records (:class:`HandState` ...).
* :mod:`hardware.allegro.bus`: :func:`open_bus`, the CAN log's channel, the driver's end of the
  bus (``FrameLink``), :func:`read_hand_info`.
* the driver's parts: :mod:`hardware.allegro.position` (position pipeline, torque law),
  :mod:`hardware.allegro.monitor` (fault rules, the hand's reports), :mod:`hardware.allegro.startup`
  (listening, identifying, the start-up's faults).
* :mod:`hardware.allegro.gravity`: gravity compensation torques for a hand orientation.
"""

from hardware.allegro import protocol
from hardware.allegro.config import AllegroDriverConfig, parse_can_arg
from hardware.allegro.driver import (
    AllegroBusError,
    AllegroDriver,
    AllegroFault,
    AllegroTimeout,
    BusOccupiedError,
    DriverPhase,
    DriverStats,
    FaultReason,
    HandInfo,
    HandState,
    SpinStatus,
    open_bus,
    read_hand_info,
)
from hardware.allegro.gravity import GravityModel, MujocoGravityModel

__all__ = [
    "AllegroBusError",
    "AllegroDriver",
    "AllegroDriverConfig",
    "AllegroFault",
    "AllegroTimeout",
    "BusOccupiedError",
    "DriverPhase",
    "DriverStats",
    "FaultReason",
    "GravityModel",
    "HandInfo",
    "HandState",
    "MujocoGravityModel",
    "SpinStatus",
    "open_bus",
    "parse_can_arg",
    "protocol",
    "read_hand_info",
]
