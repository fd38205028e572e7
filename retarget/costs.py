"""The tracking cost of SPIDER, vectorised over samples, variations and steps.

Per step ``h`` of a window (state after step ``h`` vs reference row ``h``)::

    e = [ w_op (p_obj − p̂_obj),   w_or log(q̂_obj⁻¹ q_obj),
          w_pp (p_palm − p̂_palm), w_pr log(q̂_palm⁻¹ q_palm),
          w_j ⊙ (q_robot − q̂_robot) ]
    c_h = ‖e‖₂ + w_v ‖[v_obj − v̂_obj, ω_obj − ω̂_obj, q̇_robot − q̂̇_robot]‖₂

a plain (not squared) L2 norm of a weighted tangent-space error: rotation errors are
rotation vectors [rad] in the reference's body frame, positions [m], joints [rad or m];
object twists are in the world frame. A rollout's cost is the **mean** of ``c_h`` over
the window's valid rows (padding past the demo end counts zero), so its unit is that of
one step's error (≈ metres of object error) and the early-stop tolerance is comparable
across horizons.

Optional (not in the paper, ``CostWeights.contact_tip``): for each fingertip k that the
demo has in contact at row h, ``w_ct (R_obj⁻¹ (p_tip − p_obj) − p̂_tip,obj)`` joins ``e``
(fingertip error in the simulated object's frame against the reference's).

Optional (``CostWeights.table_force``): ``+ w_tf · max(0, F_table − m_obj g)``, the
normal force on the table top beyond the object's resting weight (the robot pressing on
the table or pressing the object into it), ``+ w_over · max(0, F_table − m_obj g − F_lim)``
above ``CostWeights.table_force_limit`` (a push the arm's collision reflex would stop).

Optional (``CostWeights.contact_load_over``): ``+ w_cl · max(0, max_axis |F_robot,obj| − F_lim)``,
the net robot–object contact force's largest world axis beyond ``contact_load_limit``
(the load the Franka's collision reflex and the pre-flight's ``contact_load`` check see).

Shapes: leading batch dimensions ``(...)`` then ``H`` steps, e.g. ``(B, H, 3)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retarget.config import CostWeights
from retarget.problem import TickWindow
from spider_deploy.geometry import quat_conjugate, quat_log, quat_multiply, quat_rotate
from spider_deploy.robots import get_robot_spec, robot_names

__all__ = [
    "StepErrors",
    "joint_groups",
    "joint_weights",
    "rotation_error",
    "step_costs",
    "window_cost",
]


def rotation_error(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Rotation vector ``log(q_ref⁻¹ q)`` (..., 3) [rad], shortest arc; broadcasts."""
    return quat_log(quat_multiply(quat_conjugate(q_ref), q))


def joint_groups(joint_names: tuple[str, ...]) -> tuple[str, ...]:
    """Group of each robot joint: ``"arm"``, ``"wrist_pos"``, ``"wrist_rot"`` or ``"finger"``.

    Names are looked up in every robot spec of :mod:`spider_deploy.robots.spec`; a name
    no spec knows is a finger joint (the hand's joints are the bulk).
    """
    arm: set[str] = set()
    wpos: set[str] = set()
    wrot: set[str] = set()
    for r in robot_names():
        spec = get_robot_spec(r)
        arm.update(j.name for j in spec.arm_joints)
        for j in spec.wrist_joints:
            # slides translate, hinges rotate: the spec's wrist joints are 3 + 3
            (wpos if j.name in {w.name for w in spec.wrist_joints[:3]} else wrot).add(j.name)
    out = []
    for n in joint_names:
        out.append("arm" if n in arm else "wrist_pos" if n in wpos else "wrist_rot" if n in wrot else "finger")
    return tuple(out)


def joint_weights(joint_names: tuple[str, ...], w: CostWeights) -> np.ndarray:
    """(n_joints,) joint-error weight per robot joint, by :func:`joint_groups`."""
    table = {"arm": w.arm_joint, "wrist_pos": w.wrist_joint, "wrist_rot": w.wrist_joint, "finger": w.finger_joint}
    return np.array([table[g] for g in joint_groups(joint_names)], dtype=float)


@dataclass(frozen=True, eq=False)
class StepErrors:
    """Per-step cost and unweighted errors, each of shape (..., H).

    ``obj_pos``/``palm_pos`` [m], ``obj_rot``/``palm_rot`` [rad], ``joint`` RMS [rad],
    ``tip`` mean object-frame fingertip error over the tips in contact [m] (None when the
    contact-tip term is off).
    """

    cost: np.ndarray
    obj_pos: np.ndarray
    obj_rot: np.ndarray
    palm_pos: np.ndarray
    palm_rot: np.ndarray
    joint: np.ndarray
    tip: np.ndarray | None = None

    def terms(self) -> dict[str, np.ndarray]:
        out = {
            "obj_pos": self.obj_pos,
            "obj_rot": self.obj_rot,
            "palm_pos": self.palm_pos,
            "palm_rot": self.palm_rot,
            "joint": self.joint,
        }
        if self.tip is not None:
            out["tip"] = self.tip
        return out


