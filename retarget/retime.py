"""Retiming: the demo played slower where the human moves faster than the robot can.

A human wrist turns at several rad/s and a hand closes on an object in a tenth of a
second; the arm's joints are limited to about 2 rad/s (Franka: 2.175 / 2.61 rad/s and
10-15 rad/s²). The IK reference of such a demo asks for several times the joints'
limits, and the reference's limit smoothing (:func:`spider_deploy.trajectory.smooth_within_limits`,
per joint) then moves a joint far from where the IK put it: on the development set up to
1.0-1.9 rad, at the grasp (manipnet_cube_med2_b: panda_joint6 by 1.04 rad at 0.49 s and
the fingers by up to 1.1 rad at 0.73 s, while the hand reaches the cube at 0.6 s). Each
joint is then late by a different amount, so the fingers close before the palm arrives
and push the object away.

Retiming keeps the joints together: where the IK reference needs more than
``fraction`` of some joint's velocity or acceleration limit, the demo's own clock is
slowed, by the same factor for every joint, the hand and the object (the human's motion,
played slower). With the slowdown s(τ) >= 1 at demo time τ, a joint moving at q̇ moves at
q̇ / s and accelerates at about q̈ / s², so

    s(τ) = max_j max(|q̇_j(τ)| / (f v_j), sqrt(|q̈_j(τ)| / (f a_j)))

(clipped to [1, ``max_slowdown``]; q low-passed by ``smoothing_s`` first so that mocap
jitter does not count, and s spread over ``window_s`` so the clock changes gently), and the
retimed demo's time of demo time τ is T(τ) = ∫₀^τ s. Its frames are resampled at the
demo's frame rate (keypoints linearly, wrist and object poses by slerp); everything after
(contacts, IK, optimization, metrics, the episode) works on the retimed demo, and the
report's ``retime`` entry says where and by how much it was slowed.

What it costs: a longer episode (on the development set 5-50 % longer where it applies)
and one extra IK pass (the first, unsmoothed, from which s is measured). What it does not
do: a jump of the IK solution between frames (a flip of a finger) is not a motion the
human made; ``max_slowdown`` bounds how much one such stretch can slow the demo, and the
limit smoothing still handles what is left.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError

__all__ = ["RetimeConfig", "Retiming", "plan_retiming", "prepare_retimed", "retime_demo", "retiming_from_record",
           "retiming_record", "slowdown_profile"]


@dataclass(frozen=True)
class RetimeConfig:
    """Attributes:
        enabled: retime (False: the demo's clock as recorded, the limit smoothing alone).
        fraction: of each joint's velocity and acceleration limit the retimed reference
            may use (the IK's limit smoothing uses 0.8 of them too).
        smoothing_s: Gaussian σ [s] of the low-pass on the joint trajectory before it is
            differentiated (mocap jitter at 30-120 Hz is not motion to slow down for).
        window_s: the slowdown is spread by a moving maximum over this window [s] and then
            smoothed with σ = window_s / 4, so the clock eases in and out of a stretch.
        max_slowdown: cap of s (a stretch at most this many times slower).
        min_slowdown: below this peak slowdown the demo is left as it is (the limit
            smoothing's small shifts are harmless).
    """

    enabled: bool = True
    fraction: float = 0.8
    smoothing_s: float = 0.05
    window_s: float = 0.3
    max_slowdown: float = 4.0
    min_slowdown: float = 1.05

    def __post_init__(self) -> None:
        if not 0 < self.fraction <= 1:
            raise ConfigError(f"RetimeConfig.fraction must be in (0, 1], got {self.fraction}")
        for k in ("smoothing_s", "window_s"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"RetimeConfig.{k} must be >= 0, got {getattr(self, k)}")
        if not 1 <= self.min_slowdown <= self.max_slowdown:
            raise ConfigError(f"RetimeConfig: need 1 <= min_slowdown ({self.min_slowdown}) <= max_slowdown "
                              f"({self.max_slowdown})")


def _gaussian(x: np.ndarray, sigma_rows: float) -> np.ndarray:
    """Gaussian low-pass along axis 0 (edges held), σ in rows; x (N, ...)."""
    if sigma_rows <= 0 or len(x) < 3:
        return np.array(x, float)
    r = int(np.ceil(4 * sigma_rows))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_rows) ** 2)
    k /= k.sum()
    flat = np.asarray(x, float).reshape(len(x), -1)
    pad = np.concatenate([np.repeat(flat[:1], r, 0), flat, np.repeat(flat[-1:], r, 0)])
    out = np.stack([np.convolve(pad[:, j], k, mode="valid") for j in range(flat.shape[1])], axis=1)
    return out.reshape(np.shape(x))


def _moving_max(x: np.ndarray, width: int) -> np.ndarray:
    if width <= 1:
        return x.copy()
    h = width // 2
    pad = np.concatenate([np.full(h, x[0]), x, np.full(h, x[-1])])
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * h + 1).max(axis=1)


def slowdown_profile(q: np.ndarray, dt: float, vel: np.ndarray, acc: np.ndarray,
                     config: RetimeConfig) -> tuple[np.ndarray, np.ndarray]:
    """The slowdown s (N,) >= 1 the joint trajectory ``q`` (N, n) on a clock of step ``dt``
    [s] needs to stay within ``fraction`` of the limits ``vel`` (n,) [rad/s] and ``acc``
    (n,) [rad/s²]; and the joint (n,) index that needs the most at each row (N,)."""
    q = np.asarray(q, float)
    if q.ndim != 2 or len(q) < 3:
        raise ConfigError(f"slowdown_profile: q must be (N >= 3, n), got {q.shape}")
    if not dt > 0:
        raise ConfigError(f"slowdown_profile: dt {dt} must be > 0")
    vel = np.asarray(vel, float)
    acc = np.asarray(acc, float)
    if vel.shape != (q.shape[1],) or acc.shape != (q.shape[1],) or not (np.all(vel > 0) and np.all(acc > 0)):
        raise ConfigError(f"slowdown_profile: vel and acc must be ({q.shape[1]},) and > 0")
    qs = _gaussian(q, config.smoothing_s / dt)
    qd = np.gradient(qs, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    need = np.maximum(np.abs(qd) / (config.fraction * vel), np.sqrt(np.abs(qdd) / (config.fraction * acc)))
    worst = need.argmax(axis=1)
    s = np.clip(need.max(axis=1), 1.0, config.max_slowdown)
    w = int(round(config.window_s / dt))
    s = _gaussian(_moving_max(s, w), w / 4.0) if w > 1 else s
    return np.clip(s, 1.0, config.max_slowdown), worst


@dataclass(frozen=True, eq=False)
class Retiming:
    """The retimed clock: frame k of the retimed demo (time k / fps) shows the original demo
    at ``source_times[k]`` [s]. ``summary`` is the report's ``retime`` entry."""

    source_times: np.ndarray
    fps: float
    summary: dict

    @property
    def duration_s(self) -> float:
        return (len(self.source_times) - 1) / self.fps


def _stretches(times: np.ndarray, s: np.ndarray, threshold: float) -> list[list[float]]:
    on = np.concatenate([[False], s > threshold, [False]])
    d = np.diff(on.astype(np.int8))
    out = []
    for a, b in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0], strict=True):
        out.append([round(float(times[a]), 3), round(float(times[b - 1]), 3), round(float(s[a:b].max()), 2)])
    return out


def plan_retiming(q: np.ndarray, dt: float, vel: np.ndarray, acc: np.ndarray, fps: float,
                  joint_names: tuple[str, ...], config: RetimeConfig) -> Retiming | None:
    """The retiming of a demo whose unsmoothed IK solution is ``q`` (N, n), row i at demo
    time i·dt; None when no stretch needs more than ``min_slowdown``."""
    s, worst = slowdown_profile(q, dt, vel, acc, config)
    if not config.enabled or s.max() < config.min_slowdown:
        return None
    tau = np.arange(len(s)) * dt
    T = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * dt)])  # retimed time of each row
    n_new = int(np.floor(T[-1] * fps + 1e-9)) + 1
    t_new = np.arange(n_new) / fps
    src = np.interp(t_new, T, tau)
    src[-1] = min(src[-1], tau[-1])
    k = int(s.argmax())
    summary = {
        "applied": True,
        "duration_demo_s": round(float(tau[-1]), 4),
        "duration_s": round(float(t_new[-1]), 4),
        "slowdown_max": round(float(s.max()), 3),
        "slowdown_max_at_demo_s": round(float(tau[k]), 3),
        "slowdown_max_joint": joint_names[int(worst[k])],
        "slowed_share": round(float(np.mean(s > 1.0 + 1e-6)), 3),
        "stretches_demo_s": _stretches(tau, s, 1.0 + 1e-6),
        "config": dataclasses.asdict(config),
    }
    return Retiming(source_times=src, fps=float(fps), summary=summary)


