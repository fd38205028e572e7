"""``spider-deploy retarget``: demo → episode, with a progress bar and a summary table.

::

    spider-deploy retarget DEMO -o EPISODE.npz --report REPORT.json \\
        [--robot franka_allegro|allegro_floating] [--backend cpu|warp] [--preset NAME] [--seed N]
        [--threads N] [--device DEV]

``DEMO`` is a demo file (HOI-npz v1) or ``default`` (the embedded default demo). Besides the
episode it writes the kinematic-reference file (``--kinref``, default ``EPISODE.kinref.npz``);
when that file already exists and fits the run (same demo, robot model, clock and IK
settings) it is reused and the IK is skipped. It writes the JSON report (``--report``) and,
next to the report, a PNG figure. The placement of the
demo on the table is searched unless ``--placement FILE`` gives one; the chosen placement is
written to ``EPISODE.placement.json``.

``--calibration calib.json`` (a calibration file of the robot, ``spider-deploy calibrate``):
its hand mount goes into every model build (the episode records the mounted model's
identity, which ``check`` / ``dry-run`` / ``play`` then need the same file for), and its table
frame decides the table height (the searched placement's, under the object's start; a
``--placement`` must agree within 5 mm). ``--object-at X,Y,YAW`` (mm, mm, degrees, table
frame) puts the demo's object start there instead of searching. The report's
``calibration`` records the file's hash and dates, ``placement_table`` the object's start in
table coordinates (what ``play`` tells the operator).

``--twin-dynamics twin.json`` (a twin-dynamics file of the robot, ``spider-deploy calibrate
twin``): the retargeting scene's nominal world takes the fitted values (hand joint damping,
friction, armature and servo strength, arm friction, armature and impedance, object mass
and friction) and the dynamics variations are drawn around them, their latency centred on
the fitted hand latency (:mod:`retarget.twin_centre`). The gear friction the plan's hand
feels is the fitted one less the driver's default friction compensation. A file of another
robot is refused. The report's ``scene.twin_dynamics`` and ``variations.twin_dynamics``
(also in the episode) record the file's hash, robot, date and the fields applied.

Success needs more than object tracking: the demo's hand must touch the object, and the
robot must touch it during the demo's contact phases (``retarget.evaluate.check_contacts``;
the report's ``contact_check`` entry says why not). A demo in which no fingertip ever touches the
object is refused (exit 2): there is nothing to retarget. A ``--duration`` stretch without
contact is retargeted but is not a success.

The written episode goes through the pre-flight of ``spider-deploy check``
(``hardware.preflight``, default settings); the report's ``preflight`` entry holds its
result (``ok``, ``violations``), and a failure is printed.

Exit code: 0 when the retargeted trajectory meets SPIDER's success rule (contacts included)
and the episode passes the pre-flight, 1 when it was written but does not (the output says
which), 2 when the input was refused (bad file, bad option, a demo without contact).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from retarget.files import RetargetFiles

__all__ = ["add_retarget_parser", "preflight_of", "retarget_demo_to_files", "retarget_main", "write_retarget_recording"]


def add_retarget_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``retarget`` command to ``subparsers`` and return its parser."""
    from retarget.backends import BACKENDS
    from retarget.config import PRESETS
    from spider_deploy.robots import robot_names

    p = subparsers.add_parser(
        "retarget", help="demo -> physically feasible episode (SPIDER)",
        description="Retarget a human demo to the robot: placement, IK reference (the IK-only "
        "baseline), SPIDER's annealed sampling with contact guidance and dynamics variations, "
        "feasibility checks, episode export. Exit 0 when SPIDER's success rule holds, 1 when not.")
    p.add_argument("demo", help="demo file (HOI-npz v1), or 'default' for the embedded default demo")
    p.add_argument("-o", "--output", required=True, type=pathlib.Path, help="episode file to write (.npz)")
    p.add_argument("--report", type=pathlib.Path, help="JSON report to write (a PNG figure goes next to it)")
    p.add_argument("--force", action="store_true",
                   help="replace outputs that exist (the episode, its placement, the report; never an input)")
    p.add_argument("--robot", default="franka_allegro", choices=[r for r in robot_names()], help="robot (default %(default)s)")
    p.add_argument("--backend", default="cpu", choices=sorted(BACKENDS), help="rollout backend (default %(default)s)")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="optimizer preset (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="optimizer and variation seed (default %(default)s)")
    p.add_argument("--threads", type=int, metavar="N",
                   help="worker threads of the cpu backend (default: every core this process may use; "
                   "the result does not depend on it)")
    p.add_argument("--device", help="Warp device of the warp backend, e.g. cpu or cuda:0 (default: Warp's default)")
    p.add_argument("--placement", type=pathlib.Path, help="placement file (JSON) instead of the automatic search")
    p.add_argument("--calibration", type=pathlib.Path, metavar="calib.json",
                   help="calibration file of the robot: its hand mount in every model, its table frame for the "
                   "placement (table height; the object's start recorded in table coordinates)")
    p.add_argument("--twin-dynamics", type=pathlib.Path, metavar="twin.json",
                   help="twin-dynamics file of the robot (spider-deploy calibrate twin): the scene's nominal world "
                   "takes its values and the dynamics variations are drawn around them")
    p.add_argument("--object-at", metavar="X,Y,YAW",
                   help="with --calibration: the object's start at table x, y [mm] and yaw [deg] instead of the "
                   "placement search")
    p.add_argument("--kinref", type=pathlib.Path,
                   help="kinematic-reference file: reused when it exists and fits, else written (default EPISODE.kinref.npz)")
    p.add_argument("--object-density", type=float, help="object density [kg/m^3] (default 500)")
    p.add_argument("--object-mass", type=float, help="object mass [kg] (overrides the density)")
    p.add_argument("--fps", type=float, help="frame rate of a SPIDER keypoints demo (that layout stores none)")
    p.add_argument("--duration", type=float, help="retarget only the first DURATION seconds of the demo")
    p.add_argument("--ik-only", action="store_true", help="skip the physics optimization (episode = IK-only baseline)")
    p.add_argument("--no-refine", action="store_true", help="skip the re-optimization of divergent stretches")
    p.add_argument("--refine-budget", type=float, metavar="S",
                   help="refine only if the run plus the refinement's estimated cost stays within S seconds "
                   "(default: always; a budget makes the result depend on the machine's speed)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="pipeline config override, e.g. --set targets.grip_depth=0.015 (repeatable)")
    p.add_argument("--recording", type=pathlib.Path, help="also write a Rerun recording of the episode (.rrd)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _overrides(items: list[str]) -> dict:
    from spider_deploy.errors import ConfigError

    out: dict = {}
    for it in items:
        if "=" not in it:
            raise ConfigError(f"--set {it!r}: expected KEY=JSON (e.g. targets.grip_depth=0.015)")
        key, val = it.split("=", 1)
        try:
            v = json.loads(val)
        except json.JSONDecodeError:
            v = val
        d = out
        parts = key.split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


class _Progress:
    """Rich progress bar: stage, tick, iteration and the current best cost."""

    def __init__(self, console) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                            TimeElapsedColumn(), console=console, transient=False)
        self.task = self.bar.add_task("starting", total=1.0)
        self.stage = ""

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        self.bar.__exit__(*exc)

    def __call__(self, kind: str, payload) -> None:
        if kind == "stage":
            name, detail = payload
            self.stage = name
            self.bar.update(self.task, description=f"[bold]{name}[/bold]")
        elif kind == "optimizer":
            ev = payload
            frac = (ev.step + (0 if ev.tick_done else (ev.iteration + 1) / max(ev.n_iterations, 1)
                               * min(ev.n_steps - ev.step, ev.n_steps / ev.n_ticks))) / max(ev.n_steps, 1)
            self.bar.update(self.task, total=1.0, completed=min(frac, 1.0),
                            description=f"[bold]{self.stage}[/bold] tick {ev.tick + 1}/{ev.n_ticks} "
                            f"it {ev.iteration + 1}/{ev.n_iterations} cost {ev.best_score:.4f}"
                            + (f" guidance {ev.guidance:.2f}" if ev.guidance > 0 else ""))


def _summary_table(report: dict):
    from rich.table import Table

    t = Table(title="retarget summary")
    t.add_column("metric")
    t.add_column("optimized", justify="right")
    t.add_column("IK-only", justify="right")
    ik = report.get("ik_only", {})

    def fmt(v, unit=""):
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "yes" if v else "no"
        return f"{v:.3f}{unit}"

    rows = [("object position error mean", "object_pos_err_mean_m", " m"),
            ("object position error final", "object_pos_err_final_m", " m"),
            ("object position error max", "object_pos_err_max_m", " m"),
            ("object rotation error mean", "object_rot_err_mean_rad", " rad"),
            ("lift ratio", "lift_ratio", ""),
            ("success (SPIDER rule)", "success_spider", ""),
            ("success (strict rule)", "success_strict", "")]
    for label, key, unit in rows:
        t.add_row(label, fmt(report.get(key), unit), fmt(ik.get(key), unit))
    t.add_row("wall time", fmt(report.get("wall_s"), " s"), "")
    t.add_row("demo frames / s", fmt(report.get("frames_per_s")), "")
    t.add_row("sim steps / s", fmt(report.get("sim_steps_per_s")), "")
    feas = report.get("feasibility", {})
    t.add_row("feasibility checks", "ok" if feas.get("ok") else "see report", "")
    con = report.get("contact_check") or {}
    t.add_row("robot touches the object in the demo's contact phases",
              "yes" if con.get("ok") else "no", "yes" if (ik.get("contact_check") or {}).get("ok") else "no")
    pf = report.get("preflight")
    if pf is not None:
        t.add_row("pre-flight (spider-deploy check)", "ok" if pf.get("ok") else "FAILED", "")
    return t


def retarget_demo_to_files(demo: str | pathlib.Path, episode: str | pathlib.Path, *, report: str | pathlib.Path | None = None,
                           recording: str | pathlib.Path | None = None, **kw) -> RetargetFiles:
    """:func:`retarget.retarget_to_files` plus the views: the report's PNG figure next to
    ``report`` and, with ``recording``, a Rerun recording. ``kw`` are
    :func:`retarget.retarget_to_files`'s options."""
    from retarget import retarget_to_files

    files = retarget_to_files(demo, episode, report=report, **kw)
    cal = (kw.get("overrides") or {}).get("calibration")
    files.report["preflight"] = preflight_of(files.output.episode, mount=None if cal is None else cal.mount)
    if report is not None:
        from spider_deploy.files import write_json_atomic

        write_json_atomic(report, files.report, sort_keys=True)  # with the pre-flight's result
        try:
            files.artifacts["report figure"] = _figure(files.output, pathlib.Path(report).with_suffix(".png"))
        except ImportError:  # matplotlib missing: the JSON report is the record
            pass
    if recording is not None:
        files.artifacts["recording"] = write_retarget_recording(files.output, pathlib.Path(recording))
    return files


def preflight_of(episode, mount=None) -> dict:
    """The pre-flight of ``spider-deploy check`` (default settings) on a retargeted
    episode: its report as a dict (``ok``, ``violations`` with messages, ``checks``,
    ``summary``). ``mount``: the calibrated hand mount it was made with (the model it is
    checked against and whose kinematics the clearance checks use)."""
    from hardware import PreflightConfig, preflight
    from spider_deploy.robots import get_robot_spec

    robot = get_robot_spec(episode.robot_name)
    kw = {}
    if mount is not None:
        from spider_deploy.robots.models import load_model, robot_identity

        ident = robot_identity(robot.name, mount=mount)
        kw = {"expected_identity": (ident["name"], ident["sha256"]), "fk_model": load_model(robot.name, mount=mount)}
    return preflight(episode, robot, config=PreflightConfig(), **kw).to_dict()


def write_retarget_recording(out, path: pathlib.Path) -> pathlib.Path:
    """Rerun recording of a retargeting run: the scene (static geometry, then body poses),
    the IK reference vs the optimized joints, the object against the demo, contacts, the
    cost per step and per iteration / tick (best and mean), and the variations used."""
    import numpy as np

    from spider_deploy.viz.retarget_log import RetargetRecorder

    ep = out.episode
    prob = out.prepared.problem
    ref = out.prepared.reference
    with RetargetRecorder(path, joint_names=ep.joint_names, model=prob.model, tip_names=ep.tip_names) as rec:
        rec.log_trajectory(np.asarray(ref.times), np.asarray(ref.q), kind="reference")
        if out.result is not None:
            rec.log_result(out.result, target_pose=np.asarray(prob.object_ref))
            vs = getattr(out.result, "variation_set", None)
            if vs is not None and vs.n:
                rec.log_variations([{"variation": i, **{k: float(vs.column(k)[i]) for k in vs.names}}
                                    for i in range(vs.n)])
        else:
            rec.log_trajectory(np.asarray(ep.times), np.asarray(ep.q), kind="optimized")
        rec.log_contact_flags(np.asarray(ep.times), np.asarray(ep.tip_contact), ep.tip_names)
    return path


def _figure(out, path: pathlib.Path) -> pathlib.Path:
    import numpy as np

    from spider_deploy import geometry as geo
    from spider_deploy.viz.reports import retarget_figure

    rep = out.final
    dr = out.prepared.demo_robot
    t = rep.times - rep.times[0]
    ref = geo.interpolate_poses(dr.times, dr.object_pose, t, extrapolate="clamp")
    pe = np.linalg.norm(rep.object_pose[:, :3] - ref[:, :3], axis=1)
    re = geo.quat_angle(rep.object_pose[:, 3:], ref[:, 3:])
    r = out.report
    ik = r["ik_only"]
    abl = {"IK-only": {k: ik[k] for k in ("object_pos_err_mean_m", "object_rot_err_mean_rad") if ik.get(k) is not None},
           "optimized": {k: r[k] for k in ("object_pos_err_mean_m", "object_rot_err_mean_rad") if r.get(k) is not None}}
    return retarget_figure(path, times=t, object_pos_err=pe, object_rot_err=re, joint_names=out.episode.joint_names,
                           q_opt=out.episode.q, q_ref=out.prepared.reference.q, ref_times=out.prepared.reference.times,
                           ablation=abl, title=f"retarget {out.prepared.demo.object_name} -> {r['robot']} "
                           f"({r['backend']}, {r['preset']})")


def _guard_paths(args: argparse.Namespace) -> None:
    """Every input and output path checked before any work (:func:`spider_deploy.files.check_outputs`):
    outputs that exist need ``--force`` and are never an input; the kinematic reference is a
    cache (reused when it fits, else replaced) but must load as one."""
    from spider_deploy.files import check_input_file, check_outputs

    inputs = [] if str(args.demo) == "default" else [check_input_file(args.demo, what="demo")]
    if args.placement is not None:
        from spider_deploy.formats.placement import load_placement

        inputs.append(check_input_file(args.placement, what="--placement"))
        load_placement(args.placement)  # a bad placement is refused now, not inside the pipeline
    if getattr(args, "calibration", None) is not None:
        inputs.append(check_input_file(args.calibration, what="--calibration"))
    if getattr(args, "twin_dynamics", None) is not None:
        inputs.append(check_input_file(args.twin_dynamics, what="--twin-dynamics"))
    ep = args.output
    kinref = args.kinref or ep.with_name(ep.stem + ".kinref.npz")
    check_outputs([("-o/--output", ep), ("the placement file", ep.with_name(ep.stem + ".placement.json")),
                   ("--kinref", kinref), ("--report", args.report),
                   ("--report's figure", args.report.with_suffix(".png") if args.report else None),
                   ("--recording", args.recording)],
                  inputs=inputs, force=args.force, may_exist=("--kinref",))
    if (kinref.exists() or kinref.is_symlink()) and not args.force:  # a cache, but one: a damaged file is not silently replaced
        from spider_deploy.formats.kinref import load_kinref

        load_kinref(check_input_file(kinref, what="--kinref"))


def _check_duration(args: argparse.Namespace) -> None:
    """``--duration`` and the demo's own length at least
    :data:`retarget.pipeline_config.MIN_RETARGET_S`, before any work."""
    from retarget.pipeline_config import check_demo_length, check_duration

    check_duration(args.duration, "--duration")
    if str(args.demo) != "default":
        from retarget.files import load_demo_arg

        check_demo_length(load_demo_arg(str(args.demo), args.seed, fps=getattr(args, "fps", None)), str(args.demo))


def _calibration(args: argparse.Namespace):
    """The run's :class:`~spider_deploy.table_frame.CalibrationRef` (None without
    ``--calibration``) and the placement ``--object-at`` asks for (None: searched or the
    ``--placement`` file)."""
    from spider_deploy.errors import ConfigError

    if args.calibration is None:
        if args.object_at is not None:
            raise ConfigError("--object-at is in table coordinates: it needs --calibration")
        return None, None
    from spider_deploy.formats.calibration import load_calibration
    from spider_deploy.table_frame import calibration_ref

    cal = load_calibration(args.calibration)
    if cal.robot_name != args.robot:
        raise ConfigError(f"--calibration {args.calibration} is for robot {cal.robot_name!r}, not --robot {args.robot}")
    ref = calibration_ref(cal, args.calibration)
    if args.object_at is None:
        return ref, None
    if args.placement is not None:
        raise ConfigError("--object-at and --placement both place the demo: give one")
    if ref.table is None:
        raise ConfigError(f"--object-at: {args.calibration} has no table frame (spider-deploy calibrate table)")
    parts = args.object_at.split(",")
    try:
        x, y, yaw = (float(v) for v in parts)
    except ValueError:
        raise ConfigError(f"--object-at {args.object_at!r}: expected X,Y,YAW (mm, mm, degrees)") from None
    import math

    if not all(math.isfinite(v) for v in (x, y, yaw)) or max(abs(x), abs(y)) > 2000.0:
        raise ConfigError(f"--object-at {args.object_at!r}: x and y must be finite, within ±2000 mm")
    from retarget.files import load_demo_arg

    d = load_demo_arg(str(args.demo), args.seed, fps=getattr(args, "fps", None))
    return ref, ref.table.placement_for(d.object_pose[0], d.table_height, x * 1e-3, y * 1e-3, math.radians(yaw))


def _twin_dynamics(args: argparse.Namespace):
    """The run's :class:`retarget.TwinCentre` (None without ``--twin-dynamics``): the file
    read and checked against ``--robot``, with the Allegro driver's default friction
    compensation (what the robot's driver takes off the gear friction)."""
    if getattr(args, "twin_dynamics", None) is None:
        return None
    from hardware.allegro.config import AllegroDriverConfig
    from retarget import load_twin_centre

    drv = AllegroDriverConfig()
    return load_twin_centre(args.twin_dynamics, robot=args.robot,
                       gear_compensation=(drv.friction_coulomb_nm, drv.friction_viscous_nm_s))


def retarget_main(args: argparse.Namespace) -> int:
    """Run the ``retarget`` command; returns the exit code (see the module docstring)."""
    from rich.console import Console

    _guard_paths(args)
    _check_duration(args)
    calibration, placement_at = _calibration(args)
    twin = _twin_dynamics(args)

    overrides = _overrides(args.set)
    if args.object_density is not None:
        overrides.setdefault("object", {})["density"] = args.object_density
    if args.object_mass is not None:
        overrides.setdefault("object", {})["mass"] = args.object_mass
    if args.duration is not None:
        overrides["duration"] = args.duration
    if args.ik_only:
        overrides["optimize"] = False
    if args.no_refine:
        overrides["refine"] = False
    if args.refine_budget is not None:
        overrides["refine_budget_s"] = args.refine_budget
    if args.threads is not None:
        overrides["threads"] = args.threads
    if args.device is not None:
        overrides["device"] = args.device
    if calibration is not None:
        overrides["calibration"] = calibration
    if twin is not None:
        overrides["twin_dynamics"] = twin
    console = Console(stderr=True)
    command = "spider-deploy retarget " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "spider-deploy retarget"
    t0 = time.perf_counter()
    kw = dict(report=args.report, robot=args.robot, backend=args.backend, preset=args.preset, seed=args.seed,
              placement=placement_at if placement_at is not None else args.placement, kinref=args.kinref, overrides=overrides, recording=args.recording,
              command=command, fps=args.fps)
    if args.quiet:
        files = retarget_demo_to_files(args.demo, args.output, **kw)
    else:
        with _Progress(console) as prog:
            files = retarget_demo_to_files(args.demo, args.output, progress=prog, **kw)
    out = Console()
    rep = files.report
    out.print(_summary_table(rep))
    for name, path in files.artifacts.items():
        out.print(f"{name}: {path}")
    if "twin_dynamics" in rep.get("scene", {}):
        from retarget.twin_centre import describe

        out.print(describe(rep["scene"]["twin_dynamics"]), markup=False)
    out.print(f"done in {time.perf_counter() - t0:.1f} s")
    code = 0
    con = rep.get("contact_check") or {}
    if not rep.get("success_spider"):
        why = con.get("reason") or "the object does not follow the demo (SPIDER's rule: mean errors < 0.1 m, 0.5 rad)"
        out.print(f"not a success: {why}", markup=False)
        code = 1
    pf = rep.get("preflight") or {}
    if not pf.get("ok", False):
        out.print(f"the episode fails the pre-flight (spider-deploy check would refuse it): "
                  f"{len(pf.get('violations', []))} violation(s)", markup=False)
        for v in pf.get("violations", []):
            out.print(f"  - [{v['check']}] {v['message']}", markup=False)
        code = 1
    return code
