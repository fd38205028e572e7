"""The development-set benchmark: retarget → check → dry-run for every demo in a folder.

Every stage runs as the ``spider-deploy`` command a user types, in its own process, so the
figures are those of the shipped command line (and do not depend on where functions live
inside the package)::

    python benchmarks/demo_set.py ../shared/demos --default --out bench/set \\
        [--preset cpu] [--backend cpu] [--seed 0] [--jobs 8 --threads 2] [--perturb 5]

For each demo (``*.npz`` in the folder, longest first, plus the embedded ``default`` demo
with ``--default``):

1. ``spider-deploy retarget DEMO -o EP --report R --preset P --backend B --seed S --quiet``
   (``--threads T`` when the command offers it, else the optimizer's ``n_threads`` through
   ``--set``; ``--retarget-args`` are appended: give them with ``=``, e.g.
   ``--retarget-args=--ik-only`` or ``--retarget-args="--set refine=false"``);
2. ``spider-deploy check EP --json`` (pre-flight: ok and every violation);
3. ``spider-deploy dry-run EP --log L --report D --no-rrd`` on the nominal twin, with
   ``--perturb K [--perturb-seed S]`` when the command offers it (report keys
   ``perturbed.completion_rate`` and ``perturbed.object_pos_err_final_m``).

Each demo's result is one JSON file ``OUT/<demo>.json`` (its artifacts — episode, reports,
each stage's output — in ``OUT/<demo>/``). A rerun with the same settings (preset, backend,
seed, duration, extra arguments, perturbed twins, and the demo file's sha256) skips the demos
already answered; a demo whose stage was killed by a signal is not recorded and runs again;
one whose stage answered with an error or ran past ``--stage-timeout`` is recorded as failed
and runs again only with ``--retry-failed``. ``--force`` redoes everything; ``--report-only``
runs nothing and tabulates the results found in ``OUT`` (brought back from another machine);
with ``--best-of OUT2`` (repeatable: other seeds' result folders) it tabulates, per demo, the
best of the plans in ``OUT`` and ``OUT2 ...`` by the batch's portfolio rank
(:func:`spider_deploy.commands.batching.summary.plan_rank`; the row's name gives the seed, its
wall time the sum over the seeds).

Output: one table (rich) and one JSON summary (``OUT/summary.json``, or ``--json``) with per
demo: strict / SPIDER success, object position error mean and final, rotation error mean and
final, lift ratio, the IK-only baseline's figures (the retarget report's ``ik_only``),
diagnostics (torque ratios, penetrations, divergent stretches, refinement), pre-flight ok and
violations, the dry-run (completed, stop reason, object error; the perturbed twins'
completion rate and errors), wall time per stage; and the set's rates:

* ``strict_rate``, ``spider_rate``: demos whose plan meets the rule / all demos (a demo whose
  retargeting failed counts as not meeting it);
* ``dry_run_completion_of_strict``: strict plans whose nominal dry-run completed / strict plans;
* ``perturbed_completion_of_strict``: mean completion rate of the perturbed twins over the
  strict plans (when the dry-run offers ``--perturb``);
* ``worse_than_ik_only``: demos whose optimized plan is worse than the IK-only baseline — its
  mean object position error larger by more than ``--worse-tolerance`` (1 mm), or the
  baseline meets the strict rule and the plan does not.

The summary records the commit, the machine (CPU count and model, Python), the UTC date and
the command line. ``--markdown FILE`` also writes the table as Markdown (for
``docs/benchmarks.md``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import hashlib
import json
import os
import pathlib
import platform
import shlex
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

ROOT = pathlib.Path(__file__).resolve().parents[1]

__all__ = ["DemoJob", "Features", "build_summary", "detect_features", "find_demos", "main", "run_demo",
           "settings_key"]

RESULT_FORMAT = "spider-deploy/demo-set-result/1"
SUMMARY_FORMAT = "spider-deploy/demo-set/1"
DEFAULT_DEMO = "default"  # the CLI's name of the embedded default demo
TAIL_CHARS = 4000  # characters of a failed stage's output kept in its result

#: the issue's targets for the development set (default preset, CPU)
TARGETS = {"strict_rate": 0.8, "dry_run_completion_of_strict": 0.9, "perturbed_completion_of_strict": 0.8}

#: metric keys copied from the retarget report (and its ``ik_only`` entry)
METRIC_KEYS = ("success_spider", "success_strict", "object_pos_err_mean_m", "object_pos_err_final_m",
               "object_pos_err_max_m", "object_rot_err_mean_rad", "object_rot_err_final_rad", "lift_ratio",
               "lift_m", "demo_lift_m")

#: ``twin_vs_demo`` keys of the dry-run report (when the command writes them)
TWIN_VS_DEMO_KEYS = ("pos_err_mean_m", "pos_err_final_m", "rot_err_mean_rad", "lift_ratio")


# --- the command line under test ---------------------------------------------------------


def default_cli() -> list[str]:
    """The ``spider-deploy`` entry point of this interpreter's environment, else ``python -m``."""
    exe = pathlib.Path(sys.executable).parent / "spider-deploy"
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("spider-deploy")
    return [found] if found else [sys.executable, "-m", "spider_deploy.cli"]


