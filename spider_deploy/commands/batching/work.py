"""One task's work, without Ray: retarget, pre-flight and dry-run of one job or one group.

:func:`run_task` is what a Ray task runs (and what ``--no-ray`` runs in the driver). Per job:

1. **retarget** through the :mod:`retarget` face: :func:`retarget.retarget_to_files` (CPU
   backend, one job), or :func:`retarget.retarget_group_to_files` (Warp backend: the
   group's physics stages share MuJoCo Warp launches);
2. **pre-flight** (:func:`hardware.preflight`, the settings a default stream needs:
   :func:`hardware.preflight_config_for`);
3. **dry-run** on the MuJoCo twin (:func:`hardware.dry_run`) when asked and the pre-flight
   passed, its object compared with the demo's (``twin_vs_demo``, from the job's kinematic
   reference); with ``dry_run_twins`` = K > 0 then K perturbed twins
   (:func:`hardware.run_perturbed`, seed :data:`PERTURB_SEED`: dynamics drawn wider than the
   optimizer's variations), in ``dry_run.json``'s ``perturbed`` and the record's ``twins``
   (``completion_rate``, ``object_pos_err_final_m`` one per twin).

A job run again (other settings, a retry) starts from the kinematic reference of its last
finished folder, which the retargeting reuses when it fits (no IK, no placement search;
the record's ``metrics.ik_cached``).

Outputs are written into ``OUT_DIR/.<job>.<token>.partial/`` (each file through the
formats' atomic savers and :func:`spider_deploy.files.write_json_atomic`) and the folder is
renamed to ``OUT_DIR/<job>/`` once every stage is over (an older folder of the job is moved
aside first and removed after), so a killed task leaves a ``.partial`` folder, never a
truncated episode under the job's name. Any exception ends that job only: it becomes a
``failed`` record with the stage, the exception's type and message and a traceback tail.

Warp: the per-module "Module … load on device …" lines are silenced
(``warp.config.log_level`` = warning) and the backend's messages (compilation, graph
capture) become the record's one ``warp`` status line.
"""

from __future__ import annotations

import datetime
import os
import pathlib
import re
import secrets
import shutil
import signal
import socket
import time
import traceback
from collections.abc import Sequence

from spider_deploy.commands.batching.jobs import Job, Settings, TaskOptions
from spider_deploy.commands.batching.manifest import RECORD_FORMAT, failed_record, sanitize

__all__ = ["FAULT_KINDS", "PARTIAL_SUFFIX", "publish", "remove_partial", "run_task"]

PARTIAL_SUFFIX = ".partial"
OLD_SUFFIX = ".old"
FAULT_KINDS = ("raise", "crash")
TRACEBACK_CHARS = 3000
KINREF_NAME = "episode.kinref.npz"  # retarget_to_files's default name beside episode.npz

#: retarget-report keys copied into a record's ``metrics``
METRIC_KEYS = ("success_spider", "success_strict", "object_pos_err_mean_m", "object_pos_err_final_m",
               "object_pos_err_max_m", "object_rot_err_mean_rad", "object_rot_err_final_rad", "lift_ratio",
               "frames", "frames_per_s", "wall_s", "sim_steps", "sim_steps_per_s")


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _partial_dir(out_dir: pathlib.Path, job: Job) -> pathlib.Path:
    """A new unfinished folder for ``job``, with the kinematic reference of the job's last
    finished folder (a cache: the retargeting reuses it when it fits the run — same demo,
    robot and IK settings — and skips the IK and the placement search)."""
    d = out_dir / f".{job.name}.{secrets.token_hex(4)}{PARTIAL_SUFFIX}"
    d.mkdir(parents=True)
    cached = out_dir / job.name / KINREF_NAME
    if cached.is_file() and not cached.is_symlink():
        shutil.copyfile(cached, d / KINREF_NAME)
    return d


def remove_partial(out_dir: str | os.PathLike, job_name: str) -> int:
    """Remove the unfinished folders of ``job_name`` (a task whose worker died left them)."""
    pat = re.compile(re.escape(f".{job_name}.") + r"[0-9a-f]{8}" + re.escape(PARTIAL_SUFFIX))
    n = 0
    for p in pathlib.Path(out_dir).iterdir():
        if pat.fullmatch(p.name) and p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
            n += 1
    return n


