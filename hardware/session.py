"""Dry-run and play: an episode through the streamer, on the MuJoCo twin or the real robot.

:func:`dry_run` builds the twin and serves the robot's arm and hand from it (the twin
plants of :mod:`hardware.robots`: for the Franka the server with pylibfranka's calls, for
the Allegro its emulated firmware on a virtual CAN bus), :func:`play` connects to the
real arm and hand (:mod:`hardware.robots`' drivers: pylibfranka, CAN); both refuse to move an episode that fails its pre-flight
checks (:func:`preflight_config_for`: the checks that match a stream's settings), open the
execution log, run the :class:`~hardware.streamer.Streamer` and always close the drivers
and the log.

Execution log: every tick goes to :class:`~spider_deploy.formats.execlog.ExecLogWriter`
(commanded / measured arm and hand joints, twin object pose in a dry-run, compute time,
overrun); phases, faults and the stop reason are events. The writer hands blocks to its
I/O thread every 0.5 s and is always closed. The caller may pass its own sink instead
(``log_sink=``, a :class:`~hardware.stream_types.LogSinkFactory`): the commands pass
:class:`spider_deploy.viz.exec_log.LiveRecording`, which also records the run to Rerun while
it goes on (an ``.rrd`` file and/or a live viewer; off the control thread: what its worker
cannot keep up with is dropped from the recording and counted, never from the execution
log).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from hardware.stream_types import ARM_DT, ExecLogSink, LogSinkFactory, StreamConfig, StreamResult
from hardware.streamer import Streamer
from spider_deploy.errors import ConfigError, SafetyError
from spider_deploy.robots.spec import RobotSpec

if TYPE_CHECKING:
    import mujoco

    from hardware.franka.driver import (
        FrankaArm,  # the streamer is Franka-shaped (docs/howto/add-an-arm.md)
    )
    from hardware.safety import PreflightConfig, PreflightReport
    from spider_deploy.formats.episode import Episode
    from spider_deploy.formats.execlog import ExecLogHeader, ExecLogWriter
    from spider_deploy.formats.twin_dynamics import TwinDynamics
    from spider_deploy.robots.spec import MountTransform

__all__ = [
    "STREAM_PREFLIGHT_FIELDS",
    "DryRunResult",
    "dry_run",
    "episode_object_mass",
    "episode_twin_model",
    "episode_streamer_args",
    "execlog_writer",
    "play",
    "preflight_config_for",
]


def episode_streamer_args(episode: Episode) -> dict[str, Any]:
    """The :class:`Streamer` arguments taken from an Episode (targets, names, timing)."""
    q_exp = getattr(episode, "q_expected", None)
    return dict(q_ref=np.asarray(episode.q), joint_names=tuple(episode.joint_names), dt=float(episode.dt),
                t0=float(episode.times[0]), qd0=np.asarray(episode.qd[0]), qd1=np.asarray(episode.qd[-1]),
                q_expected=None if q_exp is None else np.asarray(q_exp))


def _log_header(episode: Episode, robot: RobotSpec, mode: str, config: StreamConfig,
                has_object: bool) -> ExecLogHeader:
    from spider_deploy.formats.execlog import ExecLogHeader

    return ExecLogHeader(
        episode_hash=episode.content_hash, robot_name=robot.name, model=episode.model, mode=mode,
        arm_joint_names=robot.arm.joint_names if robot.arm else (), hand_joint_names=robot.hand.joint_names,
        start_wall_time=time.time(), tick_dt=ARM_DT, has_object_pose=has_object,
        config=json.dumps(dataclasses.asdict(config)),
    )


def execlog_writer(path: str, header: ExecLogHeader, *, overwrite: bool, episode: Episode | None = None,
                   model: mujoco.MjModel | None = None) -> ExecLogWriter:
    """The default :class:`~hardware.stream_types.LogSinkFactory`: the execution log alone
    (an :class:`~spider_deploy.formats.execlog.ExecLogWriter`)."""
    from spider_deploy.formats.execlog import ExecLogWriter

    return ExecLogWriter(path, header, overwrite=overwrite)


def _close_log(log: ExecLogSink | None, exc: BaseException | None) -> tuple[dict[str, Any], str | None]:
    """Close the streamer's log (``exc``: the exception that ended the run). Returns the
    counters of a sink that recorded the run elsewhere too (its ``rerun_stats``; {}
    otherwise) and why closing failed (None when it did not): a full disk or an unwritable
    folder must not lose the run's result once the robot has stopped — what the writer had
    written stays on disk (its parts folder, :func:`~spider_deploy.formats.execlog.load_execlog`)."""
    if log is None:
        return {}, None
    error = None
    try:
        log.close(exc)
    except Exception as err:
        error = f"the execution log could not be closed: {type(err).__name__}: {err}"
    st = getattr(log, "rerun_stats", None)
    if st is None:
        return {}, error
    return (dataclasses.asdict(st) if dataclasses.is_dataclass(st) and not isinstance(st, type) else dict(st)), error


#: the pre-flight settings that a stream's settings fix (:func:`preflight_config_for`)
STREAM_PREFLIGHT_FIELDS = ("speed", "smoothing_s", "limit_fraction", "hand_period_s")


def preflight_config_for(config: StreamConfig, **overrides: Any) -> PreflightConfig:
    """The pre-flight settings that check an episode for a stream with ``config`` (the one
    place they are mapped): its speed, smoothing, limit fraction and hand period
    (:data:`STREAM_PREFLIGHT_FIELDS`); ``overrides``: the checks' own settings (margins,
    tolerances, ``check_model_identity`` ...), never those four."""
    from hardware.safety import PreflightConfig

    fixed = sorted(set(overrides) & set(STREAM_PREFLIGHT_FIELDS))
    if fixed:
        raise ConfigError(f"preflight_config_for: {fixed} follow the stream's settings (StreamConfig), "
                          "they cannot be overridden")
    return PreflightConfig(speed=config.speed, smoothing_s=config.smoothing_s, limit_fraction=config.limit_fraction,
                           hand_period_s=ARM_DT * config.hand_period_ticks, **overrides)


def _require_preflight(episode: Episode, robot: RobotSpec, config: StreamConfig,
                       preflight_config: PreflightConfig | None, report: PreflightReport | None) -> PreflightReport:
    """The passing pre-flight report that lets ``episode`` move on ``robot`` with the stream
    settings ``config``: ``report`` when given (the checks the caller ran and showed), else
    the checks run now with ``preflight_config`` (default :func:`preflight_config_for`).

    Raises :class:`~spider_deploy.errors.SafetyError` (nothing has moved) when the checks
    fail, when ``report`` is of another episode or robot, or when the checks are (or were)
    of other stream settings than ``config``'s."""
    from hardware.safety import preflight

    want = preflight_config_for(config)
    if report is not None:
        why = []
        if report.episode_hash != episode.content_hash:
            why.append(f"it is of episode {report.episode_hash[:12] or '(none)'}…, not of this one "
                       f"({episode.content_hash[:12]}…)")
        if report.summary.get("robot") != robot.name:
            why.append(f"it is for robot {report.summary.get('robot')!r}, not {robot.name!r}")
        if report.config is None:
            why.append("it does not say its settings")
        elif preflight_config is not None and report.config != preflight_config:
            why.append("its settings are not preflight_config")
        if why:
            raise SafetyError("the pre-flight report given is not this run's: " + "; ".join(why) + "; nothing moved")
    cfg = report.config if report is not None and report.config is not None else (preflight_config or want)
    other = [f"{f} {getattr(cfg, f)} (the stream's: {getattr(want, f)})" for f in STREAM_PREFLIGHT_FIELDS
             if getattr(cfg, f) != getattr(want, f)]
    if other:
        raise SafetyError("the pre-flight checks are of other stream settings than the run's: " + ", ".join(other)
                          + "; nothing moved")
    if report is None:
        report = preflight(episode, robot, config=cfg)
    if not report.ok:
        raise SafetyError("the episode fails its pre-flight checks; nothing moved.\n" + report.to_text())
    return report