@dataclass(frozen=True)
class Features:
    """What the installed command offers (read from its ``--help``)."""

    threads: bool  # ``retarget --threads``
    perturb: bool  # ``dry-run --perturb``
    perturb_seed: bool  # ``dry-run --perturb-seed``
    perturb_jobs: bool = False  # ``dry-run --perturb-jobs``


def _help(cli: Sequence[str], command: str, env: dict) -> str:
    res = subprocess.run([*cli, command, "--help"], capture_output=True, text=True, env=env, timeout=300)
    if res.returncode != 0:
        raise RuntimeError(f"`{' '.join([*cli, command, '--help'])}` exited {res.returncode}: {res.stderr[-2000:]}")
    return res.stdout


def detect_features(cli: Sequence[str], env: dict) -> Features:
    """Read which optional flags ``retarget`` and ``dry-run`` offer."""
    rt, dr = _help(cli, "retarget", env), _help(cli, "dry-run", env)
    return Features(threads="--threads" in rt, perturb="--perturb" in dr, perturb_seed="--perturb-seed" in dr,
                    perturb_jobs="--perturb-jobs" in dr)


# --- demos and settings -------------------------------------------------------------------


@dataclass(frozen=True)
class DemoJob:
    """One demo of the set: ``path`` is a file, or ``default`` (the embedded demo)."""

    name: str
    path: str
    sha256: str
    duration_s: float | None  # demo length read from the file (None: unreadable or embedded)


def _sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _demo_duration(path: pathlib.Path) -> float | None:
    """Length of an HOI-npz demo [s] (frames / fps), None when the file does not read."""
    try:
        import numpy as np

        with np.load(path, allow_pickle=False) as z:
            fps = float(z["fps"])
            key = "right_keypoints" if "right_keypoints" in z.files else "object_pose"
            arr = z[key]
            n = arr.shape[1] if key == "object_pose" else arr.shape[0]
        return (n - 1) / fps if fps > 0 else None
    except Exception:  # noqa: BLE001 - any unreadable file: the retarget stage will say why
        return None


def find_demos(folder: str | os.PathLike | None, *, include_default: bool, only: Sequence[str] = ()) -> list[DemoJob]:
    """The set: every ``*.npz`` in ``folder`` (longest first), then ``default`` if asked.

    ``only``: keep the demos with these names (file stems, or ``default``)."""
    jobs: list[DemoJob] = []
    if folder is not None:
        root = pathlib.Path(folder)
        if not root.is_dir():
            raise SystemExit(f"demo folder {root} does not exist")
        for p in sorted(root.glob("*.npz")):
            jobs.append(DemoJob(p.stem, str(p.resolve()), _sha256(p), _demo_duration(p)))
    if include_default:
        jobs.append(DemoJob(DEFAULT_DEMO, DEFAULT_DEMO, DEFAULT_DEMO, None))
    if only:
        want = set(only)
        missing = want - {j.name for j in jobs}
        if missing:
            raise SystemExit(f"--only: no demo named {sorted(missing)}; valid: {[j.name for j in jobs]}")
        jobs = [j for j in jobs if j.name in want]
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise SystemExit(f"two demos share a name: {names}")
    # longest first, so the slowest demos do not start last; unknown lengths at the end
    return sorted(jobs, key=lambda j: -(j.duration_s if j.duration_s is not None else -1.0))


def settings_of(args: argparse.Namespace) -> dict:
    """The settings that decide a demo's result (not the jobs, threads or the output folder)."""
    return {"preset": args.preset, "backend": args.backend, "seed": args.seed, "robot": args.robot,
            "duration": args.duration, "retarget_args": list(args.retarget_args),
            "dry_run_args": list(args.dry_run_args), "perturb": args.perturb, "perturb_seed": args.perturb_seed}


def settings_key(settings: dict, demo_sha256: str) -> str:
    """Hash of the settings and the demo's content: equal keys = the same experiment."""
    blob = json.dumps({"settings": settings, "demo": demo_sha256}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


# --- provenance ---------------------------------------------------------------------------


def git_commit(root: pathlib.Path = ROOT) -> str | None:
    """HEAD of the checkout holding this script (``+dirty`` when tracked files differ), or None."""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=30)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=30)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info() -> dict:
    """CPU count (and the cores this process may use), CPU model, OS, Python."""
    model = platform.processor() or ""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    return {"cpu_count": os.cpu_count(), "cpus_usable": usable, "cpu_model": model,
            "platform": platform.platform(), "python": platform.python_version(), "node": platform.node()}


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


