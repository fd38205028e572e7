"""The physics-retargeting problem: a compiled scene plus reference arrays on the sim clock.

A :class:`RetargetProblem` is what the kinematic stage (IK, contact detection, scene
builder) hands to the physics optimizer. Everything is sampled at **every sim step**:
row ``t`` of a reference array is the reference at time ``t * dt`` seconds after the
start of the demo; there are ``N`` rows (``N - 1`` steps). ``ctrl_ref[t]`` is the
position-servo target held during the step from ``t`` to ``t + 1`` (the last row is
only used to pad the horizon).

Time/row convention used by every stage (optimizer, backends, evaluation):

* the state at row 0 is :attr:`RetargetProblem.initial_state`;
* control row ``t`` is applied during step ``t``; the state after that step is compared
  with reference row ``t + 1``.

Conventions: positions [m], angles [rad], quaternions ``w, x, y, z`` (MuJoCo order),
poses ``(x, y, z, qw, qx, qy, qz)``.

The scene's :class:`mujoco.MjSpec` travels with the model: the optimizer never edits
the caller's spec, it copies it and adds its own elements (cost sensors, the virtual
contact guidance tendons/actuators of :mod:`retarget.guidance`). These additions are
stateless, so a state of :attr:`model` is a state of the augmented model too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.geometry import (
    pose_apply,
    pose_inverse,
    quat_conjugate,
    quat_continuous,
    quat_log,
    quat_multiply,
)

__all__ = [
    "STATE_SPEC",
    "RetargetProblem",
    "SimState",
    "TickWindow",
    "resolve_names",
]

#: The MuJoCo state components a :class:`SimState` stores in ``physics``.
STATE_SPEC: int = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)


def resolve_names(model: mujoco.MjModel, objtype: mujoco.mjtObj, names, what: str) -> np.ndarray:
    """Ids of ``names`` (objects of type ``objtype``) in ``model``; unknown names list valid ones.

    Raises:
        ConfigError: naming the unknown object(s) and the valid names.
    """
    if isinstance(names, str):
        names = (names,)
    ids = [mujoco.mj_name2id(model, objtype, n) for n in names]
    missing = [n for n, i in zip(names, ids, strict=True) if i < 0]
    if missing:
        count = {
            mujoco.mjtObj.mjOBJ_JOINT: model.njnt,
            mujoco.mjtObj.mjOBJ_ACTUATOR: model.nu,
            mujoco.mjtObj.mjOBJ_SITE: model.nsite,
            mujoco.mjtObj.mjOBJ_BODY: model.nbody,
        }.get(objtype, 0)
        valid = [mujoco.mj_id2name(model, objtype, i) for i in range(count)]
        raise ConfigError(f"unknown {what} {missing}; valid: {valid}")
    return np.array(ids, dtype=int)


@dataclass(frozen=True, eq=False)
class SimState:
    """A complete simulation state of one world, as a host copy.

    Attributes:
        physics: ``(mj_stateSize(model, mjSTATE_FULLPHYSICS),)`` time, qpos, qvel, act,
            actuator history, plugin and plastic state (:data:`STATE_SPEC`).
        warmstart: ``(nv,)`` ``qacc_warmstart`` [rad/s² or m/s²]; not part of
            ``mjSTATE_FULLPHYSICS`` in MuJoCo 4, so stored apart. With it, stepping from
            a restored state is bit-identical to stepping the original.
        ctrl_history: ``(n_hist, nu)`` the last robot controls executed, oldest first
            (``n_hist >= 1``): what a world with ``d`` steps of control latency still
            applies during the first ``d`` steps of a rollout.
    """

    physics: np.ndarray
    warmstart: np.ndarray
    ctrl_history: np.ndarray

    def __post_init__(self) -> None:
        for name in ("physics", "warmstart"):
            a = np.array(getattr(self, name), dtype=np.float64, copy=True)
            if a.ndim != 1:
                raise ConfigError(f"SimState.{name}: expected a 1-D array, got shape {a.shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        h = np.array(self.ctrl_history, dtype=np.float64, copy=True)
        if h.ndim != 2 or h.shape[0] < 1:
            raise ConfigError(f"SimState.ctrl_history: expected shape (n_hist >= 1, nu), got {h.shape}")
        h.setflags(write=False)
        object.__setattr__(self, "ctrl_history", h)

    @staticmethod
    def from_data(model: mujoco.MjModel, data: mujoco.MjData, ctrl_history: np.ndarray) -> SimState:
        """Copy the full state of ``data`` (plus the given control history)."""
        phys = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
        mujoco.mj_getState(model, data, phys, STATE_SPEC)
        return SimState(phys, data.qacc_warmstart.copy(), np.atleast_2d(ctrl_history))

    @staticmethod
    def from_qpos(
        model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray | None = None, ctrl: np.ndarray | None = None
    ) -> SimState:
        """A state at rest (or with ``qvel``) at ``qpos``, zero warm-start, time 0.

        ``ctrl`` (nu,) is the control history (default: zeros).
        """
        d = mujoco.MjData(model)
        qpos = np.asarray(qpos, dtype=float)
        if qpos.shape != (model.nq,):
            raise ConfigError(f"qpos: expected shape ({model.nq},), got {qpos.shape}")
        d.qpos[:] = qpos
        if qvel is not None:
            qvel = np.asarray(qvel, dtype=float)
            if qvel.shape != (model.nv,):
                raise ConfigError(f"qvel: expected shape ({model.nv},), got {qvel.shape}")
            d.qvel[:] = qvel
        mujoco.mj_forward(model, d)
        d.qacc_warmstart[:] = 0.0
        c = np.zeros(model.nu) if ctrl is None else np.asarray(ctrl, dtype=float)
        return SimState.from_data(model, d, c[None, :])

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Write this state into ``data`` (physics + warm-start); controls are not touched."""
        n = mujoco.mj_stateSize(model, STATE_SPEC)
        if self.physics.shape != (n,) or self.warmstart.shape != (model.nv,):
            raise ConfigError(
                f"SimState of sizes ({self.physics.size}, {self.warmstart.size}) does not fit the "
                f"model (state size {n}, nv {model.nv})"
            )
        mujoco.mj_setState(model, data, self.physics, STATE_SPEC)
        data.qacc_warmstart[:] = self.warmstart

    def with_history(self, ctrl_history: np.ndarray) -> SimState:
        return dataclasses.replace(self, ctrl_history=np.atleast_2d(ctrl_history))

    def qpos(self, model: mujoco.MjModel) -> np.ndarray:
        """``(nq,)`` joint positions stored in :attr:`physics` (time comes first)."""
        return self.physics[1 : 1 + model.nq].copy()


