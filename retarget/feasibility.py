"""Feasibility of an optimized trajectory, contact wrenches, feed-forward torques.

:func:`replay` runs a control sequence in the nominal scene (plain MuJoCo, one world) and
records everything the checks and the episode need: states, accelerations, actuator and
joint torques, fingertip contacts, and the **contact wrench of every robot link on the
object** per step (force [N] then torque [N·m] about the object frame origin, world axes),
plus contact penetrations and friction-cone ratios.

:func:`check_feasibility` then tests, with tolerances from :class:`FeasibilityConfig`:

* **penetration**: the deepest robot–object, robot–table and object–table contact;
* **torques**: MuJoCo joint torques from the actuators (gravity compensation included) and
  Pinocchio inverse dynamics (:func:`inverse_dynamics`, with the contact loads) against the
  spec's torque limits;
* **friction cone**: ``|f_t| <= μ f_n`` for every robot–object contact (MuJoCo's soft
  contacts may leave it slightly);
* **contact sequence**: per fingertip, the simulated contact against the demo's debounced
  flags; :func:`divergent_segments` finds the stretches where they (or the object) diverge,
  which the pipeline re-optimizes with stronger guidance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from retarget.problem import RetargetProblem, SimState
from spider_deploy.errors import ConfigError

__all__ = [
    "FeasibilityConfig",
    "FeasibilityReport",
    "Replay",
    "check_feasibility",
    "divergent_segments",
    "inverse_dynamics",
    "replay",
    "smoothed_motion",
]


@dataclass(frozen=True)
class FeasibilityConfig:
    """Tolerances of :func:`check_feasibility` and :func:`divergent_segments`.

    Attributes:
        penetration_tol: deepest allowed contact penetration [m].
        torque_fraction: joint torques must stay below this fraction of the spec limit.
        friction_tol: allowed relative excess of ``|f_t| / (μ f_n)`` over 1.
        min_normal_force: contacts with a smaller normal force [N] are not cone-checked.
        window: sliding window [s] for the contact-sequence comparison.
        mismatch_fraction: a window diverges when more than this share of its
            fingertip-steps disagree with the demo (only demo-contact steps count).
        object_error: a window also diverges when the object position error exceeds this [m].
        min_segment: shorter divergent stretches are ignored [s].
    """

    penetration_tol: float = 0.006
    torque_fraction: float = 1.0
    friction_tol: float = 0.05
    min_normal_force: float = 0.05
    window: float = 0.3
    mismatch_fraction: float = 0.5
    object_error: float = 0.03
    min_segment: float = 0.2

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not v >= 0:
                raise ConfigError(f"FeasibilityConfig.{k} must be >= 0, got {v}")


@dataclass(frozen=True, eq=False)
class Replay:
    """A control sequence executed in the nominal scene (N rows; row 0 = initial state).

    Attributes:
        times: (N,) [s]; qpos (N, nq), qvel (N, nv); qacc (N−1, nv) of each step.
        ctrl: (N−1, nu) robot controls; joint_torque: (N−1, n) MuJoCo actuator torque on
            each robot joint (``qfrc_actuator``, gravity compensation included) [N·m / N].
        q, qd, qdd: (N, n) robot joints (spec order) [rad, rad/s, rad/s²] (qdd: last row repeats).
        object_pose: (N, 7).
        tip_contact: (N, n_tips) bool (fingertip body touches an object geom).
        contact_links: robot bodies that ever touched the object.
        contact_wrench: (N, L, 6) wrench of link l on the object (see module docstring).
        contact_points: list (N) of (k, 3) robot–object contact points [m] (for inverse dynamics).
        penetration: dict of (N,) deepest penetration [m] per pair class
            (``robot_object``, ``robot_table``, ``object_table``), 0 without contact.
        friction_ratio: (N,) largest ``|f_t| / (μ f_n)`` over robot–object contacts.
        link_forces: per row, {link: (force (3,), point (3,))}, the link's total contact
            force on the object and its application point (force-weighted), world frame.
    """

    times: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    qacc: np.ndarray
    ctrl: np.ndarray
    joint_torque: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    object_pose: np.ndarray
    tip_contact: np.ndarray
    contact_links: tuple[str, ...]
    contact_wrench: np.ndarray
    penetration: dict
    friction_ratio: np.ndarray
    link_forces: list = field(repr=False, default_factory=list)


def replay(problem: RetargetProblem, ctrl: np.ndarray, *, initial_state: SimState | None = None,
           table_geom: str = "table") -> Replay:
    """Execute ``ctrl`` (N−1, nu) from the problem's initial state in its plain scene.

    The robot's bodies are those not belonging to the object body or the world.
    """
    m = problem.model
    ctrl = np.asarray(ctrl, float)
    if ctrl.ndim != 2 or ctrl.shape[1] != problem.nu:
        raise ConfigError(f"replay: ctrl must be (steps, {problem.nu}), got {ctrl.shape}")
    d = mujoco.MjData(m)
    st = initial_state or problem.start_state
    st.apply(m, d)
    d.ctrl[:] = 0.0
    d.ctrl[problem.actuator_ids] = st.ctrl_history[-1]
    mujoco.mj_forward(m, d)
    obj_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, problem.object_body_name)
    table_gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, table_geom)
    gbody = m.geom_bodyid
    is_obj_geom = gbody == obj_body
    is_robot_geom = (gbody != obj_body) & (gbody != 0)
    tip_bodies = [int(m.site_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s)]) for s in problem.tip_site_names]
    n_steps = ctrl.shape[0]
    N = n_steps + 1
    nq, nv = m.nq, m.nv
    qpos = np.empty((N, nq))
    qvel = np.empty((N, nv))
    qacc = np.empty((n_steps, nv))
    jt = np.empty((n_steps, len(problem.robot_joint_names)))
    obj = np.empty((N, 7))
    tipc = np.zeros((N, len(tip_bodies)), bool)
    pen = {k: np.zeros(N) for k in ("robot_object", "robot_table", "object_table")}
    fr = np.zeros(N)
    per_row_links: list[dict] = []
    oa = problem.object_qpos_adr
    f6 = np.zeros(6)

    def record(row: int) -> None:
        qpos[row] = d.qpos
        qvel[row] = d.qvel
        obj[row] = d.qpos[oa:oa + 7]
        links: dict[int, list] = {}
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            depth = max(-float(c.dist), 0.0)
            o1, o2 = is_obj_geom[g1], is_obj_geom[g2]
            r1, r2 = is_robot_geom[g1], is_robot_geom[g2]
            if (o1 and r2) or (o2 and r1):
                pen["robot_object"][row] = max(pen["robot_object"][row], depth)
                rg = g2 if o1 else g1
                rb = int(gbody[rg])
                if rb in tip_bodies:
                    tipc[row, tip_bodies.index(rb)] = True
                mujoco.mj_contactForce(m, d, i, f6)
                frame = c.frame.reshape(3, 3)
                F = frame.T @ f6[:3]  # force on geom2, world axes
                Tq = frame.T @ f6[3:] if c.dim >= 4 else np.zeros(3)
                if o1:  # object is geom1: the force on it is the opposite
                    F, Tq = -F, -Tq
                links.setdefault(rb, []).append((F, Tq, c.pos.copy()))
                fn = f6[0]
                if fn > 1e-9:
                    mu = float(c.friction[0])
                    ft = float(np.hypot(f6[1], f6[2]))
                    if mu > 0:
                        fr[row] = max(fr[row], ft / (mu * fn))
            elif (r1 and g2 == table_gid) or (r2 and g1 == table_gid):
                pen["robot_table"][row] = max(pen["robot_table"][row], depth)
            elif (o1 and g2 == table_gid) or (o2 and g1 == table_gid):
                pen["object_table"][row] = max(pen["object_table"][row], depth)
        per_row_links.append(links)

    record(0)
    dofs = problem.dof_adr
    for t in range(n_steps):
        d.ctrl[problem.actuator_ids] = ctrl[t]
        mujoco.mj_step(m, d)
        qacc[t] = d.qacc
        jt[t] = d.qfrc_actuator[dofs]
        record(t + 1)
    # contact wrenches per link, about the object frame origin
    link_ids = sorted({b for row in per_row_links for b in row})
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in link_ids)
    W = np.zeros((N, len(link_ids), 6))
    link_forces = []
    for r, row in enumerate(per_row_links):
        o = obj[r, :3]
        lf = {}
        for b, items in row.items():
            k = link_ids.index(b)
            Fs = np.sum([F for F, _, _ in items], axis=0)
            Ts = np.sum([np.cross(p - o, F) + Tq for F, Tq, p in items], axis=0)
            W[r, k, :3], W[r, k, 3:] = Fs, Ts
            wts = np.array([max(np.linalg.norm(F), 1e-12) for F, _, _ in items])
            pt = np.sum([w * p for w, (_, _, p) in zip(wts, items, strict=True)], axis=0) / wts.sum()
            lf[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)] = (Fs, pt)
        link_forces.append(lf)
    qa = problem.qpos_adr
    q = qpos[:, qa]
    qd = qvel[:, dofs]
    qdd = np.concatenate([qacc[:, dofs], qacc[-1:, dofs]]) if n_steps else np.zeros_like(q)
    times = st.physics[0] + problem.dt * np.arange(N)
    return Replay(times=times, qpos=qpos, qvel=qvel, qacc=qacc, ctrl=ctrl.copy(), joint_torque=jt, q=q, qd=qd,
                  qdd=qdd, object_pose=obj, tip_contact=tipc, contact_links=names, contact_wrench=W,
                  penetration=pen, friction_ratio=fr, link_forces=link_forces)


def inverse_dynamics(kin, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                     link_forces: list | None = None) -> np.ndarray:
    """Joint torques (N, n) [N·m / N] by Pinocchio RNEA along (q, qd, qdd) (N, n), spec order.

    Includes the robot's gravity and, with ``link_forces`` (from :class:`Replay`), the
    reaction of every contact force the links apply on the object (the object's weight and
    inertia as the arm feels them).
    """
    import pinocchio as pin

    model, data = kin.model, kin.data
    N = len(q)
    out = np.empty((N, kin.n))
    body_joint = {}
    for f in model.frames:
        if f.type == pin.FrameType.BODY:
            body_joint[f.name] = f.parentJoint
    for t in range(N):
        pq = kin.pin_q(q[t]).copy()
        v = np.zeros(model.nv)
        a = np.zeros(model.nv)
        v[kin.q_index] = qd[t]
        a[kin.q_index] = qdd[t]
        if link_forces:
            pin.forwardKinematics(model, data, pq)
            fext = [pin.Force.Zero() for _ in range(model.njoints)]
            for name, (F, p) in link_forces[t].items():
                j = body_joint.get(name)
                if j is None:
                    continue
                # the link feels -F at p: as a spatial force at the world origin, then local
                fw = pin.Force(-F, np.cross(p, -F))
                fext[j] += data.oMi[j].actInv(fw)
            tau = pin.rnea(model, data, pq, v, a, fext)
        else:
            tau = pin.rnea(model, data, pq, v, a)
        out[t] = tau[kin.q_index]
    return out


@dataclass(frozen=True, eq=False)
class FeasibilityReport:
    """Result of :func:`check_feasibility`; ``ok`` when every check passes."""

    max_penetration_m: dict
    penetration_ok: bool
    torque_ratio_max: dict  # joint -> max |tau| / limit (MuJoCo actuators)
    torque_ratio_rnea_max: dict  # joint -> max |tau_rnea| / limit
    torque_ok: bool
    friction_ratio_max: float
    friction_ok: bool
    tip_agreement: dict  # tip -> share of demo-contact steps the sim also touches
    divergent_segments: list
    ok: bool

    def to_dict(self) -> dict:
        return {
            "max_penetration_m": {k: round(float(v), 6) for k, v in self.max_penetration_m.items()},
            "penetration_ok": self.penetration_ok,
            "torque_ratio_max": {k: round(float(v), 4) for k, v in self.torque_ratio_max.items()},
            "torque_ratio_rnea_max": {k: round(float(v), 4) for k, v in self.torque_ratio_rnea_max.items()},
            "torque_ok": self.torque_ok,
            "friction_ratio_max": round(float(self.friction_ratio_max), 4),
            "friction_ok": self.friction_ok,
            "tip_agreement": {k: round(float(v), 4) for k, v in self.tip_agreement.items()},
            "divergent_segments_s": [[round(a, 3), round(b, 3)] for a, b in self.divergent_segments],
            "ok": self.ok,
        }


def divergent_segments(sim_contact: np.ndarray, demo_flags: np.ndarray, obj_err: np.ndarray, dt: float,
                       cfg: FeasibilityConfig) -> list[tuple[int, int]]:
    """Row intervals [a, b) where the simulated contacts or the object diverge from the demo.

    ``sim_contact`` and ``demo_flags`` (N, n_tips) bool, ``obj_err`` (N,) object position
    error [m], all on the sim clock. A row is bad when, in the centred window of
    ``cfg.window`` seconds, more than ``cfg.mismatch_fraction`` of the demo-contact
    fingertip-steps have no simulated contact, or the object error exceeds
    ``cfg.object_error``. Bad stretches shorter than ``cfg.min_segment`` are dropped.
    """
    sim = np.asarray(sim_contact, bool)
    demo = np.asarray(demo_flags, bool)
    err = np.asarray(obj_err, float)
    N = sim.shape[0]
    w = max(1, int(round(cfg.window / dt)))
    k = np.ones(w)
    want = np.convolve(demo.sum(axis=1).astype(float), k, mode="same")
    miss = np.convolve((demo & ~sim).sum(axis=1).astype(float), k, mode="same")
    frac = np.where(want > 0, miss / np.maximum(want, 1e-9), 0.0)
    bad = (frac > cfg.mismatch_fraction) | (err > cfg.object_error)
    segs = []
    t = 0
    n_min = int(round(cfg.min_segment / dt))
    while t < N:
        if bad[t]:
            a = t
            while t < N and bad[t]:
                t += 1
            if t - a >= n_min:
                segs.append((a, t))
        else:
            t += 1
    return segs


def check_feasibility(rep: Replay, problem: RetargetProblem, torque_limits: np.ndarray,
                      obj_err: np.ndarray, cfg: FeasibilityConfig | None = None,
                      tau_rnea: np.ndarray | None = None) -> FeasibilityReport:
    """Run every check on a :class:`Replay` of ``problem`` (see the module docstring).

    ``torque_limits`` (n,) [N·m / N] in ``problem.robot_joint_names`` order; ``obj_err``
    (N,) object position error on the sim clock [m].
    """
    cfg = FeasibilityConfig() if cfg is None else cfg
    names = problem.robot_joint_names
    lim = np.asarray(torque_limits, float)
    pen = {k: float(v.max()) for k, v in rep.penetration.items()}
    pen_ok = all(v <= cfg.penetration_tol for v in pen.values())
    tr = np.abs(rep.joint_torque).max(axis=0) / lim if len(rep.joint_torque) else np.zeros(len(names))
    tr_d = {n: float(v) for n, v in zip(names, tr, strict=True)}
    trr_d = {}
    ok_t = bool(np.all(tr <= cfg.torque_fraction + 1e-9))
    if tau_rnea is not None:
        trr = np.abs(tau_rnea).max(axis=0) / lim
        trr_d = {n: float(v) for n, v in zip(names, trr, strict=True)}
        ok_t = ok_t and bool(np.all(trr <= cfg.torque_fraction + 1e-9))
    fmax = float(rep.friction_ratio.max()) if rep.friction_ratio.size else 0.0
    fr_ok = fmax <= 1.0 + cfg.friction_tol
    agree = {}
    flags = problem.contact_flags
    if flags is not None:
        for k, tname in enumerate(problem.tip_site_names):
            want = flags[:, k]
            agree[tname] = float((rep.tip_contact[want, k]).mean()) if want.any() else 1.0
        segs = divergent_segments(rep.tip_contact, flags, obj_err, problem.dt, cfg)
    else:
        segs = divergent_segments(np.zeros((len(obj_err), 0), bool), np.zeros((len(obj_err), 0), bool), obj_err,
                                  problem.dt, cfg)
    segs_s = [(a * problem.dt, b * problem.dt) for a, b in segs]
    return FeasibilityReport(max_penetration_m=pen, penetration_ok=pen_ok, torque_ratio_max=tr_d,
                             torque_ratio_rnea_max=trr_d, torque_ok=ok_t, friction_ratio_max=fmax, friction_ok=fr_ok,
                             tip_agreement=agree, divergent_segments=segs_s,
                             ok=bool(pen_ok and ok_t and fr_ok and not segs))


def smoothed_motion(q: np.ndarray, dt: float, sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian-smoothed (``sigma`` steps) joint trajectory and its central-difference
    velocity and acceleration: the feed-forward is computed on the motion, not on the
    contact impulses in the simulated accelerations."""
    from spider_deploy.trajectory import gaussian_smooth

    qs = gaussian_smooth(q, sigma)
    qd = np.gradient(qs, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    return qs, qd, qdd
