"""benchmarks/demo_set.py: the set benchmark through the real command line (tiny demos, ci preset)."""

from __future__ import annotations

import json
import pathlib
import shutil
import sys

import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import demo_set  # noqa: E402


def _result(name, *, strict, pos, ik_pos, ik_strict=False, completed=None, status="done", pert=None):
    dr = None if completed is None else {"completed": completed, "stop_reason": "completed" if completed else "hand",
                                         "perturbed": None if pert is None else {"completion_rate": pert}}
    return {"name": name, "status": status, "error": None if status == "done" else {"stage": "retarget"},
            "retarget": None if status != "done" else {
                "success_strict": strict, "success_spider": strict, "object_pos_err_mean_m": pos,
                "ik_only": {"object_pos_err_mean_m": ik_pos, "success_strict": ik_strict}},
            "check": {"ok": completed is not None}, "dry_run": dr}


def test_summary_rates_and_worse_than_ik_only():
    results = [
        _result("a", strict=True, pos=0.01, ik_pos=0.15, completed=True, pert=0.8),
        _result("b", strict=True, pos=0.02, ik_pos=0.10, completed=False, pert=0.4),
        _result("c", strict=False, pos=0.25, ik_pos=0.17),  # worse in position than IK-only
        _result("d", strict=False, pos=0.0105, ik_pos=0.0100, ik_strict=True),  # IK-only strict, plan not
        _result("e", strict=False, pos=None, ik_pos=None, status="failed"),
    ]
    rates = demo_set.build_summary(results, worse_tolerance_m=0.001)
    assert rates["demos"] == 5
    assert rates["strict"] == 2 and rates["strict_rate"] == pytest.approx(0.4)
    assert rates["dry_run_completed_of_strict"] == 1
    assert rates["dry_run_completion_of_strict"] == pytest.approx(0.5)
    assert rates["perturbed_completion_of_strict"] == pytest.approx(0.6)
    assert rates["worse_than_ik_only"] == ["c", "d"]
    assert rates["no_demo_worse_than_ik_only"] is False
    assert rates["failed_stage"] == {"e": "retarget"}
    assert rates["targets"]["strict_rate"]["met"] is False
    # within the tolerance and IK-only not strict: not worse
    assert demo_set.worse_than_ik_only(_result("f", strict=False, pos=0.1005, ik_pos=0.1), 0.001) is False


def test_settings_key_changes_with_the_experiment_only():
    s = {"preset": "cpu", "backend": "cpu", "seed": 0, "robot": "franka_allegro", "duration": None,
         "retarget_args": [], "dry_run_args": [], "perturb": 0, "perturb_seed": None}
    k = demo_set.settings_key(s, "abc")
    assert demo_set.settings_key(dict(s), "abc") == k
    assert demo_set.settings_key({**s, "seed": 1}, "abc") != k
    assert demo_set.settings_key(s, "abd") != k


def test_best_of_seeds_picks_the_playable_plan_and_sums_the_wall_time():
    def res(seed, **kw):
        r = _result("a", **kw)
        return dict(r, settings={"seed": seed}, wall_s={"retarget": 100.0, "check": 1.0, "dry_run": 10.0})

    strict_refused = res(0, strict=True, pos=0.01, ik_pos=0.2)  # no dry-run: refused by the pre-flight
    playable = res(1, strict=False, pos=0.08, ik_pos=0.2, completed=True, pert=0.4)
    playable_strict = res(2, strict=True, pos=0.02, ik_pos=0.2, completed=True, pert=0.2)
    b = demo_set.best_of([strict_refused, playable])
    assert b["name"] == "a [s1 of 2]" and b["settings"]["seed"] == 1
    assert b["wall_s"] == {"retarget": 200.0, "check": 2.0, "dry_run": 20.0}
    assert b["best_of"] == [{"seed": 0, "strict": True}, {"seed": 1, "strict": False}]
    assert demo_set.best_of([strict_refused, playable, playable_strict])["settings"]["seed"] == 2
    failed = dict(res(3, strict=False, pos=None, ik_pos=None, status="failed"))
    assert demo_set.best_of([failed, playable])["settings"]["seed"] == 1
    with pytest.raises(SystemExit, match="--report-only"):
        demo_set.main(["--default", "--out", "x", "--best-of", "y"])


