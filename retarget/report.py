"""The retarget report: the JSON dict :func:`retarget.pipeline.retarget` returns, writes and
records in the episode's ``metrics``.

:func:`report_keys` -- the keys every report has; :func:`variation_record` -- its (and the
episode's) record of the dynamics variations; the rest assembles the report from the
pipeline's records (:mod:`retarget.pipeline_config`): metrics, IK, feasibility, optimizer,
threads, calibration, every value made JSON-safe (numpy scalars as Python numbers,
non-finite floats as None). :mod:`retarget.pipeline` re-exports the public names.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from retarget.evaluate import TrackingMetrics
from retarget.feasibility import FeasibilityReport
from retarget.pipeline_config import PipelineConfig, Prepared

__all__ = ["METRIC_KEYS", "report_keys", "variation_record"]

#: Keys every report has (the metrics ones also inside ``report["ik_only"]``).
METRIC_KEYS = ("success_spider", "success_strict", "object_pos_err_mean_m", "object_rot_err_mean_rad",
               "object_pos_err_final_m", "lift_ratio")


def report_keys() -> tuple[str, ...]:
    """Top-level keys a retarget report always has."""
    return METRIC_KEYS + ("ik_only", "wall_s", "frames", "frames_per_s", "sim_steps", "sim_steps_per_s",
                          "backend", "robot", "preset")

def variation_record(vset, opt_cfg) -> dict:
    """The episode's (and report's) record of the dynamics variations the plan was
    optimized against: per world the drawn values (``names``, ``values``, row 0 the
    nominal world), the seed they were drawn with, the distribution (ranges) and how a
    sample's worlds were scored."""
    vc = opt_cfg.variations
    return {**vset.to_dict(), "seed": int(vc.seed), "optimizer_seed": int(opt_cfg.seed), "score": vc.score,
            "cvar_alpha": float(vc.cvar_alpha), "distribution": dataclasses.asdict(vc)}


def _threads_record(config: PipelineConfig, opt_cfg) -> dict:
    """The report's ``threads``: what the CPU backend ran with and why."""
    from retarget.config import preset, usable_cores

    return {"cpu_backend": opt_cfg.threads if config.backend == "cpu" else None, "requested": config.threads,
            "preset_n_threads": preset(config.preset).n_threads, "usable_cores": usable_cores()}


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    return obj


def _calibration_report(prep: Prepared, config: PipelineConfig) -> dict:
    """The report's ``calibration`` (the file's hash, dates, table frame, mount) and
    ``placement_table`` (the object's start in table coordinates: x, y, z [m], yaw [rad]),
    when the run has a calibration."""
    cal = config.calibration
    if cal is None:
        return {}
    out: dict = {"calibration": cal.record()}
    if cal.table is not None:
        out["placement_table"] = cal.table.object_in_table(prep.demo_robot.object_pose[0])
    return out


def _report(prep: Prepared, config: PipelineConfig, metrics: TrackingMetrics, ik: TrackingMetrics,
            feas: FeasibilityReport, result, refinement: dict, timings: dict, wall: float, sim_steps: int,
            t_opt: float) -> dict:
    rt = prep.retiming
    frames = int(rt.summary["frames_demo"]) if rt is not None else int(prep.demo.n_frames)  # the demo's own frames
    ref = prep.reference
    rep = {
        **metrics.to_dict(),
        "ik_only": ik.to_dict(),
        "wall_s": wall,
        "frames": frames,
        "frames_per_s": frames / wall if wall > 0 else None,
        "sim_steps": int(sim_steps),
        "sim_steps_per_s": sim_steps / t_opt if t_opt > 0 else None,
        "backend": config.backend,
        "robot": config.robot,
        "preset": config.preset,
        "seed": config.seed,
        "optimized": bool(config.optimize),
        "demo": {"object": prep.demo.object_name, "fps": prep.demo.fps, "duration_s": frames / prep.demo.fps,
                 "hash": prep.demo.content_hash},
        "retime": rt.summary if rt is not None else {"applied": False},
        "placement": prep.placement.to_dict(),
        **_calibration_report(prep, config),
        "scene": prep.scene_info,
        "contacts": prep.contacts.summary(),
        "grasps": list(prep.robot_contacts.grasps),
        "ik": {
            "rows": int(ref.n_rows), "cached": bool(timings.get("ik_cached", False)),
            "frames_per_s": None if timings.get("ik_cached") else ref.ik.frames_per_s,
            "palm_pos_err_mean_m": float(ref.ik.palm_pos_err.mean()),
            "palm_rot_err_mean_rad": float(ref.ik.palm_rot_err.mean()),
            "tip_err_mean_m": {t: float(v) for t, v in zip(ref.tip_names, ref.ik.tip_err.mean(axis=0), strict=True)},
            "min_limit_margin_rad": float(ref.ik.min_limit_margin.min()),
            "limits": ref.ik.stats.get("limits"),
        },
        "feasibility": feas.to_dict(),
        "refinement": refinement,
        "timings_s": timings,
    }
    if result is not None:
        rep["optimizer"] = {
            "ticks": len(result.ticks),
            "iterations": int(sum(t.iterations for t in result.ticks)),
            "early_stops": int(sum(t.early_stop for t in result.ticks)),
            "overflow_iterations": int(sum(t.overflow_iterations for t in result.ticks)),
            "config": dataclasses.asdict(result.config),
        }
    return _json_safe(rep)
