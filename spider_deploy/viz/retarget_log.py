"""Retargeting to Rerun: a live :class:`RetargetRecorder` and :func:`log_episode` for files.

How retargeting calls the recorder (one per run; every method is cheap next to a tick)::

    rr_rec = RetargetRecorder("out/retarget.rrd", joint_names=spec.joint_names,
                              model=scene_model, tip_names=spec.fingertip_sites)
    rr_rec.log_demo_target(demo.times, demo.object_pose, demo.object_vertices, demo.object_faces)
    rr_rec.log_trajectory(ref_times, q_ref, kind="reference")          # IK reference
    rr_rec.log_variations([{"name": "nominal"}, {"name": "mu-0.3", "friction": 0.3}])
    for tick ...:
        for it ...:
            rr_rec.log_iteration(tick, it, best=best_ret, mean=mean_ret, guidance=w, noise=s)
        rr_rec.log_tick(tick, t_end, cost=c, iterations=n, wall_s=dt,
                        object_pos_err=e_p, object_rot_err=e_r,
                        variation_returns={"nominal": r0, "mu-0.3": r1})
    rr_rec.log_trajectory(times, q_opt, kind="optimized",
                          free_bodies={"object": object_pose})  # 3D scene follows this
    rr_rec.log_object_error(times, object_pose, target_pose)
    rr_rec.log_contacts(times, points=[...], forces=[...])       # per frame (k_i, 3)
    rr_rec.close()

``best``/``mean`` are logged as given: the optimizer's scores (SPIDER: mean per-step cost,
lower is better) or returns, whichever the caller has. With :mod:`retarget.optimizer`
the two shortcuts are::

    result = optimize(problem, cfg, backend, progress=rr_rec.progress_callback())
    rr_rec.log_result(result, target_pose=problem_object_reference)   # whole trajectory

Entities: ``world/scene/*`` (optimized robot + simulated object, from the MuJoCo model),
``world/reference/*`` (optional ghost of the IK reference), ``world/target/object`` (the
demo object), ``world/contacts/{points,forces}``, ``plots/joints/<group>/<joint>/{ref,opt}``,
``plots/optimizer/{best,mean,guidance,noise,iteration,n_valid}`` on ``opt_step`` (+ ``tick``),
``plots/tick/{cost,iterations,wall_s}``, ``plots/object/{pos_err,rot_err}``,
``plots/variations/<name>``, ``info/variations``, ``events``.

Threading: one recorder is used from one thread.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import rerun as rr

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.geometry import wxyz_to_xyzw
from spider_deploy.viz.rr_util import (
    EVENTS,
    TIMELINE_EPISODE,
    TIMELINE_OPT_STEP,
    TIMELINE_TICK,
    TIMELINE_WALL,
    RecordingTarget,
    close_recording,
    entity_name,
    joint_group,
    make_blueprint,
    open_recording,
    send_series,
    time_column,
)
from spider_deploy.viz.scene_log import SceneLogger, SceneStats, model_focus, vertex_normals

__all__ = ["RetargetRecorder", "free_body_name", "joint_entity", "log_episode", "log_joint_series"]

_LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
_TARGET_COLOR = (60, 200, 255, 90)


def joint_entity(prefix: str, joint: str) -> str:
    """``<prefix>/<group>/<joint>``: where a joint's series live (groups: :func:`joint_group`)."""
    return f"{prefix}/{joint_group(joint)}/{entity_name(joint)}"


def log_joint_series(
    rec: rr.RecordingStream,
    times: np.ndarray,
    joint_names: Sequence[str],
    q: np.ndarray,
    series: str,
    *,
    prefix: str = "plots/joints",
    timeline: str = TIMELINE_EPISODE,
    kind: str = "duration",
) -> int:
    """One series per joint, ``<prefix>/<group>/<joint>/<series>``, from ``q`` ``(N, n)``."""
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != len(joint_names):
        raise FormatError(f"{series}: expected shape (N, {len(joint_names)}) for joints "
                          f"{list(joint_names)}, got {q.shape}")
    for j, name in enumerate(joint_names):
        send_series(rec, f"{joint_entity(prefix, name)}/{series}", times, q[:, j],
                    names=[f"{name} {series}"], timeline=timeline, kind=kind)
    return len(joint_names)


