"""The twin's object during a dry-run, on the episode's clock, and how it compares.

:class:`ObjectTrackRecorder` is a streamer hook (``hook(streamer, t_play)``): while the
playback runs it samples the twin's object pose (7,) every ``every_s`` of EPISODE time
(:attr:`hardware.streamer.Streamer.t_ep`, which the speed scale and pauses bend, so the
samples line up with the episode's and the demo's samples whatever the speed). A stop
freezes the episode time: the run's last episode time is where the playback stopped.

:func:`compare_object_track` compares such a track with a reference trajectory on the
same clock — the plan's object (the episode's ``object_pose``) or the demo's object (the
kinematic reference's ``object_pose``: the demo's object placed in the robot base frame,
:func:`demo_object_track`) — over the part of the episode that was PLAYED: a run stopped
at 0.4 s is compared with the reference up to 0.4 s, and its final error is the error at
the stop against the reference at the same time, never against the reference's last pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError

if TYPE_CHECKING:
    from hardware.streamer import Streamer
    from spider_deploy.formats.episode import Episode
    from spider_deploy.formats.kinref import KinematicReference

__all__ = ["ObjectTrackRecorder", "compare_object_track", "demo_object_track", "reference_pose_at"]

#: a demo lifts its object when its lowest point rises at least this much [m] (as retargeting's evaluation)
MIN_DEMO_LIFT_M = 0.02


class ObjectTrackRecorder:
    """Streamer hook sampling the twin's object every ``every_s`` [s] of episode time.

    Args:
        observe: returns the object pose (7,) now (:meth:`hardware.twin.twin.Twin.object_pose`).
        duration_s: the episode's duration [s]; samples past it (the finish phase holds the
            last sample) are not taken.
        every_s: sampling period in episode time [s] (default 10 ms).

    After the run :meth:`finish` adds the object's pose at the end of the run at the
    episode time reached; :attr:`times` (M,) [s from the episode's start] and
    :attr:`poses` (M, 7) are then the track. Threading: called on the control thread only.
    """

    def __init__(self, observe: Callable[[], np.ndarray], duration_s: float, every_s: float = 0.01) -> None:
        if not every_s > 0:
            raise ConfigError(f"ObjectTrackRecorder.every_s {every_s} must be > 0 s")
        self._observe, self._dur, self._every = observe, float(duration_s), float(every_s)
        self._t: list[float] = []
        self._p: list[np.ndarray] = []
        self._next = 0.0

    def __call__(self, streamer: Streamer, t_play: float) -> None:
        t = streamer.t_ep
        if t >= self._next and t <= self._dur and t_play > 0.0:
            self._t.append(float(t))
            self._p.append(self._observe())
            self._next = t + self._every

    def finish(self, t_end: float, pose: np.ndarray) -> None:
        """Add the pose at the end of the run, at episode time ``t_end`` (clamped to the duration)."""
        t = min(max(float(t_end), 0.0), self._dur)
        while self._t and self._t[-1] >= t - 1e-9:
            self._t.pop()
            self._p.pop()
        self._t.append(t)
        self._p.append(np.asarray(pose, dtype=float).copy())

    @property
    def times(self) -> np.ndarray:
        return np.asarray(self._t, dtype=float)

    @property
    def poses(self) -> np.ndarray:
        return np.asarray(self._p, dtype=float).reshape(-1, 7)


def reference_pose_at(ref_times: np.ndarray, ref_poses: np.ndarray, t: float) -> np.ndarray:
    """The reference pose (7,) at time ``t`` [s] (clamped to the reference's span)."""
    return geo.interpolate_poses(np.asarray(ref_times, float), np.asarray(ref_poses, float),
                                 np.array([float(t)]), extrapolate="clamp")[0]


def _lowest_z(poses: np.ndarray, vertices: np.ndarray | None) -> np.ndarray:
    """z [m] of the lowest mesh vertex (object frame, (V, 3)) at each pose (T, 7); the origin's without a mesh."""
    if vertices is None or len(vertices) == 0:
        return poses[:, 2].copy()
    R = geo.quat_to_matrix(poses[:, 3:])
    return (np.asarray(vertices, float) @ R[:, 2, :].T).min(axis=0) + poses[:, 2]


def compare_object_track(times: np.ndarray, poses: np.ndarray, ref_times: np.ndarray, ref_poses: np.ndarray,
                         *, vertices: np.ndarray | None = None) -> dict[str, Any]:
    """The twin's object track (``times`` (M,) [s], ``poses`` (M, 7)) against a reference
    (``ref_times`` (T,) [s] on the same clock, ``ref_poses`` (T, 7)), over the played span.

    Returns (JSON-ready; None where undefined):

    * ``pos_err_mean_m``: mean |p_twin(t) − p_ref(t)| over the track's samples;
    * ``pos_err_final_m``: the same at the track's last sample (the end of the run: the
      stop, for a stopped run) against the reference at that same time;
    * ``rot_err_mean_rad``: mean geodesic angle between the two orientations;
    * ``lift_ratio``: the twin's largest rise of the object's lowest point (``vertices``
      (V, 3), object frame; its origin without them) over the run / the reference's over
      its WHOLE span (None when the reference lifts less than 2 cm): a run stopped before
      the lift scores near 0;
    * ``lift_m``, ``ref_lift_m`` [m], ``played_s`` (the track's span) and ``ref_s``.
    """
    t, p = np.asarray(times, float), np.asarray(poses, float).reshape(-1, 7)
    rt, rp = np.asarray(ref_times, float), np.asarray(ref_poses, float).reshape(-1, 7)
    if t.size != p.shape[0] or rt.size != rp.shape[0] or rt.size == 0:
        raise ConfigError(f"compare_object_track: poses {p.shape} / {rp.shape} do not match times "
                          f"({t.size},) / ({rt.size},)")
    z_ref = _lowest_z(rp, vertices)
    ref_lift = float(z_ref.max() - z_ref[0])
    out: dict[str, Any] = {"pos_err_mean_m": None, "pos_err_final_m": None, "rot_err_mean_rad": None,
                           "lift_ratio": None, "lift_m": None, "ref_lift_m": ref_lift,
                           "played_s": float(t[-1]) if t.size else 0.0, "ref_s": float(rt[-1] - rt[0])}
    if t.size == 0 or not np.all(np.isfinite(p)):
        return out  # nothing played, or the twin diverged: no meaningful error
    r = geo.interpolate_poses(rt, rp, t, extrapolate="clamp")
    pe = np.linalg.norm(p[:, :3] - r[:, :3], axis=1)
    re = geo.quat_angle(p[:, 3:], r[:, 3:])
    z = _lowest_z(p, vertices)
    lift = float(max(z.max() - z[0], 0.0))
    out.update(pos_err_mean_m=float(pe.mean()), pos_err_final_m=float(pe[-1]), rot_err_mean_rad=float(re.mean()),
               lift_m=lift, lift_ratio=(lift / ref_lift if ref_lift >= MIN_DEMO_LIFT_M else None))
    return out


def demo_object_track(episode: Episode, kinref: KinematicReference) -> tuple[np.ndarray, np.ndarray]:
    """The demo's object trajectory on the episode's clock, from the kinematic reference
    the episode was retargeted from: (times (T,) [s from the start], poses (T, 7) in the
    robot base frame). The episode itself holds only the PLAN's object (``object_pose``).

    Raises :class:`~spider_deploy.errors.ConfigError` when the reference is of another demo
    (its ``demo_hash`` is not the episode's provenance's) or holds no object trajectory.
    """
    ep_hash, ref_hash = episode.demo_hash, kinref.demo_hash
    if ep_hash != ref_hash:
        raise ConfigError(f"the kinematic reference is of demo {ref_hash[:12]}…, the episode of demo "
                          f"{ep_hash[:12]}…: it cannot stand for this episode's demo")
    if kinref.object_pose is None:
        raise ConfigError("the kinematic reference holds no object trajectory (object_pose)")
    times = np.asarray(kinref.times, float)
    poses = np.asarray(kinref.object_pose, float)
    if not (times.size == poses.shape[0] and math.isfinite(float(times[0]))):
        raise ConfigError("the kinematic reference's object trajectory does not match its times")
    return times - times[0], poses
