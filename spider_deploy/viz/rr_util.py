"""Rerun recording setup shared by every stage: sinks, timelines, entity layout, blueprints.

One recording per stage (application id ``spider-deploy-<stage>``). A recording goes to
an ``.rrd`` file by default; ``--spawn`` adds a local viewer and ``--connect ADDR`` a
remote one (both may be combined with a file). The default blueprint is stored in the
``.rrd`` itself, so the file opens on a useful layout: the 3D view on the left, joint
plots (one tab per joint group) and stage plots on the right, and the event log below.

Timelines (the same names in every stage):

* ``episode_time`` -- duration [s] since the start of the demo / episode;
* ``wall_clock`` -- timestamp [s since Unix epoch] when a tick ran (execution, optimizer);
* ``tick`` -- sequence, receding-horizon tick index (retargeting);
* ``opt_step`` -- sequence, global optimizer iteration counter (retargeting).

Rerun's automatic ``log_time`` timeline is switched off: it says when the *logger thread*
wrote a row, not when the tick happened, and would only confuse the wall-clock timeline.

Entity layout (documented once here, used by every logger):

* ``world/...`` 3D: ``world/table``, ``world/object`` (+ ``/mesh``), ``world/hand/right/*``
  (demo), ``world/scene/<body>`` (MuJoCo bodies, static geometry below each),
  ``world/target/object`` (the reference object pose), ``world/contacts/*``;
* ``plots/joints/<group>/<joint>`` per-joint series (``ref``/``opt`` or ``cmd``/``meas``),
  ``plots/joint_error/<group>/<joint>`` tracking error, groups ``arm``, ``wrist``,
  ``index``, ``middle``, ``ring``, ``thumb`` (see :func:`joint_group`);
* ``plots/<topic>/<series>`` every other scalar (object error, optimizer, CAN, loop);
* ``events`` text log (safety events, faults, stage messages).

Threading: a :class:`rerun.RecordingStream` may be used from any thread; the loggers here
each use one stream from one thread at a time.
"""

from __future__ import annotations

import argparse
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from spider_deploy.errors import ConfigError
from spider_deploy.geometry import wxyz_to_xyzw

__all__ = [
    "EVENTS",
    "STAGES",
    "TIMELINE_EPISODE",
    "TIMELINE_OPT_STEP",
    "TIMELINE_TICK",
    "TIMELINE_WALL",
    "RecordingTarget",
    "add_recording_args",
    "close_recording",
    "entity_name",
    "grpc_url",
    "joint_group",
    "joint_groups",
    "make_blueprint",
    "open_recording",
    "send_series",
    "target_from_args",
    "time_column",
]

TIMELINE_EPISODE = "episode_time"
TIMELINE_WALL = "wall_clock"
TIMELINE_TICK = "tick"
TIMELINE_OPT_STEP = "opt_step"
EVENTS = "events"
STAGES = ("demo", "episode", "retarget", "execution")

_FINGER_PREFIXES = ("index", "middle", "ring", "thumb")


@dataclass(frozen=True)
class RecordingTarget:
    """Where a recording goes. At least one of the three must be set.

    ``path``: ``.rrd`` file to write; ``spawn``: start a local viewer (needs a display);
    ``connect``: URL or ``HOST:PORT`` of a running viewer (``rerun+http://HOST:PORT/proxy``).
    """

    path: Path | None = None
    spawn: bool = False
    connect: str | None = None

    def __post_init__(self) -> None:
        if self.path is None and not self.spawn and self.connect is None:
            raise ConfigError("RecordingTarget: set at least one of path, spawn, connect")
        if self.path is not None and Path(self.path).suffix != ".rrd":
            raise ConfigError(f"RecordingTarget.path {str(self.path)!r}: must end in .rrd")


def grpc_url(addr: str) -> str:
    """``HOST:PORT`` or a full ``rerun+http://...`` URL -> the viewer's gRPC proxy URL."""
    if "://" in addr:
        return addr
    if ":" not in addr:
        raise ConfigError(f"--connect {addr!r}: expected HOST:PORT or rerun+http://HOST:PORT/proxy")
    return f"rerun+http://{addr}/proxy"


