"""Reports people look at: PNG figures next to the JSON reports, and terminal tables.

Figures use matplotlib's Agg backend through :class:`matplotlib.figure.Figure` directly
(no pyplot, no display, no global state, safe in a worker thread).

* :func:`retarget_figure`: object position / rotation error over time, per-joint IK
  reference vs optimized trajectory (one panel per joint group), and the ablation chart
  (bars per method and metric) when given.
* :func:`execution_figure` (and :func:`execlog_figure` for a saved log): per-joint
  tracking error over time, max / RMS error per joint, the twin object's error against the
  episode, and the loop's compute time with overruns.
* :func:`tracking_stats`, :func:`tracking_table`, :func:`metrics_table`,
  :func:`ablation_table`, :func:`print_tables`: rich tables for the terminal summary.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from spider_deploy import geometry as geo
from spider_deploy.errors import FormatError
from spider_deploy.viz.rr_util import joint_group, joint_groups

__all__ = [
    "JointTracking",
    "ablation_table",
    "episode_object_errors",
    "execlog_figure",
    "execution_figure",
    "flatten_metrics",
    "metrics_table",
    "print_tables",
    "retarget_figure",
    "tracking_stats",
    "tracking_table",
]

_DPI = 110


# --- numbers -------------------------------------------------------------------------------


@dataclass(frozen=True)
class JointTracking:
    """Tracking error of one joint: RMS and max of ``|cmd - meas|`` [rad], time of the max [s]."""

    name: str
    rms: float
    max: float
    t_max: float


def tracking_stats(joint_names: Sequence[str], t: np.ndarray, q_cmd: np.ndarray,
                   q_meas: np.ndarray) -> list[JointTracking]:
    """Per-joint tracking error of ``q_cmd`` vs ``q_meas`` ``(N, n)`` at ``t`` ``(N,)``."""
    qc, qm = np.asarray(q_cmd, dtype=np.float64), np.asarray(q_meas, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if qc.shape != qm.shape or qc.ndim != 2 or qc.shape[1] != len(joint_names) or qc.shape[0] != t.shape[0]:
        raise FormatError(f"tracking_stats: q_cmd {qc.shape}, q_meas {qm.shape}, t {t.shape} for "
                          f"{len(joint_names)} joints: expected (N, n), (N, n), (N,)")
    e = np.abs(qc - qm)
    k = np.argmax(e, axis=0)
    return [JointTracking(n, float(np.sqrt(np.mean(e[:, j] ** 2))), float(e[k[j], j]), float(t[k[j]]))
            for j, n in enumerate(joint_names)]


def episode_object_errors(episode, demo) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planned object track of ``episode`` vs the ``demo``'s, placed by ``episode.placement``.

    The demo is interpolated (linear / slerp) to the episode's times. Returns
    ``(times (N,), position error (N,) [m], rotation error (N,) [rad])``.
    """
    t = np.asarray(episode.times, dtype=np.float64)
    placed = geo.pose_multiply(np.asarray(episode.placement)[None], np.asarray(demo.object_pose))
    ref = geo.interpolate_poses(demo.times, placed, np.clip(t, demo.times[0], demo.times[-1]))
    obj = np.asarray(episode.object_pose)
    return t, np.linalg.norm(obj[:, :3] - ref[:, :3], axis=1), geo.quat_angle(obj[:, 3:], ref[:, 3:])


def flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings -> ``{"a.b": value}``."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten_metrics(v, key + "."))
        else:
            out[key] = v
    return out


# --- rich tables --------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, np.integer)):
        return f"{int(v)}"
    if isinstance(v, (float, np.floating)):
        a = abs(float(v))
        return f"{float(v):.4g}" if (a == 0 or 1e-3 <= a < 1e5) else f"{float(v):.3e}"
    if isinstance(v, (list, tuple)) and len(v) <= 8:
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def metrics_table(metrics: Mapping[str, Any], title: str = "metrics") -> Table:
    """Two columns (metric, value) of a (nested) metrics mapping."""
    tab = Table(title=title, title_justify="left")
    tab.add_column("metric", style="cyan")
    tab.add_column("value", justify="right")
    for k, v in flatten_metrics(metrics).items():
        tab.add_row(k, _fmt(v))
    return tab