@dataclass(frozen=True, eq=False)
class TickWindow:
    """The references of one optimisation window, as the backend receives them per tick.

    Row ``h`` (0 <= h < H) of every array is the reference for the state **after** step
    ``h`` of the window, i.e. demo row ``start + h + 1``; rows past the end of the demo
    repeat the last one (hold), with zero reference velocity.

    Attributes:
        start: demo row of the window's initial state.
        object_pos: (H, 3) [m];  object_quat: (H, 4) wxyz.
        object_vel: (H, 6) reference object velocity, linear [m/s] then angular [rad/s]
            (world frame), by finite differences of the reference.
        palm_pos: (H, 3) [m];  palm_quat: (H, 4) wxyz.
        joint_pos: (H, n_robot_joints) [rad or m];  joint_vel: (H, n_robot_joints).
        ctrl_ref: (H, nu) nominal controls for the window's steps (demo rows
            ``start .. start + H - 1``).
        guidance_gate: (H, n_tips) in [0, 1]: the contact flag of fingertip k during
            step h (scaled by the guidance curriculum at rollout time).
        valid: (H,) 1.0 for rows inside the demo, 0.0 for padding (costs there count 0).
        tip_pos_obj: (H, n_tips, 3) reference fingertip positions in the reference object
            frame [m] (zeros without ``tip_ref``).
        tip_gate: (H, n_tips) 1.0 where fingertip k should touch the object at that row
            (its contact flag; 0 without ``tip_ref`` or flags): the contact-tip cost term.
    """

    start: int
    object_pos: np.ndarray
    object_quat: np.ndarray
    object_vel: np.ndarray
    palm_pos: np.ndarray
    palm_quat: np.ndarray
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    ctrl_ref: np.ndarray
    guidance_gate: np.ndarray
    valid: np.ndarray
    tip_pos_obj: np.ndarray | None = None
    tip_gate: np.ndarray | None = None

    def __post_init__(self) -> None:
        H = self.object_pos.shape[0]
        nt = self.guidance_gate.shape[1] if self.tip_pos_obj is None else self.tip_pos_obj.shape[1]
        if self.tip_pos_obj is None:
            object.__setattr__(self, "tip_pos_obj", np.zeros((H, nt, 3)))
        if self.tip_gate is None:
            object.__setattr__(self, "tip_gate", np.zeros((H, nt)))

    @property
    def horizon(self) -> int:
        return int(self.object_pos.shape[0])


