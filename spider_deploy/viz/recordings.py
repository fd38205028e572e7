"""Recordings of files: a demo, episode or execution log (or its ``.parts`` directory after a
crash) turned into a Rerun ``.rrd`` with its blueprint.

The kind is read from the file's ``format`` entry (:func:`detect_kind`);
:func:`build_recording` writes the recording. ``spider-deploy view`` (in
:mod:`spider_deploy.commands.view`) opens, streams or summarises it.
"""

from __future__ import annotations

from pathlib import Path

from spider_deploy.errors import ConfigError, FormatError

__all__ = ["KINDS", "build_recording", "detect_kind"]

KINDS = ("demo", "episode", "execution", "rrd")


def detect_kind(path: Path) -> str:
    """``demo``, ``episode``, ``execution`` or ``rrd`` from the file's content
    (:func:`spider_deploy.formats.sniff.file_kind`, the sniffer every command uses)."""
    from spider_deploy.formats.sniff import file_kind, is_demo

    kind = file_kind(path)
    if is_demo(kind):
        return "demo"
    if kind not in KINDS:
        raise FormatError(f"{path}: is a {kind} file, which view does not open; it opens a demo, an "
                          "episode, an execution log or an .rrd")
    return kind


def _demo_contacts(demo):
    """Signed fingertip-to-surface distances (T, 5) [m] via ``spider_deploy.mesh.MeshSDF``, or None."""
    if demo.object_vertices is None:
        return None
    try:
        from spider_deploy.mesh import MeshSDF
    except ImportError:
        return None
    from spider_deploy import geometry as geo

    sdf = MeshSDF(demo.object_vertices, demo.object_faces)
    tips = geo.pose_apply(geo.pose_inverse(demo.object_pose)[:, None, :], demo.fingertips)
    return sdf.signed_distance(tips.reshape(-1, 3)).reshape(demo.n_frames, 5)


def _robot_model(robot_name: str):
    """The robot's MuJoCo model from ``spider_deploy.robots.models``, or None (with the reason)."""
    try:
        from spider_deploy.robots.models import load_model
    except ImportError as err:
        return None, f"robot model loader not available ({err})"
    try:
        return load_model(robot_name), ""
    except Exception as err:  # a missing asset must not stop the viewer
        return None, f"robot model {robot_name!r} could not be loaded ({err})"


def build_recording(path: Path, out: Path, *, kind: str | None = None, episode_path: Path | None = None,
                    robot_model: bool = True, fps: float | None = None, target=None) -> tuple[str, list[str]]:
    """Convert ``path`` into the recording ``out`` (or ``target``); returns ``(kind, notes)``."""
    from spider_deploy.viz.rr_util import RecordingTarget, close_recording, open_recording

    kind = kind or detect_kind(path)
    notes: list[str] = []
    tgt = target or RecordingTarget(path=out)
    if kind == "demo":
        from spider_deploy.formats import load_demo
        from spider_deploy.viz.demo_log import demo_focus, log_demo
        from spider_deploy.viz.rr_util import make_blueprint

        demo = load_demo(path, fps=fps) if fps is not None else load_demo(path)
        dist = _demo_contacts(demo)
        if dist is None:
            notes.append("no contact flags (needs the object mesh and spider_deploy.mesh)")
        rec = open_recording("demo", tgt, blueprint=make_blueprint("demo", focus=demo_focus(demo)))
        try:
            log_demo(rec, demo, tip_distance=dist)
        finally:
            close_recording(rec)
    elif kind == "episode":
        from spider_deploy.formats import load_episode
        from spider_deploy.viz.retarget_log import log_episode
        from spider_deploy.viz.rr_util import make_blueprint

        ep = load_episode(path)
        model = None
        if robot_model:
            model, why = _robot_model(ep.robot_name)
            if model is None:
                notes.append(why + "; joints and object only")
        from spider_deploy.viz.scene_log import model_focus

        rec = open_recording("episode", tgt, blueprint=make_blueprint(
            "episode", joint_names=ep.joint_names, focus=model_focus(model) if model is not None else None))
        try:
            log_episode(rec, ep, model=model)
        finally:
            close_recording(rec)
    elif kind == "execution":
        from spider_deploy.formats import load_episode, load_execlog
        from spider_deploy.viz.exec_columns import log_execlog
        from spider_deploy.viz.rr_util import make_blueprint

        log = load_execlog(path)
        ep_or_none = load_episode(episode_path) if episode_path is not None else None
        if ep_or_none is not None and ep_or_none.content_hash != log.header.episode_hash:
            raise FormatError(f"{episode_path}: episode hash {ep_or_none.content_hash[:12]} is not the one this log "
                              f"executed ({log.header.episode_hash[:12]})")
        model = None
        if robot_model:
            model, why = _robot_model(log.header.robot_name)
            if model is None:
                notes.append(why + "; joints only")
        names = tuple(log.header.arm_joint_names) + tuple(log.header.hand_joint_names)
        from spider_deploy.viz.scene_log import model_focus

        rec = open_recording("execution", tgt, blueprint=make_blueprint(
            "execution", joint_names=names, focus=model_focus(model) if model is not None else None))
        try:
            log_execlog(rec, log, model=model, episode=ep_or_none)
        finally:
            close_recording(rec)
        if not log.complete:
            notes.append("log recovered from a crash (incomplete)")
    else:
        raise ConfigError(f"build_recording: kind {kind!r}; valid: {list(KINDS[:3])}")
    return kind, notes
