"""Measurements → calibration files: world frame, mount offsets, twin identification.

The face the commands (and the other stages' owners) call:

* :func:`fit_table_frame`, :func:`register_table`, :func:`record_marks` -- the table frame
  from marks (file or interactive, through the Franka driver);
* :class:`ArmProbe`, :class:`ToolKinematics`, :func:`tool_for` -- a tool point read and
  jogged through the driver;
* :class:`TwinRig` -- the twin as the robot a calibration measures.

Reads the robot through :mod:`hardware`'s drivers and simulates with its twin; never
imports :mod:`retarget`.
"""

from __future__ import annotations

import importlib
from typing import Any

_FACE = {
    "DegenerateMarksError": "calibration.frames",
    "Mark": "calibration.frames",
    "TableFit": "calibration.frames",
    "TableFitConfig": "calibration.frames",
    "fit_table_frame": "calibration.frames",
    "marks_from_dict": "calibration.frames",
    "register_table": "calibration.table",
    "record_marks": "calibration.table",
    "table_calibration": "calibration.table",
    "SessionAborted": "calibration.table",
    "ArmProbe": "calibration.probe",
    "JogConfig": "calibration.probe",
    "Tool": "calibration.probe",
    "ToolKinematics": "calibration.probe",
    "tool_for": "calibration.probe",
    "TwinRig": "calibration.rig",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    mod = _FACE.get(name)
    if mod is None:
        raise AttributeError(f"module 'calibration' has no attribute {name!r}")
    return getattr(importlib.import_module(mod), name)


def __dir__() -> list[str]:
    return __all__
