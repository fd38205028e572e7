"""The one interface every batched-rollout backend implements (MuJoCo CPU, MuJoCo Warp).

The optimizer (:mod:`retarget.optimizer`) is numpy-only and talks to physics solely
through :class:`RolloutBackend`. A backend owns:

* the **committed state** (one :class:`~retarget.problem.SimState`): the nominal world's
  state at the start of the current tick. Every rollout starts from it in every world.
* the **variation set** (:class:`~retarget.robust.VariationSet`, V rows, row 0 = the
  nominal world): per-world model parameters, object start offsets, control latency.
* the **reference window** of the current tick (:class:`~retarget.problem.TickWindow`)
  and the cost weights: costs are computed *inside* the backend (on device for Warp),
  so only per-sample returns travel back to the host, never state trajectories.

Call sequence per tick::

    backend.set_tick(window)                       # references for this window, once
    for it in iterations:
        res = backend.rollout(controls, guidance_scale=g)   # (S, H, nu) -> costs (S, V)
    traj = backend.step_nominal(best[:tick])       # nominal world, guidance off; the
                                                   # final state becomes the committed one

Units and shapes: controls are the robot actuators' position targets [rad / m], shape
``(S, H, nu)`` with ``H == window.horizon``; costs are the **mean per-step cost** over
the window's valid rows (see :mod:`retarget.costs`), shape ``(S, V)``, float64, NaN or
inf where a rollout diverged. A backend never mutates the controls it is given.

Threading: a backend is used from one thread; it may run its own worker threads (which
must be stopped by :meth:`RolloutBackend.close`). Backends are context managers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import mujoco
import numpy as np

from retarget.config import CostWeights, GuidanceConfig
from retarget.costs import joint_weights
from retarget.guidance import GuidanceElements, add_guidance
from retarget.problem import STATE_SPEC, RetargetProblem, SimState, TickWindow, resolve_names
from spider_deploy.errors import ConfigError
from spider_deploy.scene import TABLE_GEOM

__all__ = [
    "COST_TERMS",
    "NominalTrajectory",
    "ObjectContacts",
    "RolloutBackend",
    "RolloutModel",
    "RolloutResult",
    "build_rollout_model",
    "guidance_gate",
    "object_contacts",
]

#: Names of the unweighted per-term diagnostics a backend reports (means over valid rows):
#: object position error [m], object rotation error [rad], palm position error [m],
#: palm rotation error [rad], robot joint error (RMS over joints) [rad or m]. With the
#: contact-tip cost term on, a backend adds ``"tip"`` (object-frame fingertip error [m]).
COST_TERMS: tuple[str, ...] = ("obj_pos", "obj_rot", "palm_pos", "palm_rot", "joint")


@dataclass(frozen=True, eq=False)
class RolloutResult:
    """What one batched rollout returns to the optimizer.

    Attributes:
        costs: (S, V) mean per-step cost of sample s in variation v (lower is better);
            NaN/inf where the rollout diverged.
        terms: {name: (S, V)} unweighted diagnostics, names from :data:`COST_TERMS`
            (a backend may return an empty dict if asked not to compute them).
        overflow: True if any world hit a contact/constraint buffer limit in this
            rollout (contacts were dropped: results are suspect). A backend that knows
            which worlds overflowed sets their costs to inf; the optimizer counts the
            flag per tick (``TickStats.overflow_iterations``).
    """

    costs: np.ndarray
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    overflow: bool = False


@dataclass(frozen=True, eq=False)
class NominalTrajectory:
    """The committed execution of ``h`` steps in the nominal world, guidance off.

    Row ``i`` holds the state **after** step ``i`` (time ``(start + i + 1) * dt``).

    Attributes:
        ctrl: (h, nu) robot controls applied [rad / m].
        qpos: (h, nq), qvel: (h, nv) full joint state of the scene.
        object_pose: (h, 7) object body pose (xyz, wxyz) in the world.
        palm_pose: (h, 7) palm site pose (xyz, wxyz).
        tip_pos: (h, n_tips, 3) fingertip site positions [m].
        tip_contact: (h, n_tips) bool: the fingertip's body touches an object geom.
        object_contact_force: (h,) total normal force between robot and object [N].
        costs: (h,) per-step cost (same definition as rollouts).
        terms: {name: (h,)} per-step unweighted errors (:data:`COST_TERMS`).
        final_state: the committed state after the last step.
    """

    ctrl: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    object_pose: np.ndarray
    palm_pose: np.ndarray
    tip_pos: np.ndarray
    tip_contact: np.ndarray
    object_contact_force: np.ndarray
    costs: np.ndarray
    terms: dict[str, np.ndarray]
    final_state: SimState


@runtime_checkable
class RolloutBackend(Protocol):
    """Batched rollouts of S control sequences in V dynamics variations (S·V worlds).

    Attributes (read-only):
        nu: number of optimised robot controls (guidance actuators are internal).
        n_variations: V, the rows of the variation set (row 0 = nominal world).
        n_samples: S, the batch size :meth:`rollout` accepts (fixed at construction,
            so a GPU backend can size its worlds and capture graphs once).
        horizon: H, the steps per rollout (fixed at construction).
        variation_set: the :class:`~retarget.robust.VariationSet` in use (names + values),
            for the episode record.
        control_dtype: optional; the dtype :meth:`rollout` takes without a conversion
            (the optimizer samples in it; float64 when absent).
    """

    nu: int
    n_variations: int
    n_samples: int
    horizon: int

    @property
    def variation_set(self): ...  # retarget.robust.VariationSet

    def reset(self, state: SimState) -> None:
        """Make ``state`` the committed state (copied to every world, warm-start included)."""

    def get_state(self) -> SimState:
        """A host copy of the committed state."""

    def set_tick(self, window: TickWindow) -> None:
        """Load the references of this tick (``window.horizon == horizon``)."""

    def rollout(self, controls: np.ndarray, guidance_scale: float = 0.0, *, terms: bool = False) -> RolloutResult:
        """Roll out ``controls`` (S, H, nu) from the committed state in all V variations.

        ``guidance_scale`` in [0, 1] multiplies the window's ``guidance_gate`` to drive
        the virtual contact guidance actuators (0: guidance off, bit-identical physics
        to a scene without guidance). ``terms`` asks for the per-term diagnostics.
        The committed state is not changed.
        """

    def step_nominal(self, controls: np.ndarray) -> NominalTrajectory:
        """Execute ``controls`` (h, nu), 1 <= h <= H, in the nominal world, guidance off.

        Uses the window loaded by :meth:`set_tick` for the per-step costs. The final
        state becomes the committed state (and the control history is updated).
        """

    def close(self) -> None:
        """Release threads and device memory. Idempotent."""

    def __enter__(self): ...

    def __exit__(self, *exc) -> None: ...


# --- the rollout model shared by backends ----------------------------------------------


@dataclass(frozen=True, eq=False)
class RolloutModel:
    """The scene compiled for rollouts: cost sensors and guidance actuators added.

    Built once per problem by :func:`build_rollout_model`; every backend (CPU, Warp)
    uses the same model and layout, so their physics agree.

    Attributes:
        model: the augmented :class:`mujoco.MjModel` (same state layout as the scene).
        robot_actuator_ids: (nu,) ids of the optimised actuators (problem order).
        guide_actuator_ids: (n_tips,) ids of the guidance actuators ([] without guidance).
        qpos_index / qvel_index: (n_joints,) columns of the robot joints in a
            ``mjSTATE_FULLPHYSICS`` state row (time first, then qpos, qvel, ...).
        obj_qpos_index: (7,) columns of the object free joint's qpos in a state row;
            obj_qvel_index: (6,) of its qvel (linear world, angular body frame).
        palm_pos_adr, palm_quat_adr: first sensordata column of the palm framepos
            (3) / framequat (4); tip_pos_adr: (n_tips,) first column of each fingertip
            framepos (3).
        object_body_id, object_geom_ids, robot_geom_ids, tip_geom_ids (list per tip).
        joint_weights: (n_joints,) joint-error weights of the cost.
        guidance: the added guidance elements, or None.
        table_force_adr: sensordata column of the table-top touch sensor (−1: none, the
            ``table_force`` cost is off or the scene has no table);
        table_force_allow: [N] the object's resting weight, not penalised.
        contact_load_adr: first of the 3 sensordata columns of the robot–object net contact
            force (−1: none, the ``contact_load_over`` cost is off).
    """

    model: mujoco.MjModel
    robot_actuator_ids: np.ndarray
    guide_actuator_ids: np.ndarray
    qpos_index: np.ndarray
    qvel_index: np.ndarray
    obj_qpos_index: np.ndarray
    obj_qvel_index: np.ndarray
    palm_pos_adr: int
    palm_quat_adr: int
    tip_pos_adr: np.ndarray
    object_body_id: int
    object_geom_ids: np.ndarray
    robot_geom_ids: np.ndarray
    tip_geom_ids: tuple[np.ndarray, ...]
    joint_weights: np.ndarray
    guidance: GuidanceElements | None
    table_force_adr: int = -1
    table_force_allow: float = 0.0
    contact_load_adr: int = -1

    @property
    def uses_sensors_on_device(self) -> bool:
        """A cost term reads a sensor during the rollouts (the table's touch, the contact load)."""
        return self.table_force_adr >= 0 or self.contact_load_adr >= 0

    @property
    def nstate(self) -> int:
        return int(mujoco.mj_stateSize(self.model, STATE_SPEC))

    @property
    def n_guides(self) -> int:
        return int(self.guide_actuator_ids.size)


_SENSOR_PREFIX = "spider_cost_"


def build_rollout_model(problem: RetargetProblem, cost: CostWeights, guidance: GuidanceConfig | None) -> RolloutModel:
    """Copy the problem's spec, add cost sensors (+ guidance if configured and the problem
    has contact inputs), compile, and resolve the layout.

    Raises:
        ConfigError: if the compiled model's state layout differs from ``problem.model``.
    """
    spec = problem.spec.copy()
    site = mujoco.mjtObj.mjOBJ_SITE
    spec.add_sensor(name=f"{_SENSOR_PREFIX}palm_pos", type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
                    objtype=site, objname=problem.palm_site_name)
    spec.add_sensor(name=f"{_SENSOR_PREFIX}palm_quat", type=mujoco.mjtSensor.mjSENS_FRAMEQUAT,
                    objtype=site, objname=problem.palm_site_name)
    for tip in problem.tip_site_names:
        spec.add_sensor(name=f"{_SENSOR_PREFIX}tip_{tip}", type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
                        objtype=site, objname=tip)
    base_m = problem.model
    table_gid = mujoco.mj_name2id(base_m, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM)
    touch = (cost.table_force > 0 or cost.table_force_over > 0) and table_gid >= 0 and int(base_m.geom_bodyid[table_gid]) == 0
    if touch:
        # a touch sensor zone over the table top (the table is a world geom: contacts of the
        # world body inside the zone are the table's)
        size = base_m.geom_size[table_gid]
        if base_m.geom_type[table_gid] == mujoco.mjtGeom.mjGEOM_PLANE:  # top at its origin; 0 = infinite
            top, half = base_m.geom_pos[table_gid].copy(), [float(size[0] or 10.0), float(size[1] or 10.0)]
        else:
            top, half = base_m.geom_pos[table_gid] + np.array([0.0, 0.0, size[2]]), size[:2].tolist()
        zone = spec.worldbody.add_site(name=f"{_SENSOR_PREFIX}table_zone", type=mujoco.mjtGeom.mjGEOM_BOX,
                                       pos=top.tolist(), size=[*half, 0.01], group=5, rgba=[0, 0, 0, 0])
        spec.add_sensor(name=f"{_SENSOR_PREFIX}table_force", type=mujoco.mjtSensor.mjSENS_TOUCH,
                        objtype=site, objname=zone.name)
    load = cost.contact_load_over > 0
    if load:
        # the net force between the robot (the subtree under its first joint's top-level
        # body) and the object, in world axes, as the Franka's external-wrench estimate sees it
        jb = int(base_m.jnt_bodyid[mujoco.mj_name2id(base_m, mujoco.mjtObj.mjOBJ_JOINT, problem.robot_joint_names[0])])
        while int(base_m.body_parentid[jb]) != 0:
            jb = int(base_m.body_parentid[jb])
        root = mujoco.mj_id2name(base_m, mujoco.mjtObj.mjOBJ_BODY, jb)
        spec.add_sensor(name=f"{_SENSOR_PREFIX}contact_load", type=mujoco.mjtSensor.mjSENS_CONTACT,
                        objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=root,
                        reftype=mujoco.mjtObj.mjOBJ_BODY, refname=problem.object_body_name,
                        intprm=[2, 3, 1])  # data: force (bit 1); reduce: netforce (3); one slot
    elems = None
    if guidance is not None and guidance.enabled and problem.has_guidance_inputs:
        ob0 = mujoco.mj_name2id(base_m, mujoco.mjtObj.mjOBJ_BODY, problem.object_body_name)
        mass = float(base_m.body_subtreemass[ob0])
        elems = add_guidance(
            spec,
            tip_site_names=problem.tip_site_names,
            object_body_name=problem.object_body_name,
            contact_points_obj=problem.contact_points_obj,
            cfg=guidance,
            object_mass=mass,
            gravity=float(np.linalg.norm(base_m.opt.gravity)) or 9.81,
        )
    try:
        m = spec.compile()
    except Exception as err:  # mujoco raises ValueError with the compiler's message
        raise ConfigError(f"rollout model does not compile: {err}") from err
    base = problem.model
    if (m.nq, m.nv, m.na, mujoco.mj_stateSize(m, STATE_SPEC)) != (
        base.nq, base.nv, base.na, mujoco.mj_stateSize(base, STATE_SPEC)
    ):
        raise ConfigError(
            f"rollout model state layout (nq {m.nq}, nv {m.nv}, na {m.na}) differs from the scene "
            f"(nq {base.nq}, nv {base.nv}, na {base.na}): the spec does not match the model"
        )
    act = resolve_names(m, mujoco.mjtObj.mjOBJ_ACTUATOR, problem.actuator_names, "robot actuator(s)")
    guide = (
        resolve_names(m, mujoco.mjtObj.mjOBJ_ACTUATOR, elems.actuator_names, "guidance actuator(s)")
        if elems
        else np.zeros(0, dtype=int)
    )
    jids = resolve_names(m, mujoco.mjtObj.mjOBJ_JOINT, problem.robot_joint_names, "robot joint(s)")
    (oj,) = resolve_names(m, mujoco.mjtObj.mjOBJ_JOINT, problem.object_joint_name, "object joint")
    (ob,) = resolve_names(m, mujoco.mjtObj.mjOBJ_BODY, problem.object_body_name, "object body")

    def sadr(name: str) -> int:
        return int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name)])

    tip_adr = np.array([sadr(f"{_SENSOR_PREFIX}tip_{t}") for t in problem.tip_site_names], dtype=int)
    # robot bodies: any body moved by a robot joint (the joint's body and its subtree)
    robot_bodies = set(int(b) for b in m.jnt_bodyid[jids])
    for b in range(m.nbody):
        p = b
        while p > 0:
            if p in robot_bodies:
                robot_bodies.add(b)
                break
            p = int(m.body_parentid[p])
    gbody = m.geom_bodyid
    robot_geoms = np.flatnonzero(np.isin(gbody, sorted(robot_bodies)))
    obj_geoms = np.flatnonzero(gbody == ob)
    tip_sites = resolve_names(m, mujoco.mjtObj.mjOBJ_SITE, problem.tip_site_names, "fingertip site(s)") if problem.tip_site_names else np.zeros(0, dtype=int)
    tip_geoms = tuple(np.flatnonzero(gbody == m.site_bodyid[s]) for s in tip_sites)
    nq = m.nq
    qadr, dadr = int(m.jnt_qposadr[oj]), int(m.jnt_dofadr[oj])
    return RolloutModel(
        model=m,
        robot_actuator_ids=act,
        guide_actuator_ids=guide,
        qpos_index=1 + m.jnt_qposadr[jids].astype(int),
        qvel_index=1 + nq + m.jnt_dofadr[jids].astype(int),
        obj_qpos_index=1 + qadr + np.arange(7),
        obj_qvel_index=1 + nq + dadr + np.arange(6),
        palm_pos_adr=sadr(f"{_SENSOR_PREFIX}palm_pos"),
        palm_quat_adr=sadr(f"{_SENSOR_PREFIX}palm_quat"),
        tip_pos_adr=tip_adr,
        object_body_id=int(ob),
        object_geom_ids=obj_geoms,
        robot_geom_ids=robot_geoms,
        tip_geom_ids=tip_geoms,
        joint_weights=joint_weights(problem.robot_joint_names, cost),
        guidance=elems,
        table_force_adr=sadr(f"{_SENSOR_PREFIX}table_force") if touch else -1,
        table_force_allow=float(m.body_subtreemass[ob] * np.linalg.norm(m.opt.gravity)) if touch else 0.0,
        contact_load_adr=sadr(f"{_SENSOR_PREFIX}contact_load") if load else -1,
    )


