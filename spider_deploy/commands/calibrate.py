"""``spider-deploy calibrate ...``: measurements → calibration files (parse, call, print).

* ``calibrate table --points POINTS.json -o calib.json``: the table frame from marks whose
  base coordinates were measured; ``--interactive --marks MARKS.json --arm twin|franka:HOST``
  measures them with the arm (jog or hand-guide to each mark, ``record``).
* ``calibrate offsets --hand can:IFACE:CHANNEL|twin -o calib.json``: the Allegro's encoder
  zero offsets from ``--trials`` placements of the hand in a reference pose (``--reference
  flat``: fingers pressed flat on a plate, thumb at its base stop); the operator is asked to
  place and lift the hand; ``twin`` emulates the plate (``--twin-plant-seed N`` plants random
  offsets of up to 0.1 rad on the twin's encoders and reports how well they come back).
* ``calibrate mount -o calib.json``: the hand mount section — the spec's adapter, or with
  ``--touches TOUCHES.json`` checked against fingertip touches of points (each touch's
  residual; refused beyond ``--max-residual-mm``), and with ``--fit`` fitted to them.
* ``calibrate excite -o excite.npz``: the excitation episode (safe to play: the pre-flight
  checks run on it and must pass) whose logs make the twin's parameters identifiable.
* ``calibrate twin --log LOG... -o twin.json``: fit the twin's dynamics to execution logs
  (replays through the twin's drivers, ``mujoco.minimize``), write the twin-dynamics file
  with its record, and print the prediction errors before and after on held-out logs
  (``--held-out LOG``, else the last of two or more ``--log``).
* ``calibrate show calib.json``: the file's sections, residuals and ages.

An output that exists and is a calibration of the same robot keeps its other sections
(the table section is replaced); one of another robot is refused. Exit 0 on success, 2
when refused (degenerate marks, bad files), as every command.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Any

import numpy as np

from spider_deploy.errors import ConfigError, FormatError

__all__ = ["add_calibrate_parser", "calibrate_main"]

EXIT_OK = 0


def add_calibrate_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("calibrate", help="fit the twin / world frame to what the robot did",
                              description="Calibration: the table frame, the hand's joint offsets and mount, "
                              "and the twin's dynamics, written to versioned, validated files.")
    sub = p.add_subparsers(dest="calibrate_command", metavar="WHAT", required=True)

    t = sub.add_parser("table", help="table / object frame from N >= 3 marks",
                       description="Register the table frame in the robot base frame from marks (least squares, "
                       "residual per mark; degenerate sets refused).")
    t.add_argument("--points", metavar="POINTS.json",
                   help='marks with both coordinates: {"points": [{"name", "table_xyz", "base_xyz"}, ...]} [m]')
    t.add_argument("--interactive", action="store_true",
                   help="measure the marks with the arm (jog or hand-guide to each, then 'record')")
    t.add_argument("--marks", metavar="MARKS.json", help="interactive: the marks to measure (name, table_xyz)")
    t.add_argument("--arm", default="twin", metavar="twin|franka:HOST", help="interactive: the arm (default twin)")
    t.add_argument("--hand", default=None, metavar="can:IFACE:CHANNEL",
                   help="interactive on the robot: the Allegro (read for a fingertip tool)")
    t.add_argument("--tool", default="flange", help="what touches the marks: flange or a fingertip site "
                   "(index_tip, ...; its pad touches from above) (default flange)")
    t.add_argument("--save-points", metavar="FILE", help="interactive: also write the measured POINTS.json")
    t.add_argument("--robot", default="franka_allegro", help="the robot (default franka_allegro)")
    t.add_argument("--max-residual-mm", type=float, default=3.0,
                   help="refuse a mark this far off the fitted frame (default 3 mm)")
    t.add_argument("-o", "--output", required=True, metavar="calib.json", help="calibration file to write")
    t.set_defaults(_calibrate_main=table_main)

    o = sub.add_parser("offsets", help="the Allegro's encoder zero offsets from a reference pose",
                       description="Encoder zero offsets of the hand joints from repeated placements in a known "
                       "pose (servos released, fingers held by a plate); the driver applies them.")
    o.add_argument("--hand", required=True, metavar="can:IFACE:CHANNEL|twin", help="the hand")
    o.add_argument("--reference", default="flat",
                   help="reference pose: 'flat' (fingers flat on a plate, thumb at its base stop) or a JSON file "
                   "{joint name: rad} (default flat)")
    o.add_argument("--trials", type=int, default=3, help="placements in the pose (default 3)")
    o.add_argument("--max-spread-mrad", type=float, default=10.0,
                   help="refuse a joint whose offset varies more than this over the trials (default 10 mrad)")
    o.add_argument("--robot", default="franka_allegro", help="the robot (default franka_allegro)")
    o.add_argument("--twin-plant-seed", type=int, default=None, metavar="N",
                   help="twin only: plant random encoder offsets (up to 0.1 rad, seed N) and report the recovery")
    o.add_argument("-o", "--output", required=True, metavar="calib.json", help="calibration file to write")
    o.set_defaults(_calibrate_main=offsets_main)

    m = sub.add_parser("mount", help="the flange -> palm transform: default, checked or fitted from touches",
                       description="The hand mount (flange -> palm) stored in the calibration file: the robot "
                       "spec's adapter, checked against fingertip touches, or fitted to them.")
    m.add_argument("--touches", metavar="TOUCHES.json",
                   help='{"touches": [{"site": "index_tip", "arm_q": [7], "hand_q": [16], "point": "P", '
                   '"base_xyz": [x, y, z] (optional: unknown points are fitted too)}, ...]}')
    m.add_argument("--fit", action="store_true", help="fit the mount to the touches (else only check it)")
    m.add_argument("--max-residual-mm", type=float, default=1.0,
                   help="a check refuses a touch this far off (default 1 mm)")
    m.add_argument("--robot", default="franka_allegro", help="the robot (default franka_allegro)")
    m.add_argument("-o", "--output", required=True, metavar="calib.json", help="calibration file to write")
    m.set_defaults(_calibrate_main=mount_main)

    e = sub.add_parser("excite", help="write the excitation episode (safe to play; makes the twin identifiable)",
                       description="An episode of multi-sine joint motion from rest to rest, within a fraction "
                       "of every limit, checked by the pre-flight checks; play it (dry-run or play) and fit the "
                       "twin to its log with 'calibrate twin'.")
    e.add_argument("-o", "--output", required=True, metavar="excite.npz")
    e.add_argument("--robot", default="franka_allegro")
    e.add_argument("--duration", type=float, default=5.0, help="seconds (default 5)")
    e.add_argument("--seed", type=int, default=0, help="phases of the sines (default 0)")
    e.add_argument("--force", action="store_true", help="replace the output if it exists")
    e.set_defaults(_calibrate_main=excite_main)

    w = sub.add_parser("twin", help="fit the twin's dynamics to execution logs",
                       description="Identify the twin's parameters (hand servo response, friction, damping, "
                       "armature, latency; arm tracking) from execution logs by replaying them through the "
                       "twin's drivers; writes the twin-dynamics file that dry-run --twin-calibration reads.")
    w.add_argument("--log", action="append", required=True, metavar="LOG", help="execution log to fit (repeat)")
    w.add_argument("--held-out", action="append", default=[], metavar="LOG",
                   help="log to judge the fit on (default: the last --log when there are two or more)")
    w.add_argument("--params", default=None,
                   help="comma-separated parameters to fit (default all: "
                   "hand_torque_scale, hand_damping, hand_armature, hand_gear_coulomb_nm, hand_latency_s, "
                   "arm_stiffness_scale, arm_damping_scale, arm_frictionloss)")
    w.add_argument("--max-iter", type=int, default=12)
    w.add_argument("--workers", type=int, default=0, help="processes for the replays (default one per CPU)")
    w.add_argument("-o", "--output", required=True, metavar="twin.json")
    w.add_argument("--force", action="store_true", help="replace the output if it exists")
    w.set_defaults(_calibrate_main=twin_main)

    s = sub.add_parser("show", help="print a calibration or twin-dynamics file's sections, residuals and ages")
    s.add_argument("file")
    s.set_defaults(_calibrate_main=show_main)
    return p


def calibrate_main(args: argparse.Namespace) -> int:
    return int(args._calibrate_main(args))


def _read_json(path: str, what: str) -> Any:
    from spider_deploy.files import read_json_file

    return read_json_file(path, what=what)


def _existing(path: str, robot: str) -> Any:
    """The calibration at ``path`` to update (same robot), or a new one."""
    from spider_deploy.formats.calibration import Calibration, load_calibration

    p = pathlib.Path(path)
    if not p.exists():
        return Calibration(robot_name=robot)
    cal = load_calibration(p)
    if cal.robot_name != robot:
        raise ConfigError(f"{p} is a calibration of {cal.robot_name}, not {robot}: write another file")
    return cal


def table_main(args: argparse.Namespace) -> int:
    from calibration.frames import TableFitConfig, marks_from_dict
    from calibration.table import register_table
    from spider_deploy.formats.calibration import describe_calibration, save_calibration

    cfg = TableFitConfig(max_residual_m=args.max_residual_mm * 1e-3)
    if args.interactive == bool(args.points):
        raise ConfigError("calibrate table: give --points POINTS.json, or --interactive --marks MARKS.json")
    cal = _existing(args.output, args.robot)
    if args.points:
        marks = marks_from_dict(_read_json(args.points, "points file"), where=args.points)
    else:
        if not args.marks:
            raise ConfigError("calibrate table --interactive needs --marks MARKS.json (names and table_xyz)")
        todo = marks_from_dict(_read_json(args.marks, "marks file"), where=args.marks, need_base=False)
        marks = _interactive_marks(args, todo, cfg, cal.hand_mount.transform if cal.hand_mount else None)
        if args.save_points:
            from spider_deploy.files import write_json_atomic

            write_json_atomic(args.save_points, {"points": [
                {"name": m.name, "table_xyz": list(m.table_xyz), "base_xyz": list(m.base_xyz or ())} for m in marks]})
    fit, section = register_table(marks, tool=args.tool, config=cfg)
    cal = cal.with_section(table=section)
    save_calibration(cal, args.output)
    for n, r in zip(fit.names, fit.residuals_m, strict=True):
        print(f"  {n:<12} residual {r * 1e3:7.3f} mm")
    print("\n".join(describe_calibration(cal)))
    print(f"wrote {args.output}")
    return EXIT_OK


def _interactive_marks(args: argparse.Namespace, todo: list, cfg: Any, mount: Any) -> list:
    from calibration.probe import ArmProbe, ToolKinematics, tool_for
    from calibration.table import record_marks
    from spider_deploy.robots import get_robot_spec

    robot = get_robot_spec(args.robot)
    tool = tool_for(robot, args.tool)
    read_line = getattr(args, "_read_line", None) or input
    if args.arm == "twin":
        from calibration.rig import POINTING_HAND_Q, TwinRig

        with TwinRig(robot.name, hand_q=None if args.tool == "flange" else np.asarray(POINTING_HAND_Q)) as rig:
            rig.hold(0.2)
            kin = ToolKinematics(robot, tool, hand_q=rig.hand_q, mount=mount)
            probe = ArmProbe(rig.arm, kin, on_cycle=rig.spin)
            return record_marks(probe, todo, read_line, print, config=cfg)
    kind, _, host = args.arm.partition(":")
    if kind != "franka" or not host:
        raise ConfigError(f"--arm {args.arm!r}: expected 'twin' or franka:HOST")
    from hardware.franka.driver import FrankaArm
    from hardware.franka.libfranka_backend import LibfrankaRobot

    hand = None
    if args.tool != "flange":
        if not args.hand:
            raise ConfigError(f"--tool {args.tool} on the robot needs --hand can:IFACE:CHANNEL (the fingertip "
                              "depends on the hand's joints)")
        from hardware.allegro.config import AllegroDriverConfig, parse_can_arg
        from hardware.allegro.driver import AllegroDriver
        from spider_deploy.clock import WallClock

        kind_h, _, rest = args.hand.partition(":")
        if kind_h != "can":
            raise ConfigError(f"--hand {args.hand!r}: expected can:IFACE:CHANNEL")
        iface, channel = parse_can_arg(rest)
        hand = AllegroDriver(AllegroDriverConfig(interface=iface, channel=channel), WallClock())
    try:
        if hand is not None:
            hand.open()
            hand.start_thread()
            hand.hold()
        with FrankaArm(LibfrankaRobot(host)) as arm:
            kin = ToolKinematics(robot, tool, hand_q=(lambda: hand.state().q) if hand is not None else None,
                                 mount=mount)
            return record_marks(ArmProbe(arm, kin), todo, read_line, print, config=cfg)
    finally:
        if hand is not None:
            hand.close(raise_fault=False)


def offsets_main(args: argparse.Namespace) -> int:
    from calibration.offsets import OffsetConfig, measure_offsets, reference_pose
    from spider_deploy.formats.calibration import describe_calibration, save_calibration
    from spider_deploy.robots import get_robot_spec

    robot = get_robot_spec(args.robot)
    cfg = OffsetConfig(n_trials=args.trials, max_spread_rad=args.max_spread_mrad * 1e-3)
    lim = robot.hand.as_arrays()
    pose = args.reference if args.reference in ("flat",) else _read_json(args.reference, "reference pose file")
    ref = reference_pose(pose, robot.hand.joint_names, lim["lower"], lim["upper"])
    ref_name = args.reference if isinstance(pose, str) else pathlib.Path(args.reference).name
    cal = _existing(args.output, robot.name)
    planted = None
    if args.hand == "twin":
        from calibration.rig import HandFixture, TwinRig
        from hardware.twin.allegro_firmware import FirmwareConfig

        fw = FirmwareConfig()
        if args.twin_plant_seed is not None:
            planted = np.random.default_rng(args.twin_plant_seed).uniform(-0.1, 0.1, len(ref))
            fw = FirmwareConfig(encoder_offset_rad=tuple(float(x) for x in planted))
        with TwinRig(robot.name, firmware=fw) as rig:
            rig.hold(0.3)
            fixture = HandFixture(rig, ref, seating_sigma_rad=0.5e-3, seed=args.twin_plant_seed or 0)
            section = measure_offsets(rig.hand, ref, place=fixture.engage, remove=fixture.release,
                                      advance=rig.advance, config=cfg, reference_name=ref_name)
    else:
        import time

        from hardware.allegro.config import AllegroDriverConfig, parse_can_arg
        from hardware.allegro.driver import AllegroDriver
        from spider_deploy.clock import WallClock

        kind, _, rest = args.hand.partition(":")
        if kind != "can":
            raise ConfigError(f"--hand {args.hand!r}: expected can:IFACE:CHANNEL or twin")
        iface, channel = parse_can_arg(rest)
        read_line = getattr(args, "_read_line", None) or input
        with AllegroDriver(AllegroDriverConfig(interface=iface, channel=channel), WallClock()) as hand:
            hand.start_thread()
            hand.hold()

            def place(k: int) -> None:
                read_line(f"trial {k + 1}/{cfg.n_trials}: the servos will be released; press the "
                          f"hand into the '{ref_name}' pose and hold it, then press Enter ")

            def remove(k: int) -> None:
                read_line("lift the hand out of the pose, press Enter ")

            section = measure_offsets(hand, ref, config=cfg, reference_name=ref_name, advance=time.sleep,
                                      place=place, remove=remove)
    cal = cal.with_section(joint_offsets=section)
    save_calibration(cal, args.output)
    for n, o, r in zip(section.joint_names, section.offsets_rad, section.repeatability_rad, strict=True):
        line = f"  {n:<10} offset {o:+.4f} rad  repeatability {r:.4f} rad"
        if planted is not None:
            line += f"  planted {planted[section.joint_names.index(n)]:+.4f} (error {o - planted[section.joint_names.index(n)]:+.5f})"
        print(line)
    if planted is not None:
        print(f"largest recovery error {np.max(np.abs(np.array(section.offsets_rad) - planted)):.5f} rad")
    print("\n".join(describe_calibration(cal)))
    print(f"wrote {args.output}")
    return EXIT_OK


def _touches(path: str) -> list:
    from calibration.mount import MountTouch

    data = _read_json(path, "touches file")
    if not isinstance(data, dict) or set(data) != {"touches"} or not isinstance(data["touches"], list):
        raise FormatError(f"touches file {path}: expected {{\"touches\": [...]}}")
    out = []
    for i, t in enumerate(data["touches"]):
        w = f"touches file {path}: touches[{i}]"
        if not isinstance(t, dict):
            raise FormatError(f"{w}: expected an object")
        extra = sorted(set(t) - {"site", "arm_q", "hand_q", "point", "base_xyz"})
        if extra:
            raise FormatError(f"{w}: unknown key(s) {extra}")
        try:
            arm, hand = [float(x) for x in t["arm_q"]], [float(x) for x in t["hand_q"]]
            base = None if t.get("base_xyz") is None else tuple(float(x) for x in t["base_xyz"])
            if len(arm) != 7 or len(hand) != 16 or (base is not None and len(base) != 3):
                raise ValueError("arm_q needs 7 values, hand_q 16, base_xyz 3")
            out.append(MountTouch(str(t["site"]), tuple(arm), tuple(hand), str(t["point"]), base))
        except (KeyError, TypeError, ValueError) as err:
            raise FormatError(f"{w}: {err}") from err
    return out


def mount_main(args: argparse.Namespace) -> int:
    from calibration.mount import check_mount, default_mount, fit_mount, mount_calibration
    from spider_deploy.formats.calibration import describe_calibration, save_calibration
    from spider_deploy.robots import get_robot_spec

    robot = get_robot_spec(args.robot)
    cal = _existing(args.output, robot.name)
    if not args.touches:
        if args.fit:
            raise ConfigError("calibrate mount --fit needs --touches TOUCHES.json")
        section = default_mount(robot)
    else:
        touches = _touches(args.touches)
        current = cal.hand_mount.transform if cal.hand_mount is not None else robot.mount
        if args.fit:
            fit = fit_mount(robot, touches, start=current)
            for i, (b, a) in enumerate(zip(fit.residuals_before_m, fit.residuals_m, strict=True)):
                print(f"  touch {i:<3} {touches[i].site:<11} residual {b * 1e3:7.3f} mm before, {a * 1e3:7.3f} mm fitted")
            print(f"mount ({', '.join(f'{x:.5f}' for x in fit.mount.pos)}) m, std "
                  f"{np.linalg.norm(fit.std_translation_m) * 1e3:.3f} mm / {np.degrees(np.linalg.norm(fit.std_rotation_rad)):.3f} deg")
            section = mount_calibration(touches, fit.mount, fit.residuals_m, fit.points)
        else:
            res = check_mount(robot, current, touches)
            for i, r in enumerate(res):
                print(f"  touch {i:<3} {touches[i].site:<11} residual {r * 1e3:7.3f} mm")
            worst = int(np.argmax(res))
            if res[worst] > args.max_residual_mm * 1e-3:
                raise ConfigError(f"touch {worst} ({touches[worst].site} on {touches[worst].point}) is "
                                  f"{res[worst] * 1e3:.2f} mm off with the current mount (limit {args.max_residual_mm} "
                                  "mm): fit it (--fit) or check the touches")
            section = mount_calibration(touches, current, res, {t.point: np.asarray(t.base_xyz) for t in touches
                                                                 if t.base_xyz is not None} or None)
    cal = cal.with_section(hand_mount=section)
    save_calibration(cal, args.output)
    print("\n".join(describe_calibration(cal)))
    print(f"wrote {args.output}")
    return EXIT_OK


def _refuse_existing(path: str, force: bool, inputs: tuple = ()) -> None:
    from spider_deploy.files import check_outputs

    check_outputs([("-o", path)], inputs=inputs, force=force)


def excite_main(args: argparse.Namespace) -> int:
    from calibration.excite import ExcitationConfig, excitation_episode
    from hardware import preflight
    from spider_deploy.errors import SafetyError
    from spider_deploy.formats.episode import save_episode
    from spider_deploy.robots import get_robot_spec

    _refuse_existing(args.output, args.force)
    ep = excitation_episode(args.robot, ExcitationConfig(duration_s=args.duration, seed=args.seed))
    rep = preflight(ep, get_robot_spec(args.robot))
    if not rep.ok:
        raise SafetyError("the excitation episode fails its pre-flight checks; nothing written.\n" + rep.to_text())
    save_episode(ep, args.output)
    print(rep.to_text())
    print(f"wrote {args.output} ({ep.times[-1]:.1f} s); play it (dry-run / play) and fit the twin to its log: "
          f"spider-deploy calibrate twin --log LOG -o twin.json")
    return EXIT_OK


def twin_main(args: argparse.Namespace) -> int:
    from calibration.identify import PARAMETERS, IdentifyConfig, identify, prediction_error, replay
    from spider_deploy.formats.calibration import utc_now
    from spider_deploy.formats.execlog import load_execlog
    from spider_deploy.formats.twin_dynamics import save_twin_dynamics

    _refuse_existing(args.output, args.force, tuple(args.log) + tuple(args.held_out))
    fit_paths = list(args.log)
    held_paths = list(args.held_out)
    if not held_paths and len(fit_paths) >= 2:
        held_paths = [fit_paths.pop()]
    logs = [load_execlog(p) for p in fit_paths]
    held = [load_execlog(p) for p in held_paths]
    robots = sorted({lg.header.robot_name for lg in logs + held})
    if len(robots) != 1:
        raise ConfigError(f"the logs are of different robots {robots}: fit one robot at a time")
    names = tuple(args.params.split(",")) if args.params else tuple(PARAMETERS)
    cfg = IdentifyConfig(parameters=names, max_iter=args.max_iter, workers=args.workers)
    res = identify(logs, cfg, progress=lambda text: print("  " + text, flush=True))
    judged = held or logs
    rows: list[dict[str, Any]] = []
    for p, lg in zip(held_paths or fit_paths, judged, strict=True):
        before = prediction_error(lg, replay(lg, _dyn(res.start)))
        after = prediction_error(lg, replay(lg, res.dynamics))
        rows.append({"log": pathlib.Path(p).name, "held_out": bool(held), "before": before, "after": after})
    print(f"\n{'parameter':<22} {'start':>10} {'fitted':>10} {'95 % interval':<26} identifiable")
    for k in names:
        lo, hi = res.ci95[k]
        print(f"{k:<22} {res.start[k]:>10.5g} {res.values[k]:>10.5g} [{lo:<10.5g}, {hi:<10.5g}]   "
              + ("yes" if res.identifiable[k] else f"no: {res.why_not[k]}"))
    print(f"\nprediction error ({'held-out' if held else 'fitted: no held-out log given'}), RMS / max [rad]:")
    print(f"{'log':<24} {'hand before':>12} {'hand after':>12} {'arm before':>12} {'arm after':>12}")
    for r in rows:
        b, a = r["before"], r["after"]
        print(f"{r['log']:<24} {b['hand_rms_rad']:>12.3e} {a['hand_rms_rad']:>12.3e} {b['arm_rms_rad']:>12.3e} "
              f"{a['arm_rms_rad']:>12.3e}")
    record = res.record([pathlib.Path(p).name for p in fit_paths])
    record["held_out"] = rows
    save_twin_dynamics(res.dynamics, args.output, robot_name=robots[0], created_utc=utc_now(), fit=record,
                       comment=f"fitted by spider-deploy calibrate twin to {len(logs)} log(s)")
    print(f"wrote {args.output}")
    return EXIT_OK


def _dyn(values: dict) -> Any:
    from calibration.identify import dynamics_for

    return dynamics_for(values)


def show_main(args: argparse.Namespace) -> int:
    from spider_deploy.formats.calibration import (
        describe_calibration,
        describe_twin_dynamics,
        load_calibration,
    )
    from spider_deploy.formats.twin_dynamics import TWIN_DYNAMICS_FORMAT, load_twin_dynamics_record

    data = _read_json(args.file, "calibration file")
    if isinstance(data, dict) and data.get("format") == TWIN_DYNAMICS_FORMAT:
        print("\n".join(describe_twin_dynamics(load_twin_dynamics_record(args.file))))
    else:
        print("\n".join(describe_calibration(load_calibration(args.file))))
    sys.stdout.flush()
    return EXIT_OK
