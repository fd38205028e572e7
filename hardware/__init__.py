"""Episode → motion: Allegro CAN driver, Franka driver, the MuJoCo twin, streaming, safety.

The face the commands call (names load lazily, so ``import hardware`` stays cheap and the
driver subpackages load without the streamer):

* :func:`preflight` + :class:`PreflightConfig` -- every limit checked before anything moves;
  :func:`preflight_config_for` -- the checks that match a stream's settings;
* :func:`dry_run` -- the episode on the MuJoCo twin through the real drivers;
* :func:`run_perturbed` + :class:`PerturbationDistribution` -- the episode on K twins whose
  dynamics are drawn wider than the optimizer's variations; :func:`demo_object_track` --
  the demo's object (from the kinematic reference) a dry-run compares the twin's with;
* :func:`play` -- the episode on the real Franka + Allegro;
* :class:`StreamConfig`, :func:`parse_fault_spec` -- the streamer's settings, injected faults;
* :class:`LogSinkFactory`, :class:`ExecLogSink` -- how a caller gives the run its own
  execution log sink (the commands: one that records to Rerun while the run goes on).

Modules: ``safety`` (pre-flight, faults), ``session`` (dry-run, play), ``perturb`` (perturbed
twins), ``object_track`` (the twin's object against the plan's and the demo's), ``streamer`` (the
1 kHz loop), ``filters`` (ruckig), ``stream_types`` (settings, result, ports), ``allegro/``,
``franka/``, ``twin/``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hardware.object_track import demo_object_track
    from hardware.perturb import PerturbationDistribution, PerturbedRuns, run_perturbed
    from hardware.safety import PreflightConfig, PreflightReport, parse_fault_spec, preflight
    from hardware.session import DryRunResult, dry_run, play, preflight_config_for
    from hardware.stream_types import ExecLogSink, LogSinkFactory, StreamConfig, StreamResult

_FACE = {
    "demo_object_track": "hardware.object_track",
    "PerturbationDistribution": "hardware.perturb",
    "PerturbedRuns": "hardware.perturb",
    "run_perturbed": "hardware.perturb",
    "PreflightConfig": "hardware.safety",
    "PreflightReport": "hardware.safety",
    "parse_fault_spec": "hardware.safety",
    "preflight": "hardware.safety",
    "DryRunResult": "hardware.session",
    "dry_run": "hardware.session",
    "play": "hardware.session",
    "preflight_config_for": "hardware.session",
    "ExecLogSink": "hardware.stream_types",
    "LogSinkFactory": "hardware.stream_types",
    "StreamConfig": "hardware.stream_types",
    "StreamResult": "hardware.stream_types",
}

__all__ = [
    "DryRunResult",
    "ExecLogSink",
    "LogSinkFactory",
    "PerturbationDistribution",
    "PerturbedRuns",
    "PreflightConfig",
    "PreflightReport",
    "StreamConfig",
    "StreamResult",
    "demo_object_track",
    "dry_run",
    "parse_fault_spec",
    "play",
    "preflight",
    "preflight_config_for",
    "run_perturbed",
]


def __getattr__(name: str) -> Any:
    mod = _FACE.get(name)
    if mod is None:
        raise AttributeError(f"module 'hardware' has no attribute {name!r}")
    return getattr(importlib.import_module(mod), name)


def __dir__() -> list[str]:
    return __all__
