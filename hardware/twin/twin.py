"""The twin: one MuJoCo simulation of arm + hand + object + table on one clock.

The twin steps physics at 1 kHz. Devices attach to it and run inside each step: the
Franka server (:mod:`hardware.twin.franka_server`, the arm's internal joint-impedance
controller and the robot's own checks) and the Allegro firmware (driven through its
``poll()``/``step(dt)``) which applies PWM-derived torques to the hand joints. Drivers talk
to those devices exactly as they talk to the hardware, so the twin sits at the hardware's
boundary.

Clock: the twin owns a :class:`~spider_deploy.clock.SimClock` (:attr:`Twin.clock`) and
advances it by ``dt`` per step; the hand firmware and the drivers read time from it. In
**lockstep** nothing sleeps: runs are deterministic and faster than real time. In
**real-time** mode the Franka server additionally paces the steps to a
:class:`~spider_deploy.clock.WallClock` (:attr:`Twin.wall`), as the robot's 1 kHz packets
pace libfranka; if the process stalls, simulated time stalls with it (a real hand would go
on broadcasting, so the driver's watchdog must not see a gap the hardware would not make).

Threading: a twin is stepped by one thread (the control loop's); not thread-safe.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Any, Protocol

import mujoco
import numpy as np

from spider_deploy.clock import Clock, SimClock, WallClock
from spider_deploy.errors import ConfigError
from spider_deploy.formats.twin_dynamics import TwinDynamics
from spider_deploy.objects import DEFAULT_CONVEX, OBJECT_DENSITY, OBJECT_FRICTION, ConvexSettings
from spider_deploy.robots.spec import RobotSpec
from spider_deploy.scene import ObjectSpec, TableSpec, build_scene

__all__ = [
    "TWIN_DT",
    "Twin",
    "build_twin_model",
    "TwinDevice",
]

TWIN_DT = 0.001  # [s] physics step = the Franka control period



def build_twin_model(
    robot_name: str,
    *,
    table_height: float = 0.0,
    object_pose: np.ndarray | None = None,
    object_vertices: np.ndarray | None = None,
    object_faces: np.ndarray | None = None,
    object_mass: float | None = None,
    object_density: float = OBJECT_DENSITY,
    convex: ConvexSettings | None = None,
    mount: Any = None,
) -> mujoco.MjModel:
    """Robot + table + object at 1 kHz, arm and hand torque-driven, for the twin.

    The scene is :func:`spider_deploy.scene.build_scene` (the one retargeting uses) with
    ``arm_actuation="torque"``, ``hand_actuation="torque"``, ``timestep=0.001``: table top at
    ``table_height`` [m], the object from the episode's mesh (``object_vertices`` (V, 3) [m]
    in the object frame, ``object_faces`` (F, 3)) at ``object_pose`` (7,) (xyz + wxyz, world
    = robot base frame), mass ``object_mass`` [kg] or uniform ``object_density`` [kg/m³].
    The defaults (density, friction, ``convex``: the convex decomposition's settings) are
    :mod:`spider_deploy.objects`, those retargeting uses, so that both simulate the same
    object. Without a mesh the object is a 5 cm box. ``mount``: the hand's mount on the flange
    (a :class:`~spider_deploy.robots.spec.MountTransform`, a calibration's; None: the spec's).
    """
    pose = np.array([0.5, 0.0, table_height + 0.025, 1.0, 0.0, 0.0, 0.0]) if object_pose is None \
        else np.asarray(object_pose, dtype=float)
    obj = None
    if object_vertices is not None and object_faces is not None:
        kw = {"mass": object_mass} if object_mass is not None else {"density": object_density}
        obj = ObjectSpec.from_mesh("object", np.asarray(object_vertices), np.asarray(object_faces), pose,
                                   convex=(DEFAULT_CONVEX if convex is None else convex).as_kwargs(), **kw)
    scene = build_scene(robot_name, obj, table=TableSpec(height=table_height), arm_actuation="torque",
                        hand_actuation="torque", timestep=TWIN_DT, **({} if mount is None else {"mount": mount}))
    spec = scene.spec
    if obj is None:
        _add_box_object(spec, pose, object_mass, object_density)
    spec.modelname = f"twin_{robot_name}"
    try:
        return spec.compile()
    except ValueError as err:
        raise ConfigError(f"twin scene for {robot_name} does not compile: {err}") from err


def _add_box_object(spec: mujoco.MjSpec, pose: np.ndarray, mass: float | None, density: float) -> None:
    body = spec.worldbody.add_body(name="object", pos=pose[:3].tolist(), quat=pose[3:].tolist())
    body.add_freejoint(name="object_free")
    g = body.add_geom(name="object_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.025, 0.025],
                      density=density, friction=list(OBJECT_FRICTION), condim=4, rgba=[0.9, 0.7, 0.1, 1.0])
    if mass is not None:
        g.mass = mass


class TwinDevice(Protocol):
    """Something that runs inside every twin step (the Franka server, the hand firmware)."""

    def pre_step(self, twin: Twin) -> None:
        """Called before each physics step: read sensors, write actuation."""

    def post_step(self, twin: Twin) -> None:
        """Called after each physics step, once the clock has advanced."""


def _names_to_joint_ids(model: mujoco.MjModel, names: Sequence[str], what: str) -> np.ndarray:
    ids = []
    missing = []
    for n in names:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
        (missing.append(n) if j < 0 else ids.append(j))
    if missing:
        valid = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(model.njnt)]
        raise ConfigError(f"twin model lacks {what} joint(s) {missing}; model joints: {valid}")
    return np.array(ids, dtype=int)


class Twin:
    """One MuJoCo simulation of robot + table + object at 1 kHz, with attached devices.

    Args:
        model: compiled model of the scene (copied: the twin edits its own copy); its
            timestep must be :data:`TWIN_DT`. The
            robot's joints carry the spec's names; the object (optional) is a free body
            named ``object_body``. Arm joints must not be driven by position actuators
            (the twin applies the emulated controller's torques itself).
        robot: spec of the robot in the model (joint names, limits).
        realtime: wall clock instead of simulated time (see module docstring).
        dynamics: optional calibrated parameters, applied to the model on construction.
        object_body: name of the object's free body, or None for a scene without one.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        robot: RobotSpec,
        *,
        realtime: bool = False,
        dynamics: TwinDynamics | None = None,
        object_body: str | None = "object",
    ) -> None:
        if abs(model.opt.timestep - TWIN_DT) > 1e-12:
            raise ConfigError(f"twin model timestep {model.opt.timestep} s must be {TWIN_DT} s (1 kHz)")
        if robot.arm is None:
            raise ConfigError(f"robot {robot.name} has no arm; the twin serves Franka + Allegro robots")
        model = copy.copy(model)  # the twin edits its model (dynamics, damping, gravcomp)
        self.model = model
        self.data = mujoco.MjData(model)
        self.robot = robot
        self.dt = TWIN_DT
        self.realtime = bool(realtime)
        self.clock = SimClock()
        self.wall: Clock | None = WallClock() if realtime else None
        self.dynamics = dynamics or TwinDynamics()
        self.steps = 0  # physics steps taken
        self.arm_joint_names = robot.arm.joint_names
        self.hand_joint_names = robot.hand.joint_names
        arm_j = _names_to_joint_ids(model, self.arm_joint_names, "arm")
        hand_j = _names_to_joint_ids(model, self.hand_joint_names, "hand")
        self.arm_qadr = model.jnt_qposadr[arm_j].astype(int)
        self.arm_dadr = model.jnt_dofadr[arm_j].astype(int)
        self.hand_qadr = model.jnt_qposadr[hand_j].astype(int)
        self.hand_dadr = model.jnt_dofadr[hand_j].astype(int)
        self._check_arm_actuators(arm_j)
        # The emulated Franka controller compensates gravity of the whole robot tree
        # (qfrc_bias); model-side gravity compensation would count it twice.
        model.body_gravcomp[:] = 0.0
        self.object_body = -1
        self.object_qadr = -1
        self.object_dadr = -1
        if object_body is not None:
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, object_body)
            if b < 0:
                raise ConfigError(f"twin model has no object body {object_body!r}")
            jadr = model.body_jntadr[b]
            if model.body_jntnum[b] != 1 or model.jnt_type[jadr] != mujoco.mjtJoint.mjJNT_FREE:
                raise ConfigError(f"twin object body {object_body!r} must have exactly one free joint")
            self.object_body = int(b)
            self.object_qadr = int(model.jnt_qposadr[jadr])
            self.object_dadr = int(model.jnt_dofadr[jadr])
        # Disturbance forces (fault injection, tests): generalized force, added each step.
        self.qfrc_disturbance = np.zeros(model.nv)
        self._joint_torque = np.zeros(model.nv)
        self._push: tuple[int, np.ndarray] | None = None
        self._impedance_damping = np.zeros(7)
        self._physical_arm_damping = model.dof_damping[self.arm_dadr].copy()
        self._apply_dynamics()
        self._devices: list[Any] = []
        mujoco.mj_forward(model, self.data)

    # --- construction helpers ---------------------------------------------------------

    def _check_arm_actuators(self, arm_j: np.ndarray) -> None:
        m = self.model
        self._arm_motor_ids = []
        for a in range(m.nu):
            if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or int(m.actuator_trnid[a, 0]) not in set(arm_j.tolist()):
                continue
            if m.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
                raise ConfigError(f"twin: arm actuator {name!r} is a servo; build the model with "
                                  "arm_actuation='torque' (the twin emulates Franka's controller)")
            self._arm_motor_ids.append(a)

    def _apply_dynamics(self) -> None:
        m, dyn = self.model, self.dynamics
        if dyn.arm_damping is not None:
            self._physical_arm_damping = np.array(dyn.arm_damping, dtype=float)
        for field_name, adr, vals in (
            ("dof_frictionloss", self.arm_dadr, dyn.arm_frictionloss),
            ("dof_armature", self.arm_dadr, dyn.arm_armature),
            ("dof_damping", self.hand_dadr, dyn.hand_damping),
            ("dof_frictionloss", self.hand_dadr, dyn.hand_frictionloss),
            ("dof_armature", self.hand_dadr, dyn.hand_armature),
        ):
            if vals is not None:
                getattr(m, field_name)[adr] = np.asarray(vals, dtype=float)
        if self.object_body >= 0:
            if dyn.object_mass is not None:
                self.set_object_mass(dyn.object_mass)
            if dyn.object_friction is not None:
                geoms = np.nonzero(m.geom_bodyid == self.object_body)[0]
                m.geom_friction[geoms] = np.asarray(dyn.object_friction, dtype=float)
        self.set_impedance_damping(np.asarray(dyn.impedance_damping, dtype=float))

    def set_object_mass(self, mass: float) -> float:
        """Give the object ``mass`` [kg] (> 0, finite), its inertia scaled with it (the same
        shape and mass distribution), and recompute the model's constants that derive from
        the masses (``mj_setConst`` on a scratch ``MjData``: the run's state is untouched) as
        compiling the scene with that mass would. Returns the mass it had [kg]. Used for
        the twin's dynamics at construction and, mid-run, for the ``heavy`` fault (an object
        heavier than the plan's). Without the recomputation the contact solver kept the
        light object's regularization (``body_invweight0``): a 10 x heavier box held by the
        hand made the simulation diverge (NaN accelerations), where the same box compiled
        at that mass slipped out of the grasp."""
        if self.object_body < 0:
            raise ConfigError("twin scene has no object whose mass to set")
        mass = float(mass)
        if not (math.isfinite(mass) and mass > 0):
            raise ConfigError(f"twin object mass {mass} kg: must be finite and > 0")
        m, b = self.model, self.object_body
        before = float(m.body_mass[b])
        m.body_mass[b] = mass
        m.body_inertia[b] *= mass / before
        mujoco.mj_setConst(m, mujoco.MjData(m))
        return before

    def object_mass(self) -> float:
        """The object's mass [kg] (NaN when the scene has no object)."""
        return float(self.model.body_mass[self.object_body]) if self.object_body >= 0 else math.nan

    def set_impedance_damping(self, d: np.ndarray) -> None:
        """Damping gains D of the emulated joint-impedance controller [N·m·s/rad] (7,).

        The ``-D q̇`` part is put into the arm joints' damping so that MuJoCo integrates it
        implicitly (stable at 1 kHz even for the light wrist joints); the ``D q̇_c`` feed-
        forward part is applied explicitly by the Franka server.
        """
        self._impedance_damping = np.asarray(d, dtype=float).copy()
        self.model.dof_damping[self.arm_dadr] = self._physical_arm_damping + self._impedance_damping

    # --- devices and stepping ----------------------------------------------------------

    def add_device(self, device: Any) -> None:
        """Attach a device; its ``pre_step(twin)``/``post_step(twin)`` run in every step."""
        self._devices.append(device)

    def remove_device(self, device: Any) -> None:
        if device in self._devices:
            self._devices.remove(device)

    @property
    def time(self) -> float:
        """Simulated time [s] (number of steps × dt)."""
        return self.steps * self.dt

    def step(self, n: int = 1) -> None:
        """Advance physics by ``n`` steps of 1 ms, running every device around each step.

        The clock advances with each step; in real-time mode the caller paces the steps.
        """
        d = self.data
        for _ in range(n):
            if self._push is not None:
                self._update_push()
            d.qfrc_applied[:] = self.qfrc_disturbance
            for dev in self._devices:
                dev.pre_step(self)  # devices add their actuation (qfrc_applied / ctrl)
            mujoco.mj_step(self.model, d)
            self.steps += 1
            self.clock.advance(self.dt)
            for dev in self._devices:
                dev.post_step(self)

    # --- state access ----------------------------------------------------------------

    def arm_q(self) -> np.ndarray:
        return self.data.qpos[self.arm_qadr].copy()

    def arm_dq(self) -> np.ndarray:
        return self.data.qvel[self.arm_dadr].copy()

    def hand_q(self) -> np.ndarray:
        return self.data.qpos[self.hand_qadr].copy()

    def hand_dq(self) -> np.ndarray:
        return self.data.qvel[self.hand_dadr].copy()

    def object_pose(self) -> np.ndarray:
        """Object pose (7,): x, y, z [m], qw, qx, qy, qz; NaN when the scene has no object."""
        if self.object_qadr < 0:
            return np.full(7, np.nan)
        return self.data.qpos[self.object_qadr:self.object_qadr + 7].copy()

    def site_pos(self, name: str) -> np.ndarray:
        s = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)
        if s < 0:
            raise ConfigError(f"twin model has no site {name!r}")
        return self.data.site_xpos[s].copy()

    def set_state(
        self,
        arm_q: np.ndarray | None = None,
        hand_q: np.ndarray | None = None,
        object_pose: np.ndarray | None = None,
    ) -> None:
        """Place the robot (at rest) and the object, then recompute kinematics.

        Only for setup before a run (a real robot cannot be teleported).
        """
        d = self.data
        if arm_q is not None:
            d.qpos[self.arm_qadr] = np.asarray(arm_q, dtype=float)
            d.qvel[self.arm_dadr] = 0.0
        if hand_q is not None:
            d.qpos[self.hand_qadr] = np.asarray(hand_q, dtype=float)
            d.qvel[self.hand_dadr] = 0.0
        if object_pose is not None:
            if self.object_qadr < 0:
                raise ConfigError("twin scene has no object to place")
            pose = np.asarray(object_pose, dtype=float)
            d.qpos[self.object_qadr:self.object_qadr + 7] = pose
            d.qvel[self.object_dadr:self.object_dadr + 6] = 0.0
        d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, d)

    def external_arm_torque(self) -> np.ndarray:
        """Torque the environment exerts on the arm joints [N·m] (7,): contacts, joint
        stops and injected disturbances (what the robot's external-torque observer sees)."""
        return self.data.qfrc_constraint[self.arm_dadr] + self.qfrc_disturbance[self.arm_dadr]

    def push_body(self, body: str | None, force: np.ndarray | None = None) -> None:
        """Apply a constant external force [N] (3,) at the origin of ``body`` from now on
        (recomputed every step as the body moves); ``body=None`` removes it. For fault
        injection and tests (a push the robot's collision detection should see)."""
        if body is None or force is None or not np.any(force):
            self._push = None
        else:
            b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)
            if b < 0:
                raise ConfigError(f"twin model has no body {body!r}")
            self._push = (int(b), np.asarray(force, dtype=float).copy())
        self._update_push()

    def disturb_joint(self, joint: str, torque: float) -> None:
        """Apply a constant external torque [N·m] to ``joint`` from now on (0 removes it);
        e.g. a finger blocked by an obstacle."""
        j = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        if j < 0:
            raise ConfigError(f"twin model has no joint {joint!r}")
        self._joint_torque[self.model.jnt_dofadr[j]] = float(torque)
        self._update_push()

    def _update_push(self) -> None:
        self.qfrc_disturbance[:] = self._joint_torque
        if self._push is None:
            return
        b, f = self._push
        mujoco.mj_applyFT(self.model, self.data, f, np.zeros(3), self.data.xpos[b].copy(), b,
                          self.qfrc_disturbance)