def episode_object_mass(episode: Episode) -> float | None:
    """The object mass [kg] the episode was retargeted with (``metrics.scene.object_mass_kg``),
    or None when the episode does not record it."""
    try:
        m = episode.metrics_data.get("scene", {}).get("object_mass_kg")
    except (AttributeError, ValueError):
        return None
    return float(m) if isinstance(m, (int, float)) and m > 0 else None


def episode_twin_model(episode: Episode, *, object_pose: np.ndarray | None = None,
                       mount: MountTransform | None = None) -> mujoco.MjModel:
    """The twin's scene of ``episode`` (:func:`hardware.twin.twin.build_twin_model`): its robot,
    table, object mesh and mass, the object at ``object_pose`` (7,) (default the episode's
    first pose), the hand on ``mount`` (a calibration's
    :class:`~spider_deploy.robots.spec.MountTransform`; None: the spec's)."""
    from hardware.twin.twin import build_twin_model

    pose = np.asarray(episode.object_pose[0] if object_pose is None else object_pose, dtype=float)
    return build_twin_model(episode.robot_name, table_height=float(episode.table_height), object_pose=pose,
                            object_vertices=episode.object_mesh_vertices, object_faces=episode.object_mesh_faces,
                            object_mass=episode_object_mass(episode), mount=mount)


