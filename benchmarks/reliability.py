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

Faults injected on the twin, the soak and the log completeness are the fault suite's
rows (``issue 15`` items 3-4); this script prints them as not measured until it exists.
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


def main() -> int:
    p = argparse.ArgumentParser(description="the bad-input reliability table")
    p.add_argument("--json", type=pathlib.Path, help="every case's result, one JSON line each")
    p.add_argument("--markdown", type=pathlib.Path, help="write the table (markdown) here too")
    p.add_argument("--only", help="only the cases whose id holds this text")
    a = p.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="spider-reliability-") as tmp:
        results = rc.run_cases(pathlib.Path(tmp), only=a.only)
    wall = time.perf_counter() - t0
    rows = table(results)
    md = markdown(rows)
    peak = max((r["maxrss"] for r in results), default=0) / 2**20
    info = (f"{datetime.date.today().isoformat()}, commit {_commit()}, {_machine()}; {len(results)} cases in "
            f"{wall:.1f} s, peak memory of the process {peak:.0f} MiB (`python benchmarks/reliability.py`)")
    print(md)
    print()
    print("| faults injected / stopped cleanly | limit violations in the stop | log complete | soak |")
    print("|---|---|---|---|")
    print("| not measured here (the fault suite and the soak, issue 15 items 3-4) | | | |")
    print()
    print(info)
    bad = [r for r in results if r["verdict"]]
    for r in bad:
        print(f"NOT CLEAN {r['id']}: {r['verdict']}")
    if a.json:
        a.json.write_text("".join(json.dumps(r) + "\n" for r in results))
    if a.markdown:
        a.markdown.write_text(md + "\n\n" + info + "\n")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
