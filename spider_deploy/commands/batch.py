"""``spider-deploy batch``: many demos through retarget → check → dry-run, on Ray, resumable.

::

    spider-deploy batch DEMO_DIR -o OUT_DIR [--default] [--seeds 0,1,2] [--only NAME]
        [--address auto|ray://HOST:PORT | --no-ray] [--preset P] [--backend cpu|warp]
        [--duration S] [--set KEY=JSON] [--gpus-per-task F] [--demos-per-launch N]
        [--threads N] [--jobs N] [--no-dry-run] [--dry-run-twins K] [--max-retries R] [--force]

Every ``*.npz`` demo of ``DEMO_DIR`` (and, with ``--default``, the embedded default demo)
is retargeted once per seed, its episode checked by the pre-flight and played on the
MuJoCo twin (dry-run), all in one Ray task per demo (``--backend cpu``) or per group of
``--demos-per-launch`` demos whose physics stages share MuJoCo Warp launches
(``--backend warp``; a group shares a seed and an object mesh). Without ``--address`` the
batch starts a local Ray cluster on this machine (its cores, its GPUs if any); with one it
joins that cluster (every node needs spider-deploy and ``OUT_DIR`` at the same path).

``OUT_DIR/<demo>-s<seed>/`` holds a job's files (``episode.npz`` with its kinematic
reference and placement, ``retarget.json``, ``preflight.json``, ``dry_run.json``,
``dry_run_log.npz``), renamed into place when the job is over; ``OUT_DIR/manifest.jsonl``
one record per finished attempt (:mod:`spider_deploy.commands.batching.manifest`);
``OUT_DIR/summary.json`` the figures of the last run; with several seeds,
``OUT_DIR/best.json`` each demo's best plan over its seeds (the optimizer's restarts as a
portfolio, ranked by the plans' own checks:
:func:`~spider_deploy.commands.batching.summary.plan_rank`). A rerun skips the jobs done with the
same settings (config hash), retries the failed ones up to ``--max-retries`` times, and
re-runs everything whose settings changed. A demo that raises or kills its worker is
recorded as failed; the others go on.

Exit code: 0 when every job is done (whatever its plan's success), 1 when some failed,
2 when refused (bad option, Ray missing, ``OUT_DIR`` in use), 130 when interrupted (what
finished is in the manifest; run the same command again to go on).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import pathlib
import platform
import shutil
import signal
import sys
import time

from spider_deploy.errors import ConfigError

__all__ = ["add_batch_parser", "batch_main"]

EXIT_OK, EXIT_FAILED, EXIT_REFUSED, EXIT_INTERRUPTED = 0, 1, 2, 130
LOCK_NAME = ".batch.lock"


def add_batch_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``batch`` command to ``subparsers`` and return its parser."""
    from retarget import PRESETS

    p = subparsers.add_parser(
        "batch", help="retarget, check and dry-run many demos on Ray (resumable; fills a GPU)",
        description="Retarget every demo of a folder (x seeds), check and dry-run each plan, one Ray task per "
        "demo or per group of demos in one Warp launch; a local Ray cluster unless --address names one. "
        "OUT_DIR/manifest.jsonl records every job; a rerun resumes. Exit 0 when every job is done, 1 when some "
        "failed.")
    p.add_argument("demo_dir", nargs="?", type=pathlib.Path, metavar="DEMO_DIR",
                   help="folder of demo files (*.npz, HOI-npz v1)")
    p.add_argument("-o", "--output", required=True, type=pathlib.Path, metavar="OUT_DIR",
                   help="output folder (one folder per job, manifest.jsonl, summary.json)")
    p.add_argument("--default", action="store_true", help="also the embedded default demo (name 'default')")
    p.add_argument("--seeds", default="0", metavar="LIST",
                   help="optimizer seeds, comma separated (default %(default)s): one job per demo and seed")
    p.add_argument("--only", action="append", default=[], metavar="NAME", help="only this demo (repeatable)")
    g = p.add_argument_group("cluster")
    g.add_argument("--address", default=None, metavar="auto|ray://HOST:PORT",
                   help="join this Ray cluster (default: start a local one on this machine)")
    g.add_argument("--no-ray", action="store_true",
                   help="no cluster: the tasks one after another in this process (no isolation; measures "
                   "Ray's overhead)")
    g.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="tasks running at once (default: the local cluster's cores / --threads, or the "
                   "cluster's resources)")
    g.add_argument("--threads", type=int, default=1, metavar="N",
                   help="CPU-backend threads per task, and the CPUs each task asks for (default %(default)s)")
    g.add_argument("--gpus-per-task", type=float, default=None, metavar="F",
                   help="GPUs per warp task, may be a fraction (default: 1 when the cluster has GPUs, else 0: "
                   "Warp's CPU device)")
    g.add_argument("--demos-per-launch", type=int, default=1, metavar="N",
                   help="warp backend: demos whose physics stages share one MuJoCo Warp launch (default 1)")
    g.add_argument("--device", default=None,
                   help="Warp device of the warp tasks (default: cuda:0 of the task's GPU, else cpu)")
    r = p.add_argument_group("retargeting")
    r.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="optimizer preset (default %(default)s)")
    r.add_argument("--backend", default="cpu", choices=["cpu", "warp"], help="rollout backend (default %(default)s)")
    r.add_argument("--robot", default="franka_allegro", help="robot (default %(default)s)")
    r.add_argument("--duration", type=float, default=None, help="retarget only the first DURATION seconds")
    r.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="pipeline config override, as retarget's --set (repeatable)")
    d = p.add_argument_group("check and dry-run")
    d.add_argument("--no-dry-run", action="store_true", help="pre-flight only, no dry-run on the twin")
    d.add_argument("--dry-run-twins", type=int, default=0, metavar="K",
                   help="after each nominal dry-run, K twins with dynamics drawn wider than the optimizer's "
                   "variations (as dry-run --perturb K, seed 0; default 0: none)")
    m = p.add_argument_group("resuming")
    m.add_argument("--max-retries", type=int, default=1, metavar="R",
                   help="a failed job runs again on a rerun while it failed at most R times (default %(default)s)")
    m.add_argument("--force", action="store_true", help="run every job again, done or not")
    p.add_argument("--fault", action="append", default=[], metavar="JOB:KIND",
                   help="inject a fault into a job's task to check the isolation: raise (an exception) or crash "
                   "(the worker dies by SIGSEGV); JOB as <demo>-s<seed>")
    p.add_argument("--verbose", action="store_true", help="the workers' output in this terminal")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _seeds(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError as err:
        raise ConfigError(f"--seeds {text!r}: expected integers separated by commas, e.g. 0,1,2") from err


def _faults(items: list[str]) -> dict[str, str]:
    from spider_deploy.commands.batching.work import FAULT_KINDS

    out = {}
    for it in items:
        job, sep, kind = it.rpartition(":")
        if not sep or not job or kind not in FAULT_KINDS:
            raise ConfigError(f"--fault {it!r}: expected JOB:KIND with KIND in {list(FAULT_KINDS)}")
        out[job] = kind
    return out


@contextlib.contextmanager
def _locked(out_dir: pathlib.Path):
    """Hold ``OUT_DIR/.batch.lock`` (one batch per output folder at a time)."""
    import fcntl

    path = out_dir / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            other = os.pread(fd, 64, 0).decode(errors="replace").strip()
            raise ConfigError(f"-o {out_dir}: another batch is writing this folder (pid {other or '?'})") from err
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def _clean_stale(out_dir: pathlib.Path) -> int:
    """Remove the ``.partial`` / ``.old`` folders a killed batch left (under the lock)."""
    from spider_deploy.commands.batching.work import OLD_SUFFIX, PARTIAL_SUFFIX

    n = 0
    for p in out_dir.iterdir():
        if p.name.startswith(".") and p.name.endswith((PARTIAL_SUFFIX, OLD_SUFFIX)) and p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
            n += 1
    return n


def _check_args(args: argparse.Namespace) -> None:
    if args.demo_dir is None and not args.default:
        raise ConfigError("give DEMO_DIR, --default, or both")
    for opt, v, lo in (("--threads", args.threads, 1), ("--demos-per-launch", args.demos_per_launch, 1),
                       ("--max-retries", args.max_retries, 0), ("--dry-run-twins", args.dry_run_twins, 0)):
        if v < lo:
            raise ConfigError(f"{opt} {v}: must be >= {lo}")
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: must be >= 1")
    if args.dry_run_twins > 100:
        raise ConfigError(f"--dry-run-twins {args.dry_run_twins}: at most 100 perturbed twins per dry-run")
    if args.gpus_per_task is not None and args.gpus_per_task < 0:
        raise ConfigError(f"--gpus-per-task {args.gpus_per_task}: must be >= 0")
    if args.backend == "cpu":
        if args.demos_per_launch > 1:
            raise ConfigError(f"--demos-per-launch {args.demos_per_launch}: several demos share a launch on the "
                              "warp backend only (--backend warp)")
        if args.gpus_per_task:
            raise ConfigError("--gpus-per-task: the cpu backend uses no GPU")
        if args.device is not None:
            raise ConfigError("--device: the cpu backend runs on the host (a device is for --backend warp)")
    if args.no_ray and args.address:
        raise ConfigError("--no-ray and --address exclude each other")
    if args.address is not None and not (args.address == "auto" or args.address.startswith("ray://")):
        raise ConfigError(f"--address {args.address!r}: expected auto or ray://HOST:PORT")


def _machine() -> dict:
    model = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {"node": platform.node(), "cpu_count": os.cpu_count(), "cpu_model": model,
            "python": platform.python_version(), "platform": platform.platform()}


def batch_main(args: argparse.Namespace) -> int:
    """Run the ``batch`` command; returns the exit code (see the module docstring)."""
    from spider_deploy.commands.batching.jobs import Settings, TaskOptions, config_hash, find_jobs
    from spider_deploy.commands.retarget import _overrides

    _check_args(args)
    settings = Settings(preset=args.preset, backend=args.backend, robot=args.robot, duration=args.duration,
                        overrides=_overrides(args.set), dry_run=not args.no_dry_run,
                        dry_run_twins=args.dry_run_twins)
    options = TaskOptions(threads=args.threads, device=args.device, faults=_faults(args.fault))
    if args.no_ray and "crash" in options.faults.values():
        raise ConfigError("--fault JOB:crash kills the process running the task: not with --no-ray")
    jobs = find_jobs(args.demo_dir, include_default=args.default, seeds=_seeds(args.seeds), only=args.only)
    unknown = sorted(set(options.faults) - {j.name for j in jobs})
    if unknown:
        raise ConfigError(f"--fault {unknown}: no such job; jobs: {[j.name for j in jobs]}")
    out_dir = args.output
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"-o {out_dir}: is a file, expected a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    out_dir = out_dir.resolve()
    with _locked(out_dir):
        return _run(args, jobs, settings, options, out_dir, {j.name: config_hash(settings, j) for j in jobs})


def _run(args, jobs, settings, options, out_dir: pathlib.Path, hashes: dict[str, str]) -> int:
    from rich.console import Console

    from spider_deploy.commands.batching.jobs import group_jobs
    from spider_deploy.commands.batching.manifest import Manifest, plan_resume

    err = Console(stderr=True) if sys.stderr.isatty() else Console(stderr=True, width=200)
    stale = _clean_stale(out_dir)
    manifest = Manifest(out_dir)
    plan = plan_resume(jobs, manifest.read(), hashes, max_retries=args.max_retries, out_dir=out_dir,
                       force=args.force)
    err.print(f"batch: {len(jobs)} job(s) ({len({j.demo for j in jobs})} demo(s) x {len({j.seed for j in jobs})} "
              f"seed(s)); {len(plan.done)} done before, {len(plan.run)} to run, {len(plan.given_up)} given up"
              + (f"; {manifest.skipped_lines} unreadable manifest line(s) skipped" if manifest.skipped_lines else "")
              + (f"; {stale} unfinished folder(s) of a killed run removed" if stale else ""), highlight=False)
    for name, why in plan.notes.items():
        err.print(f"  {name}: {why}", markup=False, highlight=False)
    for name, recs in plan.given_up.items():
        err.print(f"  {name}: given up after {len(recs)} failed attempt(s) (--max-retries {args.max_retries}): "
                  f"{(recs[-1].get('error') or {}).get('message')}", markup=False, highlight=False)
    run_jobs = [j for j, _ in plan.run]
    attempts = {j.name: a for j, a in plan.run}
    if settings.backend == "warp" and args.demos_per_launch > 1:
        groups = group_jobs(run_jobs, args.demos_per_launch, alone=sorted(plan.crashed))
    else:
        groups = [[j] for j in run_jobs]
    t0 = time.perf_counter()
    new: dict[str, dict] = {}
    cluster_info: dict = {}
    code = EXIT_OK
    if groups:
        code, cluster_info = _execute(args, groups, hashes, attempts, settings, options, out_dir, manifest, new, err)
    wall = time.perf_counter() - t0
    return _finish(args, jobs, plan, new, hashes, settings, out_dir, wall, cluster_info, code)


def _execute(args, groups, hashes, attempts, settings, options, out_dir, manifest, new: dict, err) -> tuple[int, dict]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from spider_deploy.commands.batching.cluster import LocalExecutor, RayExecutor, TaskLost
    from spider_deploy.commands.batching.manifest import failed_record
    from spider_deploy.commands.batching.work import remove_partial

    env = {k: str(args.threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    env["MPLBACKEND"] = "Agg"
    ex: LocalExecutor | RayExecutor
    if args.no_ray:
        ex = LocalExecutor()
    else:
        num_cpus = None
        if args.address is None and args.jobs is not None:
            from spider_deploy.commands.batching.cluster import usable_cores

            num_cpus = max(usable_cores(), args.jobs * args.threads)
        err.print("starting Ray ..." if args.address is None else f"joining Ray at {args.address} ...")
        ex = RayExecutor(args.address, num_cpus=num_cpus, env=env, verbose=args.verbose)
    info = {"executor": ex.describe(), "start_s": round(ex.start_s, 3), "cpus": ex.cpus, "gpus": ex.gpus,
            "nodes": ex.nodes}
    err.print(info["executor"], highlight=False)
    try:
        if settings.backend == "warp":
            gpt = args.gpus_per_task if args.gpus_per_task is not None else (1.0 if ex.gpus > 0 else 0.0)
            if gpt > ex.gpus:
                raise ConfigError(f"--gpus-per-task {gpt:g}: the cluster has {ex.gpus:g} GPU(s); a task could never "
                                  "start (0: Warp's CPU device)")
            cpt = 1.0
        else:
            gpt, cpt = 0.0, float(args.threads)
        info.update(gpus_per_task=gpt, cpus_per_task=cpt)
        if args.jobs is not None:
            inflight = args.jobs
        elif args.address is None and not args.no_ray:
            inflight = max(1, int(ex.cpus // cpt)) if gpt == 0 else max(1, int(ex.gpus // gpt))
        else:
            inflight = len(groups)
        info["jobs"] = inflight
        queue = list(groups)
        pending: dict = {}
        n_jobs = sum(len(g) for g in groups)
        prog = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                        console=err, disable=args.quiet)
        prev_term = signal.signal(signal.SIGTERM, _interrupt)
        try:
            with prog:
                task = prog.add_task("batch", total=n_jobs)

                def describe() -> str:
                    now = [j.name for g in pending.values() for j in g]
                    return "running " + ", ".join(now[:4]) + (f" +{len(now) - 4}" if len(now) > 4 else "") \
                        if now else "batch"

                while queue or pending:
                    while queue and len(pending) < inflight:
                        g = queue.pop(0)
                        h = ex.submit((g, {j.name: hashes[j.name] for j in g}, {j.name: attempts[j.name] for j in g},
                                       settings, options, str(out_dir)), num_cpus=cpt, num_gpus=gpt,
                                      name="batch:" + ",".join(j.name for j in g))
                        pending[h] = g
                    prog.update(task, description=describe())
                    for h in ex.wait(list(pending), timeout=0.5):
                        g = pending.pop(h)
                        try:
                            recs = ex.get(h)
                        except TaskLost as lost:
                            names = ", ".join(j.name for j in g)
                            for j in g:  # its worker is gone: what it left unfinished goes too
                                remove_partial(out_dir, j.name)
                            recs = [failed_record(j, hashes[j.name], stage="task", kind=lost.kind,
                                                  message=f"{lost.message} (the task of {names})",
                                                  attempt=attempts[j.name]) for j in g]
                        for rec in recs:
                            manifest.append(rec)
                            new[rec["job"]] = rec
                            prog.console.print(_line(rec), markup=False, highlight=False)
                        prog.update(task, advance=len(recs), description=describe())
        except KeyboardInterrupt:
            ex.cancel(list(pending))
            err.print(f"interrupted: {len(new)} record(s) written to {manifest.path}; run the same command again "
                      "to go on", highlight=False)
            return EXIT_INTERRUPTED, info
        finally:
            signal.signal(signal.SIGTERM, prev_term)
    finally:
        ex.close()
    return EXIT_OK, info


def _interrupt(signum, frame) -> None:
    """SIGTERM as Ctrl-C: the batch stops its tasks and says how to go on."""
    raise KeyboardInterrupt


def _line(rec: dict) -> str:
    m = rec.get("metrics") or {}
    if rec["status"] != "done":
        e = rec.get("error") or {}
        return f"{rec['job']}: FAILED at {e.get('stage')}: {e.get('type')}: {str(e.get('message'))[:160]}"
    dr = rec.get("dry_run") or {}
    drs = ("completed" if dr.get("completed") else f"stopped ({dr.get('stop_reason')})") if dr.get("ran") else "-"
    return (f"{rec['job']}: done, strict {'yes' if m.get('success_strict') else 'no'}, pre-flight "
            f"{'ok' if (rec.get('preflight') or {}).get('ok') else 'FAILED'}, dry-run {drs}, {rec.get('frames')} "
            f"frames in {rec.get('seconds', 0):.1f} s on {rec.get('host')}" + (f" [{rec['warp']}]" if rec.get("warp")
                                                                               else ""))


def _finish(args, jobs, plan, new: dict, hashes, settings, out_dir: pathlib.Path, wall: float, cluster: dict,
            code: int) -> int:
    from rich.console import Console

    from spider_deploy import __version__
    from spider_deploy.commands.batching.summary import SUMMARY_FORMAT, print_summary, summarize
    from spider_deploy.files import write_json_atomic

    records = []
    for j in jobs:
        r = new.get(j.name) or plan.done.get(j.name)
        if r is None and j.name in plan.given_up:
            r = plan.given_up[j.name][-1]
        if r is not None:
            records.append(r)
    summary = summarize(records, ran=sorted(new), wall_s=wall, given_up=sorted(plan.given_up))
    out = Console() if sys.stdout.isatty() else Console(width=200)
    print_summary(records, summary, sorted(new), out)
    doc = {"format": SUMMARY_FORMAT, "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
           "version": __version__, "command": "spider-deploy batch " + " ".join(sys.argv[2:]),
           "machine": _machine(), "cluster": cluster, "settings": settings.to_dict(),
           "ran": sorted(new), "resumed": sorted(plan.done), "interrupted": code == EXIT_INTERRUPTED,
           "summary": summary, "config_hashes": hashes}
    write_json_atomic(out_dir / "summary.json", doc, default=str)
    if summary["best_of_seeds"]:
        write_json_atomic(out_dir / "best.json", {"format": "spider-deploy/batch-best/1", **summary["best_of_seeds"]})
    if code == EXIT_INTERRUPTED:
        return code
    return EXIT_OK if summary["failed"] == 0 and len(records) == len(jobs) else EXIT_FAILED
