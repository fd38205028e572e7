"""Demo → episode: the whole retargeting pipeline, as a library call.

Stages (each reported to the ``progress`` callback as ``("stage", name)``):

1. ``contacts``: human fingertip contacts with the object mesh (:mod:`retarget.contacts`).
2. ``placement``: the demo's pose on the table in the robot base frame — given, or searched
   (:mod:`retarget.placement`).
3. ``scene``: robot + table + object (convex pieces, cached) (:mod:`spider_deploy.scene`).
4. ``ik``: the kinematic reference on the sim clock (:mod:`retarget.kinematic`); cached as
   a kinematic-reference file (:mod:`spider_deploy.formats.kinref`) when a path is given.
5. ``ik_only``: the IK-only baseline — the reference controls executed open loop.
6. ``optimize``: SPIDER's annealed sampling MPC (:mod:`retarget.optimizer`); its progress
   events are passed on as ``("optimizer", event)``.
7. ``feasibility``: replay of the committed controls, checks, and (``refine``) one
   re-optimization, with stronger contact guidance, of the first stretch where the
   simulated contacts or the object diverge from the demo; kept only if it is better.
8. ``export``: the :class:`~spider_deploy.formats.episode.Episode` at the control rate (one
   row per sim step): joint targets (the committed controls), their velocities, feed-forward
   torques (Pinocchio RNEA along the smoothed simulated motion, with the contact loads of
   the object on the links), the object track, fingertip contacts and per-link contact
   wrenches from the final replay; and the report dict (:func:`report_keys`).

The configuration and the records the stages pass on (:class:`PipelineConfig`,
:class:`ObjectConfig`, :class:`Prepared`, :class:`RetargetOutput`) live in
:mod:`retarget.pipeline_config`, the report's assembly in :mod:`retarget.report`; both are
re-exported here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from retarget import deployable
from retarget.contacts import HumanContacts, extract_contacts, robot_grasps
from retarget.deployable import check_deployable, limit_controls
from retarget.evaluate import TrackingMetrics, check_contacts, evaluate_tracking
from retarget.feasibility import (
    Replay,
    check_feasibility,
    inverse_dynamics,
    replay,
    smoothed_motion,
)
from retarget.kinematic import (
    HandGeometry,
    IKReference,
    ObjectProxy,
    RobotKinematics,
    build_reference,
    hand_targets,
    human_finger_lengths,
    human_hand_frames,
    human_palm_length,
)
from retarget.physics_stage import (
    PhysicsInputs,
    PhysicsOutcome,
    ctrl_range,
    optimize_physics,
    score,
)
from retarget.pipeline_config import (
    ObjectConfig,
    PipelineConfig,
    Prepared,
    RetargetOutput,
    check_demo_length,
)
from retarget.placement import auto_placement, transform_demo
from retarget.problem import RetargetProblem, SimState
from retarget.report import _json_safe, _report, _threads_record, report_keys, variation_record
from retarget.retime import prepare_retimed, retiming_record
from retarget.twin_centre import apply_twin_dynamics
from spider_deploy import __version__
from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.placement import Placement, load_placement
from spider_deploy.mesh import MeshSDF, convex_decomposition

__all__ = [
    "ObjectConfig",
    "PipelineConfig",
    "RetargetOutput",
    "build_problem",
    "export_keeps",
    "report_keys",
    "retarget",
    "kinref_matches",
    "require_contact",
    "robot_touches_object",
    "truncate_demo",
    "variation_record",
]

ProgressFn = Callable[[str, object], None]

#: how much worse (:func:`retarget.physics_stage.score`, ≈ metres of object error) the
#: export's re-simulation of a plan that was not strict may score than the plan itself
#: before a lighter smoothing is tried (a strict plan's export must stay strict)
EXPORT_KEEP_SCORE = 0.01


def export_keeps(plan: TrackingMetrics, exported: TrackingMetrics) -> bool:
    """Whether the export's re-simulation (``exported``) keeps the optimized ``plan``: its
    strict success when the plan had it, else its score (:func:`retarget.physics_stage.score`)
    within :data:`EXPORT_KEEP_SCORE`."""
    if plan.success_strict:
        return bool(exported.success_strict)
    return score(exported) <= score(plan) + EXPORT_KEEP_SCORE


def truncate_demo(demo, duration: float):
    """The first ``duration`` seconds of ``demo`` (at least 2 frames)."""
    n = max(2, min(demo.n_frames, int(math.floor(duration * demo.fps + 1e-9)) + 1))
    if n == demo.n_frames:
        return demo
    kp = None if demo.right_keypoints is None else demo.right_keypoints[:n]
    return dataclasses.replace(demo, wrist_pose=demo.wrist_pose[:n], fingertips=demo.fingertips[:n],
                               object_pose=demo.object_pose[:n], right_keypoints=kp)


def _stage(progress: ProgressFn | None, name: str, detail: object = None) -> None:
    if progress is not None:
        progress("stage", (name, detail))


def _site_pose(m: mujoco.MjModel, d: mujoco.MjData, sid: int) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, d.site_xmat[sid])
    return np.concatenate([d.site_xpos[sid], q])


def build_problem(scene_model: mujoco.MjModel, spec: mujoco.MjSpec, ref: IKReference, kin: RobotKinematics,
                  *, object_body: str, object_joint: str, contact_points_obj: np.ndarray | None,
                  contact_flags: np.ndarray | None, name: str = "", rows: slice = slice(None),
                  initial_state: SimState | None = None) -> RetargetProblem:
    """The :class:`RetargetProblem` of an IK reference (rows ``rows`` of it).

    ``ctrl_ref`` is the IK solution clipped to the actuators' ctrlrange; palm and fingertip
    references are the reference's forward kinematics (Pinocchio, identical to MuJoCo's).
    """
    m = scene_model
    names = kin.names
    aid = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names])
    if (aid < 0).any():
        raise ConfigError(f"build_problem: actuators {[n for n, a in zip(names, aid, strict=True) if a < 0]} not in the scene")
    lo = m.actuator_ctrlrange[aid, 0]
    hi = m.actuator_ctrlrange[aid, 1]
    q = ref.q[rows]
    ctrl = np.clip(q, lo, hi)
    flags = None if contact_flags is None else np.asarray(contact_flags)[rows]
    return RetargetProblem(
        model=m, spec=spec, ctrl_ref=ctrl, qpos_robot_ref=q, object_ref=ref.object_pose[rows],
        palm_ref=ref.palm[rows], robot_joint_names=names, palm_site_name=kin.spec.palm_site,
        object_body_name=object_body, object_joint_name=object_joint, tip_site_names=kin.tip_names,
        tip_ref=ref.tips[rows], contact_flags=flags,
        contact_points_obj=None if flags is None else contact_points_obj, initial_state=initial_state,
        dt=float(m.opt.timestep), name=name,
    )


def _kinref_record(ref: IKReference, robot: str, placement: Placement, demo_hash: str, provenance: dict,
                   mount=None):
    from spider_deploy.formats import ModelIdentity
    from spider_deploy.formats.kinref import KinematicReference
    from spider_deploy.robots.models import robot_identity

    ident = robot_identity(robot, mount=mount)
    res_names = ("palm_pos", "palm_rot") + tuple(f"{t}_pos" for t in ref.tip_names)
    res = np.concatenate([ref.ik.palm_pos_err[:, None], ref.ik.palm_rot_err[:, None], ref.ik.tip_err], axis=1)
    return KinematicReference(robot_name=robot, model=ModelIdentity(ident["name"], ident["sha256"]),
                              joint_names=ref.joint_names, times=ref.times, qpos=ref.q, placement=placement.pose,
                              demo_hash=demo_hash, residual_names=res_names, ik_residuals=res,
                              object_pose=ref.object_pose, provenance=json.dumps(provenance, sort_keys=True))


def prepare(demo, config: PipelineConfig, *, placement: Placement | str | pathlib.Path | None = None,
            progress: ProgressFn | None = None, kinref=None) -> Prepared:
    """Stages 1–4: contacts, placement, scene, IK reference and the problem.

    ``kinref``: a cached :class:`spider_deploy.formats.kinref.KinematicReference` of this demo
    and robot (checked by :func:`kinref_matches`); its joint trajectory and placement replace
    the IK solve and the placement search.
    """
    from spider_deploy.scene import OBJECT_BODY, OBJECT_JOINT, ObjectSpec, TableSpec, build_scene

    check_demo_length(demo, "retarget")
    if config.retime.enabled:
        return prepare_retimed(prepare, truncate_demo, demo, config, placement=placement, progress=progress,
                               kinref=kinref)
    timings = {}
    if not demo.has_mesh:
        raise FormatError("retarget: the demo has no object mesh; the scene needs one")
    t0 = time.perf_counter()
    _stage(progress, "contacts")
    sdf = MeshSDF(demo.object_vertices, demo.object_faces)
    contacts = extract_contacts(demo, sdf, config.contacts)
    require_contact(demo, contacts)
    if config.duration is not None:
        demo = truncate_demo(demo, config.duration)
        contacts = extract_contacts(demo, sdf, config.contacts)
    timings["contacts_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _stage(progress, "placement")
    kin = RobotKinematics.for_robot(config.robot, **_model_kw(config))
    if isinstance(placement, (str, pathlib.Path)):
        placement = load_placement(placement)
    if kinref is not None:
        placement = _placement_of_kinref(kinref, demo)
    table = config.calibration.table if config.calibration is not None else None
    if placement is None:
        geom = HandGeometry.from_kinematics(kin)
        hf = human_hand_frames(demo.wrist_pose, human_palm_length(demo))
        knuck = None if demo.right_keypoints is None else demo.right_keypoints[:, [1, 5, 9, 13, 17]]
        palm_demo, _ = hand_targets(hf, demo.fingertips, geom, knuckles_h=knuck,
                                    finger_length_h=human_finger_lengths(demo))
        pcfg = config.placement
        if table is not None:  # the calibrated table's height where the search centres the object
            pcfg = dataclasses.replace(pcfg, table_height=table.height_at((pcfg.nominal_distance, 0.0)))
        placement = auto_placement(demo, kin, palm_demo, pcfg)
        if table is not None:  # ... and under the object's start where the search put it
            start = placement.apply_points(demo.object_pose[0, :3])
            placement = dataclasses.replace(placement, table_height=table.height_at(start[:2]),
                                            score=dict(placement.score, table="calibration"))
    elif table is not None:
        start = placement.apply_points(demo.object_pose[0, :3])
        dz = placement.table_height - table.height_at(start[:2])
        if abs(dz) > 0.005:
            raise ConfigError(f"the placement puts the table top at z {placement.table_height:.4f} m; the calibrated "
                              f"table is at {table.height_at(start[:2]):.4f} m under the object's start "
                              f"({dz * 1e3:+.1f} mm, limit 5 mm): drop --placement or make it on this table")
    dr = transform_demo(demo, placement)
    timings["placement_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _stage(progress, "scene")
    oc = config.object
    pieces = convex_decomposition(demo.object_vertices, demo.object_faces, threshold=oc.convex_threshold,
                                  max_hulls=oc.max_hulls, max_hull_vertices=oc.max_hull_vertices)
    pose0 = np.array(dr.object_pose[0], float)
    # never start inside the table: lift the start pose by the collision pieces' penetration
    low = min(float(geo.pose_apply(pose0, pc.vertices)[:, 2].min()) for pc in pieces)
    if low < dr.table_height:
        pose0[2] += dr.table_height - low
    obj = ObjectSpec.from_mesh(demo.object_name, demo.object_vertices, demo.object_faces, pose0,
                               density=None if oc.mass is not None else oc.density, mass=oc.mass, pieces=pieces,
                               friction=tuple(oc.friction))
    scene = build_scene(config.robot, obj, table=TableSpec(height=float(dr.table_height)), timestep=config.dt,
                        **_model_kw(config))
    twin = {} if config.twin_dynamics is None else {"twin_dynamics": apply_twin_dynamics(
        scene.spec, config.twin_dynamics, kin.spec, latency_dt=config.dt if config.optimize else None)}
    model = scene.compile()
    timings["scene_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _stage(progress, "grasp")
    rc = robot_grasps(demo, contacts, kin.tip_names, sdf, config.grasp, com=obj.com)
    timings["grasp_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _stage(progress, "ik")
    proxy = ObjectProxy.from_pieces(pieces)
    ref = build_reference(dr, kin, dt=config.dt, contacts=rc, sdf=sdf, object_proxy=proxy,
                          ik_config=config.ik, target_config=config.targets, q_override=None if kinref is None
                          else np.asarray(kinref.qpos, float))
    timings["ik_s"] = time.perf_counter() - t0
    # guidance target: where the fingertip site sits when its pad presses the surface
    pts_site = rc.point_obj + rc.normal_obj * (kin.tip_radius[:, None] - config.targets.grip_depth)
    st0 = None
    if low < dr.table_height:
        q0 = model.qpos0.copy()
        q0[[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in kin.names]] = ref.q[0]
        oa = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)]
        q0[oa:oa + 7] = pose0
        st0 = SimState.from_qpos(model, q0, ctrl=np.clip(ref.q[0], *ctrl_range(model, kin.names)))
    problem = build_problem(model, scene.spec, ref, kin, object_body=OBJECT_BODY, object_joint=OBJECT_JOINT,
                            contact_points_obj=pts_site, contact_flags=ref.contact_flags, name=demo.object_name,
                            initial_state=st0)
    info = dict(scene.info, **twin, n_pieces=len(pieces), start_lift_m=max(0.0, dr.table_height - low))
    return Prepared(demo=demo, demo_robot=dr, placement=placement, contacts=contacts, robot_contacts=rc, kin=kin,
                    reference=ref,
                    problem=problem, scene_info=info, timings=timings)


def require_contact(demo, contacts: HumanContacts) -> None:
    """Refuse a demo in which no fingertip ever touches the object (after debouncing):
    there is nothing to retarget, and a robot that leaves the object alone would track
    it perfectly.

    Raises:
        FormatError: naming the closest approach (finger, distance, time) and the
            contact threshold.
    """
    if contacts.flags.any():
        return
    dist = contacts.distance
    k, f = np.unravel_index(int(np.argmin(dist)), dist.shape)
    cfg = contacts.config
    raise FormatError(
        f"demo {demo.object_name!r}: no fingertip touches the object (closest: {contacts.fingers[f]} at "
        f"{float(dist[k, f]):.4g} m, t={float(contacts.times[k]):.3f} s; contact needs < {cfg.threshold} m for "
        f">= {cfg.min_on} s): nothing to retarget")


def kinref_matches(kinref, demo, config: PipelineConfig) -> str | None:
    """None when the cached kinematic reference fits ``demo`` and ``config`` (same demo
    hash, robot, model and sim clock); otherwise the reason it does not."""
    from spider_deploy.robots.models import robot_identity

    d = truncate_demo(demo, config.duration) if config.duration is not None else demo
    if kinref.demo_hash != demo.content_hash:
        return f"demo hash {kinref.demo_hash[:12]} is not this demo's ({demo.content_hash[:12]})"
    if kinref.robot_name != config.robot:
        return f"robot {kinref.robot_name!r} is not {config.robot!r}"
    ident = robot_identity(config.robot, mount=config.mount)
    if kinref.model.sha256 != ident["sha256"]:
        return f"robot model sha256 {kinref.model.sha256[:12]} is not the current model's ({ident['sha256'][:12]})"
    try:
        prov = json.loads(kinref.provenance)
    except json.JSONDecodeError:
        return "provenance is not JSON"
    rt = prov.get("retime") or {"applied": False, "config": None}
    if config.retime.enabled and rt.get("config") != dataclasses.asdict(config.retime):
        return "retiming settings differ"
    if not config.retime.enabled and rt.get("applied"):
        return "it is of a retimed demo and retiming is off"
    t_end = float(d.times[-1]) if not rt.get("applied") else (len(rt.get("source_times") or ()) - 1) / d.fps
    times = geo.resample_times(0.0, max(t_end, 0.0), config.dt)
    if kinref.n_frames != times.size or np.abs(kinref.times - times).max() > 1e-9:
        return f"clock of {kinref.n_frames} rows does not match the {times.size}-row sim clock at dt {config.dt}"
    if prov.get("ik") != dataclasses.asdict(config.ik) or prov.get("targets") != dataclasses.asdict(config.targets):
        return "IK or target settings differ"
    return None


def _placement_of_kinref(kinref, demo) -> Placement:
    pl = np.asarray(kinref.placement, float)
    yaw = 2.0 * math.atan2(pl[6], pl[3])
    if abs(pl[4]) > 1e-9 or abs(pl[5]) > 1e-9:
        raise FormatError("kinematic reference: its placement is not a rotation about +z")
    try:
        prov = json.loads(kinref.provenance)
        table = float(prov["placement"]["table_height"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        table = float(pl[2] + demo.table_height)
    return Placement(yaw=yaw, x=float(pl[0]), y=float(pl[1]), table_height=table,
                     demo_table_height=float(demo.table_height), source="file")


def robot_touches_object(rep: Replay) -> np.ndarray:
    """(N,) bool: some robot link touches the object at that row of ``rep`` (a fingertip
    contact, or any link's contact force on the object)."""
    force = np.abs(rep.contact_wrench[:, :, :3]).max(axis=(1, 2)) if rep.contact_wrench.shape[1] else 0.0
    return np.asarray(np.asarray(rep.tip_contact, dtype=bool).any(axis=1) | (force > 1e-6))


def _evaluate(rep: Replay, prep: Prepared) -> TrackingMetrics:
    """Tracking of the object against the demo, success gated by the contact check
    (:func:`retarget.evaluate.check_contacts` of the demo's fingertip flags on the sim
    clock against the replay's robot-object contacts)."""
    dr = prep.demo_robot
    m = evaluate_tracking(rep.times - rep.times[0], rep.object_pose, dr.times, dr.object_pose,
                          vertices=dr.object_vertices)
    pb = prep.problem
    return m.with_contacts(check_contacts(pb.contact_flags, robot_touches_object(rep), pb.dt))


def _obj_err_sim_clock(rep: Replay, problem: RetargetProblem) -> np.ndarray:
    return np.linalg.norm(rep.object_pose[:, :3] - problem.object_ref[:, :3], axis=1)


def retarget(demo, config: PipelineConfig | None = None, *, placement: Placement | str | pathlib.Path | None = None,
             kinref_path: str | pathlib.Path | None = None, progress: ProgressFn | None = None,
             command: str = "", kinref=None, plan: np.ndarray | None = None, prepared: Prepared | None = None,
             physics: PhysicsOutcome | None = None) -> RetargetOutput:
    """Retarget ``demo`` (:class:`spider_deploy.formats.demo.Demo`) to the robot; see the
    module docstring for the stages. Deterministic for a given config (seed included).

    Args:
        placement: a :class:`Placement`, a placement file, or None (searched).
        kinref_path: where to write the kinematic-reference file (None: not written).
        kinref: a cached kinematic reference to reuse instead of the IK (must match, see
            :func:`kinref_matches`; :class:`ConfigError` otherwise).
        progress: ``progress(kind, payload)`` with kind ``"stage"`` (payload (name, detail))
            or ``"optimizer"`` (a :class:`retarget.optimizer.ProgressEvent`).
        command: the command line, for the provenance record.
        plan: (N−1, nu) scene controls made elsewhere (e.g. by the physics stage on a GPU
            machine, ``benchmarks/retarget_speed.py``) in place of the optimization: it is
            replayed, checked and exported like an optimized plan (``config.optimize`` is
            then ignored).
        prepared, physics: what :func:`prepare` and the physics stage already made for this
            demo and config (:func:`retarget.group.retarget_group`: several demos optimized in
            one MuJoCo Warp launch); the pipeline then goes on from them (replay, export).
    """
    from spider_deploy.formats.episode import Episode
    from spider_deploy.formats.kinref import save_kinref
    from spider_deploy.robots.models import robot_identity

    config = PipelineConfig() if config is None else config
    t_start = time.perf_counter()
    if kinref is not None:
        why = kinref_matches(kinref, demo, config)
        if why is not None:
            raise ConfigError(f"the kinematic reference does not fit this run: {why}")
    prep = prepared if prepared is not None else prepare(demo, config, placement=placement, progress=progress,
                                                          kinref=kinref)
    problem = prep.problem
    timings = dict(prep.timings)
    opt_cfg = config.optimizer_config()
    provenance = {"demo_hash": demo.content_hash, "tool_version": __version__, "preset": config.preset,
                  "backend": config.backend, "robot": config.robot, "seed": config.seed, "command": command,
                  "dt": config.dt, "duration": config.duration}
    cached = kinref is not None
    kinref = _kinref_record(prep.reference, config.robot, prep.placement, demo.content_hash,
                            dict(provenance, stage="ik", ik=dataclasses.asdict(config.ik),
                                 targets=dataclasses.asdict(config.targets), placement=prep.placement.to_dict(),
                                 retime=retiming_record(prep.retiming, config.retime)),
                            mount=config.mount)
    timings["ik_cached"] = cached
    if kinref_path is not None:
        save_kinref(kinref, kinref_path)

    t0 = time.perf_counter()
    _stage(progress, "ik_only")
    ik_rep = replay(problem, problem.ctrl_ref[:-1])
    ik_metrics = _evaluate(ik_rep, prep)
    timings["ik_only_s"] = time.perf_counter() - t0

    inputs = PhysicsInputs.from_prepared(prep)
    result = None
    sim_steps = 0
    t_opt = 0.0
    refinement = {"attempted": False}
    final_rep, final_metrics = ik_rep, ik_metrics
    variations: dict[str, Any] = {"names": [], "values": []}
    if plan is not None:
        plan = np.asarray(plan, dtype=float)
        want = (problem.n_rows - 1, len(problem.actuator_names or ()))
        if plan.shape != want or not np.all(np.isfinite(plan)):
            raise ConfigError(f"retarget: plan must be finite {want} (rows - 1, actuators), got {plan.shape}")
        _stage(progress, "feasibility")
        final_rep = replay(problem, plan)
        final_metrics = _evaluate(final_rep, prep)
        provenance["plan"] = "given"
    elif config.optimize:
        _stage(progress, "optimize")
        phys = physics if physics is not None else optimize_physics(
            problem, inputs, opt_cfg, backend=config.backend, backend_kwargs=_backend_kwargs(config),
            feasibility=config.feasibility, refine=config.refine, refine_guidance=config.refine_guidance,
            refine_budget_s=config.refine_budget_s, started=t_start, progress=progress)
        result, refinement = phys.result, phys.refinement
        final_rep, final_metrics = phys.replay, _evaluate(phys.replay, prep)
        sim_steps, t_opt = phys.sim_steps, phys.optimize_s
        variations = variation_record(result.variation_set, opt_cfg)
        timings["optimize_s"] = t_opt
    if "twin_dynamics" in prep.scene_info:  # the world the variations were drawn around
        variations["twin_dynamics"] = prep.scene_info["twin_dynamics"]
    plan_out = final_rep.ctrl.copy() if (config.optimize or plan is not None) else None
    t0 = time.perf_counter()
    _stage(progress, "export")
    export: dict[str, Any] = {"smoothed": False}
    cmd_q = final_rep.ctrl  # what the robot is sent (the ``command`` argument is the command line)
    if (config.optimize or plan is not None) and config.export_limit_fraction > 0:
        base = _robot_command(final_rep.ctrl, prep)
        # the flange lifted with 5 mm to spare before the smoothing (which rounds the lift's
        # corners a little), to its exact clearance after it
        assist = deployable.EXPORT_ARM_ASSIST
        clr = inputs.clearance(problem.model, problem.tip_site_names, arm_assist=assist)
        clr_pad = inputs.clearance(problem.model, problem.tip_site_names, pad=0.005, arm_assist=assist)
        tries, cands = [], []
        for fc in config.export_cutoff_hz * np.array([1.0, 2.0, 4.0]):
            # the smoothing measures its own spline; the streamer plays the samples through
            # its smoothing and spline: where those leave the pre-flight's limits, smooth
            # to a smaller fraction of the limits
            for k in range(3):
                frac = config.export_limit_fraction * 0.85 ** k
                cmd, srep, n_clear = limit_controls(base, problem.dt, inputs.control_limits, (clr_pad, clr),
                                                    config.export_rest_s, float(fc), frac)
                dep = check_deployable(np.concatenate([cmd, cmd[-1:]]), problem.dt, prep.kin.spec,
                                       model=problem.model, table_height=inputs.table_height)
                if dep.ok:
                    break
            rep_s = replay(problem, _sim_controls(cmd, prep))
            m_s = _evaluate(rep_s, prep)
            tries.append({"cutoff_hz": float(fc), "fraction": round(frac, 4), "within_limits": bool(srep.ok),
                          "deployable": dep.ok, "score": score(m_s), "success_strict": bool(m_s.success_strict)})
            cands.append((cmd, srep, n_clear, rep_s, m_s, float(fc), dep))
            # the least smoothing that is needed: stop at the first cutoff whose re-simulation
            # keeps the optimized plan — its strict success, or (a plan that was not strict)
            # its score within EXPORT_KEEP_SCORE
            if dep.ok and export_keeps(final_metrics, m_s):
                chosen = cands[-1]
                break
        else:  # none kept it: the best deployable one (else the default cutoff's)
            ok = [c for c in cands if c[6].ok]
            chosen = min(ok, key=lambda c: score(c[4])) if ok else cands[0]
        cmd, srep, n_clear, rep_s, m_s, fc, dep = chosen
        export = {"smoothed": True, "before": final_metrics.to_dict(), "after": m_s.to_dict(),
                  "cutoff_hz": fc, "tries": tries, "deployable": dep.to_dict(),
                  "smoothing": srep.to_dict(prep.kin.names), "clearance_rows_lifted": int(n_clear),
                  "arm_lead_s": {n: round(float(t), 4) for n, t in zip(*_arm_lead(prep), strict=True)}}
        final_rep, final_metrics, cmd_q = rep_s, m_s, cmd
    tau = inverse_dynamics(prep.kin, *smoothed_motion(final_rep.q, problem.dt), final_rep.link_forces)
    feas = check_feasibility(final_rep, problem, inputs.torque_limits, _obj_err_sim_clock(final_rep, problem),
                             config.feasibility, tau_rnea=tau)
    wall = time.perf_counter() - t_start
    report = _report(prep, config, final_metrics, ik_metrics, feas, result, refinement, timings, wall, sim_steps,
                     t_opt)
    report["export"] = _json_safe(export)
    report["threads"] = _threads_record(config, opt_cfg)
    report["variations"] = _json_safe(variations)
    if config.backend == "warp":
        report["device"] = config.device
    # the push of the plan's contacts on the robot as its collision reflex sees it (the
    # pre-flight's contact_load check compares it with the arm's Cartesian thresholds)
    from spider_deploy.trajectory import WRENCH_ESTIMATE_FILTER_S, contact_force_on_robot

    f = np.abs(contact_force_on_robot(final_rep.contact_wrench, problem.dt))
    k = f.argmax(axis=0)
    report["contact_load"] = {"peak_n": [round(float(f[k[i], i]), 3) for i in range(3)],
                              "t_s": [round(float(final_rep.times[k[i]] - final_rep.times[0]), 3) for i in range(3)],
                              "filter_s": WRENCH_ESTIMATE_FILTER_S, "axes": ["x", "y", "z"]}
    ident = robot_identity(config.robot, mount=config.mount)
    from spider_deploy.formats import ModelIdentity

    q_t = np.concatenate([cmd_q, cmd_q[-1:]])
    qd_t = np.gradient(q_t, problem.dt, axis=0) if len(q_t) > 1 else np.zeros_like(q_t)
    dr = prep.demo_robot
    episode = Episode(
        dt=problem.dt, times=final_rep.times - final_rep.times[0], joint_names=prep.kin.names, q=q_t, qd=qd_t,
        tau_ff=tau, object_pose=final_rep.object_pose, tip_names=problem.tip_site_names,
        tip_contact=final_rep.tip_contact, contact_links=final_rep.contact_links,
        contact_wrench=final_rep.contact_wrench, robot_name=config.robot,
        model=ModelIdentity(ident["name"], ident["sha256"]), placement=prep.placement.pose,
        # mappings: Episode stores them as canonical JSON text (its docstring)
        table_height=float(dr.table_height), provenance=provenance, variations=variations,  # type: ignore[arg-type]
        seeds=np.array(sorted({opt_cfg.seed, opt_cfg.variations.seed}), dtype=np.int64),
        metrics=_json_safe(report), object_mesh_vertices=dr.object_vertices, object_mesh_faces=dr.object_faces,
        q_expected=final_rep.q,
    )
    timings["export_s"] = time.perf_counter() - t0
    return RetargetOutput(episode=episode, report=report, kinref=kinref, prepared=prep, result=result,
                          ik_only=ik_rep, final=final_rep, ik_only_metrics=ik_metrics, metrics=final_metrics,
                          feasibility=feas, plan=plan_out)


def _model_kw(config: PipelineConfig) -> dict:
    """The robot model options of every model build of this run (the calibrated mount)."""
    return {} if config.mount is None else {"mount": config.mount}


def _backend_kwargs(config: PipelineConfig) -> dict:
    """Constructor options of the configured backend beyond the optimizer config."""
    if config.backend == "warp" and config.device is not None:
        return {"device": config.device}
    return {}


def _arm_lead(prep: Prepared) -> tuple[list[str], np.ndarray]:
    """Arm joint names and τ = k_v / k_p [s] of their position servos in the scene."""
    spec = prep.kin.spec
    if spec.arm is None:
        return [], np.zeros(0)
    m = prep.problem.model
    names = list(spec.arm.joint_names)
    aid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names]
    kp = m.actuator_gainprm[aid, 0]
    kv = -m.actuator_biasprm[aid, 2]
    return names, kv / kp