def retime_demo(demo, retiming: Retiming):
    """``demo`` (:class:`spider_deploy.formats.demo.Demo`) resampled on the retimed clock
    (frames at the demo's rate; keypoints and fingertips linearly, poses by slerp)."""
    from spider_deploy.formats.demo import Demo

    if abs(retiming.fps - demo.fps) > 1e-9:
        raise ConfigError(f"retime_demo: the retiming is for {retiming.fps} fps, the demo has {demo.fps}")
    t = demo.times
    src = np.clip(retiming.source_times, t[0], t[-1])
    obj = geo.interpolate_poses(t, demo.object_pose, src)
    common = dict(fps=demo.fps, object_pose=obj, object_name=demo.object_name, table_height=demo.table_height,
                  object_vertices=demo.object_vertices, object_faces=demo.object_faces, source=demo.source,
                  license=demo.license,
                  processing=(demo.processing + "; " if demo.processing else "")
                  + f"retimed {retiming.summary['duration_demo_s']:.3f} -> {retiming.duration_s:.3f} s")
    if demo.right_keypoints is not None and demo.wrist_frame == "palm":
        kp = geo.interpolate_linear(t, demo.right_keypoints, src)
        return Demo.from_keypoints(kp, **common)
    return Demo(wrist_pose=geo.interpolate_poses(t, demo.wrist_pose, src),
                fingertips=geo.interpolate_linear(t, demo.fingertips, src),
                right_keypoints=None if demo.right_keypoints is None
                else geo.interpolate_linear(t, demo.right_keypoints, src),
                wrist_frame=demo.wrist_frame, **common)


