"""Gravity compensation torques of the hand joints for a given hand orientation.

On a moving Franka wrist the direction of gravity in the hand's frame changes, so the
caller (the streamer, from the arm's forward kinematics) gives the hand base's
orientation in the world with :meth:`MujocoGravityModel.set_orientation`.

The torque that holds joint configuration ``q`` against gravity is
``tau = -J_c(q)^T (m g_model)`` where ``J_c`` is the Jacobian of the centre of mass of
the subtree below the hand's base body, ``m`` its mass and ``g_model`` gravity expressed
in the model's world frame (the hand's base pose in the model is taken as the reference
mounting). The model is only read; the object keeps its own ``MjData``.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT

__all__ = ["GravityModel", "MujocoGravityModel"]


class GravityModel:
    """Interface: ``torques(q)`` -> (16,) [N·m] holding ``q`` (16,) [rad] against gravity."""

    def torques(self, q: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def set_orientation(self, quat_world_hand: Sequence[float] | np.ndarray | None) -> None:  # pragma: no cover
        raise NotImplementedError


def _quat_to_mat(quat: Sequence[float] | np.ndarray) -> np.ndarray:
    q = np.asarray(quat, dtype=float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise ConfigError(f"orientation quaternion {q.tolist()} must be a unit quaternion (w, x, y, z); norm {n:.6f}")
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q / n)
    return m.reshape(3, 3)


class MujocoGravityModel(GravityModel):
    """Gravity torques from any MjModel holding the 16 named hand joints.

    Args:
        model: MuJoCo model (only read).
        joint_names: hand joints in CAN order (default: the spec's).
        base_body: the hand's base body; default the parent of the first joint's body.
        gravity: gravity in the real world frame [m/s²], default (0, 0, -9.81).

    ``set_orientation(quat)``: the hand base's orientation in the world (w, x, y, z);
    ``None`` means "as mounted in the model" (gravity = ``model.opt.gravity``).
    """

    def __init__(self, model: mujoco.MjModel, joint_names: Sequence[str] = ALLEGRO_V4_RIGHT.joint_names,
                 base_body: str | None = None, gravity: Sequence[float] = (0.0, 0.0, -9.81)) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        jids = []
        for name in joint_names:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                valid = [model.joint(i).name for i in range(model.njnt)]
                raise ConfigError(f"gravity model: joint {name!r} not in the model; joints: {valid}")
            jids.append(jid)
        self._qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self._dadr = np.array([model.jnt_dofadr[j] for j in jids])
        if base_body is None:
            self._base = int(model.body_parentid[model.jnt_bodyid[jids[0]]])
        else:
            self._base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base_body)
            if self._base < 0:
                raise ConfigError(f"gravity model: body {base_body!r} not in the model")
        self._g_world = np.asarray(gravity, dtype=float)
        self._mass = float(model.body_subtreemass[self._base])
        mujoco.mj_kinematics(model, self.data)
        self._r_model_base = self.data.xmat[self._base].reshape(3, 3).copy()
        self._g_model = np.array(model.opt.gravity, dtype=float)
        self._jac = np.zeros((3, model.nv))

    @property
    def g_model(self) -> np.ndarray:
        """Gravity in the model's world frame currently used [m/s²], (3,)."""
        return self._g_model.copy()

    def set_orientation(self, quat_world_hand: Sequence[float] | np.ndarray | None) -> None:
        if quat_world_hand is None:
            self._g_model = np.array(self.model.opt.gravity, dtype=float)
            return
        r_world_base = _quat_to_mat(quat_world_hand)
        g_base = r_world_base.T @ self._g_world
        self._g_model = self._r_model_base @ g_base

    def torques(self, q: np.ndarray) -> np.ndarray:
        d = self.data
        d.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_jacSubtreeCom(self.model, d, self._jac, self._base)
        jc = self._jac[:, self._dadr]  # (3, 16)
        return -(jc.T @ (self._mass * self._g_model))
