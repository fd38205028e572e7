"""Rerun recordings, blueprints, PNG reports and progress bars for every stage.

Modules (import the one you need; names below are also reachable lazily from here):

* :mod:`~spider_deploy.viz.rr_util` -- recording setup (file / spawn / connect),
  timelines, entity layout, blueprints;
* :mod:`~spider_deploy.viz.scene_log` -- MuJoCo geometry as static entities + body poses;
* :mod:`~spider_deploy.viz.demo_log`, :mod:`~spider_deploy.viz.retarget_log`,
  :mod:`~spider_deploy.viz.exec_log` -- one logger per stage (the execution's entities
  and a saved execution log: :mod:`~spider_deploy.viz.exec_columns`);
* :mod:`~spider_deploy.viz.reports` -- PNG figures and rich tables;
* :mod:`~spider_deploy.viz.progress` -- the progress helper every long step uses;
* :mod:`~spider_deploy.viz.rrd_read` -- read a written ``.rrd`` back (tests, ``view --summary``);
* :mod:`~spider_deploy.viz.recordings` -- a demo, episode or log file → ``.rrd``.

Importing this package is cheap: rerun, mujoco and matplotlib load only with the module
that needs them.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "RecordingTarget": "rr_util", "open_recording": "rr_util", "close_recording": "rr_util",
    "make_blueprint": "rr_util", "add_recording_args": "rr_util", "target_from_args": "rr_util",
    "rr_quaternion": "rr_util",
    "SceneLogger": "scene_log",
    "log_demo": "demo_log",
    "RetargetRecorder": "retarget_log", "log_episode": "retarget_log",
    "ExecutionRerunLogger": "exec_log", "log_execlog": "exec_columns",
    "retarget_figure": "reports", "execution_figure": "reports", "execlog_figure": "reports",
    "tracking_stats": "reports", "tracking_table": "reports", "metrics_table": "reports",
    "ablation_table": "reports", "print_tables": "reports",
    "progress": "progress", "track": "progress",
    "read_rrd": "rrd_read", "read_column": "rrd_read",
    "build_recording": "recordings", "detect_kind": "recordings",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'spider_deploy.viz' has no attribute {name!r}")
    return getattr(importlib.import_module(f"spider_deploy.viz.{mod}"), name)


def __dir__() -> list[str]:
    return __all__