def _robot_command(ctrl: np.ndarray, prep: Prepared) -> np.ndarray:
    """The command that makes the real arm do what the scene's arm did under ``ctrl``.

    The scene's arm servos apply k_p (u − q) − k_v q̇; the Franka's joint impedance
    controller (and the twin's) applies k_p (q_c − q) + k_v (q̇_c − q̇). They are the same
    torque when u = q_c + τ q̇_c with τ = k_v / k_p, so the arm command is ``ctrl``
    through a first-order low-pass with time constant τ (exact for the held controls of
    one sim step). Without it the real arm, which does not lag, would run ahead of the plan
    by τ·q̇ (≈ 0.05 rad at 1 rad/s). The hand's servos are the hand's own PD: unchanged.
    """
    names, tau = _arm_lead(prep)
    out = np.array(ctrl, dtype=float, copy=True)
    if not names:
        return out
    cols = prep.kin.index(names)
    dt = prep.problem.dt
    a = np.exp(-dt / tau)
    u = out[:, cols].copy()
    qc = u.copy()
    for k in range(1, len(u)):
        qc[k] = u[k - 1] + (qc[k - 1] - u[k - 1]) * a
    out[:, cols] = qc
    return out


def _sim_controls(command: np.ndarray, prep: Prepared) -> np.ndarray:
    """The scene controls equivalent to sending ``command`` to the robot: the exact inverse
    of :func:`_robot_command`'s low-pass, u_k = (q_c,k+1 − a q_c,k) / (1 − a) with
    a = exp(−dt/τ) (≈ q_c + τ q̇_c); the last row holds."""
    names, tau = _arm_lead(prep)
    out = np.array(command, dtype=float, copy=True)
    if not names:
        return out
    cols = prep.kin.index(names)
    a = np.exp(-prep.problem.dt / tau)
    qc = out[:, cols].copy()
    u = qc.copy()
    u[:-1] = (qc[1:] - a * qc[:-1]) / (1.0 - a)
    lo, hi = ctrl_range(prep.problem.model, names)
    out[:, cols] = np.clip(u, lo, hi)
    return out
