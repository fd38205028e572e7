"""``OUT_DIR/manifest.jsonl``: one JSON record per finished attempt of a job, and what a rerun does.

Only the driver writes it. Each record is appended as ONE line in one ``write`` on a file
opened ``O_APPEND``, then flushed and ``fsync``-ed, so a killed batch leaves whole lines
(a line cut short by a crash of the machine is skipped when read, and counted). Records
are never rewritten: a rerun appends.

A record has at least ``demo``, ``status`` (``done`` | ``failed``), ``error``, ``metrics``,
``episode``, ``config_hash``, ``seconds`` and ``host`` (see :func:`failed_record` and
:mod:`.work` for the rest). ``done`` means the job ran to its end (retargeted, checked,
dry-run when asked), whatever the plan's success; ``failed`` means it stopped with an error
(a bad file, an exception, its worker died).

:func:`plan_resume` decides per job, from its records with the current config hash: the
latest is ``done`` (and its episode is there) → skipped; it failed ``k`` times → run again
while ``k <= max_retries``, else given up. Records of another config hash do not count.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from spider_deploy.commands.batching.jobs import Job

__all__ = ["MANIFEST_NAME", "RECORD_FORMAT", "Manifest", "ResumePlan", "failed_record", "plan_resume", "sanitize"]

MANIFEST_NAME = "manifest.jsonl"
RECORD_FORMAT = "spider-deploy/batch-record/1"


class Manifest:
    """The append-only manifest of ``out_dir`` (created when missing)."""

    def __init__(self, out_dir: str | os.PathLike) -> None:
        self.path = pathlib.Path(out_dir) / MANIFEST_NAME
        self.skipped_lines = 0

    def read(self) -> list[dict]:
        """Every whole record, in order (lines that are not a JSON object of this format are
        skipped and counted in ``skipped_lines``)."""
        self.skipped_lines = 0
        if not self.path.exists():
            return []
        out = []
        with open(self.path, "rb") as f:
            for raw in f:
                try:
                    rec = json.loads(raw.decode("utf-8"))
                except (UnicodeDecodeError, ValueError):
                    self.skipped_lines += 1
                    continue
                if isinstance(rec, dict) and rec.get("format") == RECORD_FORMAT and isinstance(rec.get("job"), str):
                    out.append(rec)
                else:
                    self.skipped_lines += 1
        return out

    def append(self, record: dict) -> None:
        """Append ``record`` as one line: one ``write`` (``O_APPEND``), then ``fsync``."""
        line = (json.dumps(record, sort_keys=True, default=_json_default, allow_nan=False) + "\n").encode("utf-8")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        try:
            # a file that does not end in a newline (a line cut short): start on a new line
            size = os.fstat(fd).st_size
            if size:
                with open(self.path, "rb") as f:
                    f.seek(size - 1)
                    if f.read(1) != b"\n":
                        line = b"\n" + line
            view = memoryview(line)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)


def _json_default(o):
    import numpy as np

    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, pathlib.Path):
        return str(o)
    raise TypeError(f"not JSON: {type(o).__name__}")


def sanitize(value):
    """``value`` with NaN / infinite floats as None (the manifest is strict JSON)."""
    import math

    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): sanitize(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [sanitize(v) for v in value]
    with contextlib.suppress(Exception):
        import numpy as np

        if isinstance(value, np.generic):
            return sanitize(value.item())
    return value


def failed_record(job: Job, chash: str, *, stage: str, kind: str, message: str, seconds: float = 0.0,
                  host: str | None = None, **extra) -> dict:
    """A ``failed`` record (``error``: ``stage``, ``type``, ``message``)."""
    rec = {"format": RECORD_FORMAT, "job": job.name, "demo": job.demo, "demo_path": job.path, "seed": job.seed,
           "demo_sha256": job.sha256, "config_hash": chash, "status": "failed",
           "error": {"stage": stage, "type": kind, "message": message}, "metrics": None, "episode": None,
           "seconds": round(float(seconds), 3), "host": host}
    rec.update(extra)
    return sanitize(rec)


@dataclass
class ResumePlan:
    """What a rerun does: ``run`` (jobs with their attempt number), ``done`` (latest done
    record per skipped job), ``given_up`` (job → its failed records), ``crashed`` (jobs whose
    last attempt lost its worker: they run alone), ``notes`` (per job, why it runs again)."""

    run: list[tuple[Job, int]] = field(default_factory=list)
    done: dict[str, dict] = field(default_factory=dict)
    given_up: dict[str, list[dict]] = field(default_factory=dict)
    crashed: set[str] = field(default_factory=set)
    notes: dict[str, str] = field(default_factory=dict)


def plan_resume(jobs: Sequence[Job], records: Iterable[dict], hashes: dict[str, str], *, max_retries: int,
                out_dir: str | os.PathLike, force: bool = False) -> ResumePlan:
    """Per job (``hashes``: job name → its config hash): skip it when its latest record with
    that hash is ``done`` and the episode it names exists; give up when it failed more than
    ``max_retries`` times with that hash; else run it (attempt = failures + 1). ``force``
    runs every job."""
    by_job: dict[str, list[dict]] = {}
    for r in records:
        by_job.setdefault(r["job"], []).append(r)
    plan = ResumePlan()
    out_dir = pathlib.Path(out_dir)
    for j in jobs:
        mine = [r for r in by_job.get(j.name, []) if r.get("config_hash") == hashes[j.name]]
        others = len(by_job.get(j.name, [])) - len(mine)
        if force:
            plan.run.append((j, 1))
            plan.notes[j.name] = "--force"
            continue
        last = mine[-1] if mine else None
        if last is not None and last.get("status") == "done":
            ep = last.get("episode")
            if ep and (out_dir / ep).is_file():
                plan.done[j.name] = last
                continue
            plan.run.append((j, 1))
            plan.notes[j.name] = f"its episode {ep} is missing"
            continue
        failures = [r for r in mine if r.get("status") == "failed"]
        # attempts since the last done one (a done record whose episode went missing resets them)
        k = len(failures)
        if k > max_retries:
            plan.given_up[j.name] = failures
            continue
        plan.run.append((j, k + 1))
        if k:
            plan.notes[j.name] = f"retry {k} of {max_retries} (last: {failures[-1].get('error', {}).get('message')})"
            if (failures[-1].get("error") or {}).get("type") == "worker_died":
                plan.crashed.add(j.name)
        elif others:
            plan.notes[j.name] = "the settings changed (another config hash)"
    return plan
