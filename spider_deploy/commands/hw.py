"""``spider-deploy check | dry-run | play``: parse, call the hardware library, print.

* ``check EPISODE [--json]``: pre-flight checks (:func:`hardware.safety.preflight`);
  exit 0 when they pass, 2 with every violation listed when not.
* ``dry-run EPISODE --log LOG --report REPORT.json [--realtime] [--fault SPEC]``: the
  pre-flight report, then the episode on the MuJoCo twin through the real drivers
  (:func:`hardware.dry_run`); the report JSON holds ``completed``, ``stop_reason``,
  ``arm_track_err_max_rad``, ``hand_track_err_max_rad``, ``object_pos_err_final_m``,
  ``limit_violations``, ``faults``, ``ticks``, ``overruns``, ``log_path`` and more.
  ``object_pos_err_final_m`` compares the object where the run ended with the PLAN's object
  at the same episode time (``object_err_episode_s``: the end, or the stop); ``twin_vs_plan``
  and ``twin_vs_demo`` (``pos_err_mean_m``, ``pos_err_final_m``, ``rot_err_mean_rad``,
  ``lift_ratio``) compare the twin's object over the played span with the plan's and with
  the DEMO's — the demo's object placed in the robot base frame, read from the kinematic
  reference ``retarget`` wrote beside the episode (``--kinref``, default
  ``EPISODE.kinref.npz``; ``twin_vs_demo`` is null, with ``twin_vs_demo_why``, without one).
  ``--perturb K [--perturb-seed S]``: after the nominal run, K more twins with dynamics
  drawn wider than the optimizer's variations (:mod:`hardware.perturb`: object mass
  × [0.5, 2] against the optimizer's × [0.7, 1.4], friction × [0.4, 1.5] against
  × [0.6, 1.2], hand servo gain × [0.6, 1.6] and arm stiffness × [0.6, 1.5] against servo
  stiffness × [0.8, 1.2], hand gear friction × [0.5, 2] against none, object start offset
  ≤ 2 cm against ≤ 1 cm, a start turn ± 0.1 rad against none, hand latency 0–20 ms against
  0–10 ms), each through the same drivers in lockstep, without a log or faults; the
  report's ``perturbed`` holds ``completion_rate``, ``object_pos_err_final_m`` (one per
  twin), per twin its seed, draws, completion and stop reason, and both distributions.
  ``--perturb-jobs N``: twins at once, one process each (default K, at most the usable
  cores). Exit 0 when the NOMINAL run completed, 1 after its controlled stop, 2 when
  refused — the perturbed twins never change the exit code (read
  ``perturbed.completion_rate``).
* ``play EPISODE --robot NAME --arm franka:HOST --hand can:INTERFACE:CHANNEL [--speed F] [--yes]``:
  the pre-flight report against the robot NAMED (never the file's own claim), then asks
  to type ``yes`` at a terminal (piped input never confirms; ``--yes`` skips the question)
  before anything moves; streams to the real Franka (pylibfranka) and Allegro (CAN).

Before any work every option is checked against its safe range and every path
(:func:`spider_deploy.files.check_outputs`): an output that exists needs ``--force``, an
input is never an output, a killed run's ``LOG.parts`` is never deleted and ``play``
never replaces a log (``docs/reliability.md``).

``dry-run`` and ``play`` also take a demo (HOI-npz) instead of an episode: it is retargeted
first (the ``retarget`` command's options), the episode saved beside it
(``<demo>.episode.npz``), and the run goes on with it.

The pre-flight report printed is the one the run is allowed by (the checks run once).
Both record the run to Rerun WHILE it goes on (the log sink they pass down,
:class:`spider_deploy.viz.exec_log.LiveRecording`, off the control thread): by default to
``<log>.rrd`` (``--rrd FILE``, ``--no-rrd``), and to a live viewer with
``--rerun-connect HOST:PORT`` or ``--rerun-spawn``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from spider_deploy.commands import hw_calibration as hwc
from spider_deploy.errors import ConfigError, FormatError

__all__ = [
    "add_check_parser",
    "add_dry_run_parser",
    "add_play_parser",
    "check_main",
    "dry_run_main",
    "load_episode_or_demo",
    "play_main",
]

EXIT_OK, EXIT_STOPPED, EXIT_REFUSED = 0, 1, 2


# --- shared options --------------------------------------------------------------------


def _add_preflight_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("pre-flight")
    g.add_argument("--speed", type=float, default=1.0, help="playback time scale (default 1.0)")
    g.add_argument("--smoothing", type=float, default=0.01, metavar="SECONDS",
                   help="Gaussian smoothing (sigma) of the episode's samples before interpolation (default 0.01 s)")
    g.add_argument("--position-margin", type=float, default=0.02, metavar="RAD",
                   help="keep arm joint targets this far inside their limits (default 0.02 rad)")
    g.add_argument("--hand-position-margin", type=float, default=0.0, metavar="RAD",
                   help="the same for the hand's joints (default 0: the driver clamps to the range)")
    g.add_argument("--limit-fraction", type=float, default=0.9,
                   help="fraction of the velocity/acceleration/jerk limits the episode may use (default 0.9)")
    g.add_argument("--no-model-check", action="store_true",
                   help="skip the model identity check (the episode's model sha256 vs the project's)")


#: the pre-flight options' safe ranges: (option, attribute, low, high, low included, unit)
_OPTION_RANGES = (("--speed", "speed", 0.0, 2.0, False, ""), ("--smoothing", "smoothing", 0.0, 0.5, True, " s"),
                  ("--position-margin", "position_margin", 0.0, 0.5, True, " rad"),
                  ("--hand-position-margin", "hand_position_margin", 0.0, 0.5, True, " rad"),
                  ("--limit-fraction", "limit_fraction", 0.0, 1.0, False, ""))


def _check_options(args: argparse.Namespace) -> None:
    """The pre-flight options within their safe ranges, before any file is read: a negative
    margin or a fraction above 1 would let real limit violations pass."""
    for opt, attr, lo, hi, closed, unit in _OPTION_RANGES:
        v = getattr(args, attr)
        if not ((lo <= v if closed else lo < v) and v <= hi):
            raise ConfigError(f"{opt} {v:g}: outside the safe range {'[' if closed else '('}{lo:g}, {hi:g}]{unit}")


def _preflight_config(args: argparse.Namespace) -> Any:
    """The pre-flight settings of the options: the stream's (:func:`hardware.preflight_config_for`)
    and the checks' own margins."""
    from hardware import preflight_config_for

    return preflight_config_for(_stream_config(args), position_margin_rad=args.position_margin,
                                hand_position_margin_rad=args.hand_position_margin,
                                check_model_identity=not args.no_model_check)


