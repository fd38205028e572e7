"""Log a human demonstration (:class:`spider_deploy.formats.demo.Demo`) to Rerun.

What is logged (timeline ``episode_time`` = frame ``k / fps``):

* ``world/table``: the support plane ``z = table_height`` (static slab around the scene);
* ``world/object``: object pose per frame; ``world/object/mesh``: the mesh in the object
  frame (static, once);
* ``world/hand/right/keypoints``: the 21 MANO keypoints per frame (static colours, one
  per finger) and ``world/hand/right/bones`` the 5 finger chains wrist -> tip;
* ``world/hand/right/fingertips``: the 5 fingertips per frame, red while in contact;
* ``world/hand/right/wrist``: the wrist frame (``Demo.wrist_pose``) with axes;
* ``plots/contact/<finger>``: contact flag 0/1 and ``plots/contact_distance/<finger>``
  the signed fingertip-to-surface distance [m] when given;
* ``plots/object/height`` [m] above the table, ``plots/object/speed`` [m/s];
* ``info/demo``: a text document with the demo's source, licence and processing notes.

Contact flags are not part of a demo file: the caller passes them (``contact_flags``)
and/or the signed distances (``tip_distance``, from ``spider_deploy.mesh.MeshSDF``); given
only distances, a flag is ``distance < contact_threshold``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr

from spider_deploy.errors import FormatError
from spider_deploy.formats.demo import FINGER_NAMES
from spider_deploy.geometry import wxyz_to_xyzw
from spider_deploy.viz.rr_util import (
    EVENTS,
    TIMELINE_EPISODE,
    entity_name,
    send_series,
    time_column,
)
from spider_deploy.viz.scene_log import vertex_normals

__all__ = ["FINGER_COLORS", "DemoLogStats", "bone_strips", "demo_focus", "log_demo"]

FINGERS = FINGER_NAMES  # the human hand's fingers, in the demo format's order
FINGER_COLORS = ((230, 120, 30), (40, 160, 60), (40, 110, 220), (160, 60, 200), (200, 170, 30))
_WRIST_COLOR = (90, 90, 90)
_CONTACT_COLOR = (230, 30, 30)
_TABLE_COLOR = (150, 130, 100, 255)
_OBJECT_COLOR = (225, 190, 40, 255)


@dataclass(frozen=True)
class DemoLogStats:
    frames: int
    has_keypoints: bool
    has_mesh: bool
    has_contacts: bool


def bone_strips(keypoints: np.ndarray) -> np.ndarray:
    """Finger chains ``(T, 5, 5, 3)``: per finger wrist -> 4 joints outward (MANO-21)."""
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (21, 3):
        raise FormatError(f"keypoints: expected shape (T, 21, 3), got {kp.shape}")
    chains = np.array([[0, 4 * f + 1, 4 * f + 2, 4 * f + 3, 4 * f + 4] for f in range(5)])
    return kp[:, chains, :]


def demo_focus(demo) -> tuple[np.ndarray, float, np.ndarray]:
    """(centre (3,) [m], radius [m], view direction (3,)) for the 3D camera: around the
    object's track (where the grasp happens), seen from the side the hand comes from (so
    the hand is in front of the object, not hidden behind it)."""
    obj = demo.object_pose[:, :3]
    lo, hi = obj.min(0), obj.max(0)
    size = 0.1
    if demo.object_vertices is not None:
        size = float(np.ptp(demo.object_vertices, axis=0).max())
    side = demo.wrist_pose[0, :3] - demo.object_pose[0, :3]
    # the object's track plus a hand's reach around it
    return 0.5 * (lo + hi), float(0.3 * np.linalg.norm(hi - lo) + 0.4 * size + 0.04), side


def _check_tip_array(name: str, a: np.ndarray | None, T: int) -> np.ndarray | None:
    if a is None:
        return None
    a = np.asarray(a)
    if a.shape != (T, 5):
        raise FormatError(f"{name}: expected shape ({T}, 5) (frames, thumb..pinky), got {a.shape}")
    return a


def log_demo(
    rec: rr.RecordingStream,
    demo,
    *,
    contact_flags: np.ndarray | None = None,
    tip_distance: np.ndarray | None = None,
    contact_threshold: float = 0.01,
    timeline: str = TIMELINE_EPISODE,
    finger_names: Sequence[str] = FINGERS,
) -> DemoLogStats:
    """Log ``demo`` (a :class:`~spider_deploy.formats.demo.Demo`) to ``rec``.

    ``contact_flags`` ``(T, 5)`` bool and ``tip_distance`` ``(T, 5)`` [m] (negative
    inside the object), both optional, in finger order thumb..pinky.
    """
    T = int(demo.n_frames)
    times = np.asarray(demo.times, dtype=np.float64)
    idx = [time_column(timeline, times)]
    tip_distance = _check_tip_array("tip_distance", tip_distance, T)
    contact_flags = _check_tip_array("contact_flags", contact_flags, T)
    if contact_flags is None and tip_distance is not None:
        contact_flags = tip_distance < contact_threshold
    if contact_flags is not None:
        contact_flags = contact_flags.astype(bool)

    # --- static: table, object mesh, info -------------------------------------------
    pts = [demo.fingertips.reshape(-1, 3), demo.object_pose[:, :3], demo.wrist_pose[:, :3]]
    if demo.right_keypoints is not None:
        pts.append(demo.right_keypoints.reshape(-1, 3))
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - 0.15, allp.max(0) + 0.15
    centre = 0.5 * (lo + hi)
    rec.log("world/table", rr.Boxes3D(
        centers=[[centre[0], centre[1], demo.table_height - 0.005]],
        half_sizes=[[0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), 0.005]],
        colors=[_TABLE_COLOR], fill_mode=rr.components.FillMode.Solid), static=True)
    if demo.object_vertices is not None:
        v = np.asarray(demo.object_vertices, dtype=np.float32)
        f = np.asarray(demo.object_faces, dtype=np.int64)
        rec.log("world/object/mesh", rr.Mesh3D(vertex_positions=v, triangle_indices=f.astype(np.uint32),
                                               vertex_normals=vertex_normals(v, f),
                                               albedo_factor=_OBJECT_COLOR), static=True)
    rec.log("world/object", rr.TransformAxes3D(0.05), static=True)
    info = (f"# Demo: {demo.object_name}\n\n{T} frames at {demo.fps:g} fps ({demo.duration:.2f} s), "
            f"table z = {demo.table_height:g} m, wrist frame: {demo.wrist_frame}\n\n"
            f"**source** {demo.source}\n\n**license** {demo.license}\n\n"
            f"**processing**\n\n{demo.processing}\n")
    rec.log("info/demo", rr.TextDocument(info, media_type=rr.MediaType.MARKDOWN), static=True)

    # --- object pose -----------------------------------------------------------------
    rec.send_columns("world/object", indexes=idx, columns=rr.Transform3D.columns(
        translation=demo.object_pose[:, :3],
        quaternion=wxyz_to_xyzw(demo.object_pose[:, 3:], name="object_pose")))
    height = demo.object_pose[:, 2] - demo.table_height
    speed = np.zeros(T)
    speed[1:] = np.linalg.norm(np.diff(demo.object_pose[:, :3], axis=0), axis=1) * demo.fps
    send_series(rec, "plots/object/height", times, height, names=["object height [m]"], timeline=timeline)
    send_series(rec, "plots/object/speed", times, speed, names=["object speed [m/s]"], timeline=timeline)

    # --- hand --------------------------------------------------------------------------
    rec.send_columns("world/hand/right/wrist", indexes=idx, columns=rr.Transform3D.columns(
        translation=demo.wrist_pose[:, :3], quaternion=wxyz_to_xyzw(demo.wrist_pose[:, 3:], name="wrist_pose")))
    rec.log("world/hand/right/wrist", rr.TransformAxes3D(0.04), static=True)
    if demo.right_keypoints is not None:
        kp_colors = [_WRIST_COLOR] + [FINGER_COLORS[f] for f in range(5) for _ in range(4)]
        rec.log("world/hand/right/keypoints", rr.Points3D.from_fields(
            colors=kp_colors, radii=[0.004]), static=True)
        rec.send_columns("world/hand/right/keypoints", indexes=idx, columns=rr.Points3D.columns(
            positions=demo.right_keypoints.reshape(-1, 3)).partition([21] * T))
        strips = bone_strips(demo.right_keypoints).reshape(T * 5, 5, 3)
        rec.log("world/hand/right/bones", rr.LineStrips3D.from_fields(
            colors=list(FINGER_COLORS), radii=[0.002]), static=True)
        rec.send_columns("world/hand/right/bones", indexes=idx, columns=rr.LineStrips3D.columns(
            strips=list(strips)).partition([5] * T))
    rec.log("world/hand/right/fingertips", rr.Points3D.from_fields(
        radii=[0.007], labels=list(finger_names), show_labels=False), static=True)
    tip_cols: dict = {"positions": demo.fingertips.reshape(-1, 3)}
    if contact_flags is not None:
        base = np.array(FINGER_COLORS, dtype=np.uint8)
        cols = np.where(contact_flags[..., None], np.array(_CONTACT_COLOR, dtype=np.uint8), base[None])
        tip_cols["colors"] = cols.reshape(-1, 3)
    else:
        rec.log("world/hand/right/fingertips", rr.Points3D.from_fields(colors=list(FINGER_COLORS)), static=True)
    rec.send_columns("world/hand/right/fingertips", indexes=idx,
                     columns=rr.Points3D.columns(**tip_cols).partition([5] * T))

    # --- contacts ----------------------------------------------------------------------
    if contact_flags is not None or tip_distance is not None:
        for k, fname in enumerate(finger_names):
            e = entity_name(fname)
            if contact_flags is not None:
                send_series(rec, f"plots/contact/{e}", times, contact_flags[:, k].astype(float),
                            names=[f"{fname} contact"], colors=[FINGER_COLORS[k]], timeline=timeline)
            if tip_distance is not None:
                send_series(rec, f"plots/contact_distance/{e}", times, tip_distance[:, k],
                            names=[f"{fname} distance [m]"], colors=[FINGER_COLORS[k]], timeline=timeline)
    if contact_flags is not None:
        # One text event per contact onset / release, on the same timeline.
        texts, levels, ts = [], [], []
        for k, fname in enumerate(finger_names):
            c = contact_flags[:, k].astype(np.int8)
            for i in np.flatnonzero(np.diff(c) != 0) + 1:
                ts.append(times[i])
                texts.append(f"{fname}: contact {'on' if c[i] else 'off'}")
                levels.append("INFO")
        if ts:
            o = np.argsort(ts, kind="stable")
            rec.send_columns(EVENTS, indexes=[time_column(timeline, np.asarray(ts)[o])],
                             columns=rr.TextLog.columns(text=[texts[i] for i in o], level=[levels[i] for i in o]))
    return DemoLogStats(frames=T, has_keypoints=demo.right_keypoints is not None,
                        has_mesh=demo.object_vertices is not None, has_contacts=contact_flags is not None)
