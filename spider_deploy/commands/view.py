"""``spider-deploy view FILE``: open a demo, episode or execution log in Rerun.

A file that is not an ``.rrd`` is turned into one first (next to it, or ``-o``) by
:func:`spider_deploy.viz.recordings.build_recording`, written atomically (a temporary
file in the folder, renamed when complete); an ``.rrd`` that exists is replaced only with
``--force``, and never when it is the file viewed. An execution log is opened as its
``.npz`` or, after a killed run, as the ``.parts`` directory it left (``view L`` also
finds ``L.parts`` when ``L`` was never consolidated). Then the recording is opened in a
local viewer when there is a display (or ``--spawn``), streamed to ``--connect ADDR``,
and/or summarised in the terminal (``--summary``: entities, timelines, row counts).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.viz.recordings import build_recording, detect_kind

__all__ = ["add_view_parser", "view_main"]


def add_view_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "view", help="open a demo, episode or execution log in Rerun",
        description="Open a demo (.npz), episode (.npz), execution log (.npz or its .parts directory) "
        "or Rerun recording (.rrd) in Rerun. Non-.rrd files are converted to an .rrd first.")
    p.add_argument("file", type=Path, help="demo / episode / execution log / .rrd")
    p.add_argument("-o", "--out", type=Path, default=None,
                   help="where to write the .rrd (default: FILE with the suffix .rrd)")
    p.add_argument("--force", action="store_true", help="replace the .rrd if it exists (never the file viewed)")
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


def _input_path(path: Path) -> Path:
    """The file to open: ``path``, or the ``.parts`` directory a killed run left for it."""
    from spider_deploy.files import check_input_file
    from spider_deploy.formats.execlog import parts_dir

    if path.is_dir():
        if not path.name.endswith(".parts"):
            raise FormatError(f"{path}: is a directory that is not an execution log's .parts directory")
        return path
    if not path.exists() and parts_dir(path).is_dir():
        return parts_dir(path)
    return check_input_file(path, what="file")


def _write_recording(path: Path, rrd: Path, args: argparse.Namespace) -> tuple[str, list[str]]:
    """:func:`build_recording` into a new temporary file beside ``rrd``, renamed over it when
    complete (a failed or killed conversion leaves ``rrd`` as it was)."""
    import tempfile

    rrd.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{rrd.stem}.", suffix=".tmp.rrd", dir=rrd.parent)
    os.close(fd)
    try:
        out = build_recording(path, Path(tmp), episode_path=args.episode, robot_model=args.robot_model, fps=args.fps)
        os.chmod(tmp, 0o644)
        os.replace(tmp, rrd)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


def view_main(args: argparse.Namespace) -> int:
    from spider_deploy.files import check_input_file, check_outputs

    path: Path = _input_path(args.file)
    if args.episode is not None:
        check_input_file(args.episode, what="--episode")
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
        check_outputs([("--out" if args.out is not None else "the recording", rrd)],
                      inputs=[path, args.episode] if path.is_file() else [args.episode], force=args.force)
        kind, notes = _write_recording(path, rrd, args)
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