@dataclass
class DryRunResult:
    """A dry-run: the stream's result plus what the twin did with the object.

    ``object_pos_err_final_m`` [m]: the object where the run ended against the PLAN's
    object at the same episode time, ``object_err_episode_s`` [s from the episode's start]:
    the episode's end for a completed run, the stop's time for a stopped one.
    ``twin_vs_plan`` / ``twin_vs_demo``: :func:`hardware.object_track.compare_object_track`
    of the twin's object over the played span against the plan's object and against the
    demo's (None when the run was not given the demo's object trajectory).
    ``object_track_times`` (M,) [s] / ``object_track_poses`` (M, 7): the twin's object every
    10 ms of episode time (not in the report)."""

    stream: StreamResult
    object_pos_err_final_m: float
    object_pose_final: list[float]
    server: dict[str, Any]
    hand: dict[str, Any]
    realtime: bool
    wall_s: float
    rerun: dict[str, Any] = field(default_factory=dict)  # live recording: counters (pushed, dropped ...)
    recording_path: str | None = None
    object_err_episode_s: float | None = None
    twin_vs_plan: dict[str, Any] | None = None
    twin_vs_demo: dict[str, Any] | None = None
    object_start_pose: list[float] | None = None
    object_track_times: np.ndarray | None = None
    object_track_poses: np.ndarray | None = None

    def report(self) -> dict[str, Any]:
        """The dry-run report (JSON-ready)."""
        s = self.stream
        return {
            "completed": s.completed,
            "stop_reason": s.stop_reason,
            "arm_track_err_max_rad": s.arm_track_err_max_rad,
            "hand_track_err_max_rad": s.hand_track_err_max_rad,
            "object_pos_err_final_m": self.object_pos_err_final_m,
            "object_err_episode_s": self.object_err_episode_s,
            "object_pose_final": self.object_pose_final,
            "object_start_pose": self.object_start_pose,
            "twin_vs_plan": self.twin_vs_plan,
            "twin_vs_demo": self.twin_vs_demo,
            "limit_violations": s.limit_violations,
            "clamped": s.clamped,
            "clamped_total": s.clamped_total,
            "faults": s.faults,
            "ticks": s.ticks,
            "overruns": s.overruns,
            "missed_cycles": s.missed_cycles,
            "log_path": s.log_path,
            "log_errors": s.log_errors,
            "log_error": s.log_error,
            "realtime": self.realtime,
            "wall_s": self.wall_s,
            "homing_s": s.homing_s,
            "play_s": s.play_s,
            "compute_us": s.compute_us,
            "stream_compute_us": s.stream_compute_us,
            "hand_io_us": s.hand_io_us,
            "period_jitter_us": s.period_jitter_us,
            "events": s.events,
            "server": self.server,
            "hand": self.hand,
            "recording_path": self.recording_path,
            "rerun": self.rerun,
        }