def open_recording(
    stage: str,
    target: RecordingTarget | str | Path,
    *,
    blueprint: rrb.Blueprint | None = None,
    recording_id: str | None = None,
) -> rr.RecordingStream:
    """A new recording stream for ``stage`` writing to ``target``.

    ``target`` may be a path (``.rrd``) as a shortcut for ``RecordingTarget(path=...)``.
    The blueprint (default: :func:`make_blueprint` for the stage) is stored with the file
    and sent to viewers. The stream is not global: pass it to the loggers. Call
    ``rec.flush(); rec.disconnect()`` (or use :func:`close_recording`) when done.
    """
    if stage not in STAGES:
        raise ConfigError(f"recording stage {stage!r}; valid: {list(STAGES)}")
    if not isinstance(target, RecordingTarget):
        target = RecordingTarget(path=Path(target))
    bp = blueprint if blueprint is not None else make_blueprint(stage)
    rec = rr.RecordingStream(f"spider-deploy-{stage}", recording_id=recording_id or str(uuid.uuid4()))
    rec.set_log_time_enabled(False)
    sinks: list = []
    if target.path is not None:
        Path(target.path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(target.path)))
    if target.connect is not None:
        sinks.append(rr.GrpcSink(grpc_url(target.connect)))
    if target.spawn:
        # spawn() starts the viewer process and connects this stream to it; other sinks
        # are added after so the file still receives everything.
        rec.spawn(default_blueprint=bp, connect=not sinks)
        if sinks:
            sinks.append(rr.GrpcSink())
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=bp)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush everything to the sinks and close them (the ``.rrd`` footer is written)."""
    rec.flush()
    rec.disconnect()


def add_recording_args(parser: argparse.ArgumentParser, *, default_rrd: str | None = None) -> None:
    """Add ``--rrd PATH``, ``--spawn`` and ``--connect ADDR`` to a stage's CLI parser."""
    g = parser.add_argument_group("Rerun recording")
    g.add_argument("--rrd", metavar="PATH", default=default_rrd,
                   help="write the Rerun recording to this .rrd file" +
                   (f" (default {default_rrd})" if default_rrd else ""))
    g.add_argument("--spawn", action="store_true", help="also open a local Rerun viewer")
    g.add_argument("--connect", metavar="ADDR", default=None,
                   help="also stream to a running viewer at HOST:PORT or rerun+http://HOST:PORT/proxy")


def target_from_args(args: argparse.Namespace) -> RecordingTarget | None:
    """The target given by :func:`add_recording_args` options, or None when none was asked."""
    path = getattr(args, "rrd", None)
    spawn, connect = bool(getattr(args, "spawn", False)), getattr(args, "connect", None)
    if path is None and not spawn and connect is None:
        return None
    return RecordingTarget(path=Path(path) if path else None, spawn=spawn, connect=connect)


def time_column(name: str, values: np.ndarray, kind: str = "duration") -> rr.TimeColumn:
    """A Rerun index column: ``kind`` is ``duration`` [s], ``timestamp`` [s epoch] or ``sequence``."""
    v = np.asarray(values)
    if kind == "duration":
        return rr.TimeColumn(name, duration=v.astype(np.float64))
    if kind == "timestamp":
        return rr.TimeColumn(name, timestamp=v.astype(np.float64))
    if kind == "sequence":
        return rr.TimeColumn(name, sequence=v.astype(np.int64))
    raise ConfigError(f"time column kind {kind!r}; valid: duration, timestamp, sequence")


def send_series(
    rec: rr.RecordingStream,
    entity: str,
    times: np.ndarray,
    values: np.ndarray,
    *,
    names: Sequence[str] | None = None,
    colors: Sequence[Sequence[int]] | None = None,
    timeline: str = TIMELINE_EPISODE,
    kind: str = "duration",
    extra_indexes: Sequence[rr.TimeColumn] = (),
) -> None:
    """One time series entity: ``values`` ``(N,)`` or ``(N, k)`` at ``times`` ``(N,)``.

    ``names`` (k,) label the series in the plot legend (static ``SeriesLines``). NaN
    values are sent as-is (Rerun leaves a gap).
    """
    v = np.asarray(values, dtype=np.float64)
    t = np.asarray(times)
    if v.shape[0] != t.shape[0]:
        raise ConfigError(f"series {entity!r}: {t.shape[0]} times but {v.shape[0]} values")
    if v.ndim == 1:
        v = v[:, None]
    if names is not None and len(names) != v.shape[1]:
        raise ConfigError(f"series {entity!r}: {len(names)} names for {v.shape[1]} columns")
    if names is not None or colors is not None:
        rec.log(entity, rr.SeriesLines(names=list(names) if names is not None else None,
                                       colors=colors), static=True)
    if t.shape[0] == 0:
        return
    rec.send_columns(entity, indexes=[time_column(timeline, t, kind), *extra_indexes],
                     columns=rr.Scalars.columns(scalars=v))