def _stream_config(args: argparse.Namespace, **kw: Any) -> Any:
    from hardware import StreamConfig

    return StreamConfig(speed=args.speed, smoothing_s=args.smoothing, limit_fraction=args.limit_fraction,
                        hand_on_stop=getattr(args, "hand_on_stop", "hold"), **kw)


def load_episode_or_demo(path: str | pathlib.Path, *, fps: float | None = None) -> Any:
    """The episode at ``path``; a demo (either layout; ``fps`` for SPIDER keypoints) is
    retargeted first and the episode saved beside it as ``<demo stem>.episode.npz``."""
    from spider_deploy.formats.episode import load_episode
    from spider_deploy.formats.sniff import KINDS, file_kind, is_demo

    p = pathlib.Path(path)
    kind = file_kind(p)
    if kind == "episode":
        return load_episode(p)
    if is_demo(kind):
        from retarget import retarget_to_files

        out = p.with_name(p.stem + ".episode.npz")
        print(f"{p} is a demo: retargeting it to {out} (default settings)", file=sys.stderr)
        retarget_to_files(p, out, fps=fps)
        return load_episode(out)
    raise FormatError(f"{p}: is {KINDS[kind]}; expected an episode or a demo")


def _run_preflight(episode: Any, args: argparse.Namespace) -> Any:
    from hardware import preflight
    from spider_deploy.robots import get_robot_spec

    # the robot named on the command line (play requires it), not the file's own claim: an
    # episode for another robot is refused by the model-identity check
    robot = get_robot_spec(getattr(args, "robot", None) or episode.robot_name)
    return preflight(episode, robot, config=_preflight_config(args), **hwc.preflight_kw(args, robot.name))