# --- one demo -----------------------------------------------------------------------------


@dataclass
class StageRun:
    rc: int | None
    wall_s: float
    timed_out: bool
    stdout: str
    stderr: str


def _run_stage(cmd: list[str], *, env: dict, log_stem: pathlib.Path, timeout: float | None,
               procs: set, lock: threading.Lock) -> StageRun:
    """Run one command, its output into ``<log_stem>.out.txt`` / ``.err.txt``."""
    t0 = time.perf_counter()
    log_stem.parent.mkdir(parents=True, exist_ok=True)
    (log_stem.parent / f"{log_stem.name}.cmd.txt").write_text(shlex.join(cmd) + "\n")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    with lock:
        procs.add(proc)
    timed_out = False
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        proc.kill()
        out, err = proc.communicate()
    finally:
        with lock:
            procs.discard(proc)
    (log_stem.parent / f"{log_stem.name}.out.txt").write_text(out or "")
    (log_stem.parent / f"{log_stem.name}.err.txt").write_text(err or "")
    return StageRun(proc.returncode, time.perf_counter() - t0, timed_out, out or "", err or "")


def _read_json(path: pathlib.Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _pick(d: dict | None, keys: Sequence[str]) -> dict:
    d = d or {}
    return {k: d.get(k) for k in keys}


def _max_item(d: dict | None, prefix: str | None = None, exclude_prefix: str | None = None) -> dict | None:
    """The largest value of a {name: value} map (optionally only names with a prefix)."""
    if not d:
        return None
    items = [(k, v) for k, v in d.items() if isinstance(v, (int, float))
             and (prefix is None or k.startswith(prefix)) and (exclude_prefix is None or not k.startswith(exclude_prefix))]
    if not items:
        return None
    k, v = max(items, key=lambda kv: kv[1])
    return {"joint": k, "value": v}


def retarget_summary(rep: dict) -> dict:
    """The figures the set table and the failure taxonomy read from a retarget report."""
    feas = rep.get("feasibility") or {}
    ik = rep.get("ik") or {}
    place = (rep.get("placement") or {}).get("score") or {}
    refinement = rep.get("refinement") or {}
    contact = rep.get("contact_load") or {}
    tips = ik.get("tip_err_mean_m") or {}
    out = _pick(rep, METRIC_KEYS)
    out["ik_only"] = _pick(rep.get("ik_only"), METRIC_KEYS)
    out["diagnostics"] = {
        "feasibility_ok": feas.get("ok"),
        "torque_ok": feas.get("torque_ok"),
        "penetration_ok": feas.get("penetration_ok"),
        "friction_ok": feas.get("friction_ok"),
        "torque_ratio_max_arm": _max_item(feas.get("torque_ratio_max"), prefix="panda_joint"),
        "torque_ratio_max_hand": _max_item(feas.get("torque_ratio_max"), exclude_prefix="panda_joint"),
        "max_penetration_m": feas.get("max_penetration_m"),
        "friction_ratio_max": feas.get("friction_ratio_max"),
        "divergent_segments_s": feas.get("divergent_segments_s"),
        "refinement_attempted": refinement.get("attempted"),
        "refinement": {k: v for k, v in refinement.items() if not isinstance(v, (list, dict))},
        "ik_palm_pos_err_mean_m": ik.get("palm_pos_err_mean_m"),
        "ik_palm_rot_err_mean_rad": ik.get("palm_rot_err_mean_rad"),
        "ik_tip_err_mean_max_m": max(tips.values()) if tips else None,
        "ik_min_limit_margin_rad": ik.get("min_limit_margin_rad"),
        "placement_object_distance_m": place.get("object_distance_m"),
        "placement_min_limit_margin_rad": place.get("min_limit_margin_rad"),
        "contact_load_peak_n": max(contact.get("peak_n") or [0.0]) if contact.get("peak_n") else None,
        "notes": rep.get("notes"),
    }
    out["demo_duration_s"] = (rep.get("demo") or {}).get("duration_s")  # what was retargeted
    out["frames"] = rep.get("frames")
    out["report_wall_s"] = rep.get("wall_s")
    out["timings_s"] = rep.get("timings_s")
    return out


def dry_run_summary(rep: dict) -> dict:
    """Completion, stop reason, errors (and the perturbed twins when run) of a dry-run report."""
    events = rep.get("events") or []
    stop_text = None
    for ev in reversed(events):
        if isinstance(ev, dict) and ev.get("level") in ("warning", "error", "fault"):
            stop_text = ev.get("text")
            break
    pert = rep.get("perturbed")
    out = {"completed": rep.get("completed"), "stop_reason": rep.get("stop_reason"), "stop_event": stop_text,
           "object_pos_err_final_m": rep.get("object_pos_err_final_m"),
           "limit_violations": rep.get("limit_violations"),
           "arm_track_err_max_rad": rep.get("arm_track_err_max_rad"),
           "hand_track_err_max_rad": rep.get("hand_track_err_max_rad"),
           "play_s": rep.get("play_s"), "faults": rep.get("faults"),
           "twin_vs_demo": _pick(rep["twin_vs_demo"], TWIN_VS_DEMO_KEYS) if isinstance(rep.get("twin_vs_demo"), dict)
           else None}
    if isinstance(pert, dict):
        out["perturbed"] = {"completion_rate": pert.get("completion_rate"),
                            "object_pos_err_final_m": pert.get("object_pos_err_final_m"),
                            **{k: v for k, v in pert.items() if k not in ("completion_rate", "object_pos_err_final_m")
                               and not isinstance(v, (list, dict))}}
    else:
        out["perturbed"] = None
    return out


def _tail(text: str) -> str:
    return text[-TAIL_CHARS:]


class Interrupted(Exception):
    """A stage was killed by a signal (not by the stage timeout): the demo is not recorded."""


def run_demo(job: DemoJob, *, args: argparse.Namespace, cli: list[str], features: Features, env: dict,
             out_dir: pathlib.Path, settings: dict, procs: set, lock: threading.Lock,
             on_stage=None) -> dict:
    """Retarget, check and dry-run one demo; returns its result (also written to ``OUT/<name>.json``)."""
    d = out_dir / job.name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    ep, rep_path = d / "episode.npz", d / "retarget.json"
    res: dict[str, Any] = {
        "format": RESULT_FORMAT, "name": job.name, "demo": job.path, "demo_sha256": job.sha256,
        "demo_duration_s": job.duration_s, "settings": settings, "settings_key": settings_key(settings, job.sha256),
        "commit": args.commit, "machine": machine_info(), "started": _now(), "threads": args.threads,
        "jobs": args.jobs, "status": "done", "error": None, "retarget": None, "check": None, "dry_run": None,
        "wall_s": {},
    }

    def stage(name: str, cmd: list[str]) -> StageRun:
        if on_stage is not None:
            on_stage(job.name, name)
        r = _run_stage(cmd, env=env, log_stem=d / name, timeout=args.stage_timeout, procs=procs, lock=lock)
        res["wall_s"][name] = round(r.wall_s, 3)
        if r.rc is not None and r.rc < 0 and not r.timed_out:
            raise Interrupted(f"{job.name}: {name} killed by signal {-r.rc}")
        return r

    def fail(name: str, r: StageRun, why: str) -> dict:
        res["status"] = "failed"
        res["error"] = {"stage": name, "rc": r.rc, "timed_out": r.timed_out, "why": why,
                        "stderr_tail": _tail(r.stderr), "stdout_tail": _tail(r.stdout)}
        return res

    # 1. retarget
    cmd = [*cli, "retarget", job.path, "-o", str(ep), "--report", str(rep_path), "--robot", args.robot,
           "--backend", args.backend, "--preset", args.preset, "--seed", str(args.seed), "--quiet"]
    if args.duration is not None:
        cmd += ["--duration", str(args.duration)]
    cmd += list(args.retarget_args)
    if args.threads is not None:
        # after the extra arguments, so a whole optimizer_overrides JSON given there is merged into
        cmd += ["--threads", str(args.threads)] if features.threads else \
            ["--set", f"optimizer_overrides.n_threads={args.threads}"]
    r = stage("retarget", cmd)
    rep = _read_json(rep_path)
    res["retarget"] = {"rc": r.rc, **(retarget_summary(rep) if rep is not None else {})}
    if r.timed_out:
        return fail("retarget", r, f"timed out after {args.stage_timeout} s")
    if rep is None or not ep.is_file():
        last = (r.stderr.strip().splitlines() or r.stdout.strip().splitlines() or [""])[-1]
        return fail("retarget", r, f"exit {r.rc}, no {'report' if rep is None else 'episode'} written: {last}")
    if r.rc not in (0, 1):
        # an episode was written but the command refused it (e.g. it fails its own pre-flight):
        # recorded, and the check / dry-run still show why
        last = (r.stderr.strip().splitlines() or [""])[-1]
        res["retarget"]["refused"] = last

    # 2. check (pre-flight)
    r = stage("check", [*cli, "check", str(ep), "--json", *args.check_args])
    try:
        chk = json.loads(r.stdout)
    except ValueError:
        chk = None
    if chk is None:
        return fail("check", r, f"exit {r.rc}, no JSON report" + (" (timed out)" if r.timed_out else ""))
    viol = chk.get("violations") or []
    res["check"] = {"rc": r.rc, "ok": chk.get("ok"), "violations": len(viol),
                    "messages": [v.get("message") if isinstance(v, dict) else str(v) for v in viol],
                    "checks": [v.get("check") for v in viol if isinstance(v, dict)]}

    # 3. dry-run on the nominal twin (and the perturbed twins)
    dr_path = d / "dry_run.json"
    cmd = [*cli, "dry-run", str(ep), "--log", str(d / "dry_run_log.npz"), "--report", str(dr_path), "--no-rrd",
           *args.dry_run_args]
    if args.perturb and features.perturb:
        cmd += ["--perturb", str(args.perturb)]
        if args.perturb_seed is not None and features.perturb_seed:
            cmd += ["--perturb-seed", str(args.perturb_seed)]
        if features.perturb_jobs:  # the demo's share of the cores, as its optimizer threads
            cmd += ["--perturb-jobs", str(args.threads or 1)]
    r = stage("dry_run", cmd)
    dr = _read_json(dr_path)
    if dr is None:
        return fail("dry_run", r, f"exit {r.rc}, no report written" + (" (timed out)" if r.timed_out else ""))
    res["dry_run"] = {"rc": r.rc, **dry_run_summary(dr)}
    if r.timed_out:
        return fail("dry_run", r, f"timed out after {args.stage_timeout} s")
    return res


def _write_result(out_dir: pathlib.Path, res: dict) -> None:
    path = out_dir / f"{res['name']}.json"
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    res["finished"] = _now()
    tmp.write_text(json.dumps(res, indent=1, default=str))
    os.replace(tmp, path)


def load_result(out_dir: pathlib.Path, name: str) -> dict | None:
    r = _read_json(out_dir / f"{name}.json")
    return r if r is not None and r.get("format") == RESULT_FORMAT else None


# --- the set ------------------------------------------------------------------------------


def _rate(num: int, den: int) -> float | None:
    return num / den if den else None


def _strict(r: dict) -> bool:
    return bool((r.get("retarget") or {}).get("success_strict"))


def worse_than_ik_only(r: dict, tolerance_m: float) -> bool | None:
    """True when the optimized plan is worse than the IK-only baseline (None: no figures)."""
    rt = r.get("retarget") or {}
    ik = rt.get("ik_only") or {}
    a, b = rt.get("object_pos_err_mean_m"), ik.get("object_pos_err_mean_m")
    if a is None or b is None:
        return None
    return bool(a > b + tolerance_m or (ik.get("success_strict") and not rt.get("success_strict")))


def build_summary(results: Sequence[dict], *, worse_tolerance_m: float = 0.001) -> dict:
    """The set's rates over ``results`` (one per demo; a failed demo counts as not successful)."""
    n = len(results)
    strict = [r for r in results if _strict(r)]
    spider = [r for r in results if (r.get("retarget") or {}).get("success_spider")]
    pre_ok = [r for r in results if (r.get("check") or {}).get("ok")]
    completed_strict = [r for r in strict if (r.get("dry_run") or {}).get("completed")]
    pert = [((r.get("dry_run") or {}).get("perturbed") or {}).get("completion_rate") for r in strict]
    pert = [p for p in pert if p is not None]
    worse = [r["name"] for r in results if worse_than_ik_only(r, worse_tolerance_m)]
    failed = {r["name"]: (r.get("error") or {}).get("stage") for r in results if r.get("status") != "done"}
    rates = {
        "demos": n,
        "strict": len(strict), "strict_rate": _rate(len(strict), n),
        "spider": len(spider), "spider_rate": _rate(len(spider), n),
        "preflight_ok": len(pre_ok), "preflight_ok_rate": _rate(len(pre_ok), n),
        "dry_run_completed_of_strict": len(completed_strict),
        "dry_run_completion_of_strict": _rate(len(completed_strict), len(strict)),
        "perturbed_completion_of_strict": (sum(pert) / len(pert)) if pert else None,
        "worse_than_ik_only": worse, "no_demo_worse_than_ik_only": not worse,
        "worse_tolerance_m": worse_tolerance_m,
        "failed_stage": failed,
    }
    rates["targets"] = {k: {"target": v, "value": rates[k], "met": None if rates[k] is None else rates[k] >= v}
                        for k, v in TARGETS.items()}
    rates["targets"]["no_demo_worse_than_ik_only"] = {"target": True, "value": not worse, "met": not worse}
    return rates


def _result_rank(r: dict) -> tuple:
    from spider_deploy.commands.batching.summary import plan_rank

    rt, chk, dr = r.get("retarget") or {}, r.get("check") or {}, r.get("dry_run") or {}
    rate = (dr.get("perturbed") or {}).get("completion_rate")
    return plan_rank(deployable=r.get("status") == "done" and bool(chk.get("ok")) and bool(dr.get("completed")),
                     strict=bool(rt.get("success_strict")), spider=bool(rt.get("success_spider")),
                     perturbed_rate=rate if isinstance(rate, (int, float)) else None,
                     pos_err_m=rt.get("object_pos_err_mean_m"))


def best_of(candidates: Sequence[dict]) -> dict:
    """The best of one demo's results (one per seed) by the batch's portfolio rank, named
    ``demo [sS of k]``, its wall times summed over the candidates (the portfolio's cost)."""
    best = dict(min(candidates, key=_result_rank))
    seed = (best.get("settings") or {}).get("seed")
    best["name_of_demo"] = best["name"]
    best["name"] = f"{best['name']} [s{seed} of {len(candidates)}]"
    walls = [r.get("wall_s") or {} for r in candidates]
    best["wall_s"] = {k: sum(float(w.get(k) or 0.0) for w in walls) for k in ("retarget", "check", "dry_run")}
    best["best_of"] = [{"seed": (r.get("settings") or {}).get("seed"), "strict": _strict(r)} for r in candidates]
    return best


def _cm(v: Any) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _f(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def _yn(v: Any) -> str:
    return "-" if v is None else ("yes" if v else "no")


COLUMNS = ("demo", "T s", "strict", "spider", "pos mean/final cm", "rot mean/final rad", "lift",
           "IK-only pos mean/final cm", "IK lift", "pre-flight", "dry-run", "dry-run obj cm", "perturbed",
           "wall s (rt/chk/dry)")


def table_rows(results: Sequence[dict]) -> list[list[str]]:
    """One row of text per demo, in :data:`COLUMNS` order."""
    rows = []
    for r in results:
        rt, chk, dr = r.get("retarget") or {}, r.get("check") or {}, r.get("dry_run") or {}
        ik = rt.get("ik_only") or {}
        if r.get("status") != "done":
            err = r.get("error") or {}
            status = f"FAILED at {err.get('stage')}: {str(err.get('why'))[:48]}"
        else:
            status = None
        pre = "-" if not chk else ("ok" if chk.get("ok") else f"{chk.get('violations')} viol.")
        if dr:
            drs = "completed" if dr.get("completed") else f"stop: {dr.get('stop_reason')}"
        else:
            drs = status or "-"
        pert = dr.get("perturbed") if dr else None
        pert_s = "-" if not pert else f"{_f(pert.get('completion_rate'))}"
        w = r.get("wall_s") or {}
        dur = rt.get("demo_duration_s", r.get("demo_duration_s"))
        rows.append([
            r["name"], _f(dur, ".1f"), _yn(rt.get("success_strict")), _yn(rt.get("success_spider")),
            f"{_cm(rt.get('object_pos_err_mean_m'))} / {_cm(rt.get('object_pos_err_final_m'))}",
            f"{_f(rt.get('object_rot_err_mean_rad'))} / {_f(rt.get('object_rot_err_final_rad'))}",
            _f(rt.get("lift_ratio")),
            f"{_cm(ik.get('object_pos_err_mean_m'))} / {_cm(ik.get('object_pos_err_final_m'))}",
            _f(ik.get("lift_ratio")), pre, drs, _cm(dr.get("object_pos_err_final_m")) if dr else "-", pert_s,
            f"{_f(w.get('retarget'), '.0f')} / {_f(w.get('check'), '.0f')} / {_f(w.get('dry_run'), '.0f')}",
        ])
    return rows


def rates_lines(rates: dict) -> list[str]:
    def pct(v):
        return "-" if v is None else f"{100 * v:.0f} %"

    lines = [
        f"strict success {rates['strict']} / {rates['demos']} ({pct(rates['strict_rate'])}); "
        f"SPIDER rule {rates['spider']} / {rates['demos']} ({pct(rates['spider_rate'])})",
        f"pre-flight ok {rates['preflight_ok']} / {rates['demos']}",
        f"dry-run completed {rates['dry_run_completed_of_strict']} of {rates['strict']} strict plans "
        f"({pct(rates['dry_run_completion_of_strict'])}); perturbed twins: {pct(rates['perturbed_completion_of_strict'])}",
        "no demo worse than IK-only: " + ("yes" if rates["no_demo_worse_than_ik_only"] else
                                          "no (" + ", ".join(rates["worse_than_ik_only"]) + ")"),
    ]
    if rates["failed_stage"]:
        lines.append("failed: " + ", ".join(f"{k} ({v})" for k, v in rates["failed_stage"].items()))
    return lines


def markdown_table(results: Sequence[dict], rates: dict) -> str:
    out = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    out += ["| " + " | ".join(row) + " |" for row in table_rows(results)]
    out += [""] + [f"* {line}" for line in rates_lines(rates)]
    return "\n".join(out) + "\n"


def print_table(results: Sequence[dict], rates: dict, console) -> None:
    from rich.table import Table

    t = Table(title="demo set: retarget → check → dry-run")
    for c in COLUMNS:
        t.add_column(c, justify="left" if c in ("demo", "dry-run", "pre-flight") else "right")
    for row in table_rows(results):
        t.add_row(*row)
    console.print(t)
    for line in rates_lines(rates):
        console.print(line)


# --- main ---------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folder", nargs="?", help="folder of HOI-npz demos (*.npz)")
    p.add_argument("--default", action="store_true", help="also the embedded default demo (CLI name 'default')")
    p.add_argument("--only", action="append", default=[], metavar="NAME", help="only this demo (repeatable)")
    p.add_argument("--out", required=True, type=pathlib.Path, help="output folder (one JSON per demo, artifacts)")
    p.add_argument("--json", type=pathlib.Path, help="summary JSON (default OUT/summary.json)")
    p.add_argument("--markdown", type=pathlib.Path, help="also write the table as Markdown")
    p.add_argument("--preset", default="cpu", help="optimizer preset (default %(default)s)")
    p.add_argument("--backend", default="cpu", help="rollout backend (default %(default)s)")
    p.add_argument("--robot", default="franka_allegro", help="robot (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="optimizer seed (default %(default)s)")
    p.add_argument("--duration", type=float, help="retarget only the first DURATION seconds of each demo")
    p.add_argument("--retarget-args", default="", help="extra arguments of `retarget` (one shell-quoted string)")
    p.add_argument("--check-args", default="", help="extra arguments of `check` (one shell-quoted string)")
    p.add_argument("--dry-run-args", default="", help="extra arguments of `dry-run` (one shell-quoted string)")
    p.add_argument("--perturb", type=int, default=5,
                   help="perturbed twins per dry-run when `dry-run --perturb` exists (default %(default)s; 0: none)")
    p.add_argument("--perturb-seed", type=int, default=None, help="seed of the perturbed twins")
    p.add_argument("--jobs", type=int, default=None,
                   help="demos at a time (default: usable cores / threads, at least 1)")
    p.add_argument("--threads", type=int, default=None,
                   help="worker threads per retarget (`--threads` if the command offers it, else the optimizer's "
                   "n_threads), also OMP/BLAS threads of every stage; default: the command's own")
    p.add_argument("--stage-timeout", type=float, default=None, metavar="S",
                   help="kill a stage after S seconds (recorded as failed)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: the table and summary of the results in OUT, whatever their settings "
                   "(e.g. results brought back from another machine)")
    p.add_argument("--best-of", action="append", default=[], type=pathlib.Path, metavar="OUT2",
                   help="with --report-only: per demo the best of the results in OUT and OUT2 (repeatable)")
    p.add_argument("--force", action="store_true", help="redo demos already done")
    p.add_argument("--retry-failed", action="store_true", help="redo demos recorded as failed")
    p.add_argument("--worse-tolerance", type=float, default=0.001, metavar="M",
                   help="object position error [m] by which a plan may exceed IK-only before it counts as worse")
    p.add_argument("--cli", default=None, help="the command to test (default: this environment's spider-deploy)")
    p.add_argument("--commit", default=None, help="commit to record when the code is not a git checkout")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the set; exit 0 when every demo was answered (whatever its success), 1 when not."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    args = _parser().parse_args(argv)
    for k in ("retarget_args", "check_args", "dry_run_args"):
        setattr(args, k, shlex.split(getattr(args, k)))
    if args.folder is None and not args.default:
        raise SystemExit("give a demo folder, --default, or both")
    if args.best_of and not args.report_only:
        raise SystemExit("--best-of tabulates results: give it with --report-only")
    if args.threads is not None and args.threads < 1:
        raise SystemExit(f"--threads {args.threads} must be >= 1")
    cores = machine_info()["cpus_usable"] or 1
    if args.jobs is None:
        args.jobs = max(1, cores // (args.threads or 2))
    if args.jobs < 1:
        raise SystemExit(f"--jobs {args.jobs} must be >= 1")
    args.commit = git_commit() or args.commit or "unknown"
    console = Console(stderr=True)
    out_dir = args.out
    out_dir.mkdir(parents=True, exist_ok=True)

    env = dict(os.environ)
    env.setdefault("MPLBACKEND", "Agg")
    env["PYTHONUNBUFFERED"] = "1"
    if args.threads is not None:
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(k, str(args.threads))
    cli = shlex.split(args.cli) if args.cli else default_cli()
    # --report-only never calls the command (whose working tree may differ from the results' code)
    features = Features(False, False, False) if args.report_only else detect_features(cli, env)
    settings = settings_of(args)
    if not features.perturb:
        settings["perturb"] = 0  # the command has no perturbed twins: the result does not depend on K
    jobs = find_demos(args.folder, include_default=args.default, only=args.only)

    done: dict[str, dict] = {}
    todo: list[DemoJob] = []
    for j in jobs:
        old = None if args.force else load_result(out_dir, j.name)
        if args.report_only:
            if old is not None:
                done[j.name] = old
        elif old is not None and old.get("settings_key") == settings_key(settings, j.sha256) and \
                (old.get("status") == "done" or not args.retry_failed):
            done[j.name] = old
        else:
            todo.append(j)
    console.print(f"demo set: {len(jobs)} demos, {len(done)} already answered, {len(todo)} to run; "
                  f"{args.jobs} at a time, threads {args.threads or 'default'}; cli {shlex.join(cli)}; "
                  f"retarget --threads: {'yes' if features.threads else 'no'}, dry-run --perturb: "
                  f"{'yes' if features.perturb else 'no'}")
    t0 = time.perf_counter()
    started = _now()
    procs: set = set()
    lock = threading.Lock()
    running: dict[str, str] = {}
    interrupted: list[str] = []
    new: dict[str, dict] = {}
    prog = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=console, disable=args.quiet or not todo)

    def describe() -> str:
        with lock:
            now = ", ".join(f"{k}:{v}" for k, v in sorted(running.items()))
        return f"demos ({now})" if now else "demos"

    with prog:
        task = prog.add_task(describe(), total=len(todo))

        def on_stage(name: str, stage: str) -> None:
            with lock:
                running[name] = stage
            prog.update(task, description=describe())

        def work(j: DemoJob) -> dict:
            try:
                return run_demo(j, args=args, cli=cli, features=features, env=env, out_dir=out_dir,
                                settings=settings, procs=procs, lock=lock, on_stage=on_stage)
            finally:
                with lock:
                    running.pop(j.name, None)

        pool = concurrent.futures.ThreadPoolExecutor(max_workers=args.jobs)
        try:
            futs = {pool.submit(work, j): j for j in todo}
            for fut in concurrent.futures.as_completed(futs):
                j = futs[fut]
                try:
                    res = fut.result()
                except Interrupted as err:
                    interrupted.append(j.name)
                    console.print(f"[yellow]{err}: not recorded[/]")
                else:
                    _write_result(out_dir, res)
                    new[j.name] = res
                    rt = res.get("retarget") or {}
                    dr = res.get("dry_run") or {}
                    console.print(f"{j.name}: {res['status']}, strict {_yn(rt.get('success_strict'))}, "
                                  f"pre-flight {_yn((res.get('check') or {}).get('ok'))}, dry-run "
                                  f"{dr.get('stop_reason', '-')}, {sum(res['wall_s'].values()):.0f} s")
                prog.update(task, advance=1, description=describe())
        except KeyboardInterrupt:
            for f in futs:
                f.cancel()
            with lock:
                for p in list(procs):
                    p.kill()
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    results = [new.get(j.name) or done.get(j.name) for j in jobs]
    results = [r for r in results if r is not None]
    if args.best_of:
        merged = []
        for j in jobs:
            cands = [r for r in [done.get(j.name)] + [load_result(d, j.name) for d in args.best_of] if r is not None]
            if cands:
                merged.append(best_of(cands))
        results = merged
    rates = build_summary(results, worse_tolerance_m=args.worse_tolerance)
    commits = sorted({r.get("commit") for r in results})
    machines = sorted({json.dumps({k: r["machine"].get(k) for k in ("cpu_count", "cpu_model")}) for r in results
                       if r.get("machine")})
    if args.report_only and len(commits) == 1:
        args.commit = commits[0]  # the results' code, not this checkout's
    summary = {
        "format": SUMMARY_FORMAT, "date": _now(), "started": started, "commit": args.commit,
        "report_only": bool(args.report_only),
        "result_commits": commits, "machine": machine_info(), "result_machines": [json.loads(m) for m in machines],
        "command": shlex.join([sys.executable, *sys.argv]) if argv is None else shlex.join(["demo_set.py", *argv]),
        "cli": cli, "features": features.__dict__, "settings": settings, "jobs": args.jobs, "threads": args.threads,
        "wall_s": round(time.perf_counter() - t0, 3), "ran": sorted(new), "resumed": sorted(done),
        "interrupted": interrupted, "rates": rates, "demos": results,
    }
    path = args.json or out_dir / "summary.json"
    path.write_text(json.dumps(summary, indent=1, default=str))
    out = Console() if sys.stdout.isatty() else Console(width=220)
    print_table(results, rates, out)
    if len(commits) > 1:
        out.print(f"[yellow]results from {len(commits)} commits: {commits}[/]")
    if args.markdown:
        args.markdown.write_text(markdown_table(results, rates))
    out.print(f"summary: {path}  ({len(new)} run, {len(done)} resumed, {summary['wall_s']:.0f} s)")
    return 1 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
