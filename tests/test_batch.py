"""``spider-deploy batch``: jobs, config hashes, the manifest, resuming, groups, the summary,
and end to end on a local Ray cluster (three small demos, one broken; interrupted by killing
the driver, resumed, a worker crash isolated, retries, a settings change) and a Warp group of
two demos on Warp's CPU device."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from spider_deploy.cli import main
from spider_deploy.commands.batching.jobs import Job, Settings, config_hash, find_jobs, group_jobs
from spider_deploy.commands.batching.manifest import Manifest, failed_record, plan_resume
from spider_deploy.commands.batching.summary import (
    best_per_demo,
    plan_rank,
    successful,
    summarize,
    table_rows,
)
from spider_deploy.commands.batching.work import publish

# --- jobs and config hashes ---------------------------------------------------------------


def _demo_files(folder: pathlib.Path, seeds=(0, 1)) -> list[pathlib.Path]:
    """Demo files made from the embedded default demo (its tremor seeds), in ``folder``."""
    from spider_deploy.demos import make_default_demo
    from spider_deploy.formats.demo import save_hoi_npz

    folder.mkdir(parents=True, exist_ok=True)
    return [save_hoi_npz(make_default_demo(seed=s), folder / f"{chr(ord('a') + i)}.npz") for i, s in enumerate(seeds)]


def test_jobs_are_demos_times_seeds_and_the_hash_covers_what_decides_a_result(tmp_path):
    (tmp_path / "small.npz").write_bytes(b"x" * 10)
    (tmp_path / "large.npz").write_bytes(b"y" * 100)
    (tmp_path / "notes.txt").write_text("not a demo")
    jobs = find_jobs(tmp_path, include_default=True, seeds=[1, 0, 1])
    assert [j.name for j in jobs] == ["default-s0", "default-s1", "large-s0", "large-s1", "small-s0", "small-s1"]
    assert jobs[2].path == str((tmp_path / "large.npz").resolve()) and jobs[2].size == 100
    assert [j.name for j in find_jobs(tmp_path, seeds=[0], only=["small"])] == ["small-s0"]
    with pytest.raises(Exception, match="no such demo"):
        find_jobs(tmp_path, only=["nope"])
    with pytest.raises(Exception, match="seeds are >= 0"):
        find_jobs(tmp_path, seeds=[-1])

    s = Settings(preset="ci", duration=0.5)
    j = jobs[2]
    h = config_hash(s, j)
    assert config_hash(Settings(preset="ci", duration=0.5), j) == h
    assert config_hash(Settings(preset="ci", duration=0.6), j) != h
    assert config_hash(Settings(preset="ci", duration=0.5, dry_run=False), j) != h
    assert config_hash(Settings(preset="ci", duration=0.5, overrides={"refine": False}), j) != h
    assert config_hash(s, jobs[3]) != h  # another seed
    assert config_hash(s, Job(j.name, j.demo, j.path, j.seed, "0" * 64, j.size)) != h  # the file changed
    assert s.pipeline_overrides(threads=2) == {"duration": 0.5, "threads": 2}
    assert Settings(backend="warp").pipeline_overrides(threads=2, device="cpu") == {"device": "cpu"}


def test_groups_share_a_seed_and_a_mesh_and_hold_at_most_n():
    jobs = [Job(f"{d}-s{s}", d, d, s, d) for s in (0, 1) for d in ("a", "b", "c", "x")]
    mesh = {"a": "box", "b": "box", "c": "box", "x": "mug"}
    groups = group_jobs(jobs, 2, key=lambda j: mesh[j.demo], alone=["b-s1"])
    names = [[j.name for j in g] for g in groups]
    assert names == [["a-s0", "b-s0"], ["c-s0"], ["x-s0"], ["a-s1", "c-s1"], ["b-s1"], ["x-s1"]]
    assert group_jobs(jobs, 1) == [[j] for j in jobs]


# --- the manifest and resuming ------------------------------------------------------------


def _rec(job: Job, chash: str, status: str, **kw) -> dict:
    if status == "failed":
        return failed_record(job, chash, stage="retarget", kind=kw.pop("kind", "FormatError"), message="bad", **kw)
    return {"format": "spider-deploy/batch-record/1", "job": job.name, "demo": job.demo, "config_hash": chash,
            "status": "done", "error": None, "episode": f"{job.name}/episode.npz", "metrics": {}, "seconds": 1.0,
            "host": "h", **kw}


def test_manifest_lines_are_whole_and_a_cut_line_is_skipped(tmp_path):
    m = Manifest(tmp_path)
    j = Job("a-s0", "a", "a", 0, "a")
    m.append(_rec(j, "h1", "done"))
    with open(m.path, "ab") as f:  # a line cut short (e.g. the machine lost power mid-write)
        f.write(b'{"format": "spider-deploy/batch-rec')
    m.append(_rec(j, "h1", "failed"))
    lines = m.path.read_bytes().split(b"\n")
    assert lines[-1] == b"" and len(lines) == 4  # the next record started on its own line
    recs = m.read()
    assert [r["status"] for r in recs] == ["done", "failed"] and m.skipped_lines == 1
    with pytest.raises(ValueError):  # NaN is not JSON: nothing is written
        m.append({"job": "x", "format": "spider-deploy/batch-record/1", "v": float("nan")})
    assert len(m.read()) == 2


def test_a_rerun_skips_done_retries_failed_up_to_the_limit_and_reruns_changed_settings(tmp_path):
    jobs = {n: Job(f"{n}-s0", n, n, 0, n) for n in ("done", "gone", "once", "twice", "changed", "crashed", "new")}
    (tmp_path / "done-s0").mkdir()
    (tmp_path / "done-s0" / "episode.npz").write_bytes(b"ep")
    h = {j.name: "H" for j in jobs.values()}
    records = [
        _rec(jobs["done"], "H", "failed"), _rec(jobs["done"], "H", "done"),
        _rec(jobs["gone"], "H", "done"),  # its episode is not there
        _rec(jobs["once"], "H", "failed"),
        _rec(jobs["twice"], "H", "failed"), _rec(jobs["twice"], "H", "failed"),
        _rec(jobs["changed"], "OLD", "done"),
        _rec(jobs["crashed"], "H", "failed", kind="worker_died"),
    ]
    plan = plan_resume(list(jobs.values()), records, h, max_retries=1, out_dir=tmp_path)
    assert set(plan.done) == {"done-s0"}
    assert {j.name: a for j, a in plan.run} == {"gone-s0": 1, "once-s0": 2, "changed-s0": 1, "crashed-s0": 2,
                                                  "new-s0": 1}
    assert set(plan.given_up) == {"twice-s0"} and plan.crashed == {"crashed-s0"}
    assert "missing" in plan.notes["gone-s0"] and "settings changed" in plan.notes["changed-s0"]
    assert "retry 1 of 1" in plan.notes["once-s0"]
    forced = plan_resume(list(jobs.values()), records, h, max_retries=1, out_dir=tmp_path, force=True)
    assert len(forced.run) == len(jobs) and not forced.done


def test_publish_replaces_a_job_folder_whole(tmp_path):
    final = tmp_path / "a-s0"
    final.mkdir()
    (final / "episode.npz").write_text("old")
    (final / "stale.json").write_text("old")
    part = tmp_path / ".a-s0.1234.partial"
    part.mkdir()
    (part / "episode.npz").write_text("new")
    publish(part, final)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-s0"]
    assert sorted(p.name for p in final.iterdir()) == ["episode.npz"] and (final / "episode.npz").read_text() == "new"


def test_summary_rates_and_frames_per_second():
    def rec(job, status, strict=False, frames=100, completed=True, gpus=(), host="h1"):
        return {"job": job, "status": status, "frames": frames if status == "done" else None, "seconds": 10.0,
                "host": host, "gpus": list(gpus), "error": None if status == "done" else
                {"stage": "retarget", "type": "FormatError", "message": "bad"},
                "metrics": {"success_strict": strict, "success_spider": strict, "object_pos_err_mean_m": 0.01},
                "preflight": {"ok": True, "violations": 0}, "dry_run": {"ran": True, "completed": completed}}

    records = [rec("a", "done", strict=True, gpus=["0"]), rec("b", "done", strict=True, completed=False, gpus=["1"]),
               rec("c", "done", gpus=["0"], host="h2"), rec("d", "failed")]
    refused = dict(rec("e", "done", strict=True), preflight={"ok": False, "violations": 1},
                   dry_run={"ran": False, "why": "the pre-flight failed"})
    assert not successful(refused) and successful(records[0]) and not successful(records[1])
    s = summarize(records, ran=["a", "b", "d"], wall_s=10.0)
    assert (s["jobs"], s["done"], s["failed"], s["strict"]) == (4, 3, 1, 2)
    assert s["dry_run_completion_rate"] == pytest.approx(2 / 3) and s["successful"] == 1
    assert s["frames"] == 200 and s["frames_per_s"] == pytest.approx(20.0)  # c ran before: not this run's
    assert s["strict_frames"] == 100 and s["strict_frames_per_s"] == pytest.approx(10.0)  # b's dry-run stopped
    assert s["gpus"] == ["h1:0", "h1:1"] and s["per_gpu"]["frames_per_s"] == pytest.approx(10.0)
    assert s["errors"] == {"retarget: FormatError": 1} and set(s["per_host"]) == {"h1"}
    rows = table_rows(records, ran=["a", "b", "d"])
    assert rows[2][1] == "done*" and rows[3][1] == "failed" and "FormatError" in rows[3][-1]
    assert summarize(records[:1], ran=["a"], wall_s=1.0)["per_gpu"] is not None
    assert summarize([rec("a", "done")], ran=["a"], wall_s=1.0)["per_gpu"] is None


def test_the_best_of_seeds_is_a_demos_playable_strict_plan_before_a_closer_one():
    def rec(demo, seed, *, strict, err, pre=True, completed=True, rate=None, status="done"):
        return {"job": f"{demo}-s{seed}", "demo": demo, "seed": seed, "status": status, "frames": 10,
                "episode": f"{demo}-s{seed}/episode.npz",
                "metrics": {"success_strict": strict, "success_spider": strict, "object_pos_err_mean_m": err},
                "preflight": {"ok": pre}, "dry_run": {"ran": pre, "completed": completed},
                "twins": {"completion_rate": rate}}

    records = [
        rec("a", 0, strict=True, err=0.01, pre=False),  # strict but refused by the pre-flight
        rec("a", 1, strict=False, err=0.10),  # playable: picked before the refused strict plan
        rec("b", 0, strict=True, err=0.02, rate=0.2),
        rec("b", 1, strict=True, err=0.025, rate=0.6),  # more perturbed twins completed: picked
        rec("c", 0, strict=False, err=0.08),
        rec("c", 1, strict=False, err=0.05, status="failed"),  # failed jobs are never picked
        rec("d", 0, strict=False, err=0.3, status="failed"),
    ]
    best = best_per_demo(records)
    assert {d: r["seed"] for d, r in best.items()} == {"a": 1, "b": 1, "c": 0}
    assert plan_rank(deployable=True, strict=False, spider=False, perturbed_rate=None, pos_err_m=0.1) < \
        plan_rank(deployable=False, strict=True, spider=True, perturbed_rate=1.0, pos_err_m=0.0)
    assert plan_rank(deployable=True, strict=True, spider=True, perturbed_rate=float("nan"), pos_err_m=None) == \
        (False, False, False, -0.0, float("inf"))
    b = summarize(records, ran=[], wall_s=1.0)["best_of_seeds"]
    assert (b["demos"], b["seeds"], b["strict"], b["successful"]) == (4, [0, 1], 1, 1)
    assert b["picked"]["b"] == {"job": "b-s1", "seed": 1, "episode": "b-s1/episode.npz", "strict": True,
                                "successful": True}
    assert b["no_done_plan"] == ["d"]
    assert summarize(records[:1], ran=[], wall_s=1.0)["best_of_seeds"] is None  # one seed: no portfolio


# --- the command's refusals ----------------------------------------------------------------


@pytest.mark.parametrize("argv, message", [
    (["--backend", "cpu", "--demos-per-launch", "2"], "warp backend only"),
    (["--fault", "a-s0:explode"], "JOB:KIND"),
    (["--fault", "zz-s0:raise"], "no such job"),
    (["--address", "10.0.0.1:6379"], "ray://"),
    (["--no-ray", "--fault", "a-s0:crash"], "not with --no-ray"),
    (["--seeds", "0,x"], "--seeds"),
    (["--duration", "0.2"], "needs at least 0.5 s"),  # was a ValueError in every job
])
def test_the_command_refuses_bad_options(tmp_path, capsys, argv, message):
    _demo_files(tmp_path / "demos", seeds=(0,))
    code = main(["batch", str(tmp_path / "demos"), "-o", str(tmp_path / "out"), *argv])
    assert code == 2 and message in capsys.readouterr().err


def test_a_second_batch_on_the_same_folder_is_refused(tmp_path, capsys):
    import fcntl

    out = tmp_path / "out"
    out.mkdir()
    fd = os.open(out / ".batch.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        assert main(["batch", "-o", str(out), "--default", "--no-ray"]) == 2
        assert "another batch is writing" in capsys.readouterr().err
    finally:
        os.close(fd)


def test_without_ray_the_command_says_how_to_install_it(monkeypatch):
    from spider_deploy.commands.batching import cluster
    from spider_deploy.errors import ConfigError

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ConfigError, match=r"spider-deploy\[batch\]"):
        cluster.import_ray()


def test_two_seeds_of_a_demo_name_its_best_plan_in_best_json(tmp_path):
    out = tmp_path / "out"
    code = main(["batch", "-o", str(out), "--default", "--no-ray", "--preset", "ci", "--duration", "0.5",
                 "--seeds", "0,1", "--no-dry-run", "--threads", "1", "--quiet"])
    assert code == 0
    best = json.loads((out / "best.json").read_text())
    records = {r["job"]: r for r in _records(out)}
    assert best["seeds"] == [0, 1] and set(best["picked"]) == {"default"}
    pick = best["picked"]["default"]
    assert (out / pick["episode"]).is_file() and pick["job"] in records
    other = records["default-s1" if pick["job"] == "default-s0" else "default-s0"]
    assert best_per_demo(list(records.values()))["default"]["job"] == pick["job"]
    assert other["status"] == "done"  # both seeds ran
    assert json.loads((out / "summary.json").read_text())["summary"]["best_of_seeds"]["picked"] == best["picked"]


# --- end to end ------------------------------------------------------------------------------


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "spider_deploy.cli", "batch", *argv]


def _records(out: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]


def _run(argv, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1"})


@pytest.mark.slow
def test_batch_on_local_ray_killed_resumed_crash_isolated_and_retried(tmp_path):
    demos = tmp_path / "demos"
    a, b = _demo_files(demos)
    (demos / "broken.npz").write_bytes(b"this is not an npz archive")
    out = tmp_path / "out"
    common = [str(demos), "-o", str(out), "--preset", "ci", "--duration", "0.5", "--max-retries", "1", "--quiet"]

    # 1. one job at a time; the driver is killed (SIGKILL) once the first record is in
    proc = subprocess.Popen(_cli(*common, "--jobs", "1"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, env={**os.environ, "MPLBACKEND": "Agg"})
    try:
        deadline = time.monotonic() + 240
        while not ((out / "manifest.jsonl").exists() and (out / "manifest.jsonl").read_bytes().endswith(b"\n")):
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline, "no record within 240 s"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        try:  # the local cluster's processes share the driver's session: end them with it
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.stdout.close()
    first = _records(out)
    assert len(first) == 1 and first[0]["status"] == "done", first
    x = first[0]["job"]
    # the larger file first (files largest first, then by name)
    assert x == ("a-s0" if (a.stat().st_size, "b") > (b.stat().st_size, "a") else "b-s0")
    y = ({"a-s0", "b-s0"} - {x}).pop()
    assert (out / x / "episode.npz").is_file() and (out / x / "dry_run.json").is_file()
    assert not (out / y).exists()  # the job killed mid-way left no folder of its name (at most a .partial one)
    assert all(p.name.endswith(".partial") for p in out.iterdir() if p.is_dir() and p.name.startswith("."))
    ep_mtime = (out / x / "episode.npz").stat().st_mtime_ns
    rec = first[0]
    assert rec["config_hash"] and rec["host"] and rec["seconds"] > 0 and rec["episode"] == f"{x}/episode.npz"
    assert rec["metrics"]["frames"] == rec["frames"] > 0 and rec["preflight"]["ok"] is True
    assert rec["dry_run"]["ran"] is True and isinstance(rec["dry_run"]["completed"], bool)
    assert rec["twins"] == {"requested": 0, "run": 0, "note": None}

    # 2. resumed, with the other demo's worker crashing: the done job is not run again
    r = _run(_cli(*common, "--jobs", "2", "--fault", f"{y}:crash"))
    assert r.returncode == 1, r.stdout + r.stderr
    recs = _records(out)
    assert [q["job"] for q in recs].count(x) == 1 and (out / x / "episode.npz").stat().st_mtime_ns == ep_mtime
    last = {q["job"]: q for q in recs}
    assert last[y]["status"] == "failed" and last[y]["error"]["type"] == "worker_died", last[y]
    assert last["broken-s0"]["status"] == "failed" and last["broken-s0"]["error"]["type"] == "FormatError"
    assert "broken.npz" in last["broken-s0"]["error"]["message"] and last["broken-s0"]["attempt"] == 1
    assert not any(p.name.endswith(".partial") for p in out.iterdir())  # the killed run's leftovers are gone
    assert "1 done before, 2 to run" in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["summary"]["failed"] == 2 and summary["resumed"] == [x]

    # 3. resumed without the fault: both failed jobs retried (attempt 2); the crashed one is done now
    r = _run(_cli(*common, "--jobs", "2"))
    assert r.returncode == 1, r.stdout + r.stderr
    last = {q["job"]: q for q in _records(out)}
    assert last[y]["status"] == "done" and last[y]["attempt"] == 2 and (out / y / "episode.npz").is_file()
    assert last[y]["metrics"]["ik_cached"] is False  # its crashed attempt left no folder to reuse
    assert last["broken-s0"]["status"] == "failed" and last["broken-s0"]["attempt"] == 2
    assert "retry 1 of 1" in r.stderr

    # 4. nothing left to run: the broken demo is given up (failed twice, --max-retries 1)
    n = len(_records(out))
    r = _run(_cli(*common))
    assert r.returncode == 1 and len(_records(out)) == n
    assert "given up after 2 failed attempt(s)" in r.stderr and "starting Ray" not in r.stderr
    assert "jobs 3: done 2" in r.stdout

    # 5. other settings (no dry-run): the job runs again under its new hash (in the driver's
    # process: what is tested here is the driver's decision)
    r = _run(_cli(str(demos), "-o", str(out), "--preset", "ci", "--duration", "0.5", "--no-dry-run", "--only",
                  x.removesuffix("-s0"), "--no-ray", "--quiet"))
    assert r.returncode == 0, r.stdout + r.stderr
    new = _records(out)[-1]
    assert new["job"] == x and new["config_hash"] != rec["config_hash"] and new["dry_run"]["ran"] is False
    assert "settings changed" in r.stderr
    # the same stretch of the same demo: the last folder's kinematic reference is reused
    assert new["metrics"]["ik_cached"] is True
    assert not (out / x / "dry_run.json").exists()  # the folder is the new run's, whole
    assert (out / x / "episode.npz").stat().st_mtime_ns != ep_mtime


@pytest.mark.slow
def test_warp_group_of_two_demos_in_one_launch_on_the_cpu_device(tmp_path, capsys):
    """Two demos (one mesh, one seed) in ONE MuJoCo Warp batch on Warp's CPU device, through
    the command (in this process: --no-ray), the Warp module lines replaced by one status line."""
    demos = tmp_path / "demos"
    _demo_files(demos)
    out = tmp_path / "out"
    code = main(["batch", str(demos), "-o", str(out), "--backend", "warp", "--demos-per-launch", "2", "--no-ray",
                 "--preset", "ci", "--duration", "0.5", "--set", "refine=false", "--no-dry-run", "--quiet",
                 "--set", 'optimizer_overrides={"n_samples": 8, "max_iterations": 1, "min_iterations": 1}'])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    recs = {r["job"]: r for r in _records(out)}
    assert set(recs) == {"a-s0", "b-s0"}
    for r in recs.values():
        assert r["status"] == "done" and r["launch"]["mode"] == "batch" and r["launch"]["demos"] == 2
        assert r["launch"]["device"] == "cpu" and r["metrics"]["optimizer"]["iterations"] >= 1
        assert r["warp"].startswith("warp on cpu") and (out / r["job"] / "episode.npz").is_file()
        assert r["preflight"]["ok"] is True
    assert recs["a-s0"]["launch"]["launches"] == recs["b-s0"]["launch"]["launches"]
    assert "load on device" not in captured.out + captured.err
