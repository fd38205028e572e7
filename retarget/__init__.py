"""Demo → episode: kinematic reference (IK), SPIDER physics optimization, evaluation.

The face the commands call (names load lazily, so ``import retarget`` stays cheap):

* :func:`retarget_to_files` -- a demo file → episode, kinematic reference, placement and
  report files (:mod:`retarget.files`); :func:`retarget_group_to_files` -- the same for
  several demos whose physics stages share MuJoCo Warp launches (:mod:`retarget.group`);
* :func:`retarget` -- a loaded demo → :class:`RetargetOutput` in memory
  (:mod:`retarget.pipeline`), configured by :class:`PipelineConfig`;
* :data:`PRESETS` -- the optimizer presets by name (:mod:`retarget.config`);
* :func:`load_twin_centre` -- a twin-dynamics file as the centre of the run's world
  (:class:`TwinCentre`, ``PipelineConfig.twin_dynamics``; :mod:`retarget.twin_centre`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from retarget.config import PRESETS
    from retarget.files import (
        RetargetFiles,
        load_demo_arg,
        retarget_group_to_files,
        retarget_to_files,
    )
    from retarget.pipeline import PipelineConfig, RetargetOutput, retarget
    from retarget.twin_centre import TwinCentre, load_twin_centre

_FACE = {
    "RetargetFiles": "retarget.files",
    "load_demo_arg": "retarget.files",
    "retarget_to_files": "retarget.files",
    "retarget_group_to_files": "retarget.files",
    "PipelineConfig": "retarget.pipeline",
    "RetargetOutput": "retarget.pipeline",
    "retarget": "retarget.pipeline",
    "PRESETS": "retarget.config",
    "TwinCentre": "retarget.twin_centre",
    "load_twin_centre": "retarget.twin_centre",
}

__all__ = [
    "PRESETS",
    "PipelineConfig",
    "RetargetFiles",
    "RetargetOutput",
    "TwinCentre",
    "load_demo_arg",
    "load_twin_centre",
    "retarget",
    "retarget_group_to_files",
    "retarget_to_files",
]


def __getattr__(name: str) -> Any:
    mod = _FACE.get(name)
    if mod is None:
        raise AttributeError(f"module 'retarget' has no attribute {name!r}")
    return getattr(importlib.import_module(mod), name)


def __dir__() -> list[str]:
    return __all__