def tracking_table(stats: Sequence[JointTracking], *, title: str = "joint tracking",
                   warn_rad: float | None = None) -> Table:
    """One row per joint: RMS / max error [mrad] and when the max happened; rows above
    ``warn_rad`` (max) are red."""
    tab = Table(title=title, title_justify="left")
    for c, j in (("joint", "left"), ("group", "left"), ("rms [mrad]", "right"),
                 ("max [mrad]", "right"), ("at t [s]", "right")):
        tab.add_column(c, justify="left" if j == "left" else "right")
    for s in stats:
        style = "red" if (warn_rad is not None and s.max > warn_rad) else None
        tab.add_row(s.name, joint_group(s.name), f"{s.rms * 1e3:.2f}", f"{s.max * 1e3:.2f}", f"{s.t_max:.3f}",
                    style=style)
    return tab


def ablation_table(ablation: Mapping[str, Mapping[str, float]], title: str = "ablation") -> Table:
    """Methods (rows) x metrics (columns)."""
    metrics: list[str] = []
    for m in ablation.values():
        metrics += [k for k in m if k not in metrics]
    tab = Table(title=title, title_justify="left")
    tab.add_column("method", style="cyan")
    for k in metrics:
        tab.add_column(k, justify="right")
    for name, m in ablation.items():
        tab.add_row(name, *(_fmt(m.get(k, "")) for k in metrics))
    return tab


def print_tables(*tables: Table, console: Console | None = None) -> None:
    """Print tables to the terminal (stdout), one after the other."""
    con = console or Console()
    for t in tables:
        con.print(t)


# --- figures -----------------------------------------------------------------------------


def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    # fixed margins: constrained layout doubles the drawing time
    fig = Figure(figsize=(w, h), dpi=_DPI)
    fig.subplots_adjust(left=0.07, right=0.93, top=1.0 - 0.55 / h, bottom=0.45 / h + 0.02,
                        hspace=0.6, wspace=0.3)
    return fig