def entity_name(name: str) -> str:
    """A MuJoCo / joint name as one entity-path part (escapes '/', spaces, etc.)."""
    return rr.escape_entity_path_part(name)


def joint_group(name: str) -> str:
    """The plot group of a joint name: ``arm``, ``wrist`` or the Allegro finger name."""
    for f in _FINGER_PREFIXES:
        if name.startswith(f + "_"):
            return f
    if name.startswith("wrist_"):
        return "wrist"
    return "arm"


def joint_groups(joint_names: Iterable[str]) -> list[str]:
    """Groups in first-seen order (arm/wrist first for the project's joint orders)."""
    out: list[str] = []
    for n in joint_names:
        g = joint_group(n)
        if g not in out:
            out.append(g)
    return out


def _eye(focus) -> rrb.EyeControls3D | None:
    if focus is None:
        return None
    c = np.asarray(focus[0], dtype=np.float64)
    r = float(focus[1])
    d = np.asarray(focus[2], dtype=np.float64) if len(focus) > 2 else np.array([-1.0, -1.0, 0.0])
    if c.shape != (3,) or not np.all(np.isfinite(c)) or not (np.isfinite(r) and r > 0) or d.shape != (3,):
        raise ConfigError(f"blueprint focus {focus!r}: expected ((x, y, z), radius > 0[, (dx, dy, dz)])")
    h = np.array([d[0], d[1], 0.0])
    n = np.linalg.norm(h)
    h = h / n if n > 1e-9 else np.array([-0.7071, -0.7071, 0.0])
    # from the given horizontal direction (default front-left in the robot base frame), above
    pos = c + r * (2.2 * h + np.array([0.0, 0.0, 1.2]))
    return rrb.EyeControls3D(position=pos, look_target=c, eye_up=[0.0, 0.0, 1.0])


def make_blueprint(
    stage: str,
    *,
    joint_names: Sequence[str] | None = None,
    plot_topics: Sequence[str] | None = None,
    focus: tuple | None = None,
) -> rrb.Blueprint:
    """The default layout of a stage's recording.

    3D view of ``world`` (left, 55 %); on the right a tab per joint group (commanded vs
    measured, or reference vs optimized) plus a tab per plot topic; the ``events`` text
    log at the bottom right. The time panel opens on ``episode_time``; the blueprint and
    selection side panels start collapsed. ``focus`` = (centre (3,) [m], radius [m][,
    direction (3,) from the centre toward the camera, horizontal part used]) points the 3D
    camera at that region (e.g. :func:`~spider_deploy.viz.scene_log.model_focus`),
    instead of framing everything (a 2 m floor would dwarf a hand).
    """
    if stage not in STAGES:
        raise ConfigError(f"blueprint stage {stage!r}; valid: {list(STAGES)}")
    default_topics = {
        "demo": ["contact", "contact_distance", "object"],
        "episode": ["object", "contact"],
        "retarget": ["object", "optimizer", "tick", "contact"],
        "execution": ["object", "loop", "can"],
    }[stage]
    topics = list(plot_topics) if plot_topics is not None else default_topics
    groups = joint_groups(joint_names) if joint_names else ["arm", "index", "middle", "ring", "thumb"]
    tabs: list[rrb.View] = []
    if stage != "demo":
        for g in groups:
            tabs.append(rrb.TimeSeriesView(origin=f"plots/joints/{g}", name=f"joints: {g}"))
        if stage == "execution":
            tabs.append(rrb.TimeSeriesView(origin="plots/joint_error", name="tracking error"))
    for t in topics:
        tabs.append(rrb.TimeSeriesView(origin=f"plots/{t}", name=t))
    right = rrb.Vertical(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.TextLogView(origin=EVENTS, name="events"),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3D", eye_controls=_eye(focus)),
            right,
            column_shares=[0.55, 0.45],
        ),
        rrb.TimePanel(timeline=TIMELINE_EPISODE, state="expanded"),
        rrb.BlueprintPanel(state="collapsed"),  # room for the data; one click reopens them
        rrb.SelectionPanel(state="collapsed"),
    )


def rr_quaternion(q_wxyz: np.ndarray) -> rr.Quaternion:
    """One scalar-first quaternion ``(4,)`` as a :class:`rerun.Quaternion`."""
    return rr.Quaternion(xyzw=wxyz_to_xyzw(np.asarray(q_wxyz).reshape(4)))
