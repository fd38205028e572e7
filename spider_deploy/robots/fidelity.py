"""How close the project's own Allegro + Franka models are to MuJoCo Menagerie's.

:func:`kinematic_fidelity` compares flange and fingertip positions at random joint
configurations, loading the Menagerie files directly (``MENAGERIE_ROOT``).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.allegro import FINGERS, as_allegro
from spider_deploy.robots.allegro.model import HAND_BASE_TO_BASE_LINK
from spider_deploy.robots.allegro.model import MENAGERIE as _MENAGERIE_HAND
from spider_deploy.robots.allegro.model import MENAGERIE_FINGER as _MENAGERIE_FINGER
from spider_deploy.robots.franka.model import MENAGERIE as _MENAGERIE_ARM
from spider_deploy.robots.franka.model import MENAGERIE_ATTACHMENT as _MENAGERIE_ATTACHMENT
from spider_deploy.robots.models import load_model, menagerie_spec

__all__ = ["kinematic_fidelity"]


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle [rad] of Ra^T Rb for (..., 3, 3) rotation matrices."""
    cos = (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def kinematic_fidelity(robot: str = "franka_allegro", *, n_configs: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Compare the own model's kinematics with MuJoCo Menagerie's, at random configurations.

    Draws ``n_configs`` joint vectors uniformly within the spec limits (``seed``) and
    compares, loading the Menagerie files directly (not through ``source="menagerie"``):

    * arm robots: the ``flange`` site against Menagerie's ``attachment_site`` of the same arm
      (orientation corrected by the documented constant; a robot whose Menagerie arm is not
      installed, e.g. FR3, is compared with the Panda's, whose DH table it shares);
    * every robot: each fingertip site in the ``palm`` frame against the Menagerie right
      hand's fingertip point (the origin of its fingertip visual geom, 0.0267 m / 0.0423 m
      along the distal link) in Menagerie's palm frame moved by :data:`HAND_BASE_TO_BASE_LINK`.

    Returns ``n_configs``, ``flange_pos_max`` [m], ``flange_rot_max_deg`` [°],
    ``fingertip_max`` [m], ``fingertip_max_by_site`` {site: m}, ``arm_reference``,
    ``hand_reference``. Raises ``ConfigError`` when the Menagerie models are unavailable.
    """
    if not (isinstance(n_configs, int) and n_configs > 0):
        raise ConfigError(f"n_configs {n_configs!r} must be a positive integer")
    rs = get_robot_spec(robot)
    own = load_model(robot)
    od = mujoco.MjData(own)
    lim = rs.limits()
    rng = np.random.default_rng(seed)
    q = rng.uniform(lim["lower"], lim["upper"], size=(n_configs, rs.n_joints))
    out: dict[str, Any] = {"robot": robot, "n_configs": n_configs}

    if rs.arm:
        arm_name = rs.arm.name
        try:
            ref_spec = menagerie_spec(*_MENAGERIE_ARM[arm_name])
        except ConfigError:
            arm_name = "panda"
            ref_spec = menagerie_spec(*_MENAGERIE_ARM["panda"])
        ref = ref_spec.compile()
        rd = mujoco.MjData(ref)
        site = ref.site("attachment_site").id
        fix = geo.quat_to_matrix(np.asarray(_MENAGERIE_ATTACHMENT[arm_name]))
        flange = own.site("flange").id
        arm_q = own.jnt_qposadr[[own.joint(n).id for n in rs.arm.joint_names]]
        ref_q = ref.jnt_qposadr[[ref.joint(i).id for i in range(7)]]
        dpos, drot = np.zeros(n_configs), np.zeros(n_configs)
        for k in range(n_configs):
            od.qpos[:] = q[k]
            rd.qpos[ref_q] = q[k, : len(arm_q)]
            mujoco.mj_kinematics(own, od)
            mujoco.mj_kinematics(ref, rd)
            dpos[k] = np.linalg.norm(od.site_xpos[flange] - rd.site_xpos[site])
            drot[k] = _rot_angle(od.site_xmat[flange].reshape(3, 3) @ fix, rd.site_xmat[site].reshape(3, 3))
        out.update(flange_pos_max=float(dpos.max()), flange_rot_max_deg=float(np.degrees(drot.max())),
                   arm_reference="/".join(_MENAGERIE_ARM[arm_name]))

    hand_spec = menagerie_spec(*_MENAGERIE_HAND)
    tips = {}
    for short, finger in _MENAGERIE_FINGER.items():
        body = hand_spec.body(f"{short}_tip")
        meshes = [g for g in body.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH]
        if len(meshes) != 1:
            raise ConfigError(f"Menagerie {_MENAGERIE_HAND}: expected one fingertip visual mesh in {body.name}")
        tips[finger] = (body.name, np.array(meshes[0].pos, dtype=float))
    ref = hand_spec.compile()
    rd = mujoco.MjData(ref)
    palm_ref = ref.body("palm").id
    ref_adr, own_adr = [], []
    for f, finger in enumerate(FINGERS):
        short = [k for k, v in _MENAGERIE_FINGER.items() if v == finger][0]
        for j in range(4):
            ref_adr.append(ref.jnt_qposadr[ref.joint(f"{short}j{j}").id])
            own_adr.append(own.jnt_qposadr[own.joint(as_allegro(rs.hand).joints[as_allegro(rs.hand).can_index(f, j)].name).id])
    palm_own = own.site(rs.palm_site).id
    offset = np.asarray(HAND_BASE_TO_BASE_LINK)
    worst = dict.fromkeys(rs.fingertip_sites, 0.0)
    for k in range(n_configs):
        od.qpos[:] = q[k]
        rd.qpos[ref_adr] = q[k, own_adr]
        mujoco.mj_kinematics(own, od)
        mujoco.mj_kinematics(ref, rd)
        Rp, pp = od.site_xmat[palm_own].reshape(3, 3), od.site_xpos[palm_own]
        Rr, pr = rd.xmat[palm_ref].reshape(3, 3), rd.xpos[palm_ref]
        for f, finger in enumerate(FINGERS):
            site = rs.fingertip_sites[f]
            mine = Rp.T @ (od.site_xpos[own.site(site).id] - pp)
            bid = ref.body(tips[finger][0]).id
            point = rd.xpos[bid] + rd.xmat[bid].reshape(3, 3) @ tips[finger][1]
            theirs = Rr.T @ (point - pr) + offset
            worst[site] = max(worst[site], float(np.linalg.norm(mine - theirs)))
    out.update(fingertip_max=max(worst.values()), fingertip_max_by_site=worst,
               hand_reference="/".join(_MENAGERIE_HAND))
    return out
