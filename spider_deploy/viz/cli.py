"""``spider-deploy view FILE``: open a demo, episode or execution log in Rerun.

A file that is not an ``.rrd`` is turned into one first (next to it, or ``-o``): the
kind is read from its ``format`` entry (HOI-npz demo, episode, execution log, or an
execution log's ``.parts`` directory after a crash). Then the recording is opened in a
local viewer when there is a display (or ``--spawn``), streamed to ``--connect ADDR``,
and/or summarised in the terminal (``--summary``: entities, timelines, row counts).

Wired into ``spider_deploy/cli.py`` by name (``add_view_parser`` / ``view_main``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from spider_deploy.errors import ConfigError, FormatError

__all__ = ["add_view_parser", "build_recording", "detect_kind", "view_main"]

KINDS = ("demo", "episode", "execution", "rrd")


def add_view_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "view", help="open a demo, episode or execution log in Rerun",
        description="Open a demo (.npz), episode (.npz), execution log (.npz or its .parts directory) "
        "or Rerun recording (.rrd) in Rerun. Non-.rrd files are converted to an .rrd first.")
    p.add_argument("file", type=Path, help="demo / episode / execution log / .rrd")
    p.add_argument("-o", "--out", type=Path, default=None,
                   help="where to write the .rrd (default: FILE with the suffix .rrd)")
    p.add_argument("--spawn", action="store_true", help="open a local viewer even without a detected display")
    p.add_argument("--no-viewer", action="store_true", help="only write the .rrd (and --summary)")
    p.add_argument("--connect", metavar="ADDR", default=None,
                   help="stream to a running viewer at HOST:PORT or rerun+http://HOST:PORT/proxy")
    p.add_argument("--summary", action="store_true", help="print the recording's entities and timelines")
    p.add_argument("--episode", type=Path, default=None,
                   help="for an execution log: the episode it executed (adds the object reference)")
    p.add_argument("--robot-model", action=argparse.BooleanOptionalAction, default=True,
                   help="draw the robot from its MuJoCo model (default on; needs spider_deploy.robots.models)")
    p.add_argument("--fps", type=float, default=None, help="frame rate of a SPIDER keypoints demo (not stored there)")
    return p


def detect_kind(path: Path) -> str:
    """``demo``, ``episode``, ``execution`` or ``rrd`` from the file's content."""
    path = Path(path)
    if path.is_dir():
        if path.name.endswith(".parts"):
            return "execution"
        raise FormatError(f"{path}: a directory that is not an execution log's .parts directory")
    if not path.is_file():
        raise FormatError(f"{path}: file not found")
    if path.suffix == ".rrd":
        return "rrd"
    try:
        with np.load(path, allow_pickle=False) as d:
            keys = set(d.files)
            fmt = str(d["format"]) if "format" in keys else ""
    except (OSError, ValueError) as err:
        raise FormatError(f"{path}: not an .npz or .rrd file ({err})") from err
    from spider_deploy.formats import EPISODE_FORMAT, EXECLOG_FORMAT, HOI_FORMAT

    if fmt == HOI_FORMAT or (not fmt and "qpos_wrist_right" in keys):
        return "demo"
    if fmt == EPISODE_FORMAT:
        return "episode"
    if fmt == EXECLOG_FORMAT:
        return "execution"
    raise FormatError(f"{path}: format {fmt!r} is not one view opens; expected {HOI_FORMAT!r}, "
                      f"{EPISODE_FORMAT!r} or {EXECLOG_FORMAT!r}")


def _demo_contacts(demo):
    """Signed fingertip-to-surface distances (T, 5) [m] via ``retarget.mesh.MeshSDF``, or None."""
    if demo.object_vertices is None:
        return None
    try:
        from retarget.mesh import MeshSDF
    except ImportError:
        return None
    from spider_deploy import geometry as geo

    sdf = MeshSDF(demo.object_vertices, demo.object_faces)
    tips = geo.pose_apply(geo.pose_inverse(demo.object_pose)[:, None, :], demo.fingertips)
    return sdf.signed_distance(tips.reshape(-1, 3)).reshape(demo.n_frames, 5)


def _robot_model(robot_name: str):
    """The robot's MuJoCo model from ``spider_deploy.robots.models``, or None (with the reason)."""
    try:
        from spider_deploy.robots.models import load_model
    except ImportError as err:
        return None, f"robot model loader not available ({err})"
    try:
        return load_model(robot_name), ""
    except Exception as err:  # a missing asset must not stop the viewer
        return None, f"robot model {robot_name!r} could not be loaded ({err})"