def _log_target_object(rec, times, pose, vertices, faces, timeline) -> None:
    if vertices is not None and faces is not None:
        v = np.asarray(vertices, dtype=np.float32)
        f = np.asarray(faces, dtype=np.int64)
        rec.log("world/target/object/mesh", rr.Mesh3D(
            vertex_positions=v, triangle_indices=f.astype(np.uint32),
            vertex_normals=vertex_normals(v, f), albedo_factor=_TARGET_COLOR), static=True)
    rec.log("world/target/object", rr.TransformAxes3D(0.05), static=True)
    pose = np.asarray(pose, dtype=np.float64)
    rec.send_columns("world/target/object", indexes=[time_column(timeline, times)],
                     columns=rr.Transform3D.columns(translation=pose[:, :3],
                                                    quaternion=wxyz_to_xyzw(pose[:, 3:], name="target object pose")))


def _object_errors(pose: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pose, target = np.asarray(pose, dtype=np.float64), np.asarray(target, dtype=np.float64)
    if pose.shape != target.shape or pose.shape[-1] != 7:
        raise FormatError(f"object pose {pose.shape} and target {target.shape}: expected equal shapes (N, 7)")
    return np.linalg.norm(pose[:, :3] - target[:, :3], axis=1), geo.quat_angle(pose[:, 3:], target[:, 3:])


class RetargetRecorder:
    """Live Rerun log of one retargeting run (see the module docstring for the call order).

    ``target``: an ``.rrd`` path, a :class:`RecordingTarget`, or an open
    :class:`rerun.RecordingStream` (then :meth:`close` leaves it open).
    ``joint_names``: the robot's joint order of every ``q`` given later.
    ``model``: the MuJoCo scene; its geometry is logged once now (static).
    ``ghost_reference``: also draw the IK reference robot, translucent, under
    ``world/reference`` (doubles the static geometry in the file).
    """

    def __init__(
        self,
        target: RecordingTarget | str | Path | rr.RecordingStream,
        *,
        joint_names: Sequence[str],
        model=None,
        tip_names: Sequence[str] = (),
        geoms: str = "auto",
        ghost_reference: bool = False,
        timeline: str = TIMELINE_EPISODE,
    ) -> None:
        self.joint_names = tuple(joint_names)
        if not self.joint_names:
            raise ConfigError("RetargetRecorder: joint_names is empty")
        self.tip_names = tuple(tip_names)
        self.timeline = timeline
        if isinstance(target, rr.RecordingStream):
            self.rec, self._owns = target, False
        else:
            self.rec = open_recording("retarget", target, blueprint=make_blueprint(
                "retarget", joint_names=self.joint_names, focus=model_focus(model) if model is not None else None))
            self._owns = True
        self._step = 0
        self._closed = False
        self.scene: SceneLogger | None = None
        self.reference_scene: SceneLogger | None = None
        self.scene_stats: SceneStats | None = None
        if model is not None:
            self.scene = SceneLogger(model, root="world/scene", geoms=geoms)
            self.scene_stats = self.scene.log_static(self.rec)
            if ghost_reference:
                self.reference_scene = SceneLogger(model, root="world/reference", geoms=geoms, alpha=0.3)
                self.reference_scene.log_static(self.rec)

    # --- static context ----------------------------------------------------------------

    def log_demo_target(self, times: np.ndarray, object_pose: np.ndarray,
                        vertices: np.ndarray | None = None, faces: np.ndarray | None = None) -> None:
        """The demo's object track ``(T, 7)`` (xyz + wxyz) at ``times`` ``(T,)`` [s], translucent."""
        _log_target_object(self.rec, np.asarray(times, dtype=np.float64), object_pose, vertices, faces,
                           self.timeline)

    def log_variations(self, variations: Sequence[Mapping[str, object]]) -> None:
        """The dynamics variations in use: one dict per variation (``name`` + parameters)."""
        if not variations:
            return
        keys: list[str] = []
        for v in variations:
            keys += [k for k in v if k not in keys]
        lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        for v in variations:
            lines.append("| " + " | ".join(str(v.get(k, "")) for k in keys) + " |")
        self.rec.log("info/variations", rr.TextDocument(
            f"# Dynamics variations ({len(variations)})\n\n" + "\n".join(lines),
            media_type=rr.MediaType.MARKDOWN), static=True)

    # --- per iteration / per tick --------------------------------------------------------

    def log_iteration(
        self,
        tick: int,
        iteration: int,
        *,
        best: float,
        mean: float,
        guidance: float | None = None,
        noise: float | None = None,
        n_valid: int | None = None,
    ) -> None:
        """One optimizer iteration: best and mean sample return, optional guidance weight,
        noise scale and count of finite returns. Timelines ``opt_step`` (global, +1 per call),
        ``tick`` and ``wall_clock``."""
        rec = self.rec
        rec.reset_time()
        rec.set_time(TIMELINE_OPT_STEP, sequence=self._step)
        rec.set_time(TIMELINE_TICK, sequence=int(tick))
        rec.set_time(TIMELINE_WALL, timestamp=time.time())
        self._step += 1
        rec.log("plots/optimizer/best", rr.Scalars([float(best)]))
        rec.log("plots/optimizer/mean", rr.Scalars([float(mean)]))
        rec.log("plots/optimizer/iteration", rr.Scalars([float(iteration)]))
        if guidance is not None:
            rec.log("plots/optimizer/guidance", rr.Scalars([float(guidance)]))
        if noise is not None:
            rec.log("plots/optimizer/noise", rr.Scalars([float(noise)]))
        if n_valid is not None:
            rec.log("plots/optimizer/n_valid", rr.Scalars([float(n_valid)]))
        rec.reset_time()

    def log_tick(
        self,
        tick: int,
        t: float,
        *,
        cost: float,
        iterations: int,
        wall_s: float | None = None,
        object_pos_err: float | None = None,
        object_rot_err: float | None = None,
        variation_returns: Mapping[str, float] | None = None,
        message: str | None = None,
    ) -> None:
        """One committed receding-horizon tick ending at episode time ``t`` [s]: the
        committed cost, iterations used, compute time [s], object errors [m, rad], the
        return under each dynamics variation, and an optional text event."""
        rec = self.rec
        rec.reset_time()
        rec.set_time(self.timeline, duration=float(t))
        rec.set_time(TIMELINE_TICK, sequence=int(tick))
        rec.set_time(TIMELINE_WALL, timestamp=time.time())
        rec.log("plots/tick/cost", rr.Scalars([float(cost)]))
        rec.log("plots/tick/iterations", rr.Scalars([float(iterations)]))
        if wall_s is not None:
            rec.log("plots/tick/wall_s", rr.Scalars([float(wall_s)]))
        if object_pos_err is not None:
            rec.log("plots/object/pos_err", rr.Scalars([float(object_pos_err)]))
        if object_rot_err is not None:
            rec.log("plots/object/rot_err", rr.Scalars([float(object_rot_err)]))
        for name, ret in (variation_returns or {}).items():
            rec.log(f"plots/variations/{entity_name(name)}", rr.Scalars([float(ret)]))
        if message:
            rec.log(EVENTS, rr.TextLog(message, level="INFO"))
        rec.reset_time()

    def event(self, text: str, *, level: str = "INFO", t: float | None = None) -> None:
        """A text event (stage messages, warnings) at episode time ``t`` (static when None)."""
        if level not in _LEVELS:
            raise ConfigError(f"event level {level!r}; valid: {list(_LEVELS)}")
        self.rec.reset_time()
        if t is None:
            self.rec.set_time(TIMELINE_WALL, timestamp=time.time())
        else:
            self.rec.set_time(self.timeline, duration=float(t))
        self.rec.log(EVENTS, rr.TextLog(text, level=level))
        self.rec.reset_time()

    # --- whole trajectories ----------------------------------------------------------------

    def log_trajectory(
        self,
        times: np.ndarray,
        q: np.ndarray,
        *,
        kind: str,
        free_bodies: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """A joint trajectory ``q`` ``(N, n_joints)`` at ``times`` ``(N,)`` [s].

        ``kind="reference"`` (IK) -> series ``ref`` (+ the ghost robot if enabled);
        ``kind="optimized"`` -> series ``opt`` and the 3D scene's body poses.
        ``free_bodies`` maps a body name to its pose track ``(N, 7)`` (e.g. the object).
        """
        if kind not in ("reference", "optimized"):
            raise ConfigError(f"trajectory kind {kind!r}; valid: reference, optimized")
        times = np.asarray(times, dtype=np.float64)
        log_joint_series(self.rec, times, self.joint_names, q, "ref" if kind == "reference" else "opt",
                         timeline=self.timeline)
        scene = self.scene if kind == "optimized" else self.reference_scene
        if scene is not None:
            qpos = scene.qpos_from(self.joint_names, q, free_bodies=free_bodies)
            scene.log_poses(self.rec, times, qpos, timeline=self.timeline)

    def log_object_error(self, times: np.ndarray, object_pose: np.ndarray, target_pose: np.ndarray) -> tuple[float, float]:
        """Object position [m] and rotation [rad] error over time vs the demo; returns the means."""
        ep, er = _object_errors(object_pose, target_pose)
        send_series(self.rec, "plots/object/pos_err", times, ep, names=["object position error [m]"],
                    timeline=self.timeline)
        send_series(self.rec, "plots/object/rot_err", times, er, names=["object rotation error [rad]"],
                    timeline=self.timeline)
        return float(ep.mean()), float(er.mean())

    def log_contacts(
        self,
        times: np.ndarray,
        *,
        points: Sequence[np.ndarray],
        forces: Sequence[np.ndarray] | None = None,
        force_scale: float = 0.01,
    ) -> int:
        """Contact points per frame (a ``(k_i, 3)`` array each, world [m]) and optional
        contact forces (``(k_i, 3)`` [N], drawn as arrows of ``force_scale`` m/N).
        Returns the total number of contact points logged."""
        times = np.asarray(times, dtype=np.float64)
        if len(points) != times.shape[0]:
            raise FormatError(f"contacts: {len(points)} frames of points for {times.shape[0]} times")
        counts = [int(np.asarray(p).reshape(-1, 3).shape[0]) for p in points]
        flat = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in points]) if sum(counts) else np.zeros((0, 3))
        idx = [time_column(self.timeline, times)]
        self.rec.log("world/contacts/points", rr.Points3D.from_fields(colors=[(255, 40, 40)], radii=[0.004]), static=True)
        self.rec.send_columns("world/contacts/points", indexes=idx,
                              columns=rr.Points3D.columns(positions=flat).partition(counts))
        send_series(self.rec, "plots/contact/n_points", times, np.asarray(counts, dtype=float),
                    names=["contact points"], timeline=self.timeline)
        if forces is not None:
            if len(forces) != len(points) or any(np.asarray(f).reshape(-1, 3).shape[0] != c for f, c in zip(forces, counts, strict=True)):
                raise FormatError("contacts: forces must have one (k_i, 3) array per frame matching points")
            fl = np.concatenate([np.asarray(f, dtype=np.float64).reshape(-1, 3) for f in forces]) if sum(counts) else np.zeros((0, 3))
            self.rec.log("world/contacts/forces", rr.Arrows3D.from_fields(colors=[(255, 120, 0)], radii=[0.0015]), static=True)
            self.rec.send_columns("world/contacts/forces", indexes=idx, columns=rr.Arrows3D.columns(
                origins=flat, vectors=fl * force_scale).partition(counts))
            total = np.array([np.linalg.norm(np.asarray(f).reshape(-1, 3), axis=1).sum() for f in forces])
            send_series(self.rec, "plots/contact/total_force", times, total, names=["total contact force [N]"],
                        timeline=self.timeline)
        return int(sum(counts))

    def log_contact_flags(self, times: np.ndarray, flags: np.ndarray, tip_names: Sequence[str] | None = None) -> None:
        """Contact flags ``(N, n_tips)`` (0/1) per fingertip: ``plots/contact/<tip>``."""
        names = tuple(tip_names) if tip_names is not None else self.tip_names
        flags = np.asarray(flags)
        if flags.ndim != 2 or flags.shape[1] != len(names):
            raise FormatError(f"contact flags: expected shape (N, {len(names)}) for tips {list(names)}, got {flags.shape}")
        for k, n in enumerate(names):
            send_series(self.rec, f"plots/contact/{entity_name(n)}", times, flags[:, k].astype(float),
                        names=[f"{n} contact"], timeline=self.timeline)

    # --- retarget.optimizer shortcuts (duck-typed: viz does not import retarget) -------------

    def progress_callback(self):
        """A callable for ``retarget.optimizer.optimize(progress=...)``.

        It takes the optimizer's ``ProgressEvent`` (fields ``tick``, ``iteration``,
        ``best_score``, ``mean_score``, ``guidance``, ``elapsed``, ``step``, ``tick_done``):
        an iteration event goes to :meth:`log_iteration`; a ``tick_done`` event to
        :meth:`log_tick` at the episode time ``step * dt`` (``dt`` = the model's timestep)
        with the tick's compute time.
        """
        dt = float(self.scene.model.opt.timestep) if self.scene is not None else 0.01
        state = {"t_prev": 0.0, "iters": 0}

        def on_event(ev) -> None:
            if getattr(ev, "tick_done", False):
                self.log_tick(int(ev.tick), float(ev.step) * dt, cost=float(ev.best_score),
                              iterations=state["iters"], wall_s=float(ev.elapsed) - state["t_prev"])
                state["t_prev"], state["iters"] = float(ev.elapsed), 0
            else:
                state["iters"] = int(ev.iteration) + 1
                self.log_iteration(int(ev.tick), int(ev.iteration), best=float(ev.best_score),
                                   mean=float(ev.mean_score), guidance=float(ev.guidance))

        return on_event

    def log_result(self, result, *, target_pose: np.ndarray | None = None, tip_names: Sequence[str] | None = None) -> None:
        """Log a ``retarget.optimizer.RetargetResult`` (duck-typed) in one go.

        Uses ``time`` (N,), ``qpos`` (N, nq) (3D scene + joint series ``opt`` of
        :attr:`joint_names`), ``object_pose`` (N, 7) (error vs ``target_pose`` (N, 7) when
        given), ``tip_contact`` (N-1, n_tips), ``object_contact_force`` (N-1,), ``costs``
        (N-1,) and ``terms`` {name: (N-1,)} (``plots/cost/*``). When no iteration was logged
        live, the per-tick histories in ``result.ticks`` (``best_scores``/``mean_scores``/
        ``guidance``) are logged on ``opt_step`` too.
        """
        t = np.asarray(result.time, dtype=np.float64)
        qpos = np.asarray(result.qpos, dtype=np.float64)
        if self.scene is not None:
            import mujoco

            m = self.scene.model
            if qpos.shape[1] != m.nq:
                raise FormatError(f"result.qpos has {qpos.shape[1]} columns, the recorder's model nq={m.nq}")
            self.scene.log_poses(self.rec, t, qpos, timeline=self.timeline)
            adr = []
            for n in self.joint_names:
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
                if j < 0:
                    raise ConfigError(f"joint {n!r} not in the recorder's model")
                adr.append(int(m.jnt_qposadr[j]))
            log_joint_series(self.rec, t, self.joint_names, qpos[:, adr], "opt", timeline=self.timeline)
        if target_pose is not None:
            self.log_object_error(t, result.object_pose, target_pose)
        ts = t[1:]
        flags = np.asarray(result.tip_contact)
        names = tuple(tip_names) if tip_names is not None else self.tip_names
        if flags.size and len(names) == flags.shape[1]:
            self.log_contact_flags(ts, flags, names)
        send_series(self.rec, "plots/contact/object_force", ts, np.asarray(result.object_contact_force),
                    names=["object contact force [N]"], timeline=self.timeline)
        send_series(self.rec, "plots/cost/total", ts, np.asarray(result.costs), names=["cost per step"],
                    timeline=self.timeline)
        for k, v in result.terms.items():
            send_series(self.rec, f"plots/cost/{entity_name(k)}", ts, np.asarray(v), names=[k], timeline=self.timeline)
        if self._step == 0 and result.ticks:
            best = np.concatenate([np.asarray(tk.best_scores, dtype=np.float64) for tk in result.ticks])
            mean = np.concatenate([np.asarray(tk.mean_scores, dtype=np.float64) for tk in result.ticks])
            guid = np.concatenate([np.asarray(tk.guidance, dtype=np.float64) for tk in result.ticks])
            tick = np.concatenate([np.full(len(tk.best_scores), i) for i, tk in enumerate(result.ticks)])
            steps = np.arange(best.shape[0])
            extra = [time_column(TIMELINE_TICK, tick, "sequence")]
            for name, v in (("best", best), ("mean", mean), ("guidance", guid)):
                send_series(self.rec, f"plots/optimizer/{name}", steps, v, timeline=TIMELINE_OPT_STEP,
                            kind="sequence", extra_indexes=extra)
            self._step = int(best.shape[0])

    def close(self) -> None:
        """Flush; close the recording if this recorder opened it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._owns:
            close_recording(self.rec)
        else:
            self.rec.flush()

    def __enter__(self) -> RetargetRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def free_body_name(model) -> str | None:
    """The one body with a free joint in ``model`` (the object), or None if not exactly one."""
    import mujoco

    bodies = {int(model.jnt_bodyid[j]) for j in range(model.njnt) if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)}
    if len(bodies) != 1:
        return None
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, bodies.pop())


def log_episode(rec: rr.RecordingStream, episode, *, model=None, object_body: str | None = None,
                geoms: str = "auto") -> None:
    """Log an :class:`~spider_deploy.formats.episode.Episode` to ``rec``.

    Joint targets ``q`` (series ``opt`` under ``plots/joints``), velocities
    (``plots/joint_vel``), feed-forward torques (``plots/joint_tau``), the planned object
    track (``world/target/object`` with the episode's mesh), fingertip contact flags
    (``plots/contact/<tip>``), the contact force norm per link (``plots/contact_force/<link>``),
    and the metrics / variations as text documents. With ``model`` (the scene the episode
    was made in) the robot and object move in 3D; ``object_body`` defaults to the model's
    only free body.
    """
    import json

    t = np.asarray(episode.times, dtype=np.float64)
    names = tuple(episode.joint_names)
    log_joint_series(rec, t, names, episode.q, "opt")
    log_joint_series(rec, t, names, episode.qd, "qd", prefix="plots/joint_vel")
    log_joint_series(rec, t, names, episode.tau_ff, "tau", prefix="plots/joint_tau")
    _log_target_object(rec, t, episode.object_pose, episode.object_mesh_vertices, episode.object_mesh_faces,
                       TIMELINE_EPISODE)
    if model is not None:
        scene = SceneLogger(model, geoms=geoms)
        scene.log_static(rec)
        body = object_body or free_body_name(model)
        free = {body: episode.object_pose} if body else None
        scene.log_poses(rec, t, scene.qpos_from(names, episode.q, free_bodies=free))
    flags = np.asarray(episode.tip_contact)
    for k, n in enumerate(episode.tip_names):
        send_series(rec, f"plots/contact/{entity_name(n)}", t, flags[:, k].astype(float), names=[f"{n} contact"])
    w = np.asarray(episode.contact_wrench, dtype=np.float64)
    for k, n in enumerate(episode.contact_links):
        send_series(rec, f"plots/contact_force/{entity_name(n)}", t, np.linalg.norm(w[:, k, :3], axis=1),
                    names=[f"{n} |f| [N]"])
    info = (f"# Episode: {episode.robot_name}\n\n{episode.n_steps} samples, dt {episode.dt:g} s, "
            f"{episode.duration:.2f} s; model {episode.model.name} ({episode.model.sha256[:12]})\n\n"
            "## metrics\n\n```json\n" + json.dumps(episode.metrics_data, indent=2) + "\n```\n\n"
            "## variations\n\n```json\n" + json.dumps(episode.variations_data, indent=2) + "\n```\n")
    rec.log("info/episode", rr.TextDocument(info, media_type=rr.MediaType.MARKDOWN), static=True)
