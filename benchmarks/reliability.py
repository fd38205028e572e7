"""The reliability table: bad inputs tried and refused cleanly, per format and command.

``python benchmarks/reliability.py [--json OUT] [--markdown OUT]`` builds one valid file
of every format, derives the bad cases of ``tests/robustness/robust_cases.py`` from them
(damaged and hostile files, unsafe options, destructive output paths), runs every case
through the real command line in this process, and prints one row per input group:

* tried / refused cleanly: a case is clean when the command exits 2 with one error line
  naming the field (or option, or what it found), prints no traceback, writes nothing,
  reaches no driver (the twin's dry-run, the robot's play, the retargeting pipeline are
  tripwires) and the process's peak memory stays below 1 GB;
* the columns after it count each criterion on its own;
* the peak memory printed is the process's ``ru_maxrss`` after the last case (a
  high-water mark: no case went above it).

Then the faults: every case of ``tests/test_fault_suite.py`` (lockstep, seeded) injected
on the twin through the real drivers (the heavier object's on the default demo's plan,
``tests/data/default_seed0.episode.npz``), one row per family — injected, ended as it must (a
controlled stop naming the fault, or the episode completed with a fault the drivers ride
out), limit violations (the streamer's count plus the robot's own checks over the logged
commands), drivers shut down, log complete (every tick, the fault in it). And the soak
(``benchmarks/soak.py``): 15 s of motion by default, ``--soak-minutes 10`` for the full one.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import pathlib
import platform
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "robustness"))

import robust_cases as rc  # noqa: E402

sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

GROUPS = ("demo", "spider", "kinref", "episode", "execlog", "parts", "placement", "twin", "options", "outputs")
LABELS = {"demo": "demo (HOI-npz)", "spider": "demo (SPIDER keypoints)", "kinref": "kinematic reference",
          "episode": "episode", "execlog": "execution log", "parts": "execution log .parts (killed run)",
          "placement": "placement (JSON)", "twin": "twin dynamics (JSON)", "options": "unsafe options",
          "outputs": "output paths"}


def table(results: list[dict]) -> list[list[str]]:
    by = collections.defaultdict(list)
    for r in results:
        by[r["group"]].append(r)
    head = ["inputs", "commands", "tried", "refused cleanly", *rc.CRITERIA]
    rows = [head]
    for g in GROUPS + ("total",):
        rs = results if g == "total" else by.get(g, [])
        if not rs:
            continue
        crit = [rc.checks(r) for r in rs]
        cmds = "all" if g == "total" else ", ".join(sorted({r["command"] for r in rs}))
        rows.append([LABELS.get(g, g), cmds, str(len(rs)), str(sum(not r["verdict"] for r in rs))]
                    + [str(sum(not c[k] for c in crit)) for k in rc.CRITERIA])
    return rows


def markdown(rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out)


def _machine() -> str:
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or "unknown CPU"
    import os

    return f"{platform.node()}: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def fault_cases() -> list[tuple[str, str, list, str]]:
    """(family, case, faults, expected stop reason or "completed") of the fault suite, on its
    synthetic 1 s episode (the heavier object's cases, on a real grasp: ``test_fault_suite.HEAVY``)."""
    import test_fault_suite as fs
    import test_stream_faults as sf

    from hardware.safety import FaultSpec

    out = [("play", k, [FaultSpec(k, 0.3)], r) for k, (r, _fl) in sf.EXPECTED.items()]
    out += [("stop", n, f, r) for n, (f, r, _t, _fl) in fs.STOPS.items()]
    out.append(("stall", "short_stall", [FaultSpec("stall", 0.3, 0.008)], "completed"))
    out += [("can", n, [spec], want) for n, (spec, want, _c) in fs.CAN.items()]
    out += [("signal", f"{k}@{ph}+{t}", [FaultSpec(k, t, phase=ph)], f"signal:{k.upper()}") for k, ph, t in fs.SIGNALS]
    return out


def run_faults(tmp: pathlib.Path) -> list[dict]:
    """Every fault case run once; per case its criteria (see the module docstring)."""
    import errno

    import numpy as np
    import test_fault_suite as fs
    from test_stream_standins import synthetic_episode

    from spider_deploy.formats.execlog import load_execlog

    episode = synthetic_episode(duration=1.0, model_identity="project")
    grasp = fs.grasp_episode()
    cases = [(fam, n, f, want, None, episode, {}) for fam, n, f, want in fault_cases()]
    cases += [("log", "disk_full", [], "log_error", fs._QuotaDisk(quota=(4 << 20) + 300_000), episode, {}),
              ("log", "folder_unwritable", [], "log_error", fs._QuotaDisk(quota=(4 << 20) + 300_000, err=errno.EACCES),
               episode, {})]
    cases += [("object", n, f, want, None, grasp, cfg) for n, (f, cfg, want, _t, _fl) in fs.HEAVY.items()]
    out = []
    for k, (fam, name, faults, want, disk, ep, cfg) in enumerate(cases):
        d = tmp / f"fault{k}"
        d.mkdir()
        r = {"family": fam, "case": name, "as_expected": False, "violations": None, "shut_down": False,
             "log_complete": False}
        try:
            rep, log_path, _ = fs._run(ep, d, faults, log_sink=None if disk is None else disk.writer, **cfg)
            r["shut_down"] = True
        except AssertionError:  # a thread left or the bus open
            out.append(r)
            continue
        r["as_expected"] = rep["completed"] if want == "completed" else rep["stop_reason"] == want
        log = load_execlog(log_path)
        if name == "folder_unwritable":  # nothing can be written there: every tick up to the last chunk
            r["log_complete"] = bool(np.allclose(log.t, 1e-3 * np.arange(1, log.n_ticks + 1)) and log.n_ticks > 0)
        else:
            marked = want == "completed" or any(f[3] == rep["faults"][0]["text"] for f in log.faults)
            r["log_complete"] = bool(log.n_ticks == rep["ticks"] and marked)
        try:
            if name != "short_stall":  # the robot extrapolated cycles the log does not hold
                fs._commands_pass_the_robots_checks(log.arm_q_cmd)
            robot = 0
        except AssertionError:
            robot = 1
        r["violations"] = rep["limit_violations"] + robot + len(rep["server"]["errors"]) * (want != "arm_error")
        out.append(r)
    return out


FAULT_LABELS = {"play": "hand silent, collision, comm. violation, tracking, overrun, signals, e-stop at 0.3 s",
                "stop": "homing / network / stall / CAN bus error / e-stop", "stall": "a short stall (ridden out)",
                "can": "CAN loss 1 % / 10 %, 5 ms delay, corruption (ridden out)",
                "signal": "Ctrl-C / SIGTERM at seeded random points", "log": "disk full / log folder unwritable",
                "object": "object x2 / x10 as heavy as planned (a real grasp); x10 with the hand's bound at 0.2 rad"}


def fault_table(results: list[dict]) -> list[list[str]]:
    rows = [["faults", "injected", "ended as they must", "limit violations", "drivers shut down", "log complete"]]
    for fam in ("play", "stop", "stall", "can", "signal", "log", "object", "total"):
        rs = results if fam == "total" else [r for r in results if r["family"] == fam]
        if not rs:
            continue
        rows.append([FAULT_LABELS.get(fam, fam), str(len(rs)), str(sum(r["as_expected"] for r in rs)),
                     str(sum(r["violations"] or 0 for r in rs)), str(sum(r["shut_down"] for r in rs)),
                     str(sum(r["log_complete"] for r in rs))])
    return rows


def soak_table(r: dict) -> list[list[str]]:
    t = r["tick_us"]
    return [["soak (lockstep)", "runs completed", "limit violations", "logs complete", "RSS growth",
             "tick p50 / p99 / max", "ticks over 5 ms"],
            [f"{r['motion_s'] / 60:.1f} min of motion", f"{r['completed']} of {r['runs']}", str(r["limit_violations"]),
             f"{r['logs_complete']} of {r['runs']}", f"{r['rss_growth_mib']:+.1f} MiB",
             f"{t['p50']:.0f} / {t['p99']:.0f} / {t['max']:.0f} us", f"{r['ticks_over_deadline']} of {r['ticks']}"]]


def main() -> int:
    p = argparse.ArgumentParser(description="the bad-input reliability table")
    p.add_argument("--json", type=pathlib.Path, help="every case's result, one JSON line each")
    p.add_argument("--markdown", type=pathlib.Path, help="write the table (markdown) here too")
    p.add_argument("--only", help="only the cases whose id holds this text")
    p.add_argument("--soak-minutes", type=float, default=0.25,
                   help="minutes of motion of the soak (default 0.25; 10 for the full one; 0: none)")
    p.add_argument("--no-faults", action="store_true", help="skip the fault suite's rows")
    a = p.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="spider-reliability-") as tmp:
        results = rc.run_cases(pathlib.Path(tmp), only=a.only)
        wall = time.perf_counter() - t0
        t1 = time.perf_counter()
        faults = [] if a.no_faults else run_faults(pathlib.Path(tmp))
        wall_faults = time.perf_counter() - t1
    soak_r = None
    if a.soak_minutes > 0:
        import soak

        soak_r = soak.soak(a.soak_minutes * 60.0, unit_s=20.0 if a.soak_minutes >= 1 else 5.0)
    rows = table(results)
    md = markdown(rows)
    peak = max((r["maxrss"] for r in results), default=0) / 2**20
    info = (f"{datetime.date.today().isoformat()}, commit {_commit()}, {_machine()}; {len(results)} cases in "
            f"{wall:.1f} s, peak memory of the process {peak:.0f} MiB (`python benchmarks/reliability.py`)")
    print(md)
    print()
    extra = ""
    if faults:
        fmd = markdown(fault_table(faults))
        print(fmd)
        print()
        extra += "\n\n" + fmd + f"\n\n{len(faults)} fault cases in {wall_faults:.1f} s"
    if soak_r is not None:
        smd = markdown(soak_table(soak_r))
        print(smd)
        print()
        extra += "\n\n" + smd + f"\n\nsoak: {soak_r['runs']} runs in {soak_r['wall_s']:.0f} s of wall time"
    print(info)
    bad = [r for r in results if r["verdict"]]
    bad_faults = [f for f in faults if not (f["as_expected"] and f["shut_down"] and f["log_complete"]
                                            and f["violations"] == 0)]
    for f in bad_faults:
        print(f"FAULT NOT HANDLED {f['family']}/{f['case']}: {f}")
    for r in bad:
        print(f"NOT CLEAN {r['id']}: {r['verdict']}")
    if a.json:
        a.json.write_text("".join(json.dumps(r) + "\n" for r in results))
    if a.markdown:
        a.markdown.write_text(md + extra + "\n\n" + info + "\n")
    return 0 if not bad and not bad_faults else 1


if __name__ == "__main__":
    sys.exit(main())