def _save(fig, path: str | Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    p = Path(path)
    if p.suffix.lower() != ".png":
        raise FormatError(f"report figure {str(p)!r}: must end in .png")
    FigureCanvasAgg(fig)
    from spider_deploy.files import atomic_write

    with atomic_write(p) as f:  # a new temporary file, renamed when complete: never half a PNG
        fig.savefig(f, dpi=_DPI, format="png")
    return p


def _object_panel(ax, t, pos_err, rot_err, title: str) -> None:
    ax.plot(t, np.asarray(pos_err) * 1e3, color="tab:blue", label="position [mm]")
    ax.set_ylabel("position error [mm]", color="tab:blue")
    ax.set_xlabel("time [s]")
    ax2 = ax.twinx()
    ax2.plot(t, np.degrees(rot_err), color="tab:red", label="rotation [deg]")
    ax2.set_ylabel("rotation error [deg]", color="tab:red")
    pe, re_ = np.asarray(pos_err, dtype=float), np.asarray(rot_err, dtype=float)
    if not np.isfinite(pe).any():
        ax.set_title(f"{title}: no comparable samples", fontsize=9)
        ax.grid(alpha=0.3)
        return
    ax.set_title(f"{title}: mean {np.nanmean(pe) * 1e3:.1f} mm / {np.degrees(np.nanmean(re_)):.1f} deg, "
                 f"max {np.nanmax(pe) * 1e3:.1f} mm / {np.degrees(np.nanmax(re_)):.1f} deg", fontsize=9)
    ax.grid(alpha=0.3)


def _ablation_panel(ax, ablation: Mapping[str, Mapping[str, float]]) -> None:
    methods = list(ablation)
    metrics: list[str] = []
    for m in ablation.values():
        metrics += [k for k in m if k not in metrics and isinstance(m[k], (int, float, np.number))]
    width = 0.8 / max(1, len(metrics))
    x = np.arange(len(methods))
    for i, k in enumerate(metrics):
        vals = [float(ablation[m].get(k, np.nan)) for m in methods]
        bars = ax.bar(x + (i - (len(metrics) - 1) / 2) * width, vals, width, label=k)
        ax.bar_label(bars, fmt="%.3g", fontsize=7)
    ax.set_xticks(x, methods, fontsize=8)
    ax.set_title("ablation", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)


def retarget_figure(
    path: str | Path,
    *,
    times: np.ndarray,
    object_pos_err: np.ndarray,
    object_rot_err: np.ndarray,
    joint_names: Sequence[str],
    q_opt: np.ndarray,
    q_ref: np.ndarray | None = None,
    ref_times: np.ndarray | None = None,
    ablation: Mapping[str, Mapping[str, float]] | None = None,
    title: str = "retargeting",
) -> Path:
    """The retargeting report PNG (see the module docstring). ``q_ref`` may be on its own
    clock ``ref_times`` (default ``times``). Returns the path written."""
    times = np.asarray(times, dtype=np.float64)
    q_opt = np.asarray(q_opt, dtype=np.float64)
    if q_opt.shape != (times.shape[0], len(joint_names)):
        raise FormatError(f"retarget_figure: q_opt {q_opt.shape}, expected ({times.shape[0]}, {len(joint_names)})")
    groups = joint_groups(joint_names)
    rows = 3 if ablation else 2
    fig = _figure(max(10.0, 2.6 * len(groups)), 3.0 * rows)
    fig.suptitle(title, y=1.0 - 0.08 / fig.get_figheight())
    gs = fig.add_gridspec(rows, 1)
    _object_panel(fig.add_subplot(gs[0, 0]), times, object_pos_err, object_rot_err, "object error")
    row = gs[1, 0].subgridspec(1, len(groups), wspace=0.3)
    rt = times if ref_times is None else np.asarray(ref_times, dtype=np.float64)
    first = None
    for c, g in enumerate(groups):
        ax = fig.add_subplot(row[0, c])
        first = first or ax
        for j, n in enumerate(joint_names):
            if joint_group(n) != g:
                continue
            (ln,) = ax.plot(times, q_opt[:, j], lw=1.2, label=n)
            if q_ref is not None:
                ax.plot(rt, np.asarray(q_ref)[:, j], lw=0.9, ls="--", color=ln.get_color())
        ax.set_title(f"{g}: optimized (—) vs IK (--)" if q_ref is not None else g, fontsize=9)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="best")
    if first is not None:
        first.set_ylabel("joint position [rad]")
    if ablation:
        _ablation_panel(fig.add_subplot(gs[2, 0]), ablation)
    return _save(fig, path)