def retiming_record(retiming: Retiming | None, config: RetimeConfig) -> dict:
    """What a kinematic-reference file records of the retiming (to rebuild the retimed
    demo without the first IK pass)."""
    rec: dict = {"config": dataclasses.asdict(config), "applied": retiming is not None}
    if retiming is not None:
        rec.update(fps=retiming.fps, source_times=[round(float(x), 9) for x in retiming.source_times],
                   summary=retiming.summary)
    return rec


def retiming_from_record(rec: dict, demo_duration_s: float) -> Retiming | None:
    """The :class:`Retiming` a kinematic-reference file recorded (see :func:`retiming_record`)."""
    if not rec.get("applied"):
        return None
    try:
        src = np.asarray(rec["source_times"], float)
        fps = float(rec["fps"])
        summary = dict(rec["summary"])
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"kinematic reference: its retiming record is incomplete ({e})") from None
    if src.ndim != 1 or len(src) < 2 or np.any(np.diff(src) < -1e-9) or not np.all(np.isfinite(src)) \
            or src[0] < -1e-9 or src[-1] > demo_duration_s + 1e-6:
        raise ConfigError("kinematic reference: its retiming's source_times are not a monotone clock within the demo")
    return Retiming(source_times=src, fps=fps, summary=summary)


def prepare_retimed(prepare, truncate, demo, config, *, placement=None, progress=None, kinref=None):
    """:func:`retarget.pipeline.prepare` with the demo retimed (``config.retime``).

    Pass 1 solves the IK of the demo as recorded, without its limit smoothing, and measures
    the slowdown (:func:`plan_retiming`); pass 2 is the whole preparation of the retimed
    demo, with pass 1's placement (``prepare`` and ``truncate``: the pipeline's
    :func:`~retarget.pipeline.prepare` and :func:`~retarget.pipeline.truncate_demo`). With
    ``kinref`` (a cached reference of the retimed demo) the retiming comes from its record
    and pass 1 is skipped. The result's ``retiming``
    is None when the demo needed none (then pass 1's preparation is redone with the
    limit smoothing: the demo as recorded).
    """
    t0 = time.perf_counter()
    off = dataclasses.replace(config, retime=dataclasses.replace(config.retime, enabled=False))
    base = truncate(demo, config.duration) if config.duration is not None else demo
    if kinref is not None:
        rec = json.loads(kinref.provenance).get("retime") or {"applied": False}
        rt = retiming_from_record(rec, float(base.times[-1]))
    else:
        raw = dataclasses.replace(off, ik=dataclasses.replace(config.ik, limit_fraction=0.0))
        first = prepare(demo, raw, placement=placement, progress=progress)
        lim = first.kin.spec.limits()
        rt = plan_retiming(first.reference.q, config.dt, lim["vel"], lim["acc"], base.fps,
                           tuple(first.kin.names), config.retime)
        placement = first.placement
        if rt is not None:
            rt.summary["frames_demo"] = int(base.n_frames)
    t_first = time.perf_counter() - t0
    if rt is None:
        prep = prepare(demo, off, placement=placement, progress=progress, kinref=kinref)
    else:
        # the whole demo, its retimed first ``duration`` seconds followed by the rest at its
        # own pace, cut where the retimed part ends (the contact check sees the whole demo,
        # as without retiming)
        rest = demo.times[demo.times > rt.source_times[-1] + 0.5 / demo.fps]  # (the rows end <= dt before it)
        whole = dataclasses.replace(rt, source_times=np.concatenate([rt.source_times, rest]))
        cut = None if config.duration is None else rt.duration_s
        prep = prepare(retime_demo(demo, whole), dataclasses.replace(off, duration=cut), placement=placement,
                       progress=progress, kinref=kinref)
    return dataclasses.replace(prep, retiming=rt, timings=dict(prep.timings, retime_s=t_first))