def dry_run(
    episode: Episode,
    *,
    log_path: str | None,
    realtime: bool = False,
    config: StreamConfig | None = None,
    faults: Sequence[Any] = (),
    dynamics: TwinDynamics | None = None,
    model: mujoco.MjModel | None = None,
    start_arm_q: np.ndarray | None = None,
    hand_factory: Callable[[Any], tuple[Any, Any, Callable[[], None]]] | None = None,
    settle_s: float = 0.3,
    overwrite_log: bool = True,
    check: bool = True,
    preflight_config: PreflightConfig | None = None,
    preflight_report: PreflightReport | None = None,
    log_sink: LogSinkFactory | None = None,
    object_start_pose: np.ndarray | None = None,
    demo_object: tuple[np.ndarray, np.ndarray] | None = None,
) -> DryRunResult:
    """Play ``episode`` on the twin through the real drivers (see the module docstring).

    The twin starts with the arm at ``start_arm_q`` (default the spec's home), the hand
    open and the object at ``object_start_pose`` (7,) (default the episode's first pose; a
    perturbed twin, :mod:`hardware.perturb`, offsets it), and settles ``settle_s``; the
    streamer then homes and plays.

    The object: ``report()["object_pos_err_final_m"]`` is its position where the run ended
    against the plan's object at the SAME episode time (``object_err_episode_s``: the
    episode's end, or where a stop froze the playback — a stopped run is not compared with
    the plan's last pose); ``twin_vs_plan`` compares its track over the played span with the
    plan's, ``twin_vs_demo`` with ``demo_object`` = (times (T,) [s from the episode's start],
    poses (T, 7) in the robot base frame), the demo's object
    (:func:`hardware.object_track.demo_object_track`; None: not compared).

    ``faults``: :class:`hardware.safety.FaultSpec` list.
    The arm and hand come from :mod:`hardware.robots` (their twin plants, for the robot's
    registered arm and hand; ``dynamics`` reaches the hand's plant too).
    ``hand_factory(twin) -> (hand_port, firmware_or_None, close)`` replaces the hand's
    (tests, calibration). ``model``: the scene (default :func:`episode_twin_model`).
    ``check``: nothing moves without a passing pre-flight report of this episode for these
    stream settings: ``preflight_report`` (the checks the caller already ran, e.g. to show
    them: they are not run twice), else the checks run first (``preflight_config``, default
    :func:`preflight_config_for`); a failing or foreign report raises
    :class:`~spider_deploy.errors.SafetyError` (listing every violation).

    ``log_sink``: opens the execution log at ``log_path`` (a
    :class:`~hardware.stream_types.LogSinkFactory`, called with this episode and the twin's
    model; default :func:`execlog_writer`, the log alone). The commands pass
    :class:`spider_deploy.viz.exec_log.LiveRecording`: the run is recorded to Rerun WHILE it
    goes on, and the recording's counters (``report()["rerun"]``: ticks pushed, logged,
    dropped ...) and path (``report()["recording_path"]``) come back in the result.
    """
    from hardware.object_track import ObjectTrackRecorder, compare_object_track, reference_pose_at
    from hardware.robots import arm_hardware, hand_hardware
    from hardware.safety import FaultInjector
    from hardware.twin.twin import Twin
    from spider_deploy.robots import get_robot_spec

    robot = get_robot_spec(episode.robot_name)
    pose0 = np.asarray(episode.object_pose[0] if object_start_pose is None else object_start_pose, dtype=float)
    if pose0.shape != (7,) or not np.isfinite(pose0).all():
        raise ConfigError(f"dry_run: object_start_pose must be 7 finite numbers (xyz + wxyz), got shape {pose0.shape}")
    if robot.arm is None:
        raise ConfigError(f"dry_run: robot {robot.name} has no arm to stream to (a floating hand is a "
                          "retargeting model only)")
    arm_hw, hand_hw = arm_hardware(robot.arm.name), hand_hardware(robot.hand.name)
    config = StreamConfig() if config is None else config
    if log_sink is not None and log_path is None:
        raise ConfigError("dry_run: a log sink (log_sink=...) writes the execution log: give log_path")
    if check:
        _require_preflight(episode, robot, config, preflight_config, preflight_report)
    if not realtime:  # nothing waits in lockstep: only a gross overrun is a fault
        config = dataclasses.replace(config, compute_budget_s=max(config.compute_budget_s,
                                                                  config.lockstep_compute_budget_s))
    if model is None:
        model = episode_twin_model(episode, object_pose=pose0)
    twin = Twin(model, robot, realtime=realtime, dynamics=dynamics)
    n_arm = len(robot.arm_joints)
    twin.set_state(arm_q=np.asarray(robot.arm.home if start_arm_q is None else start_arm_q, dtype=float),
                   hand_q=robot.home[n_arm:], object_pose=pose0)
    ep_times = np.asarray(episode.times, dtype=float) - float(episode.times[0])
    track = ObjectTrackRecorder(twin.object_pose, float(ep_times[-1]))
    server = arm_hw.twin(twin, robot)
    if hand_factory is not None:
        hand, firmware, close_hand = hand_factory(twin)
    else:
        hand, firmware, close_hand = hand_hw.twin(twin, dynamics=dynamics)
    log = None
    exc: BaseException | None = None
    rerun_stats: dict[str, Any] = {}
    log_error: str | None = None
    t_wall = time.perf_counter()
    try:
        for _ in range(int(round(settle_s / ARM_DT))):
            server.read_once()
        injector = FaultInjector(list(faults), twin=twin, server=server, firmware=firmware,
                                 push_body=robot.palm_site if robot.palm_site else None)
        if log_path is not None:
            log = (log_sink or execlog_writer)(log_path, _log_header(episode, robot, "dry-run", config, True),
                                               overwrite=overwrite_log, episode=episode, model=model)
        with arm_hw.driver(server) as arm:
            streamer = Streamer(robot, arm=cast("FrankaArm", arm), hand=hand, config=config, log=log, observer=twin.object_pose,
                                estop=injector.estop, hooks=[injector, track] if faults else [track],
                                clock_now=time.perf_counter,
                                **episode_streamer_args(episode))
            res = streamer.run()
        # the object where the playback ended (the hand still holding: after run() nothing
        # drives the twin's hand any more, and a held object would fall in the settle below),
        # at the episode time the playback reached (a stop freezes it)
        obj_end = twin.object_pose().copy()
        t_end = min(float(streamer.t_ep), float(ep_times[-1]))
        track.finish(t_end, obj_end)
        # let the arm come to rest holding
        for _ in range(int(round(settle_s / ARM_DT))):
            server.read_once()
    except BaseException as err:
        exc = err
        raise
    finally:
        try:
            close_hand()
        finally:
            rerun_stats, log_error = _close_log(log, exc)
    res.log_error = log_error
    obj = obj_end
    plan_poses = np.asarray(episode.object_pose, dtype=float)
    obj_err = float(np.linalg.norm(obj[:3] - reference_pose_at(ep_times, plan_poses, t_end)[:3]))
    verts = episode.object_mesh_vertices
    vs_plan = compare_object_track(track.times, track.poses, ep_times, plan_poses, vertices=verts)
    vs_demo = None if demo_object is None else compare_object_track(track.times, track.poses, demo_object[0],
                                                                    demo_object[1], vertices=verts)
    hand_stats: dict[str, Any] = {}
    stats_fn = getattr(hand, "stats", None)
    if stats_fn is not None:
        st = stats_fn()
        hand_stats = dataclasses.asdict(st) if dataclasses.is_dataclass(st) and not isinstance(st, type) else dict(st)
        hand_stats = {k: v for k, v in hand_stats.items() if isinstance(v, (int, float, str, bool))}
    srv = {"cycles": server.cycles, "missed_cycles": server.missed_total, "errors": server.errors.active(),
           "error_detail": getattr(server, "error_detail", ""), "realtime_slip_s": server.realtime_lag_s}
    return DryRunResult(res, obj_err, [float(x) for x in obj], srv, hand_stats, realtime, time.perf_counter() - t_wall,
                        rerun=rerun_stats, recording_path=getattr(log_sink, "recording_path", None),
                        object_err_episode_s=t_end, twin_vs_plan=vs_plan, twin_vs_demo=vs_demo,
                        object_start_pose=[float(x) for x in pose0], object_track_times=track.times,
                        object_track_poses=track.poses)