def execution_figure(
    path: str | Path,
    *,
    t: np.ndarray,
    joint_names: Sequence[str],
    q_cmd: np.ndarray,
    q_meas: np.ndarray,
    object_pos_err: np.ndarray | None = None,
    object_rot_err: np.ndarray | None = None,
    compute_s: np.ndarray | None = None,
    overrun: np.ndarray | None = None,
    tick_dt: float | None = None,
    title: str = "execution",
) -> Path:
    """The dry-run / play report PNG (see the module docstring). Returns the path written."""
    t = np.asarray(t, dtype=np.float64)
    stats = tracking_stats(joint_names, t, q_cmd, q_meas)
    err = np.asarray(q_cmd, dtype=np.float64) - np.asarray(q_meas, dtype=np.float64)
    groups = joint_groups(joint_names)
    fig = _figure(max(11.0, 2.6 * len(groups)), 9.0)
    fig.suptitle(title, y=1.0 - 0.08 / fig.get_figheight())
    gs = fig.add_gridspec(3, 1)
    top = gs[0, 0].subgridspec(1, len(groups), wspace=0.3)
    for c, g in enumerate(groups):
        ax = fig.add_subplot(top[0, c])
        for j, n in enumerate(joint_names):
            if joint_group(n) == g:
                ax.plot(t, err[:, j] * 1e3, lw=0.9, label=n)
        ax.set_title(f"{g}: cmd - meas", fontsize=9)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="best")
    fig.axes[0].set_ylabel("tracking error [mrad]")
    ax = fig.add_subplot(gs[1, 0])
    x = np.arange(len(stats))
    ax.bar(x - 0.2, [s.max * 1e3 for s in stats], 0.4, label="max |err|", color="tab:red")
    ax.bar(x + 0.2, [s.rms * 1e3 for s in stats], 0.4, label="RMS", color="tab:blue")
    ax.set_xticks(x, [s.name for s in stats], rotation=60, fontsize=7, ha="right")
    ax.set_ylabel("[mrad]")
    ax.set_title("per-joint tracking error", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    bottom = gs[2, 0].subgridspec(1, 2, wspace=0.35)
    ax = fig.add_subplot(bottom[0, 0])
    if object_pos_err is not None and object_rot_err is not None:
        _object_panel(ax, t[: len(object_pos_err)], object_pos_err, object_rot_err, "twin object vs episode")
    else:
        ax.text(0.5, 0.5, "no object pose in this log", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    ax = fig.add_subplot(bottom[0, 1])
    if compute_s is not None:
        c_ms = np.asarray(compute_s, dtype=np.float64) * 1e3
        ax.plot(t, c_ms, lw=0.6, color="tab:green", label="compute")
        if tick_dt:
            ax.axhline(tick_dt * 1e3, color="k", ls="--", lw=0.8, label=f"period {tick_dt * 1e3:g} ms")
        if overrun is not None and np.any(overrun):
            o = np.asarray(overrun, dtype=bool)
            ax.plot(t[o], c_ms[o], "rx", ms=4, label=f"overruns ({int(o.sum())})")
        ax.set_title(f"tick compute: p50 {np.percentile(c_ms, 50):.3f} ms, p99 {np.percentile(c_ms, 99):.3f} ms, "
                     f"max {c_ms.max():.3f} ms", fontsize=9)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("[ms]")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    else:
        ax.set_axis_off()
    return _save(fig, path)


def execlog_figure(path: str | Path, log, episode=None, *, title: str | None = None) -> Path:
    """:func:`execution_figure` of a saved :class:`~spider_deploy.formats.execlog.ExecLog`;
    with the executed ``episode`` the twin object's error against the plan is drawn."""
    h = log.header
    names = tuple(h.arm_joint_names) + tuple(h.hand_joint_names)
    n = log.n_ticks
    qc = np.concatenate([np.asarray(log.arm_q_cmd).reshape(n, -1), np.asarray(log.hand_q_cmd)], axis=1)
    qm = np.concatenate([np.asarray(log.arm_q_meas).reshape(n, -1), np.asarray(log.hand_q_meas)], axis=1)
    pe = re = None
    if episode is not None and log.object_pose_twin is not None:
        # the episode's object where the playback was at each tick (its start pose while
        # homing, its end pose after it; unknown after a pause)
        et = np.asarray(episode.times)
        te = log.episode_times(float(et[0]))
        ok = np.isfinite(te)
        o = np.asarray(log.object_pose_twin)
        pe = np.full(n, np.nan)
        re = np.full(n, np.nan)
        if ok.any():
            ref = geo.interpolate_poses(et, episode.object_pose, np.clip(te[ok], et[0], et[-1]))
            pe[ok] = np.linalg.norm(o[ok, :3] - ref[:, :3], axis=1)
            re[ok] = geo.quat_angle(o[ok, 3:], ref[:, 3:])
    return execution_figure(path, t=log.t, joint_names=names, q_cmd=qc, q_meas=qm, object_pos_err=pe,
                            object_rot_err=re, compute_s=log.compute_s, overrun=log.overrun, tick_dt=h.tick_dt,
                            title=title or f"{h.mode}: {h.robot_name} ({n} ticks, {len(log.faults)} faults)")