def _write_json(path: str | None, data: dict) -> None:
    if path:
        from spider_deploy.files import write_json_atomic

        write_json_atomic(path, data, default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _guard_paths(args: argparse.Namespace, outputs: Sequence[tuple[str, Any]] = (), *, log: str | None = None,
                 keep_log: bool = False) -> None:
    """Every input and output path checked before any work (:func:`spider_deploy.files.check_outputs`):
    an output that exists needs ``--force`` and is never an input; the log's ``.parts``
    directory (what a killed run left) is never replaced, nor (``keep_log``) the log; a
    demo given as the episode adds the episode made from it (``<demo>.episode.npz``, its
    placement and kinematic reference, as :func:`load_episode_or_demo` writes them)."""
    from spider_deploy.files import check_input_file, check_outputs
    from spider_deploy.formats.execlog import parts_dir
    from spider_deploy.formats.sniff import file_kind, is_demo

    _check_options(args)
    inputs = [check_input_file(args.episode, what="episode")]
    if getattr(args, "twin_calibration", None):
        inputs.append(check_input_file(args.twin_calibration, what="--twin-calibration"))
    if getattr(args, "calibration", None):
        inputs.append(check_input_file(args.calibration, what="--calibration"))
    if getattr(args, "kinref", None):
        inputs.append(check_input_file(args.kinref, what="--kinref"))
    outs = list(outputs)
    keep: dict[str, str] = {}
    if log is not None:
        rrd = None if args.no_rrd else (args.rrd or pathlib.Path(log).with_suffix(".rrd"))
        outs += [("--log", log), ("--log's parts directory", parts_dir(log)), ("--rrd", rrd)]
        keep["--log's parts directory"] = (f"the log of an unfinished run: open it with `spider-deploy view "
                                           f"{parts_dir(log)}` or choose another --log")
        if keep_log:
            keep["--log"] = "the record of a run on the robot: choose another --log"
    if outs and is_demo(file_kind(args.episode)):
        ep = pathlib.Path(args.episode).with_name(pathlib.Path(args.episode).stem + ".episode.npz")
        outs += [("the episode made from the demo", ep),
                 ("its placement", ep.with_name(ep.stem + ".placement.json")),
                 ("its kinematic reference", ep.with_name(ep.stem + ".kinref.npz"))]
    check_outputs(outs, inputs=inputs, force=getattr(args, "force", False), keep=keep,
                  may_exist=("its kinematic reference",))


# --- check -----------------------------------------------------------------------------


def add_check_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("check", help="pre-flight checks of an episode against every limit",
                              description="Pre-flight checks of an episode: model identity, NaN, joint "
                              "limits with margin, velocity/acceleration/jerk after interpolation at 1 kHz, "
                              "fingertips and flange above the table and inside the workspace. Exit 2 "
                              "lists every violation.")
    p.add_argument("episode", help="episode .npz")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--robot", default=None, help="the robot to check against (default: the one the episode names)")
    hwc.add_calibration_args(p, placement=False)
    _add_preflight_args(p)
    return p


def check_main(args: argparse.Namespace) -> int:
    from spider_deploy.formats.episode import load_episode

    _guard_paths(args)
    episode = load_episode(args.episode)
    report = _run_preflight(episode, args)
    print(json.dumps(report.to_dict(), indent=2, default=_json_default) if args.json else report.to_text())
    if not args.json:
        hwc.print_calibration(args, episode.robot_name)
    return EXIT_OK if report.ok else EXIT_REFUSED


# --- dry-run ------------------------------------------------------------------------------


def add_dry_run_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("dry-run", help="play an episode (or a demo) on the simulated twin",
                              description="Pre-flight checks, then the episode on the MuJoCo twin through "
                              "the real Franka/Allegro drivers: homing, playback, controlled stop on faults.")
    p.add_argument("episode", help="episode .npz (or a demo .npz, retargeted first)")
    p.add_argument("--fps", type=float, help="frame rate of a SPIDER keypoints demo (that layout stores none)")
    p.add_argument("--robot", default=None,
                   help="the robot the episode must be for (default: the one the episode names)")
    p.add_argument("--log", required=True, help="execution log to write (.npz)")
    p.add_argument("--report", required=True, help="dry-run report to write (.json)")
    p.add_argument("--force", action="store_true",
                   help="replace outputs that exist (never an input, never a killed run's .parts log)")
    p.add_argument("--realtime", action="store_true", help="pace the twin by the wall clock (default lockstep)")
    p.add_argument("--fault", default=None, metavar="SPEC",
                   help="inject faults: KIND[=VALUE]@[homing+]SECONDS[,...] (seconds of playback; homing+: "
                   "since the run's start) with KIND in hand, collision, comm, track, overrun, sigint, sigterm, "
                   "estop, network, stall[=S], canloss[=F], candelay[=S], cancorrupt[=F], canbus, "
                   "heavy[=FACTOR] (the twin's object FACTOR x as heavy as planned, FACTOR in (1, 50], "
                   "default 10; heavy@0: from the start of the playback)")
    p.add_argument("--twin-calibration", default=None, metavar="FILE",
                   help="twin dynamics parameters (JSON, spider-twin-dynamics/1)")
    p.add_argument("--hand-on-stop", choices=("hold", "release"), default="hold")
    p.add_argument("--kinref", default=None, metavar="FILE",
                   help="kinematic reference of the episode's demo, whose object the twin's is compared with "
                   "(report key twin_vs_demo; default EPISODE.kinref.npz when it exists)")
    p.add_argument("--perturb", type=int, default=0, metavar="K",
                   help="after the nominal run, K twins with dynamics drawn wider than the optimizer's variations "
                   "(object mass x[0.5,2], friction x[0.4,1.5], hand servo x[0.6,1.6], arm stiffness x[0.6,1.5], "
                   "gear friction x[0.5,2], object offset <=2 cm and turn <=0.1 rad, hand latency 0-20 ms; the "
                   "optimizer's: x[0.7,1.4], x[0.6,1.2], x[0.8,1.2], none, <=1 cm, none, 0-10 ms); report key "
                   "'perturbed'; the exit code stays the nominal run's (default 0: none)")
    p.add_argument("--perturb-seed", type=int, default=0, metavar="S", help="seed of the perturbed twins (default 0)")
    p.add_argument("--perturb-jobs", type=int, default=None, metavar="N",
                   help="perturbed twins run at once, one process each (default: K, at most the usable cores; "
                   "1: one after another in this process)")
    _add_rerun_args(p)
    p.add_argument("--rerun-scene", action="store_true",
                   help="also draw the twin (robot at the measured joints, object) in 3D in the recording")
    hwc.add_calibration_args(p, twin=True)
    _add_preflight_args(p)
    return p


def _add_rerun_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Rerun recording (written while the run goes on)")
    g.add_argument("--rrd", default=None, metavar="FILE",
                   help="Rerun recording of the execution (default: the log's name with .rrd)")
    g.add_argument("--no-rrd", action="store_true", help="write no .rrd file")
    g.add_argument("--rerun-connect", default=None, metavar="ADDR",
                   help="also stream to a running Rerun viewer at HOST:PORT (or rerun+http://HOST:PORT/proxy)")
    g.add_argument("--rerun-spawn", action="store_true", help="also start a local Rerun viewer and stream to it")


def _rerun_target(args: argparse.Namespace, log_path: str | None) -> Any:
    """The recording target of ``--rrd/--no-rrd/--rerun-connect/--rerun-spawn`` (None: none)."""
    from spider_deploy.viz.rr_util import RecordingTarget

    path = None
    if not args.no_rrd and log_path:
        path = pathlib.Path(args.rrd) if args.rrd else pathlib.Path(log_path).with_suffix(".rrd")
    if path is None and args.rerun_connect is None and not args.rerun_spawn:
        return None
    if not log_path:
        raise ConfigError("a Rerun recording is made alongside the execution log: give --log")
    return RecordingTarget(path=path, connect=args.rerun_connect, spawn=bool(args.rerun_spawn))


def _log_sink(args: argparse.Namespace, log_path: str | None) -> Any:
    """The run's log sink (:class:`hardware.LogSinkFactory`): the execution log with the Rerun
    recording the options ask for, written while the run goes on; None: the log alone."""
    target = _rerun_target(args, log_path)
    if target is None:
        return None
    from spider_deploy.viz.exec_log import LiveRecording

    return LiveRecording(target, scene=bool(getattr(args, "rerun_scene", False)))


def _execution_views(args: argparse.Namespace, episode: Any, rep: dict) -> None:
    """The PNG figure of the execution log next to the report (the Rerun recording was
    written during the run)."""
    from spider_deploy.formats import load_execlog
    from spider_deploy.viz.reports import execlog_figure

    log_path = rep.get("log_path")
    if not log_path or not pathlib.Path(log_path).exists():
        return
    log = load_execlog(log_path)
    png = execlog_figure(pathlib.Path(args.report).with_suffix(".png"), log, episode)
    rep["figure_path"] = str(png)


#: ``--perturb`` at most (each twin is one more dry-run)
MAX_PERTURB = 100


def _episode_path(path: str | pathlib.Path) -> pathlib.Path:
    """The episode file a dry-run plays: ``path``, or for a demo the episode made from it."""
    from spider_deploy.formats.sniff import file_kind, is_demo

    p = pathlib.Path(path)
    return p.with_name(p.stem + ".episode.npz") if is_demo(file_kind(p)) else p


def _demo_object(args: argparse.Namespace, episode: Any) -> tuple[Any, str | None]:
    """The demo's object trajectory for ``twin_vs_demo`` (:func:`hardware.demo_object_track`)
    from ``--kinref`` or the episode's default kinematic reference, and why not (None, reason)."""
    from hardware import demo_object_track
    from spider_deploy.formats.kinref import load_kinref

    if args.kinref:
        path = pathlib.Path(args.kinref)
    else:
        ep = _episode_path(args.episode)
        path = ep.with_name(ep.stem + ".kinref.npz")
        if not path.is_file():
            return None, (f"no kinematic reference {path} (the demo's object trajectory; retarget writes it, "
                          "--kinref names another)")
    try:
        return demo_object_track(episode, load_kinref(path)), None
    except (ConfigError, FormatError) as err:
        if args.kinref:
            raise
        return None, f"{path}: {err}"


def _print_perturbed(pert: dict) -> None:
    print(f"perturbed twins (seed {pert['seed']}): {pert['completed']} of {pert['k']} completed "
          f"({pert['completion_rate'] * 100:.0f} %)")
    print(f"  {'#':>2} {'mass':>5} {'fric':>5} {'hand':>5} {'arm':>5} {'gear':>5} {'off mm':>6} {'yaw':>6} "
          f"{'lat ms':>6}  {'result':<22} {'obj err mm':>10}")
    for t in pert["twins"]:
        off = 1000 * float(np.hypot(*t["object_offset_xy_m"]))
        err = t["object_pos_err_final_m"]
        res = "completed" if t["completed"] else "stop: " + t["stop_reason"]
        print(f"  {t['index']:>2} {t['object_mass_scale']:5.2f} {t['friction_scale']:5.2f} "
              f"{t['hand_servo_scale']:5.2f} {t['arm_stiffness_scale']:5.2f} {t['hand_gear_friction_scale']:5.2f} "
              f"{off:6.1f} {t['object_yaw_rad']:6.3f} {t['hand_latency_s'] * 1000:6.1f}  {res:<22} "
              f"{'-' if err is None else f'{err * 1000:.1f}':>10}")


def dry_run_main(args: argparse.Namespace) -> int:
    from hardware import dry_run, parse_fault_spec
    from spider_deploy.formats.twin_dynamics import load_twin_dynamics_record

    if not 0 <= args.perturb <= MAX_PERTURB:
        raise ConfigError(f"--perturb {args.perturb}: outside [0, {MAX_PERTURB}] twins")
    if args.perturb_seed < 0:
        raise ConfigError(f"--perturb-seed {args.perturb_seed}: must be >= 0")
    if args.perturb_jobs is not None and args.perturb_jobs < 1:
        raise ConfigError(f"--perturb-jobs {args.perturb_jobs}: must be >= 1")
    _guard_paths(args, [("--report", args.report), ("--report's figure", pathlib.Path(args.report).with_suffix(".png"))],
                 log=args.log)
    faults = parse_fault_spec(args.fault)
    dynamics = None
    episode = load_episode_or_demo(args.episode, fps=args.fps)
    if args.twin_calibration:
        record = load_twin_dynamics_record(args.twin_calibration)
        if record.robot_name is not None and record.robot_name != episode.robot_name:
            raise ConfigError(f"--twin-calibration {args.twin_calibration}: the file's robot_name is "
                              f"{record.robot_name!r}, the episode's robot {episode.robot_name!r}")
        dynamics = record.dynamics
    report = _run_preflight(episode, args)
    print(report.to_text())
    hwc.print_calibration(args, episode.robot_name)
    if not report.ok:
        _write_json(args.report, {"completed": False, "stop_reason": "preflight", "preflight": report.to_dict(),
                                  "limit_violations": 0, "clamped": {}, "faults": [], "ticks": 0, "overruns": 0,
                                  "log_path": None, "arm_track_err_max_rad": None,
                                  "hand_track_err_max_rad": None, "object_pos_err_final_m": None,
                                  "twin_vs_demo": None, "perturbed": None})
        return EXIT_REFUSED
    calib = {"table": hwc.check_table(args, episode), "touch": hwc.touch_check_twin_of(args, episode)}
    demo_obj, no_demo = _demo_object(args, episode)
    res = dry_run(episode, log_path=args.log, realtime=args.realtime, config=_stream_config(args), overwrite_log=args.force,
                  faults=faults, dynamics=dynamics, preflight_report=report, log_sink=_log_sink(args, args.log),
                  demo_object=demo_obj, **hwc.dry_run_kw(args, episode))
    rep = res.report()
    rep["calibration"] = calib
    rep["twin_vs_demo_why"] = no_demo
    rep["preflight"] = report.to_dict()
    rep["episode"] = str(args.episode)
    _execution_views(args, episode, rep)
    if args.perturb:
        from hardware import run_perturbed
        from retarget.config import usable_cores

        jobs = args.perturb_jobs or min(args.perturb, usable_cores())
        pert = run_perturbed(episode, args.perturb, seed=args.perturb_seed, dynamics=dynamics,
                             config=_stream_config(args), preflight_report=report, demo_object=demo_obj, jobs=jobs)
        rep["perturbed"] = pert.report()
    _write_json(args.report, rep)
    print(f"dry-run ({'real time' if args.realtime else 'lockstep'}): {rep['stop_reason']}, "
          f"{rep['ticks']} ticks, limit violations {rep['limit_violations']}, "
          f"arm tracking error max {rep['arm_track_err_max_rad']:.4f} rad, "
          f"hand {rep['hand_track_err_max_rad']:.3f} rad, final object error {rep['object_pos_err_final_m'] * 1000:.1f} mm; "
          f"log {rep['log_path']}, report {args.report}")
    _print_rerun(rep)
    _print_clamped(rep)
    for f in rep["faults"]:
        print(f"  fault at t={f['t']:.3f} s [{f['source']}]: {f['text']}")
    tvd = rep["twin_vs_demo"]
    if tvd is not None and tvd["pos_err_mean_m"] is not None:
        lr = tvd["lift_ratio"]
        print(f"twin vs demo: object error mean {tvd['pos_err_mean_m'] * 100:.1f} cm, final "
              f"{tvd['pos_err_final_m'] * 100:.1f} cm, rotation mean {tvd['rot_err_mean_rad']:.2f} rad, lift ratio "
              f"{'-' if lr is None else f'{lr:.2f}'} (over {tvd['played_s']:.2f} of {tvd['ref_s']:.2f} s)")
    else:
        print(f"twin vs demo: not compared ({no_demo or 'nothing was played'})")
    if "perturbed" in rep:
        _print_perturbed(rep["perturbed"])
    if rep.get("log_error"):
        print(f"log: {rep['log_error']} (what was written is in {args.log}.parts)", file=sys.stderr)
    return EXIT_OK if rep["completed"] and not rep.get("log_error") else EXIT_STOPPED


def _print_clamped(rep: dict) -> None:
    """The targets the streamer clamped (beyond a joint's limits less the stream's margin), if any."""
    clamped = rep.get("clamped") or {}
    if not clamped:
        return
    tot = rep.get("clamped_total") or {}
    print(f"clamped: {tot.get('joint_ticks', 0)} joint-tick(s) on {len(clamped)} joint(s), at most "
          f"{tot.get('max_excess_rad', 0.0):.4f} rad beyond the range (the commands stayed within it):")
    for name, c in clamped.items():
        print(f"  {name}: {c['ticks']} tick(s), at most {c['max_excess_rad']:.4f} rad")


def _print_rerun(rep: dict) -> None:
    st = rep.get("rerun") or {}
    if st:
        where = rep.get("recording_path") or "the viewer"
        print(f"rerun: {st.get('logged', 0)} of {st.get('pushed', 0)} ticks recorded to {where}"
              + (f", {st['dropped']} DROPPED (the recording fell behind; the execution log has every tick)"
                 if st.get("dropped") else ""))


# --- play ---------------------------------------------------------------------------------


def _parse_arm(text: str) -> str:
    kind, sep, host = text.partition(":")
    if kind != "franka" or not sep or not host:
        raise ConfigError(f"--arm {text!r}: expected franka:HOST (the robot's FCI address)")
    return host


def _parse_hand(text: str) -> tuple[str, str]:
    kind, sep, rest = text.partition(":")
    iface, sep2, channel = rest.partition(":")
    if kind != "can" or not sep or not sep2 or not iface or not channel:
        raise ConfigError(f"--hand {text!r}: expected can:INTERFACE:CHANNEL (e.g. can:socketcan:can0)")
    return iface, channel


def add_play_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("play", help="stream an episode (or a demo) to the real Franka + Allegro",
                              description="Pre-flight checks, then (after typing 'yes') homing, open-loop "
                              "playback at 1 kHz / 333 Hz and a controlled stop on any fault or Ctrl-C.")
    p.add_argument("episode", help="episode .npz (or a demo .npz, retargeted first)")
    p.add_argument("--fps", type=float, help="frame rate of a SPIDER keypoints demo (that layout stores none)")
    p.add_argument("--robot", required=True,
                   help="the robot being moved (e.g. franka_allegro for a Panda, fr3_allegro for an FR3): the "
                   "episode must be for it; its limits are the ones checked, never the file's own claim")
    p.add_argument("--arm", required=True, metavar="franka:HOST", help="the Franka's FCI address")
    p.add_argument("--hand", required=True, metavar="can:INTERFACE:CHANNEL", help="the Allegro's CAN bus")
    p.add_argument("--yes", action="store_true",
                   help="do not ask before moving (without it the confirmation needs a terminal: piped input "
                   "never confirms)")
    p.add_argument("--log", default=None, help="execution log (default: <episode>.execlog.npz)")
    p.add_argument("--report", default=None, help="run report (.json)")
    p.add_argument("--force", action="store_true",
                   help="replace a report or recording that exists (never an input, never a log)")
    p.add_argument("--realtime-config", choices=("enforce", "ignore"), default="enforce",
                   help="libfranka real-time check (default enforce: needs a PREEMPT_RT kernel)")
    p.add_argument("--hand-on-stop", choices=("hold", "release"), default="hold")
    _add_rerun_args(p)
    hwc.add_calibration_args(p)
    _add_preflight_args(p)
    return p


def play_main(args: argparse.Namespace, input_fn: Any = None) -> int:
    from hardware import play

    host = _parse_arm(args.arm)
    iface, channel = _parse_hand(args.hand)
    log_path = args.log or str(pathlib.Path(args.episode).with_suffix(".execlog.npz"))
    _guard_paths(args, [("--report", args.report)], log=log_path, keep_log=True)
    episode = load_episode_or_demo(args.episode, fps=args.fps)
    report = _run_preflight(episode, args)
    print(report.to_text())
    hwc.print_calibration(args, episode.robot_name)
    if not report.ok:
        return EXIT_REFUSED
    calib = {"table": hwc.check_table(args, episode)}
    touch = " a touch check of the placed object, then" if args.touch_check else ""
    print(f"About to move the {args.robot} Franka at {host} and the Allegro on {iface}:{channel}:{touch} homing from "
          f"the measured pose to the episode's start, then {episode.duration / args.speed:.1f} s of playback.")
    if not args.yes:
        if input_fn is None and not sys.stdin.isatty():  # `echo yes | play` never confirms
            print("not confirmed: nothing moved (the confirmation needs a terminal, and stdin is not one; "
                  "pass --yes to confirm without one)", file=sys.stderr)
            return EXIT_REFUSED
        ask = input_fn if input_fn is not None else input
        try:
            answer = ask("Type 'yes' to move the robot: ")
        except (EOFError, OSError):  # no terminal: not confirmed
            answer = ""
        if answer.strip() != "yes":
            print("not confirmed: nothing moved", file=sys.stderr)
            return EXIT_REFUSED
    calib["touch"] = hwc.touch_check_robot(args, episode, host, iface, channel)
    sink = _log_sink(args, log_path)
    t0 = time.time()
    res = play(episode, host=host, can_interface=iface, can_channel=channel, log_path=log_path,
               config=_stream_config(args), realtime_config=args.realtime_config,
               preflight_report=report, log_sink=sink)
    rep = res.to_dict()
    rep["preflight"] = report.to_dict()
    rep["calibration"] = calib
    rep["wall_start"] = t0
    rep["recording_path"] = None if sink is None else sink.recording_path
    _write_json(args.report, rep)
    print(f"play: {res.stop_reason}, {res.ticks} ticks, limit violations {res.limit_violations}; log {log_path}")
    _print_rerun(rep)
    _print_clamped(rep)
    for f in res.faults:
        print(f"  fault at t={f['t']:.3f} s [{f['source']}]: {f['text']}")
    if res.log_error:
        print(f"log: {res.log_error} (what was written is in {log_path}.parts)", file=sys.stderr)
    return EXIT_OK if res.completed and not res.log_error else EXIT_STOPPED
