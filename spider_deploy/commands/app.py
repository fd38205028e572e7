"""``spider-deploy demo``: every stage on the embedded default demo, no data or hardware.

Stages, each writing its artifacts into ``--out`` (default ``spider_deploy_out/``):

1. the procedural default demonstration (HOI-npz v1) and its Rerun recording;
2. retargeting (SPIDER, CPU backend, ``cpu`` preset): kinematic reference, episode,
   JSON + PNG report, recording;
3. pre-flight checks of the episode against every limit;
4. a lockstep dry-run on the MuJoCo twin through the real drivers: execution log,
   JSON + PNG report, recording.

It ends with a table naming every artifact. Exit code 0 when every stage succeeded,
1 when a stage ran but failed its own criterion (e.g. the dry-run stopped on a fault).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["DemoRun", "add_demo_parser", "demo_main", "run_demo"]


@dataclass
class DemoRun:
    """What :func:`run_demo` produced: artifacts by name, per-stage status and figures."""

    out: pathlib.Path
    artifacts: dict[str, pathlib.Path] = field(default_factory=dict)
    stages: list[tuple[str, str, str]] = field(default_factory=list)  # (stage, status, detail)

    @property
    def ok(self) -> bool:
        return all(s == "ok" for _, s, _ in self.stages)


def _stage(run: DemoRun, name: str, fn: Callable[[], str]) -> bool:
    t0 = time.perf_counter()
    try:
        detail = fn()
    except Exception as err:  # a failing stage is reported, later stages that need it skip
        run.stages.append((name, "failed", f"{type(err).__name__}: {err}"))
        return False
    run.stages.append((name, "ok", f"{detail} ({time.perf_counter() - t0:.1f} s)"))
    return True


def run_demo(out: str | pathlib.Path, *, seed: int = 0, preset: str = "cpu",
             recordings: bool = True, dry_run_stage: bool = True) -> DemoRun:
    """Run every stage on the default demo into ``out``; see the module docstring."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = DemoRun(out=out)
    a = run.artifacts

    def demo_stage() -> str:
        from spider_deploy.demos import write_default_demo
        from spider_deploy.formats import load_demo

        a["demo"] = write_default_demo(out / "demo.npz", seed=seed)
        d = load_demo(a["demo"])
        if recordings:
            from spider_deploy.viz.recordings import build_recording

            build_recording(a["demo"], out / "demo.rrd", kind="demo")
            a["demo recording"] = out / "demo.rrd"
        return f"{d.n_frames} frames, {d.duration:.2f} s"

    if not _stage(run, "demo", demo_stage):
        return run

    def retarget_stage() -> str:
        from spider_deploy.commands.retarget import retarget_demo_to_files

        res = retarget_demo_to_files(a["demo"], out / "episode.npz", report=out / "retarget_report.json",
                                     preset=preset, seed=seed, recording=(out / "retarget.rrd") if recordings else None)
        a.update(res.artifacts)
        r = res.report
        if not r["success_strict"]:
            raise RuntimeError(f"retargeting did not meet the strict success rule: {_brief(r)}")
        return _brief(r)

    # An episode that misses the strict rule is still checked and dry-run (the twin is
    # harmless and shows why); the stage itself is reported as failed.
    if not _stage(run, "retarget", retarget_stage) and "episode" not in a:
        return run

    checked: dict[str, Any] = {}  # the check stage's report: the dry-run moves with it (checks run once)

    def check_stage() -> str:
        from hardware import preflight
        from spider_deploy.formats import load_episode
        from spider_deploy.robots import get_robot_spec

        ep = load_episode(a["episode"])
        rep = checked["report"] = preflight(ep, get_robot_spec(ep.robot_name))
        from spider_deploy.files import write_json_atomic

        p = write_json_atomic(out / "check.json", rep.to_dict(), default=str)
        a["pre-flight report"] = p
        if not rep.ok:
            raise RuntimeError(rep.to_text())
        return "all limits respected"

    if not _stage(run, "check", check_stage) or not dry_run_stage:
        return run

    def dry_run_stage_fn() -> str:
        from hardware import dry_run
        from spider_deploy.formats import load_episode, load_execlog
        from spider_deploy.viz.reports import execlog_figure

        ep = load_episode(a["episode"])
        res = dry_run(ep, log_path=str(out / "execution.npz"), preflight_report=checked["report"])
        rep = res.report()
        from spider_deploy.files import write_json_atomic

        p = write_json_atomic(out / "dry_run_report.json", rep, default=str)
        a["execution log"] = out / "execution.npz"
        a["dry-run report"] = p
        log = load_execlog(a["execution log"])
        a["dry-run figure"] = execlog_figure(out / "dry_run_report.png", log, ep)
        if recordings:
            from spider_deploy.viz.recordings import build_recording

            build_recording(a["execution log"], out / "execution.rrd", kind="execution", episode_path=a["episode"])
            a["execution recording"] = out / "execution.rrd"
        if not rep["completed"] or rep["limit_violations"]:
            raise RuntimeError(f"dry-run stopped: {rep['stop_reason']}, limit violations {rep['limit_violations']}")
        return (f"{rep['ticks']} ticks, limit violations {rep['limit_violations']}, arm tracking max "
                f"{rep['arm_track_err_max_rad']:.4f} rad, final object error "
                f"{rep['object_pos_err_final_m'] * 100:.1f} cm")

    _stage(run, "dry-run", dry_run_stage_fn)
    return run


def _brief(r: dict[str, Any]) -> str:
    return (f"object error mean {r['object_pos_err_mean_m'] * 100:.1f} cm / {r['object_rot_err_mean_rad']:.2f} rad, "
            f"final {r['object_pos_err_final_m'] * 100:.1f} cm, lift ratio {r['lift_ratio']:.2f}, "
            f"strict {r['success_strict']} (IK-only: {r['ik_only']['object_pos_err_mean_m'] * 100:.1f} cm, "
            f"strict {r['ik_only']['success_strict']})")


def add_demo_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "demo", help="run every stage on the embedded default demo, write all artifacts",
        description="Generate the embedded default demonstration (a right hand picks up a box, lifts "
        "it 10 cm and puts it back), retarget it to franka_allegro on the CPU, check the episode, "
        "dry-run it on the MuJoCo twin, and write every artifact (demo, episode, reports, logs, "
        "Rerun recordings) into --out. No hardware, GPU or network needed.")
    p.add_argument("--out", default="spider_deploy_out", help="output folder (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the demo and the optimizer")
    p.add_argument("--preset", default="cpu", help="optimizer preset (default: %(default)s)")
    p.add_argument("--no-recordings", action="store_true", help="skip the Rerun .rrd files")
    return p


def demo_main(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    run = run_demo(args.out, seed=args.seed, preset=args.preset, recordings=not args.no_recordings)
    con = Console(file=sys.stdout)
    st = Table(title="spider-deploy demo: stages")
    for c in ("stage", "status", "detail"):
        st.add_column(c)
    for name, status, detail in run.stages:
        st.add_row(name, f"[green]{status}[/]" if status == "ok" else f"[red]{status}[/]", detail)
    con.print(st)
    at = Table(title=f"artifacts in {run.out}")
    at.add_column("artifact")
    at.add_column("file")
    for name, path in run.artifacts.items():
        at.add_row(name, str(path))
    con.print(at)
    return 0 if run.ok else 1
