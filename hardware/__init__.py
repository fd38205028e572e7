"""Episode → motion: Allegro CAN driver, Franka driver, the MuJoCo twin, streaming, safety.

The face the commands call (names load lazily, so ``import hardware`` stays cheap and the
driver subpackages load without the streamer):

* :func:`preflight` + :class:`PreflightConfig` -- every limit checked before anything moves;
* :func:`dry_run` -- the episode on the MuJoCo twin through the real drivers;
* :func:`play` -- the episode on the real Franka + Allegro;
* :class:`StreamConfig`, :func:`parse_fault_spec` -- the streamer's settings, injected faults.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hardware.safety import PreflightConfig, PreflightReport, parse_fault_spec, preflight
    from hardware.session import DryRunResult, dry_run, play
    from hardware.stream_types import StreamConfig, StreamResult

_FACE = {
    "PreflightConfig": "hardware.safety",
    "PreflightReport": "hardware.safety",
    "parse_fault_spec": "hardware.safety",
    "preflight": "hardware.safety",
    "DryRunResult": "hardware.session",
    "StreamConfig": "hardware.stream_types",
    "StreamResult": "hardware.stream_types",
    "dry_run": "hardware.session",
    "play": "hardware.session",
}

__all__ = [
    "DryRunResult",
    "PreflightConfig",
    "PreflightReport",
    "StreamConfig",
    "StreamResult",
    "dry_run",
    "parse_fault_spec",
    "play",
    "preflight",
]


def __getattr__(name: str) -> Any:
    mod = _FACE.get(name)
    if mod is None:
        raise AttributeError(f"module 'hardware' has no attribute {name!r}")
    return getattr(importlib.import_module(mod), name)


def __dir__() -> list[str]:
    return __all__