def _fsync_dir(folder: pathlib.Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def publish(partial: pathlib.Path, final: pathlib.Path) -> None:
    """Rename the finished folder ``partial`` to ``final``: an existing ``final`` is renamed
    aside first and removed after, so ``final`` is always a whole job's folder (or absent)."""
    old = None
    if final.exists() or final.is_symlink():
        old = final.with_name(f".{final.name}.{secrets.token_hex(4)}{OLD_SUFFIX}")
        os.rename(final, old)
    os.rename(partial, final)
    _fsync_dir(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _inject(job: Job, options: TaskOptions) -> None:
    kind = options.faults.get(job.name)
    if kind == "raise":
        raise RuntimeError(f"fault injected into {job.name} (--fault {job.name}:raise)")
    if kind == "crash":  # the worker process dies as on a segmentation fault
        os.kill(os.getpid(), signal.SIGSEGV)


def _metrics(report: dict) -> dict:
    m = {k: report.get(k) for k in METRIC_KEYS}
    ik = report.get("ik_only") or {}
    m["ik_only"] = {k: ik.get(k) for k in ("success_strict", "object_pos_err_mean_m", "lift_ratio")}
    m["demo_seconds"] = (report.get("demo") or {}).get("duration_s")
    m["ik_cached"] = (report.get("ik") or {}).get("cached")
    m["optimizer"] = {k: v for k, v in (report.get("optimizer") or {}).items() if k != "config"}
    return m


#: the perturbed twins' seed in a batch: the same draws for every job, so that jobs compare
PERTURB_SEED = 0


def _demo_object(episode, partial: pathlib.Path):
    """The demo's object trajectory from the job's kinematic reference (None when it cannot be read)."""
    from hardware import demo_object_track
    from spider_deploy.errors import SpiderDeployError
    from spider_deploy.formats.kinref import load_kinref

    path = partial / KINREF_NAME
    if not path.is_file():
        return None
    try:
        return demo_object_track(episode, load_kinref(path))
    except SpiderDeployError:
        return None


def _check_and_dry_run(episode, partial: pathlib.Path, settings: Settings, seconds: dict, twin_jobs: int = 1) -> dict:
    """The pre-flight and (when asked and it passes) the dry-run and its perturbed twins
    (``twin_jobs`` at once: the task's CPU share, ``--threads``); their summaries."""
    from hardware import StreamConfig, dry_run, preflight, preflight_config_for, run_perturbed
    from spider_deploy.files import write_json_atomic
    from spider_deploy.robots import get_robot_spec

    out: dict = {}
    t0 = time.perf_counter()
    stream = StreamConfig()
    pf = preflight(episode, get_robot_spec(episode.robot_name), config=preflight_config_for(stream))
    pfd = pf.to_dict()
    write_json_atomic(partial / "preflight.json", sanitize(pfd), default=str)
    seconds["check"] = round(time.perf_counter() - t0, 3)
    out["preflight"] = {"ok": bool(pf.ok), "violations": len(pfd["violations"]),
                        "messages": [v["message"] for v in pfd["violations"][:5]]}
    twins = settings.dry_run_twins
    out["twins"] = {"requested": twins, "run": 0, "note": None}
    if not settings.dry_run:
        out["dry_run"] = {"ran": False, "why": "not asked (--no-dry-run)"}
        return out
    if not pf.ok:
        out["dry_run"] = {"ran": False, "why": "the pre-flight failed", "completed": False,
                          "stop_reason": "preflight"}
        return out
    t0 = time.perf_counter()
    demo_obj = _demo_object(episode, partial)
    res = dry_run(episode, log_path=str(partial / "dry_run_log.npz"), config=stream, preflight_report=pf,
                  demo_object=demo_obj)
    rep = res.report()
    rep["log_path"] = "dry_run_log.npz"  # relative: the folder is renamed
    if twins:
        pert = run_perturbed(episode, twins, seed=PERTURB_SEED, config=stream, preflight_report=pf,
                             demo_object=demo_obj, jobs=max(1, twin_jobs)).report()
        rep["perturbed"] = pert
        out["twins"] = {"requested": twins, "run": pert["k"], "note": None, "seed": PERTURB_SEED,
                        "completion_rate": pert["completion_rate"],
                        "object_pos_err_final_m": pert["object_pos_err_final_m"],
                        "stop_reasons": [t["stop_reason"] for t in pert["twins"]]}
    write_json_atomic(partial / "dry_run.json", sanitize(rep), default=str)
    seconds["dry_run"] = round(time.perf_counter() - t0, 3)
    out["dry_run"] = {"ran": True, "completed": bool(rep["completed"]), "stop_reason": rep["stop_reason"],
                      "object_pos_err_final_m": rep["object_pos_err_final_m"],
                      "limit_violations": rep["limit_violations"], "faults": len(rep.get("faults") or []),
                      "wall_s": rep.get("wall_s"), "twin_vs_demo": rep.get("twin_vs_demo")}
    return out


def _done_record(job: Job, chash: str, *, report: dict, extra: dict, seconds: dict, t0: float, host: str,
                 **more) -> dict:
    rec = {"format": RECORD_FORMAT, "job": job.name, "demo": job.demo, "demo_path": job.path, "seed": job.seed,
           "demo_sha256": job.sha256, "config_hash": chash, "status": "done", "error": None,
           "metrics": _metrics(report), "episode": f"{job.name}/episode.npz",
           "frames": report.get("frames"), "seconds": round(time.perf_counter() - t0, 3),
           "stage_seconds": seconds, "host": host, **extra, **more}
    return sanitize(rec)


def _fail(job: Job, chash: str, stage: str, err: BaseException, t0: float, host: str, **more) -> dict:
    tb = "".join(traceback.format_exception(type(err), err, err.__traceback__))
    return failed_record(job, chash, stage=stage, kind=type(err).__name__, message=str(err) or repr(err),
                         seconds=time.perf_counter() - t0, host=host, traceback=tb[-TRACEBACK_CHARS:], **more)


def _quiet_warp() -> None:
    """Warp's per-module load lines and banner off (warnings stay)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING


def run_task(jobs: Sequence[Job], hashes: dict[str, str], attempts: dict[str, int], settings: Settings,
             options: TaskOptions, out_dir: str | os.PathLike, *, gpu_ids: Sequence = ()) -> list[dict]:
    """Run ``jobs`` (one, or a group for the Warp backend) and return one record each.

    ``hashes``/``attempts``: per job name, its config hash and attempt number;
    ``gpu_ids``: the GPUs the task was given (Warp runs on ``cuda:0`` of them, else on the
    CPU device unless ``options.device`` says otherwise)."""
    out = pathlib.Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"OUT_DIR {out} is not a folder on host {socket.gethostname()}: every node of the "
                                "cluster must see the batch's output folder at the same path")
    host = socket.gethostname()
    common = {"gpus": [str(g) for g in gpu_ids], "pid": os.getpid()}
    if settings.backend == "warp":
        return _run_warp(jobs, hashes, attempts, settings, options, out, host, common)
    return [_run_cpu(j, hashes[j.name], attempts.get(j.name, 1), settings, options, out, host, common) for j in jobs]


def _run_cpu(job: Job, chash: str, attempt: int, settings: Settings, options: TaskOptions, out: pathlib.Path,
             host: str, common: dict) -> dict:
    from retarget import retarget_to_files

    t0 = time.perf_counter()
    started = _now()
    more = dict(common, attempt=attempt, started=started, launch={"mode": "cpu", "threads": options.threads})
    stage = "retarget"
    partial = None
    try:
        partial = _partial_dir(out, job)
        _inject(job, options)
        seconds: dict = {}
        files = retarget_to_files(job.path, partial / "episode.npz", report=partial / "retarget.json",
                                  robot=settings.robot, backend="cpu", preset=settings.preset, seed=job.seed,
                                  overrides=settings.pipeline_overrides(threads=options.threads),
                                  command=f"spider-deploy batch ({job.name})")
        seconds["retarget"] = round(time.perf_counter() - t0, 3)
        stage = "check"
        extra = _check_and_dry_run(files.output.episode, partial, settings, seconds, options.threads)
        stage = "publish"
        publish(partial, out / job.name)
        partial = None
        return _done_record(job, chash, report=files.report, extra=extra, seconds=seconds, t0=t0, host=host,
                            finished=_now(), **more)
    except Exception as err:  # noqa: BLE001 - one job's failure is its record
        return _fail(job, chash, stage, err, t0, host, finished=_now(), **more)
    finally:
        if partial is not None:
            shutil.rmtree(partial, ignore_errors=True)


def _run_warp(jobs: Sequence[Job], hashes: dict[str, str], attempts: dict[str, int], settings: Settings,
              options: TaskOptions, out: pathlib.Path, host: str, common: dict) -> list[dict]:
    t0 = time.perf_counter()
    started = _now()
    device = options.device or ("cuda:0" if common["gpus"] else "cpu")
    status: list[str] = []
    records: dict[str, dict] = {}
    partials: dict[str, pathlib.Path] = {}
    try:
        _quiet_warp()
        from retarget import retarget_group_to_files

        todo = []
        for j in jobs:
            try:
                partials[j.name] = _partial_dir(out, j)
                _inject(j, options)
                todo.append(j)
            except Exception as err:  # noqa: BLE001
                records[j.name] = _fail(j, hashes[j.name], "retarget", err, t0, host, attempt=attempts.get(j.name, 1),
                                        started=started, finished=_now(), **common)
        seeds = {j.seed for j in todo}
        if len(seeds) > 1:  # group_jobs never makes such a group
            raise ValueError(f"a Warp group shares one seed, got {sorted(seeds)}")
        results = retarget_group_to_files(
            [j.path for j in todo], [partials[j.name] / "episode.npz" for j in todo],
            reports=[partials[j.name] / "retarget.json" for j in todo], robot=settings.robot, preset=settings.preset,
            seed=todo[0].seed if todo else 0, overrides=settings.pipeline_overrides(device=device),
            command=f"spider-deploy batch ({', '.join(j.name for j in todo)})", status=status.append) if todo else []
        t_group = round(time.perf_counter() - t0, 3)
        warp_line = _warp_line(status, device)
        for j, res in zip(todo, results, strict=True):
            more = dict(common, attempt=attempts.get(j.name, 1), started=started, warp=warp_line)
            if isinstance(res, BaseException):
                records[j.name] = _fail(j, hashes[j.name], "retarget", res, t0, host, finished=_now(),
                                        launch={"mode": "warp", "device": device, "demos": len(todo)}, **more)
                continue
            t1 = time.perf_counter()
            stage = "check"
            try:
                seconds = {"retarget": t_group}
                extra = _check_and_dry_run(res.output.episode, partials[j.name], settings, seconds,
                                           options.threads)
                stage = "publish"
                publish(partials.pop(j.name), out / j.name)
                launch = dict(res.report.get("group") or {}, device=device)
                rec = _done_record(j, hashes[j.name], report=res.report, extra=extra, seconds=seconds, t0=t1,
                                   host=host, finished=_now(), launch=launch, **more)
                rec["seconds"] = round(t_group + rec["seconds"], 3)  # the group's retarget time is each one's
                records[j.name] = rec
            except Exception as err:  # noqa: BLE001
                records[j.name] = _fail(j, hashes[j.name], stage, err, t0, host, finished=_now(), **more)
    except Exception as err:  # noqa: BLE001 - the group's own failure: every job not yet recorded
        for j in jobs:
            if j.name not in records:
                records[j.name] = _fail(j, hashes[j.name], "retarget", err, t0, host,
                                        attempt=attempts.get(j.name, 1), started=started, finished=_now(),
                                        warp=_warp_line(status, device), **common)
    finally:
        for p in partials.values():
            shutil.rmtree(p, ignore_errors=True)
    return [records[j.name] for j in jobs]


def _warp_line(status: Sequence[str], device: str) -> str:
    """The Warp backend's messages of a task as one line."""
    if not status:
        return f"warp on {device}"
    return f"warp on {device}: " + "; ".join(dict.fromkeys(status))