@pytest.mark.slow
def test_set_runs_records_a_broken_file_and_resumes(tmp_path, dexmv_path, capsys):
    demos = tmp_path / "demos"
    demos.mkdir()
    shutil.copy(dexmv_path, demos / "mustard.npz")
    (demos / "broken.npz").write_bytes(b"this is not an npz archive")
    out = tmp_path / "out"
    common = ["--out", str(out), "--preset", "ci", "--duration", "0.5", "--jobs", "2", "--threads", "1",
              "--perturb", "0", "--quiet", "--cli", f"{sys.executable} -m spider_deploy.cli"]

    assert demo_set.main([str(demos), *common, "--markdown", str(tmp_path / "t.md")]) == 0
    ok = json.loads((out / "mustard.json").read_text())
    assert ok["status"] == "done" and ok["error"] is None
    rt, chk, dr = ok["retarget"], ok["check"], ok["dry_run"]
    assert rt["rc"] in (0, 1) and isinstance(rt["success_strict"], bool)
    assert rt["demo_duration_s"] == pytest.approx(0.5, abs=0.05)  # --duration reached the command
    assert rt["ik_only"]["object_pos_err_mean_m"] is not None
    assert isinstance(chk["ok"], bool) and chk["violations"] == len(chk["messages"])
    assert chk["rc"] == (0 if chk["ok"] else 2)
    assert isinstance(dr["completed"], bool) and dr["stop_reason"]
    if chk["ok"]:
        assert dr["stop_reason"] != "preflight"
    assert set(ok["wall_s"]) == {"retarget", "check", "dry_run"}
    assert (out / "mustard" / "episode.npz").is_file() and (out / "mustard" / "dry_run.json").is_file()
    assert ok["machine"]["cpu_count"] >= 1

    bad = json.loads((out / "broken.json").read_text())
    assert bad["status"] == "failed"
    assert bad["error"]["stage"] == "retarget" and bad["error"]["rc"] == 2
    assert "broken.npz" in bad["error"]["why"]
    assert bad["check"] is None and bad["dry_run"] is None

    summary = json.loads((out / "summary.json").read_text())
    assert summary["ran"] == ["broken", "mustard"] and summary["resumed"] == []
    rates = summary["rates"]
    assert rates["demos"] == 2 and rates["failed_stage"] == {"broken": "retarget"}
    assert rates["strict"] == int(rt["success_strict"])
    assert "| mustard |" in (tmp_path / "t.md").read_text()

    # rerun with the embedded default demo added: the two answered demos are skipped
    before = (out / "mustard.json").read_bytes()
    log_mtime = (out / "mustard" / "retarget.out.txt").stat().st_mtime_ns
    assert demo_set.main([str(demos), "--default", *common]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ran"] == ["default"] and summary["resumed"] == ["broken", "mustard"]
    assert summary["rates"]["demos"] == 3
    assert (out / "mustard.json").read_bytes() == before
    assert (out / "mustard" / "retarget.out.txt").stat().st_mtime_ns == log_mtime
    assert json.loads((out / "default.json").read_text())["status"] == "done"
    assert "mustard" in capsys.readouterr().out  # the table

    # --report-only tabulates what is there, whatever its settings, and runs nothing
    assert demo_set.main([str(demos), "--default", *common, "--seed", "7", "--report-only"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ran"] == [] and summary["resumed"] == ["broken", "default", "mustard"]
    assert summary["report_only"] is True and (out / "mustard.json").read_bytes() == before