def step_costs(
    window: TickWindow,
    weights: CostWeights,
    joint_w: np.ndarray,
    *,
    obj_pos: np.ndarray,
    obj_quat: np.ndarray,
    obj_linvel: np.ndarray,
    obj_angvel_local: np.ndarray,
    palm_pos: np.ndarray,
    palm_quat: np.ndarray,
    joint_pos: np.ndarray,
    joint_vel: np.ndarray,
    tip_pos: np.ndarray | None = None,
    table_force: np.ndarray | None = None,
    table_force_allow: float = 0.0,
    contact_force: np.ndarray | None = None,
    rows: slice | np.ndarray = slice(None),
) -> StepErrors:
    """Per-step costs of simulated trajectories against ``window``.

    Args:
        window: references; rows ``rows`` of it are compared (default: all H).
        weights: cost weights; joint_w: (n_joints,) joint weights (:func:`joint_weights`).
        obj_pos (..., H, 3), obj_quat (..., H, 4): object body pose (free joint qpos).
        obj_linvel (..., H, 3) world frame [m/s]; obj_angvel_local (..., H, 3) body
            frame [rad/s] (MuJoCo free-joint qvel layout).
        palm_pos (..., H, 3), palm_quat (..., H, 4): palm site pose.
        joint_pos, joint_vel: (..., H, n_joints) robot joints.
        tip_pos: (..., H, n_tips, 3) fingertip site positions (world) for the contact-tip
            term; None (or ``weights.contact_tip == 0``) leaves it out.
        table_force: (..., H) normal force on the table top [N] for the ``table_force``
            term, of which ``table_force_allow`` (the object's resting weight) is free;
            None leaves it out.
        contact_force: (..., H, 3) net robot–object contact force [N] (world axes) for
            the ``contact_load_over`` term; None leaves it out.
    """
    ref_p = window.object_pos[rows]
    ref_q = window.object_quat[rows]
    dp = obj_pos - ref_p
    dr = rotation_error(obj_quat, ref_q)
    pp = palm_pos - window.palm_pos[rows]
    pr = rotation_error(palm_quat, window.palm_quat[rows])
    dj = joint_pos - window.joint_pos[rows]
    sq = (
        weights.obj_pos**2 * np.sum(dp * dp, axis=-1)
        + weights.obj_rot**2 * np.sum(dr * dr, axis=-1)
        + weights.palm_pos**2 * np.sum(pp * pp, axis=-1)
        + weights.palm_rot**2 * np.sum(pr * pr, axis=-1)
        + np.sum((joint_w * dj) ** 2, axis=-1)
    )
    tip = None
    if (tip_pos is not None and window.tip_gate is not None and window.tip_pos_obj is not None
            and weights.contact_tip > 0 and tip_pos.shape[-2] > 0):  # the window fills both
        gate = window.tip_gate[rows]  # (H, n_tips)
        local = quat_rotate(quat_conjugate(obj_quat)[..., None, :], tip_pos - obj_pos[..., None, :])
        dt_ = local - window.tip_pos_obj[rows]
        d2 = np.sum(dt_ * dt_, axis=-1)  # (..., H, n_tips)
        sq = sq + weights.contact_tip**2 * np.sum(gate * d2, axis=-1)
        n_on = np.sum(gate, axis=-1)
        tip = np.where(n_on > 0, np.sum(gate * np.sqrt(d2), axis=-1) / np.maximum(n_on, 1), 0.0)
    cost = np.sqrt(sq)
    if weights.velocity > 0:
        ref_v = window.object_vel[rows]
        dv = obj_linvel - ref_v[..., :3]
        dw = quat_rotate(obj_quat, obj_angvel_local) - ref_v[..., 3:]
        dq = joint_vel - window.joint_vel[rows]
        vsq = np.sum(dv * dv, axis=-1) + np.sum(dw * dw, axis=-1) + np.sum(dq * dq, axis=-1)
        cost = cost + weights.velocity * np.sqrt(vsq)
    if table_force is not None and (weights.table_force > 0 or weights.table_force_over > 0):
        press = np.maximum(table_force - table_force_allow, 0.0)
        cost = cost + weights.table_force * press + weights.table_force_over * np.maximum(
            press - weights.table_force_limit, 0.0)
    if contact_force is not None and weights.contact_load_over > 0:
        load = np.abs(contact_force).max(axis=-1)
        cost = cost + weights.contact_load_over * np.maximum(load - weights.contact_load_limit, 0.0)
    nj = max(dj.shape[-1], 1)
    return StepErrors(
        cost=cost,
        obj_pos=np.linalg.norm(dp, axis=-1),
        obj_rot=np.linalg.norm(dr, axis=-1),
        palm_pos=np.linalg.norm(pp, axis=-1),
        palm_rot=np.linalg.norm(pr, axis=-1),
        joint=np.sqrt(np.sum(dj * dj, axis=-1) / nj),
        tip=tip,
    )


def window_cost(per_step: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Mean over the valid rows of ``per_step`` (..., H) → (...). NaN stays NaN."""
    n = max(float(np.sum(valid)), 1.0)
    return np.sum(per_step * valid, axis=-1) / n