def build_recording(path: Path, out: Path, *, kind: str | None = None, episode_path: Path | None = None,
                    robot_model: bool = True, fps: float | None = None, target=None) -> tuple[str, list[str]]:
    """Convert ``path`` into the recording ``out`` (or ``target``); returns ``(kind, notes)``."""
    from spider_deploy.viz.rr_util import RecordingTarget, close_recording, open_recording

    kind = kind or detect_kind(path)
    notes: list[str] = []
    tgt = target or RecordingTarget(path=out)
    if kind == "demo":
        from spider_deploy.formats import load_demo
        from spider_deploy.viz.demo_log import demo_focus, log_demo
        from spider_deploy.viz.rr_util import make_blueprint

        demo = load_demo(path, fps=fps) if fps is not None else load_demo(path)
        dist = _demo_contacts(demo)
        if dist is None:
            notes.append("no contact flags (needs the object mesh and retarget.mesh)")
        rec = open_recording("demo", tgt, blueprint=make_blueprint("demo", focus=demo_focus(demo)))
        try:
            log_demo(rec, demo, tip_distance=dist)
        finally:
            close_recording(rec)
    elif kind == "episode":
        from spider_deploy.formats import load_episode
        from spider_deploy.viz.retarget_log import log_episode
        from spider_deploy.viz.rr_util import make_blueprint

        ep = load_episode(path)
        model = None
        if robot_model:
            model, why = _robot_model(ep.robot_name)
            if model is None:
                notes.append(why + "; joints and object only")
        from spider_deploy.viz.scene_log import model_focus

        rec = open_recording("episode", tgt, blueprint=make_blueprint(
            "episode", joint_names=ep.joint_names, focus=model_focus(model) if model is not None else None))
        try:
            log_episode(rec, ep, model=model)
        finally:
            close_recording(rec)
    elif kind == "execution":
        from spider_deploy.formats import load_episode, load_execlog
        from spider_deploy.viz.exec_log import log_execlog
        from spider_deploy.viz.rr_util import make_blueprint

        log = load_execlog(path)
        ep = load_episode(episode_path) if episode_path is not None else None
        if ep is not None and ep.content_hash != log.header.episode_hash:
            raise FormatError(f"{episode_path}: episode hash {ep.content_hash[:12]} is not the one this log "
                              f"executed ({log.header.episode_hash[:12]})")
        model = None
        if robot_model:
            model, why = _robot_model(log.header.robot_name)
            if model is None:
                notes.append(why + "; joints only")
        names = tuple(log.header.arm_joint_names) + tuple(log.header.hand_joint_names)
        from spider_deploy.viz.scene_log import model_focus

        rec = open_recording("execution", tgt, blueprint=make_blueprint(
            "execution", joint_names=names, focus=model_focus(model) if model is not None else None))
        try:
            log_execlog(rec, log, model=model, episode=ep)
        finally:
            close_recording(rec)
        if not log.complete:
            notes.append("log recovered from a crash (incomplete)")
    else:
        raise ConfigError(f"build_recording: kind {kind!r}; valid: {list(KINDS[:3])}")
    return kind, notes


def _has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _rerun_executable() -> str | None:
    exe = shutil.which("rerun")
    if exe:
        return exe
    cand = Path(sys.executable).with_name("rerun")
    return str(cand) if cand.exists() else None


def _print_summary(rrd: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    from spider_deploy.viz.rrd_read import blueprint_views, read_rrd

    s = read_rrd(rrd)
    tab = Table(title=f"{rrd} ({s.size_bytes / 1024:.0f} KiB, {s.application_id}, "
                f"blueprint: {'yes' if s.has_blueprint else 'no'})", title_justify="left")
    tab.add_column("entity", no_wrap=True)
    for c in ("rows", "static", "timelines", "components"):
        tab.add_column(c, justify="right" if c == "rows" else "left")
    for path in sorted(s.entities):
        e = s.entities[path]
        if path.startswith("/__"):
            continue
        comps = sorted({c.split(":")[0] for c in e.components})
        tab.add_row(path, str(e.rows), "yes" if e.static_rows else "", ", ".join(sorted(e.timelines)),
                    ", ".join(comps))
    con = Console()
    if not con.is_terminal:
        con = Console(width=200)  # a pipe or a log file: do not cut entity paths at 80 columns
    con.print(tab)
    views = blueprint_views(rrd)
    if views:
        con.print("blueprint views: " + ", ".join(f"{k} '{n}' ({o})" for k, n, o in views))


def _send_rrd(rrd: Path, addr: str) -> None:
    import rerun as rr

    from spider_deploy.viz.rr_util import grpc_url

    rd = rr.chunk.RrdReader(rrd)
    recs = rd.recordings()
    if not recs:
        raise FormatError(f"{rrd}: holds no recording")
    rec = rr.RecordingStream(recs[0].application_id, recording_id=recs[0].recording_id)
    rec.connect_grpc(grpc_url(addr))
    for bp in rd.blueprints():
        rr.send_chunks(rd.stream(store=bp), recording=rec)
    rr.send_chunks(rd.stream(store=recs[0]), recording=rec)
    rec.flush()
    rec.disconnect()


def view_main(args: argparse.Namespace) -> int:
    path: Path = args.file
    kind = detect_kind(path)
    if kind == "rrd":
        rrd = path
        if args.out is not None:
            raise ConfigError("view: -o/--out only applies when FILE is not an .rrd")
    else:
        if args.out is not None:
            rrd = args.out
        else:
            base = path.with_name(path.name[: -len(".parts")]) if path.name.endswith(".parts") else path
            rrd = base.with_suffix(".rrd")
        if rrd.suffix != ".rrd":
            raise ConfigError(f"view: --out {str(rrd)!r} must end in .rrd")
        kind, notes = build_recording(path, rrd, episode_path=args.episode, robot_model=args.robot_model,
                                      fps=args.fps)
        print(f"wrote {rrd} ({kind}, {rrd.stat().st_size / 1024:.0f} KiB)")
        for n in notes:
            print(f"  note: {n}")
    if args.summary:
        _print_summary(rrd)
    if args.connect:
        _send_rrd(rrd, args.connect)
        print(f"sent {rrd} to {args.connect}")
    if args.no_viewer:
        return 0
    if not (args.spawn or _has_display()):
        if not args.connect:
            print(f"no display found: open it elsewhere with `rerun {rrd}` (or pass --spawn / --connect ADDR)")
        return 0
    exe = _rerun_executable()
    if exe is None:
        print(f"Rerun viewer executable not found; open {rrd} with `rerun {rrd}`", file=sys.stderr)
        return 1
    subprocess.Popen([exe, str(rrd)], start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print(f"opened {rrd} in the Rerun viewer")
    return 0
