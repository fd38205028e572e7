"""The jobs of a batch: demos × seeds, the settings that decide their results, their groups.

A job is one demo (a ``*.npz`` file of the folder, or the embedded default demo) with one
optimizer seed; its outputs go to ``OUT_DIR/<demo>-s<seed>/``. Its **config hash**
(:func:`config_hash`) covers what decides the result: the demo file's content (sha256),
the seed, :class:`Settings` (preset, backend, robot, duration, pipeline overrides, the
dry-run and its perturbed twins) and the tool's version — not how it is scheduled (jobs,
threads, device, GPUs per task, demos per launch).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from spider_deploy import __version__
from spider_deploy.errors import ConfigError

__all__ = ["DEFAULT_DEMO", "Job", "Settings", "TaskOptions", "config_hash", "find_jobs", "group_jobs", "mesh_key"]

DEFAULT_DEMO = "default"  # the command line's name of the embedded default demo
HASH_FORMAT = "spider-deploy/batch-config/1"


@dataclass(frozen=True)
class Job:
    """One demo with one seed.

    Attributes:
        name: ``<demo>-s<seed>``, the job's folder in ``OUT_DIR`` and its manifest key.
        demo: the demo's name (file stem, or ``default``); path: the file (absolute) or ``default``.
        seed: optimizer and variation seed (the default demo's tremor too).
        sha256: of the file's bytes (``default@<version>`` for the embedded demo).
        size: file size [bytes] (the longest-first order's proxy; 0 for the embedded demo).
    """

    name: str
    demo: str
    path: str
    seed: int
    sha256: str
    size: int = 0


@dataclass(frozen=True)
class Settings:
    """What decides a job's result (hashed into its config hash).

    Attributes:
        preset: optimizer preset; backend: ``cpu`` or ``warp``; robot: robot name.
        duration: retarget only the first ``duration`` seconds [s] (None: all).
        overrides: :class:`retarget.PipelineConfig` overrides (``--set``), nested dicts.
        dry_run: play each plan on the twin after the pre-flight.
        dry_run_twins: perturbed twins asked for per dry-run (0: the nominal twin only).
    """

    preset: str = "cpu"
    backend: str = "cpu"
    robot: str = "franka_allegro"
    duration: float | None = None
    overrides: dict = field(default_factory=dict)
    dry_run: bool = True
    dry_run_twins: int = 0

    def __post_init__(self) -> None:
        if self.backend not in ("cpu", "warp"):
            raise ConfigError(f"Settings.backend {self.backend!r}: expected 'cpu' or 'warp'")
        from retarget.pipeline_config import check_duration

        check_duration(self.duration, "--duration")
        if self.dry_run_twins < 0:
            raise ConfigError(f"Settings.dry_run_twins {self.dry_run_twins} must be >= 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def pipeline_overrides(self, threads: int | None = None, device: str | None = None) -> dict:
        """The overrides :func:`retarget.retarget_to_files` takes (``duration``, ``threads``,
        ``device`` added to ``overrides``)."""
        out = json.loads(json.dumps(self.overrides))
        if self.duration is not None:
            out["duration"] = self.duration
        if threads is not None and self.backend == "cpu":
            out["threads"] = threads
        if device is not None and self.backend == "warp":
            out["device"] = device
        return out


@dataclass(frozen=True)
class TaskOptions:
    """How a task runs (not hashed): ``threads`` of the CPU backend, the Warp ``device``
    (None: ``cuda:0`` when the task was given a GPU, else ``cpu``), injected ``faults``
    (job name → ``raise`` | ``crash``: tests of the isolation)."""

    threads: int = 1
    device: str | None = None
    faults: dict = field(default_factory=dict)


def config_hash(settings: Settings, job: Job) -> str:
    """16 hex digits: equal for runs whose result is the same experiment."""
    blob = json.dumps({"format": HASH_FORMAT, "version": __version__, "settings": settings.to_dict(),
                       "demo_sha256": job.sha256, "seed": job.seed}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def find_jobs(folder: str | os.PathLike | None, *, include_default: bool = False, seeds: Sequence[int] = (0,),
              only: Sequence[str] = ()) -> list[Job]:
    """Every ``*.npz`` in ``folder`` (and the default demo when asked) × ``seeds``: the
    embedded demo first, then the files largest first (the slowest should not start last).

    ``only``: keep the demos with these names (file stems, or ``default``).

    Raises:
        ConfigError: the folder does not exist, no demo, a name in ``only`` matches none,
        a seed < 0.
    """
    if not seeds:
        raise ConfigError("--seeds: give at least one seed")
    bad = [s for s in seeds if s < 0]
    if bad:
        raise ConfigError(f"--seeds {bad}: seeds are >= 0")
    demos: list[tuple[str, str, str, int]] = []
    if include_default:
        demos.append((DEFAULT_DEMO, DEFAULT_DEMO, f"{DEFAULT_DEMO}@{__version__}", 0))
    if folder is not None:
        root = pathlib.Path(folder)
        if not root.is_dir():
            raise ConfigError(f"DEMO_DIR {root}: not a folder")
        files = sorted((p for p in root.glob("*.npz") if p.is_file()), key=lambda p: (-p.stat().st_size, p.name))
        for p in files:
            if p.stem == DEFAULT_DEMO:
                raise ConfigError(f"{p}: a demo file may not be named {DEFAULT_DEMO!r} (the embedded demo's name)")
            demos.append((p.stem, str(p.resolve()), _sha256(p), p.stat().st_size))
    if only:
        want = set(only)
        missing = want - {d[0] for d in demos}
        if missing:
            raise ConfigError(f"--only {sorted(missing)}: no such demo; valid: {[d[0] for d in demos]}")
        demos = [d for d in demos if d[0] in want]
    if not demos:
        raise ConfigError("no demo: DEMO_DIR holds no *.npz file (add --default for the embedded demo)")
    seen = sorted({s: None for s in seeds})
    return [Job(f"{name}-s{s}", name, path, int(s), sha, size) for name, path, sha, size in demos for s in seen]


def mesh_key(job: Job) -> str:
    """The demo's object mesh (vertices and faces) as 16 hex digits, or ``unreadable:<name>``:
    demos with one mesh may share a MuJoCo Warp batch (:func:`retarget.group.scene_layout_key`
    decides in the task)."""
    import numpy as np

    from retarget import load_demo_arg

    try:
        d = load_demo_arg(job.path, job.seed)
        v, f = np.ascontiguousarray(d.object_vertices), np.ascontiguousarray(d.object_faces)
    except Exception:  # noqa: BLE001 - unreadable: alone in its group, the task says why
        return f"unreadable:{job.name}"
    h = hashlib.sha256()
    for a in (v, f):
        h.update(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()[:16]


def group_jobs(jobs: Sequence[Job], per_launch: int, *, key: Callable[[Job], str] | None = None,
               alone: Sequence[str] = ()) -> list[list[Job]]:
    """``jobs`` in groups of at most ``per_launch`` that may share one Warp launch: the same
    seed (one optimizer config per launch) and the same ``key`` (default :func:`mesh_key`).
    Jobs named in ``alone`` (e.g. whose last attempt killed its worker) get a group each.
    Groups keep the jobs' order (of their first job)."""
    if per_launch < 1:
        raise ConfigError(f"--demos-per-launch {per_launch} must be >= 1")
    if per_launch == 1:
        return [[j] for j in jobs]
    key = key or mesh_key
    single = set(alone)
    parts: dict[tuple, list[Job]] = {}
    out: list[list[Job]] = []
    for j in jobs:
        if j.name in single:
            out.append([j])
            continue
        k = (j.seed, key(j))
        part = parts.get(k)
        if part is None or len(part) >= per_launch:
            part = parts[k] = []
            out.append(part)
        part.append(j)
    return out
