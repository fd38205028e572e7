"""Execution log: what the streamer commanded and measured, written incrementally.

This module is the format's public face (with :mod:`spider_deploy.formats`): it
re-exports the public names of its three parts:

* :mod:`~spider_deploy.formats.execlog_records` — :class:`ExecLogHeader`, :class:`ExecLog`
  and their checks, the limits, the playback's time line (:func:`playback_times`,
  :func:`run_speed`), :func:`parts_dir`;
* :mod:`~spider_deploy.formats.execlog_read` — :func:`load_execlog` (a consolidated file,
  or — after a crash — the parts directory, ``complete=False``), :func:`log_path_of`;
* :mod:`~spider_deploy.formats.execlog_writer` — :class:`ExecLogWriter` (incremental,
  crash-tolerant, on a private I/O thread; a full disk: :class:`ExecLogDiskFull`) and
  :func:`recover_execlog` (a parts directory into the final file).

Consolidated file (``format == "spider-deploy/execlog/1"``), N ticks, E events:

===================== ========== ==============================================================
key                   shape      meaning
===================== ========== ==============================================================
``episode_hash``      ()         :attr:`Episode.content_hash` of the episode executed
``robot_name``        ()         robot spec name; ``model_name``/``model_sha256`` its model
``mode``              ()         ``"dry-run"`` or ``"play"``
``start_wall_time``   ()         [s] Unix time when the log was opened
``tick_dt``           ()         [s] nominal tick period
``config``            ()         JSON object: streamer settings (speed scale, limits, ...)
``arm_joint_names``   (na,)      columns of ``arm_q_*`` (may be empty)
``hand_joint_names``  (nh,)      columns of ``hand_q_*``
``t``                 (N,)       [s] tick time on the executor's clock, strictly increasing
``arm_q_cmd/_meas``   (N, na)    [rad] commanded / measured arm joint positions
``hand_q_cmd/_meas``  (N, nh)    [rad] commanded / measured hand joint positions
``object_pose_twin``  (N, 7)     only if ``has_object_pose``: twin object pose ``xyz + wxyz``
``compute_s``         (N,)       [s] compute time of the tick
``overrun``           (N,)       bool: the tick missed its deadline
``event_t``           (E,)       [s] event times; ``event_level``/``event_source``/``event_text`` (E,)
``complete``          ()         bool: closed normally (False: recovered after a crash)
===================== ========== ==============================================================

**Limits** (from the headers before any array is loaded, and on every :class:`ExecLog`):
at most :data:`MAX_TICKS` = 4 000 000 ticks (over an hour at 1 kHz), 16 arm and 32 hand
joints, :data:`MAX_EVENTS` = 1 000 000 events and :data:`MAX_CHUNKS` = 100 000 chunks in
a parts directory; ``tick_dt`` in [10 µs, 1 s].
"""

from spider_deploy.formats.execlog_read import load_execlog, log_path_of
from spider_deploy.formats.execlog_records import (
    EVENT_LEVELS,
    EXEC_MODES,
    EXECLOG_FORMAT,
    LIMITS,
    MAX_CHUNKS,
    MAX_EVENTS,
    MAX_TICK_DT,
    MAX_TICKS,
    MIN_TICK_DT,
    PAUSE_EVENT,
    PLAY_EVENT,
    RESUME_EVENT,
    ExecLog,
    ExecLogHeader,
    parts_dir,
    playback_times,
    run_speed,
)
from spider_deploy.formats.execlog_writer import ExecLogDiskFull, ExecLogWriter, recover_execlog

__all__ = [
    "EVENT_LEVELS",
    "EXECLOG_FORMAT",
    "LIMITS",
    "MAX_CHUNKS",
    "MAX_EVENTS",
    "MAX_TICKS",
    "MAX_TICK_DT",
    "MIN_TICK_DT",
    "PAUSE_EVENT",
    "PLAY_EVENT",
    "RESUME_EVENT",
    "EXEC_MODES",
    "ExecLog",
    "ExecLogDiskFull",
    "ExecLogHeader",
    "ExecLogWriter",
    "load_execlog",
    "log_path_of",
    "parts_dir",
    "playback_times",
    "recover_execlog",
    "run_speed",
]
