"""Soak: minutes of motion in lockstep on the twin, through the real drivers.

``python benchmarks/soak.py [--minutes M] [--unit-s S] [--json OUT]`` plays a looped
episode — a smooth rest-to-rest motion of every arm and hand joint (the stream tests'
synthetic episode, ``period_s`` long) repeated ``cycles`` times in one episode of
``unit_s`` — through :func:`hardware.dry_run` (the Allegro driver on a virtual CAN bus to
the emulated firmware, the Franka driver on the twin's server, the execution log written
and reloaded) again and again until ``minutes`` of playback have run. It prints:

* memory: the process's resident set (``VmRSS``) after the first run (the warm-up: models,
  imports, first allocations) and after the last, and the growth between them [MiB];
* tick time: p50 / p99 / max of every tick's compute time [µs] (from the logs'
  ``compute_s``), and the ticks over the lockstep deadline
  (``StreamConfig.lockstep_compute_budget_s``, 5 ms);
* completeness: runs completed, limit violations, logs complete with every tick.

:func:`soak` is what ``tests/test_soak.py`` runs for 15 s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import tempfile
import time
from typing import Any

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def rss_mib() -> float:
    """The process's resident set size [MiB] (``/proc/self/status``; 0 where there is none)."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def looped_episode(unit_s: float = 20.0, period_s: float = 2.0) -> Any:
    """One motion of ``period_s`` [s] (rest to rest, back at its start) repeated to fill
    ``unit_s`` [s]: an :class:`~spider_deploy.formats.episode.Episode`."""
    from test_stream_standins import synthetic_episode

    one = synthetic_episode(duration=period_s, model_identity="project")
    cycles = max(1, int(round(unit_s / period_s)))
    n = len(one.times) - 1  # the last sample is the next cycle's first

    def tile(a: np.ndarray) -> np.ndarray:
        return np.concatenate([np.tile(a[:n], (cycles,) + (1,) * (a.ndim - 1)), a[-1:]], axis=0)

    return dataclasses.replace(one, times=np.arange(cycles * n + 1) * one.dt, q=tile(one.q), qd=tile(one.qd),
                               tau_ff=tile(one.tau_ff), object_pose=tile(one.object_pose),
                               tip_contact=tile(one.tip_contact), contact_wrench=tile(one.contact_wrench))


def soak(motion_s: float, *, unit_s: float = 20.0, log_dir: str | pathlib.Path | None = None,
         progress: bool = False) -> dict[str, Any]:
    """Play the looped episode until ``motion_s`` [s] of playback have run; the figures
    (see the module docstring) as a dict."""
    from hardware import preflight
    from hardware.session import dry_run, preflight_config_for
    from hardware.stream_types import StreamConfig
    from spider_deploy.formats.execlog import load_execlog
    from spider_deploy.robots import get_robot_spec

    episode = looped_episode(min(unit_s, max(motion_s, 2.0)))
    config = StreamConfig()
    report = preflight(episode, get_robot_spec(episode.robot_name), config=preflight_config_for(config))
    if not report.ok:
        raise SystemExit("soak: the looped episode fails its pre-flight checks:\n" + report.to_text())
    tmp = tempfile.TemporaryDirectory(prefix="soak-") if log_dir is None else None
    folder = pathlib.Path(tmp.name if tmp is not None else log_dir)
    compute: list[np.ndarray] = []
    runs = completed = violations = logs_complete = ticks = 0
    play_s = 0.0
    rss_first = rss_last = 0.0
    t_wall = time.perf_counter()
    try:
        while play_s < motion_s:
            log = folder / f"soak_{runs:04d}.npz"
            res = dry_run(episode, log_path=str(log), config=config, preflight_report=report,
                          start_arm_q=np.asarray(episode.q[0, :7]), settle_s=0.05)
            s = res.stream
            lg = load_execlog(log)
            runs += 1
            completed += bool(s.completed)
            violations += s.limit_violations
            logs_complete += bool(lg.complete and lg.n_ticks == s.ticks)
            ticks += s.ticks
            play_s += s.play_s
            compute.append(np.asarray(lg.compute_s, dtype=float))
            del lg, res
            log.unlink()
            rss_last = rss_mib()
            if runs == 1:
                rss_first = rss_last
            if progress:
                print(f"  run {runs}: {s.stop_reason}, {play_s:7.1f} s of motion, RSS {rss_last:.1f} MiB",
                      file=sys.stderr, flush=True)
            if not s.completed:  # a stop (a fault, Ctrl-C): the soak ends with it
                break
    finally:
        if tmp is not None:
            tmp.cleanup()
    c_us = np.concatenate(compute) * 1e6
    deadline_us = config.lockstep_compute_budget_s * 1e6
    return {
        "motion_s": play_s, "runs": runs, "ticks": ticks, "wall_s": time.perf_counter() - t_wall,
        "unit_s": float(episode.times[-1]), "completed": completed, "limit_violations": violations,
        "logs_complete": logs_complete,
        "rss_first_mib": rss_first, "rss_last_mib": rss_last, "rss_growth_mib": rss_last - rss_first,
        "tick_us": {"p50": float(np.percentile(c_us, 50)), "p99": float(np.percentile(c_us, 99)),
                    "max": float(c_us.max())},
        "deadline_us": deadline_us, "ticks_over_deadline": int((c_us > deadline_us).sum()),
    }


def format_soak(r: dict[str, Any]) -> str:
    """The soak's figures in a few lines."""
    t = r["tick_us"]
    return (f"soak: {r['motion_s'] / 60:.1f} min of motion ({r['runs']} runs of a {r['unit_s']:.0f} s looped "
            f"episode, {r['ticks']} ticks) in {r['wall_s']:.0f} s of wall time, lockstep\n"
            f"  completed {r['completed']} of {r['runs']}, limit violations {r['limit_violations']}, logs complete "
            f"{r['logs_complete']} of {r['runs']}\n"
            f"  memory: RSS {r['rss_first_mib']:.1f} MiB after the first run, {r['rss_last_mib']:.1f} MiB after the "
            f"last (growth {r['rss_growth_mib']:+.1f} MiB)\n"
            f"  tick time: p50 {t['p50']:.0f} us, p99 {t['p99']:.0f} us, max {t['max']:.0f} us; "
            f"{r['ticks_over_deadline']} over the {r['deadline_us'] / 1000:.0f} ms lockstep deadline")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="minutes of motion (default 10)")
    ap.add_argument("--unit-s", type=float, default=20.0, help="length of the looped episode [s] (default 20)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    r = soak(args.minutes * 60.0, unit_s=args.unit_s, progress=True)
    print(format_soak(r))
    if args.json:
        from spider_deploy.files import atomic_write

        with atomic_write(args.json) as f:
            f.write(json.dumps(r, indent=2).encode())
    ok = r["completed"] == r["runs"] == r["logs_complete"] and r["limit_violations"] == 0
    return 0 if ok and r["ticks_over_deadline"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