def guidance_gate(window: TickWindow, n_guides: int, horizon: int) -> np.ndarray:
    """The window's guidance gate as a backend with ``n_guides`` guidance actuators drives
    them: (horizon, n_guides) in [0, 1].

    A window carries the demo's contact flags, one column per fingertip, whether or not
    the rollout model has guidance (presets turn guidance off, the refinement turns it
    on for the same problem), so a model without guidance actuators ignores them: the
    result has 0 columns. A model with guidance needs one column per actuator.

    Raises:
        ConfigError: the window's horizon is not ``horizon``, or the model has guidance
            and the gate's column count differs from ``n_guides``.
    """
    if window.horizon != horizon:
        raise ConfigError(f"TickWindow horizon {window.horizon} != backend horizon {horizon}")
    gate = np.asarray(window.guidance_gate, dtype=float)
    if n_guides == 0:
        return np.zeros((horizon, 0))
    if gate.ndim != 2 or gate.shape != (horizon, n_guides):
        raise ConfigError(f"TickWindow.guidance_gate has shape {gate.shape}, the model has {n_guides} guidance "
                          f"actuators: expected ({horizon}, {n_guides})")
    return gate


@dataclass(frozen=True)
class ObjectContacts:
    """Robot-object contacts of one MuJoCo state (see :func:`object_contacts`).

    Attributes:
        n_pairs: number of contacts between a robot geom and an object geom.
        normal_force: sum of their normal forces [N] (0 when not asked for).
        tip_contact: (n_tips,) bool, fingertip k (any of ``rm.tip_geom_ids[k]``) touches
            the object.
    """

    n_pairs: int
    normal_force: float
    tip_contact: np.ndarray