def play(
    episode: Episode,
    *,
    host: str,
    can_interface: str,
    can_channel: str,
    log_path: str | None,
    config: StreamConfig | None = None,
    realtime_config: str = "enforce",
    arm_config: Any = None,
    hand_config: Any = None,
    preflight_config: PreflightConfig | None = None,
    preflight_report: PreflightReport | None = None,
    log_sink: LogSinkFactory | None = None,
) -> StreamResult:
    """Stream ``episode`` to the real robot: Franka at ``host`` (pylibfranka), Allegro on
    ``can_interface:can_channel``. Nothing connects without a passing pre-flight report of
    this episode for these settings: ``preflight_report`` (the one shown to the operator),
    else the checks run first (``preflight_config``, default :func:`preflight_config_for`);
    a failure raises SafetyError before any connection. Ask the operator before calling
    this (the CLI does).

    Both drivers are context managers: whatever happens, the arm's motion is stopped, the
    hand gets zero torque and servo off, and the execution log is closed. ``log_sink``:
    opens the execution log, as in :func:`dry_run` (called without an episode or a model:
    the robot has no twin object); a live recording's counters go to the result's
    ``rerun`` attribute.
    """
    from hardware.robots import arm_hardware, hand_hardware
    from spider_deploy.clock import WallClock
    from spider_deploy.robots import get_robot_spec

    robot = get_robot_spec(episode.robot_name)
    if robot.arm is None:
        raise ConfigError(f"play: robot {robot.name} has no arm to stream to")
    arm_hw, hand_hw = arm_hardware(robot.arm.name), hand_hardware(robot.hand.name)
    config = StreamConfig() if config is None else config
    if log_sink is not None and not log_path:
        raise ConfigError("play: a log sink (log_sink=...) writes the execution log: give log_path")
    _require_preflight(episode, robot, config, preflight_config, preflight_report)
    backend = arm_hw.robot(host, realtime=realtime_config)
    log = (log_sink or execlog_writer)(log_path, _log_header(episode, robot, "play", config, False),
                                       overwrite=False) if log_path else None
    exc: BaseException | None = None
    res: StreamResult | None = None
    try:
        hand = hand_hw.driver(can_interface, can_channel, hand_config, WallClock())
        with arm_hw.driver(backend, arm_config) as arm:
            try:
                streamer = Streamer(robot, arm=cast("FrankaArm", arm), hand=hand, config=config, log=log,
                                    clock_now=time.perf_counter, **episode_streamer_args(episode))
                res = streamer.run()
            finally:
                hand.close(raise_fault=False)
    except BaseException as err:
        exc = err
        raise
    finally:
        stats, log_error = _close_log(log, exc)
    res.rerun = stats
    res.log_error = log_error
    return res
