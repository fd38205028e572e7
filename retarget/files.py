"""Demo file → episode files: the library entry point behind ``spider-deploy retarget``.

:func:`retarget_to_files` loads the demo (or makes the embedded default one), reuses a
fitting kinematic-reference cache, runs :func:`retarget.pipeline.retarget` and writes the
episode, the kinematic reference, the placement and the JSON report. Views (the PNG
figure, the Rerun recording) are the commands' business: this module imports no viz.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field
from typing import Any

__all__ = ["RetargetFiles", "load_demo_arg", "retarget_to_files"]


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
    from retarget.pipeline import PipelineConfig, kinref_matches, retarget
    from spider_deploy.config import from_dict
    from spider_deploy.errors import FormatError
    from spider_deploy.formats.episode import save_episode
    from spider_deploy.formats.kinref import load_kinref, save_kinref
    from spider_deploy.formats.placement import save_placement

    episode = pathlib.Path(episode)
    cfg_data = {"robot": robot, "backend": backend, "preset": preset, "seed": seed, **(overrides or {})}
    cfg = from_dict(PipelineConfig, cfg_data)
    d = load_demo_arg(str(demo), seed, fps)
    kp = pathlib.Path(kinref) if kinref is not None else episode.with_name(episode.stem + ".kinref.npz")
    cached = None
    notes = []
    if kp.is_file():  # a cached kinematic reference: reuse it when it fits this run
        try:
            cached = load_kinref(kp)
            why = kinref_matches(cached, d, cfg)
        except FormatError as err:
            why = str(err)
        if why is not None:
            notes.append(f"kinematic reference {kp} not reused: {why}")
            cached = None
    out = retarget(d, cfg, placement=None if cached is not None else placement, progress=progress,
                   command=command, kinref=cached)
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


