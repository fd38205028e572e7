"""The batch's figures: success rates, errors, frames per second overall, per host, per GPU.

Rates are over the batch's jobs (the latest record of each with the current config hash:
done now or in an earlier run, failed, or given up). Throughput is over the jobs that ran
in THIS run and the run's wall time (start of the cluster to the last record):

* ``frames_per_s``: demo frames retargeted (done jobs) per wall second;
* ``strict_frames_per_s``: the same for the plans that meet the strict rule, pass the
  pre-flight and, when the dry-run ran, completed it (the issue's "frames per second of
  successful plans");
* ``per_gpu``: these divided by the GPUs the run's tasks were given (distinct host / GPU
  pairs; None without a GPU); ``per_host``: frames, jobs and task seconds per host.

With several seeds per demo (``--seeds``) the optimizer's restarts form a portfolio:
:func:`best_per_demo` picks each demo's plan by :func:`plan_rank` (its own checks, best
first: pre-flight passed and dry-run completed, strict rule, SPIDER rule, perturbed twins
completed, mean object error), and the summary's ``best_of_seeds`` gives the rates over
demos of the picked plans (``OUT_DIR/best.json`` names them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["SUMMARY_FORMAT", "best_per_demo", "plan_rank", "print_summary", "successful", "summarize",
           "table_rows"]

SUMMARY_FORMAT = "spider-deploy/batch-summary/1"


def _rate(num: int, den: int) -> float | None:
    return num / den if den else None


def successful(r: dict) -> bool:
    """A done job whose plan meets the strict rule, passes the pre-flight and, when the
    dry-run ran, completed it."""
    if r.get("status") != "done" or not (r.get("metrics") or {}).get("success_strict"):
        return False
    if not (r.get("preflight") or {}).get("ok"):
        return False
    dr = r.get("dry_run") or {}
    return bool(dr.get("completed")) if dr.get("ran") else True


def plan_rank(*, deployable: bool, strict: bool, spider: bool, perturbed_rate: float | None,
              pos_err_m: float | None) -> tuple:
    """Sort key of one demo's plans, the best smallest: a plan that can be played (passed the
    pre-flight and, when it ran, completed the dry-run) before one that cannot, then the
    strict rule, the SPIDER rule, the perturbed twins' completion rate, the mean object error.

    Every criterion is the plan's own check against the demo and the twin: nothing that a
    user's run would not have.
    """
    rate = 0.0 if perturbed_rate is None or not math.isfinite(perturbed_rate) else float(perturbed_rate)
    err = math.inf if pos_err_m is None or not math.isfinite(pos_err_m) else float(pos_err_m)
    return (not deployable, not strict, not spider, -rate, err)


def _record_rank(r: dict) -> tuple:
    m = r.get("metrics") or {}
    dr = r.get("dry_run") or {}
    deployable = bool((r.get("preflight") or {}).get("ok")) and (bool(dr.get("completed")) if dr.get("ran") else True)
    rate = (r.get("twins") or {}).get("completion_rate")
    return plan_rank(deployable=deployable, strict=bool(m.get("success_strict")), spider=bool(m.get("success_spider")),
                     perturbed_rate=rate if isinstance(rate, (int, float)) else None,
                     pos_err_m=m.get("object_pos_err_mean_m"))


def best_per_demo(records: Sequence[dict]) -> dict[str, dict]:
    """Each demo's best done record by :func:`plan_rank` (ties: the lower seed); demos with
    no done record are absent."""
    best: dict[str, dict] = {}
    for r in sorted(records, key=lambda r: int(r.get("seed") or 0)):
        if r.get("status") != "done":
            continue
        d = str(r.get("demo"))
        if d not in best or _record_rank(r) < _record_rank(best[d]):
            best[d] = r
    return best


def _best_of_seeds(records: Sequence[dict]) -> dict | None:
    demos = sorted({str(r.get("demo")) for r in records})
    seeds = sorted({int(r.get("seed") or 0) for r in records})
    if len(seeds) < 2:
        return None
    best = best_per_demo(records)
    picked = list(best.values())
    n = len(demos)
    strict = sum(1 for r in picked if (r.get("metrics") or {}).get("success_strict"))
    good = sum(1 for r in picked if successful(r))
    return {"demos": n, "seeds": seeds, "strict": strict, "strict_rate": _rate(strict, n), "successful": good,
            "successful_rate": _rate(good, n),
            "picked": {d: {"job": r.get("job"), "seed": r.get("seed"), "episode": r.get("episode"),
                           "strict": bool((r.get("metrics") or {}).get("success_strict")), "successful": successful(r)}
                       for d, r in sorted(best.items())},
            "no_done_plan": [d for d in demos if d not in best]}


def summarize(records: Sequence[dict], *, ran: Sequence[str], wall_s: float, given_up: Sequence[str] = ()) -> dict:
    """The figures of ``records`` (one per job); ``ran``: the jobs run in this run."""
    n = len(records)
    done = [r for r in records if r.get("status") == "done"]
    metrics = [(r.get("metrics") or {}) for r in done]
    strict = sum(1 for m in metrics if m.get("success_strict"))
    spider = sum(1 for m in metrics if m.get("success_spider"))
    pre_ok = sum(1 for r in done if (r.get("preflight") or {}).get("ok"))
    dry = [r for r in done if (r.get("dry_run") or {}).get("ran")]
    dry_ok = sum(1 for r in dry if r["dry_run"].get("completed"))
    # perturbed twins (``--dry-run-twins``): the mean of the jobs' completion rates
    pert = [float(r["twins"]["completion_rate"]) for r in done
            if isinstance((r.get("twins") or {}).get("completion_rate"), (int, float))]
    errors: dict[str, int] = {}
    for r in records:
        if r.get("status") == "failed":
            e = r.get("error") or {}
            k = f"{e.get('stage')}: {e.get('type')}"
            errors[k] = errors.get(k, 0) + 1
    now = set(ran)
    this = [r for r in records if r.get("job") in now]
    frames = sum(int(r.get("frames") or 0) for r in this if r.get("status") == "done")
    good = sum(int(r.get("frames") or 0) for r in this if successful(r))
    gpus = sorted({f"{r.get('host')}:{g}" for r in this for g in (r.get("gpus") or [])})
    hosts: dict[str, dict[str, Any]] = {}
    for r in this:
        h = hosts.setdefault(str(r.get("host")), {"jobs": 0, "done": 0, "frames": 0, "task_s": 0.0})
        h["jobs"] += 1
        h["task_s"] = round(h["task_s"] + float(r.get("seconds") or 0.0), 3)
        if r.get("status") == "done":
            h["done"] += 1
            h["frames"] += int(r.get("frames") or 0)
    fps = frames / wall_s if wall_s > 0 else None
    gfps = good / wall_s if wall_s > 0 else None
    return {
        "jobs": n, "done": len(done), "failed": n - len(done), "given_up": list(given_up),
        "done_rate": _rate(len(done), n), "strict": strict, "strict_rate": _rate(strict, n),
        "spider": spider, "spider_rate": _rate(spider, n), "preflight_ok": pre_ok,
        "preflight_ok_rate": _rate(pre_ok, n), "dry_runs": len(dry), "dry_run_completed": dry_ok,
        "dry_run_completion_rate": _rate(dry_ok, len(dry)),
        "perturbed_completion_rate": sum(pert) / len(pert) if pert else None, "perturbed_jobs": len(pert),
        "successful": sum(1 for r in records if successful(r)),
        "errors": errors, "ran": len(this), "wall_s": round(wall_s, 3), "frames": frames,
        "frames_per_s": fps, "strict_frames": good, "strict_frames_per_s": gfps, "gpus": gpus,
        "per_gpu": None if not gpus else {"frames_per_s": fps / len(gpus) if fps is not None else None,
                                          "strict_frames_per_s": gfps / len(gpus) if gfps is not None else None},
        "per_host": hosts,
        "best_of_seeds": _best_of_seeds(records),
    }


def _yn(v) -> str:
    return "-" if v is None else ("yes" if v else "no")


def _f(v, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


COLUMNS = ("job", "status", "strict", "spider", "pos err mean cm", "pre-flight", "dry-run", "frames", "s", "host",
           "error")


def table_rows(records: Sequence[dict], ran: Sequence[str]) -> list[list[str]]:
    """One row per job (``*`` after the status: from an earlier run)."""
    now = set(ran)
    rows = []
    for r in records:
        m = r.get("metrics") or {}
        pf = r.get("preflight") or {}
        dr = r.get("dry_run") or {}
        if not dr:
            drs = "-"
        elif not dr.get("ran"):
            drs = "skipped"
        else:
            drs = "completed" if dr.get("completed") else f"stop: {dr.get('stop_reason')}"
        e = r.get("error") or {}
        err = "" if not e else f"{e.get('stage')}: {e.get('type')}: {str(e.get('message'))[:60]}"
        pos = m.get("object_pos_err_mean_m")
        rows.append([r.get("job", "?"), str(r.get("status")) + ("" if r.get("job") in now else "*"),
                     _yn(m.get("success_strict")), _yn(m.get("success_spider")),
                     _f(None if pos is None else 100 * pos, ".2f"),
                     "-" if not pf else ("ok" if pf.get("ok") else f"{pf.get('violations')} viol."), drs,
                     str(r.get("frames") or "-"), _f(r.get("seconds")), str(r.get("host") or "-"), err])
    return rows


def summary_lines(s: dict) -> list[str]:
    def pct(v):
        return "-" if v is None else f"{100 * v:.0f} %"

    lines = [
        f"jobs {s['jobs']}: done {s['done']} ({pct(s['done_rate'])}), failed {s['failed']}"
        + (f" (given up: {', '.join(s['given_up'])})" if s["given_up"] else ""),
        f"strict {s['strict']} ({pct(s['strict_rate'])}), SPIDER rule {s['spider']} ({pct(s['spider_rate'])}), "
        f"pre-flight ok {s['preflight_ok']} ({pct(s['preflight_ok_rate'])}), dry-run completed "
        f"{s['dry_run_completed']} of {s['dry_runs']} ({pct(s['dry_run_completion_rate'])})"
        + (f", perturbed twins completed {pct(s['perturbed_completion_rate'])} (mean of {s['perturbed_jobs']} "
           "job(s))" if s.get("perturbed_jobs") else ""),
        f"this run: {s['ran']} job(s) in {s['wall_s']:.1f} s: {s['frames']} frames, "
        f"{_f(s['frames_per_s'], '.2f')} frames/s overall, {_f(s['strict_frames_per_s'], '.2f')} frames/s of "
        f"successful plans" + ("" if not s["per_gpu"] else
                               f"; per GPU ({len(s['gpus'])}): {_f(s['per_gpu']['frames_per_s'], '.2f')} / "
                               f"{_f(s['per_gpu']['strict_frames_per_s'], '.2f')} frames/s") +
        ("" if s["per_gpu"] else "; per GPU: - (no GPU)"),
    ]
    b = s.get("best_of_seeds")
    if b:
        lines.append(f"best of seeds {','.join(map(str, b['seeds']))} per demo: strict {b['strict']} of {b['demos']} "
                     f"({pct(b['strict_rate'])}), successful {b['successful']} ({pct(b['successful_rate'])}); "
                     "picked: " + ", ".join(f"{d} s{v['seed']}" for d, v in b["picked"].items()))
    if len(s["per_host"]) > 1:
        lines.append("per host: " + ", ".join(f"{h} {v['done']}/{v['jobs']} jobs, {v['frames']} frames"
                                              for h, v in sorted(s["per_host"].items())))
    if s["errors"]:
        lines.append("errors: " + ", ".join(f"{k} × {v}" for k, v in sorted(s["errors"].items())))
    return lines


def print_summary(records: Sequence[dict], summary: dict, ran: Sequence[str], console) -> None:
    from rich.table import Table

    t = Table(title="spider-deploy batch")
    for c in COLUMNS:
        t.add_column(c, justify="right" if c in ("pos err mean cm", "frames", "s") else "left",
                     overflow="fold")
    for row in table_rows(records, ran):
        t.add_row(*row)
    console.print(t)
    for line in summary_lines(summary):
        console.print(line, markup=False, highlight=False)