def object_contacts(rm: RolloutModel, d: mujoco.MjData, *, force: bool = True) -> ObjectContacts:
    """Robot-object contacts in the contact list of ``d`` (valid after ``mj_forward`` or
    ``mj_step`` of ``rm.model``): the one extraction both backends use for
    :class:`NominalTrajectory` (``tip_contact``, ``object_contact_force``).

    Args:
        rm: the rollout model ``d`` belongs to.
        d: the data, its contacts computed.
        force: also sum the contacts' normal forces (``mujoco.mj_contactForce``).
    """
    ntip = len(rm.tip_geom_ids)
    if d.ncon == 0:
        return ObjectContacts(0, 0.0, np.zeros(ntip, dtype=bool))
    g = d.contact.geom[: d.ncon]
    obj = np.isin(g, rm.object_geom_ids)
    rob = np.isin(g, rm.robot_geom_ids)
    pair = np.flatnonzero((obj[:, 0] & rob[:, 1]) | (obj[:, 1] & rob[:, 0]))
    total = 0.0
    if force and pair.size:
        f6 = np.zeros(6)
        for c in pair:
            mujoco.mj_contactForce(rm.model, d, int(c), f6)
            total += abs(f6[0])
    tips = np.zeros(ntip, dtype=bool)
    for k, tg in enumerate(rm.tip_geom_ids):
        tip = np.isin(g, tg)
        tips[k] = bool(np.any((obj[:, 0] & tip[:, 1]) | (obj[:, 1] & tip[:, 0])))
    return ObjectContacts(int(pair.size), float(total), tips)
