"""The bad-input matrix: every file format x every command that reads it, unsafe options
and destructive output paths (``robust_cases.py`` generates them).

Every case must be refused cleanly: exit 2, one error line naming the field (or the
option, or what was found), no traceback, nothing written, nothing sent to a driver, and
the process's peak memory below 1 GB. The cases run in one subprocess (its peak memory is
its own, not pytest's), in-process there (``spider_deploy.cli.main``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import robust_cases as rc

CASES = [c for c, _, _ in rc.generate()]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("robust") / "results.jsonl"
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, rc.__file__, "--json", str(out)], capture_output=True, text=True,
                          timeout=600, env=env, cwd=tmp_path_factory.getbasetemp())
    assert out.exists(), proc.stdout[-2000:] + proc.stderr[-4000:]
    return {r["id"]: r for r in map(json.loads, out.read_text().splitlines())}


def test_the_matrix_covers_every_format_and_command():
    pairs = {(c.group, c.command) for c in CASES}
    want = {("demo", "retarget"), ("demo", "dry-run"), ("demo", "play"), ("demo", "view"),
            ("spider", "retarget"), ("spider", "dry-run"), ("spider", "play"), ("spider", "view"),
            ("kinref", "retarget"), ("episode", "check"), ("episode", "dry-run"), ("episode", "play"),
            ("episode", "view"), ("episode", "view-log"), ("execlog", "view"), ("parts", "view"),
            ("placement", "retarget"), ("twin", "dry-run"), ("twin", "retarget")}
    assert want <= pairs, sorted(want - pairs)
    kinds = {c.kind for c in CASES}
    assert {"fifo", "device", "truncated-half", "empty", "pickled-field", "forged-header", "bomb", "fps-tiny",
            "dt-100s", "swapped-columns", "relabelled-fr3", "other-robot"} <= kinds
    assert len({c.id for c in CASES}) == len(CASES) > 350


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_refused_cleanly(results, case):
    r = results[case.id]
    assert r["verdict"] == "", f"{r['verdict']}\nargv: {r['argv']}\nstderr: {r['stderr'][-800:]}\n{r['traceback']}"
    assert r["maxrss"] < rc.MEMORY_LIMIT