def _as_array(value, name: str, shape: tuple, dtype=np.float64) -> np.ndarray:
    """Copy ``value`` into a read-only array of ``shape`` (-1 = any), checking finiteness."""
    try:
        a = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"RetargetProblem.{name}: not a numeric array ({err})") from err
    if a.ndim != len(shape) or any(s not in (-1, n) for s, n in zip(shape, a.shape, strict=True)):
        raise ConfigError(f"RetargetProblem.{name}: expected shape {shape} (-1 = any), got {a.shape}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ConfigError(f"RetargetProblem.{name}: non-finite value at index {tuple(bad)}")
    a.setflags(write=False)
    return a


def _normalize_quats(q: np.ndarray, name: str) -> np.ndarray:
    n = np.linalg.norm(q, axis=-1)
    bad = np.flatnonzero(np.abs(n - 1.0) > 1e-3)
    if bad.size:
        raise ConfigError(
            f"RetargetProblem.{name}: quaternion at row {bad[0]} has norm {n[bad[0]]:.6f}, expected 1"
        )
    out = quat_continuous(q / n[..., None])  # q and -q are the same rotation
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class RetargetProblem:
    """A compiled scene and the references the physics optimizer tracks.

    Attributes:
        model: the compiled scene (robot + table + free-body object). Robot joints and
            actuators are named per :mod:`spider_deploy.robots.spec`; actuator ``i`` of
            ``actuator_names`` is a position servo on joint ``i`` of ``robot_joint_names``.
        spec: the :class:`mujoco.MjSpec` ``model`` was compiled from. Never modified: the
            optimizer works on a copy (cost sensors, guidance tendons are added there).
        ctrl_ref: (N, nu) nominal position-servo targets (from IK) [rad / m].
        qpos_robot_ref: (N, n_robot_joints) reference robot joint positions.
        object_ref: (N, 7) reference object pose (xyz, wxyz) in the world.
        palm_ref: (N, 7) reference pose of ``palm_site_name`` in the world.
        robot_joint_names: robot joints, in the order of ``qpos_robot_ref``'s columns.
        palm_site_name, object_body_name, object_joint_name: names in ``model``.
        tip_site_names: fingertip sites (order of ``tip_ref`` / ``contact_flags`` columns).
        tip_ref: (N, n_tips, 3) reference fingertip positions [m], optional.
        contact_flags: (N, n_tips) bool, already debounced: fingertip k should touch the
            object at row t. Optional (no guidance without it).
        contact_points_obj: (n_tips, 3) reference contact point of each fingertip in the
            object body frame [m]. Required with ``contact_flags``.
        initial_state: the state at row 0 (``SimState``); by default the model's
            ``qpos0`` with the robot at ``qpos_robot_ref[0]`` and the object at
            ``object_ref[0]``, at rest.
        actuator_names: the robot actuators the optimizer controls, in ``ctrl_ref``
            column order (default: ``robot_joint_names``).
        dt: sim time step [s]; must equal ``model.opt.timestep``.
    """

    model: mujoco.MjModel
    spec: mujoco.MjSpec
    ctrl_ref: np.ndarray
    qpos_robot_ref: np.ndarray
    object_ref: np.ndarray
    palm_ref: np.ndarray
    robot_joint_names: tuple[str, ...]
    palm_site_name: str
    object_body_name: str
    object_joint_name: str
    tip_site_names: tuple[str, ...] = ()
    tip_ref: np.ndarray | None = None
    contact_flags: np.ndarray | None = None
    contact_points_obj: np.ndarray | None = None
    initial_state: SimState | None = None
    actuator_names: tuple[str, ...] | None = None
    dt: float = 0.01
    name: str = ""
    # resolved ids (derived, not given)
    joint_ids: np.ndarray = field(init=False, repr=False)
    qpos_adr: np.ndarray = field(init=False, repr=False)
    dof_adr: np.ndarray = field(init=False, repr=False)
    actuator_ids: np.ndarray = field(init=False, repr=False)
    object_qpos_adr: int = field(init=False, repr=False)
    object_dof_adr: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m = self.model
        if not isinstance(m, mujoco.MjModel):
            raise ConfigError(f"RetargetProblem.model: expected mujoco.MjModel, got {type(m).__name__}")
        if not isinstance(self.spec, mujoco.MjSpec):
            raise ConfigError(f"RetargetProblem.spec: expected mujoco.MjSpec, got {type(self.spec).__name__}")
        if not self.dt > 0 or abs(self.dt - m.opt.timestep) > 1e-12:
            raise ConfigError(f"RetargetProblem.dt {self.dt} s must equal model.opt.timestep {m.opt.timestep} s")
        names = tuple(self.robot_joint_names)
        object.__setattr__(self, "robot_joint_names", names)
        act_names = tuple(self.actuator_names) if self.actuator_names is not None else names
        object.__setattr__(self, "actuator_names", act_names)
        object.__setattr__(self, "tip_site_names", tuple(self.tip_site_names))

        jids = resolve_names(m, mujoco.mjtObj.mjOBJ_JOINT, names, "robot joint(s)")
        for j, n in zip(jids, names, strict=True):
            if int(m.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise ConfigError(f"robot joint {n} must be a hinge or slide joint (type {m.jnt_type[j]})")
        aids = resolve_names(m, mujoco.mjtObj.mjOBJ_ACTUATOR, act_names, "robot actuator(s)")
        resolve_names(m, mujoco.mjtObj.mjOBJ_SITE, self.palm_site_name, "palm site")
        resolve_names(m, mujoco.mjtObj.mjOBJ_BODY, self.object_body_name, "object body")
        (ojid,) = resolve_names(m, mujoco.mjtObj.mjOBJ_JOINT, self.object_joint_name, "object joint")
        if int(m.jnt_type[ojid]) != int(mujoco.mjtJoint.mjJNT_FREE):
            raise ConfigError(f"object joint {self.object_joint_name} must be a free joint")
        if self.tip_site_names:
            resolve_names(m, mujoco.mjtObj.mjOBJ_SITE, self.tip_site_names, "fingertip site(s)")
        object.__setattr__(self, "joint_ids", jids)
        object.__setattr__(self, "qpos_adr", m.jnt_qposadr[jids].astype(int))
        object.__setattr__(self, "dof_adr", m.jnt_dofadr[jids].astype(int))
        object.__setattr__(self, "actuator_ids", aids)
        object.__setattr__(self, "object_qpos_adr", int(m.jnt_qposadr[ojid]))
        object.__setattr__(self, "object_dof_adr", int(m.jnt_dofadr[ojid]))

        nu, nj, nt = len(act_names), len(names), len(self.tip_site_names)
        ctrl = _as_array(self.ctrl_ref, "ctrl_ref", (-1, nu))
        n = ctrl.shape[0]
        if n < 2:
            raise ConfigError(f"RetargetProblem: need at least 2 reference rows, got {n}")
        object.__setattr__(self, "ctrl_ref", ctrl)
        object.__setattr__(self, "qpos_robot_ref", _as_array(self.qpos_robot_ref, "qpos_robot_ref", (n, nj)))
        obj = _as_array(self.object_ref, "object_ref", (n, 7))
        palm = _as_array(self.palm_ref, "palm_ref", (n, 7))
        obj = np.concatenate([obj[:, :3], _normalize_quats(obj[:, 3:], "object_ref")], axis=1)
        palm = np.concatenate([palm[:, :3], _normalize_quats(palm[:, 3:], "palm_ref")], axis=1)
        obj.setflags(write=False)
        palm.setflags(write=False)
        object.__setattr__(self, "object_ref", obj)
        object.__setattr__(self, "palm_ref", palm)
        if self.tip_ref is not None:
            object.__setattr__(self, "tip_ref", _as_array(self.tip_ref, "tip_ref", (n, nt, 3)))
        if (self.contact_flags is None) != (self.contact_points_obj is None):
            raise ConfigError("RetargetProblem: contact_flags and contact_points_obj go together (give both or neither)")
        if self.contact_flags is not None:
            if nt == 0:
                raise ConfigError("RetargetProblem.contact_flags needs tip_site_names")
            object.__setattr__(
                self, "contact_flags", _as_array(self.contact_flags, "contact_flags", (n, nt), dtype=bool)
            )
            object.__setattr__(
                self, "contact_points_obj", _as_array(self.contact_points_obj, "contact_points_obj", (nt, 3))
            )

        # controls inside ctrlrange
        lo, hi = self.ctrl_range
        below = ctrl < lo - 1e-6
        above = ctrl > hi + 1e-6
        if below.any() or above.any():
            t, j = np.argwhere(below | above)[0]
            raise ConfigError(
                f"RetargetProblem.ctrl_ref: actuator {act_names[j]} target {ctrl[t, j]:.4f} at row {t} "
                f"(t={t * self.dt:.3f} s) outside ctrlrange [{lo[j]:.4f}, {hi[j]:.4f}]"
            )

        ctrl = np.clip(ctrl, lo, hi)  # within the 1e-6 tolerance above
        ctrl.setflags(write=False)
        object.__setattr__(self, "ctrl_ref", ctrl)

        if self.initial_state is None:
            qpos = m.qpos0.copy()
            qpos[self.qpos_adr] = self.qpos_robot_ref[0]
            qpos[self.object_qpos_adr : self.object_qpos_adr + 7] = self.object_ref[0]
            object.__setattr__(self, "initial_state", SimState.from_qpos(m, qpos, ctrl=ctrl[0]))
        else:
            st = self.initial_state
            if not isinstance(st, SimState):
                raise ConfigError(f"RetargetProblem.initial_state: expected SimState, got {type(st).__name__}")
            if st.physics.shape != (mujoco.mj_stateSize(m, STATE_SPEC),) or st.warmstart.shape != (m.nv,):
                raise ConfigError(
                    f"RetargetProblem.initial_state: sizes ({st.physics.size}, {st.warmstart.size}) do not "
                    f"fit the model (state {mujoco.mj_stateSize(m, STATE_SPEC)}, nv {m.nv})"
                )
            if st.ctrl_history.shape[1] != nu:
                raise ConfigError(
                    f"RetargetProblem.initial_state.ctrl_history has {st.ctrl_history.shape[1]} columns, expected {nu}"
                )

    # --- derived -----------------------------------------------------------------------

    @property
    def n_rows(self) -> int:
        """N: number of reference rows (the demo has N - 1 steps)."""
        return int(self.ctrl_ref.shape[0])

    @property
    def n_steps(self) -> int:
        return self.n_rows - 1

    @property
    def duration(self) -> float:
        """Demo length [s]."""
        return self.n_steps * self.dt

    @property
    def start_state(self) -> SimState:
        """:attr:`initial_state` as resolved by ``__post_init__`` (never None)."""
        if self.initial_state is None:  # only before __post_init__ ran
            raise ConfigError("RetargetProblem.initial_state: not resolved")
        return self.initial_state

    @property
    def nu(self) -> int:
        return len(self.actuator_names or ())  # resolved to a tuple by __post_init__

    @property
    def n_tips(self) -> int:
        return len(self.tip_site_names)

    @property
    def has_guidance_inputs(self) -> bool:
        return self.contact_flags is not None

    @property
    def ctrl_range(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper), each (nu,): the actuators' ctrlrange (±inf where unlimited)."""
        m = self.model
        lo = np.full(self.nu, -np.inf)
        hi = np.full(self.nu, np.inf)
        lim = m.actuator_ctrllimited[self.actuator_ids].astype(bool)
        r = m.actuator_ctrlrange[self.actuator_ids]
        lo[lim], hi[lim] = r[lim, 0], r[lim, 1]
        return lo, hi

    def window(self, start: int, horizon: int) -> TickWindow:
        """References of the window whose initial state is demo row ``start``.

        Rows past the demo's end hold the last reference (``valid`` = 0 there).
        """
        if not 0 <= start < self.n_rows - 1:
            raise ConfigError(f"window start {start} outside 0..{self.n_rows - 2}")
        if horizon < 1:
            raise ConfigError(f"window horizon {horizon} must be >= 1")
        n = self.n_rows
        rows = np.minimum(np.arange(start + 1, start + horizon + 1), n - 1)
        prev = np.minimum(np.arange(start, start + horizon), n - 1)
        valid = (np.arange(start + 1, start + horizon + 1) <= n - 1).astype(float)
        obj, palm, q = self.object_ref, self.palm_ref, self.qpos_robot_ref
        dt = self.dt
        lin = (obj[rows, :3] - obj[prev, :3]) / dt
        ang = quat_log(quat_multiply(obj[rows, 3:], quat_conjugate(obj[prev, 3:]))) / dt  # world frame
        objvel = np.concatenate([lin, ang], axis=1) * valid[:, None]
        jvel = (q[rows] - q[prev]) / dt * valid[:, None]
        crow = np.minimum(np.arange(start, start + horizon), n - 1)
        if self.contact_flags is not None:
            gate = self.contact_flags[crow].astype(float)
        else:
            gate = np.zeros((horizon, 0))
        if self.tip_ref is not None:
            inv = pose_inverse(obj[rows])
            tip_obj = pose_apply(inv[:, None], self.tip_ref[rows])
            tip_gate = (
                self.contact_flags[rows].astype(float) * valid[:, None]
                if self.contact_flags is not None
                else np.zeros((horizon, self.n_tips))
            )
        else:
            tip_obj, tip_gate = np.zeros((horizon, self.n_tips, 3)), np.zeros((horizon, self.n_tips))
        return TickWindow(
            start=start,
            object_pos=obj[rows, :3].copy(),
            object_quat=obj[rows, 3:].copy(),
            object_vel=objvel,
            palm_pos=palm[rows, :3].copy(),
            palm_quat=palm[rows, 3:].copy(),
            joint_pos=q[rows].copy(),
            joint_vel=jvel,
            ctrl_ref=self.ctrl_ref[crow].copy(),
            guidance_gate=gate,
            valid=valid,
            tip_pos_obj=tip_obj,
            tip_gate=tip_gate,
        )
