"""Demo file → episode files: the library entry point behind ``spider-deploy retarget``.

:func:`retarget_to_files` loads the demo (or makes the embedded default one), reuses a
fitting kinematic-reference cache, runs :func:`retarget.pipeline.retarget` and writes the
episode, the kinematic reference, the placement and the JSON report;
:func:`retarget_group_to_files` does the same for several demos whose physics stages share
MuJoCo Warp launches (:mod:`retarget.group`). Views (the PNG figure, the Rerun recording)
are the commands' business: this module imports no viz.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field
from typing import Any

from spider_deploy.errors import ConfigError

__all__ = ["RetargetFiles", "load_demo_arg", "retarget_group_to_files", "retarget_to_files"]


@dataclass
class RetargetFiles:
    """What :func:`retarget_to_files` wrote: artifacts by name, and the report."""

    artifacts: dict[str, pathlib.Path] = field(default_factory=dict)
    report: dict = field(default_factory=dict)
    output: Any = None  # retarget.pipeline.RetargetOutput


def load_demo_arg(arg: str, seed: int = 0, fps: float | None = None):
    """The demo named by a command-line argument: a demo file (``fps``: the frame rate of a
    SPIDER keypoints file, which stores none), or ``"default"`` for the embedded default
    demo (made with ``seed``)."""
    if arg == "default":
        from spider_deploy.demos import make_default_demo

        return make_default_demo(seed=seed)
    from spider_deploy.formats import load_demo

    return load_demo(arg, fps=fps)


def retarget_to_files(demo: str | pathlib.Path, episode: str | pathlib.Path, *,
                      report: str | pathlib.Path | None = None, robot: str = "franka_allegro",
                      backend: str = "cpu", preset: str = "cpu", seed: int = 0,
                      placement: str | pathlib.Path | None = None, kinref: str | pathlib.Path | None = None,
                      overrides: dict | None = None, progress=None, command: str = "",
                      fps: float | None = None) -> RetargetFiles:
    """Retarget the demo file ``demo`` (or ``"default"``) and write every artifact.

    Writes the episode, the kinematic-reference file (``kinref``, default
    ``EPISODE.kinref.npz``: reused when it exists and fits the run), the placement JSON
    (``EPISODE.placement.json``) and, with ``report``, the JSON report. ``overrides`` are
    :class:`retarget.pipeline.PipelineConfig` fields (nested dicts); ``progress`` receives
    the pipeline's ``(kind, payload)`` events; ``fps`` is a SPIDER keypoints file's frame rate. Returns the artifact paths and the report.
    """
    from retarget.pipeline import retarget

    episode = pathlib.Path(episode)
    cfg = _config(robot, backend, preset, seed, overrides)
    d = load_demo_arg(str(demo), seed, fps)
    kp = _kinref_path(episode, kinref)
    cached, notes = _cached_kinref(kp, d, cfg)
    out = retarget(d, cfg, placement=None if cached is not None else placement, progress=progress,
                   command=command, kinref=cached)
    return _write(out, episode, kp, cached, notes, report)


def retarget_group_to_files(demos: list[str | pathlib.Path], episodes: list[str | pathlib.Path], *,
                            reports: list[str | pathlib.Path | None] | None = None, robot: str = "franka_allegro",
                            preset: str = "cpu", seed: int = 0, overrides: dict | None = None, progress=None,
                            command: str = "", status=None) -> list[RetargetFiles | BaseException]:
    """:func:`retarget_to_files` for several demos on the ``warp`` backend, their physics
    stages sharing MuJoCo Warp launches (:func:`retarget.group.retarget_group`).

    ``demos[i]`` (a file or ``"default"``) goes to ``episodes[i]`` (with its kinematic
    reference, reused when it fits, placement and ``reports[i]``); ``progress(i, kind,
    payload)``; ``status``: the Warp backend's one-line messages. Returns per demo its
    :class:`RetargetFiles` or the exception that stopped it (one demo never fails the others).
    """
    from retarget.group import retarget_group

    n = len(demos)
    reports = list(reports) if reports is not None else [None] * n
    if len(episodes) != n or len(reports) != n:
        raise ConfigError(f"retarget_group_to_files: {n} demos, {len(episodes)} episodes, {len(reports)} reports")
    cfg = _config(robot, "warp", preset, seed, overrides)
    out: list = [None] * n
    loaded, kps, cached, notes = [], [], [], []
    for i, demo in enumerate(demos):
        try:
            d = load_demo_arg(str(demo), seed)
        except Exception as err:  # noqa: BLE001 - one bad file: reported, the others go on
            out[i] = err
            continue
        kp = _kinref_path(pathlib.Path(episodes[i]), None)
        c, nt = _cached_kinref(kp, d, cfg)
        loaded.append((i, d))
        kps.append(kp)
        cached.append(c)
        notes.append(nt)
    members = retarget_group([d for _, d in loaded], cfg, kinrefs=cached, command=command, status=status,
                             progress=None if progress is None else
                             (lambda g, kind, payload: progress(loaded[g][0], kind, payload)))
    for (i, _), kp, c, nt, m in zip(loaded, kps, cached, notes, members, strict=True):
        if m.error is not None:
            out[i] = m.error
            continue
        try:
            out[i] = _write(m.output, pathlib.Path(episodes[i]), kp, c, nt, reports[i])
        except Exception as err:  # noqa: BLE001
            out[i] = err
    return out


def _config(robot: str, backend: str, preset: str, seed: int, overrides: dict | None):
    from retarget.pipeline import PipelineConfig
    from spider_deploy.config import from_dict

    return from_dict(PipelineConfig, {"robot": robot, "backend": backend, "preset": preset, "seed": seed,
                                      **(overrides or {})})


def _kinref_path(episode: pathlib.Path, kinref: str | pathlib.Path | None) -> pathlib.Path:
    return pathlib.Path(kinref) if kinref is not None else episode.with_name(episode.stem + ".kinref.npz")


def _cached_kinref(kp: pathlib.Path, demo, cfg) -> tuple[object | None, list[str]]:
    """The kinematic reference cached at ``kp`` when it exists and fits this run, and notes."""
    from retarget.pipeline import kinref_matches
    from spider_deploy.errors import FormatError
    from spider_deploy.formats.kinref import load_kinref

    if not kp.is_file():
        return None, []
    try:
        cached = load_kinref(kp)
        why = kinref_matches(cached, demo, cfg)
    except FormatError as err:
        why = str(err)
    if why is not None:
        return None, [f"kinematic reference {kp} not reused: {why}"]
    return cached, []


def _write(out, episode: pathlib.Path, kp: pathlib.Path, cached, notes: list[str],
           report: str | pathlib.Path | None) -> RetargetFiles:
    from spider_deploy.formats.episode import save_episode
    from spider_deploy.formats.kinref import save_kinref
    from spider_deploy.formats.placement import save_placement

    files = RetargetFiles(report=out.report, output=out)
    files.report["notes"] = notes
    episode.parent.mkdir(parents=True, exist_ok=True)
    files.artifacts["episode"] = save_episode(out.episode, episode)
    files.artifacts["kinematic reference"] = kp if cached is not None else save_kinref(out.kinref, kp)
    files.artifacts["placement"] = save_placement(out.prepared.placement, episode.with_name(episode.stem + ".placement.json"))
    if report is not None:
        from spider_deploy.files import write_json_atomic

        files.artifacts["report"] = write_json_atomic(report, out.report, sort_keys=True)
    return files
