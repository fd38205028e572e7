"""Table clearance of the commanded finger poses.

The controls are joint *targets*: a grasp near the table can ask a curled finger to reach
below the table top, and a position servo then pushes into the table with all its gain
(the DexMV mustard plan pressed its ring finger's two outer links on the table with
~90 N, which trips the Franka's Cartesian reflex at 20 N). :class:`TableClearance`
computes, by forward kinematics of the target configuration, the lowest point of every
collision geom of each finger (:func:`spider_deploy.scene.geom_lowest_point`, the
pre-flight's measure: exact for boxes, spheres, capsules and cylinders, the lowest vertex
for meshes) and lifts any that is below the table top plus the clearance by a few
Gauss-Newton steps on that finger's own joints (flexing it less). The arm and the
other fingers are not touched.

Arm sites (``arm_sites``: the flange) keep their own clearance the same way on the arm's
joints: a site below the table top plus its clearance is lifted straight up, its
orientation held (damped least squares on the site's 6-D Jacobian over the arm joints),
before the fingers are checked. The pre-flight refuses a flange below
:data:`spider_deploy.margins.DEPLOY_MARGINS` ``.flange_clearance_m``; the pipeline passes
that number here.

Arm links (``arm_link_clearance``): the lowest point of every arm link's collision geom
(the first link, on the mount, excepted) is lifted to the table top plus that clearance by
the arm's joints, the flange's pose held softly (damped least squares on the point's height
traded against the flange's 6-D motion, weighted ``LINK_HOLD_WEIGHT``): the wrist housing
comes up, the hand moves little. Episodes whose ``panda_link6``
sat 1–6 cm inside the table passed the site checks and stopped on the twin's joint reflex.

Used on every committed optimizer tick (:func:`retarget.optimizer.optimize`'s
``commit_filter``) and on the exported controls.
"""

from __future__ import annotations

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.scene import geom_lowest_point

__all__ = ["TableClearance"]


class TableClearance:
    """Keep the target configuration's finger points above the table (module docstring).

    Args:
        model: the scene model (robot joints named ``joint_names`` in it).
        joint_names: the control / target columns (robot joints, in order).
        tip_sites: fingertip site names.
        hand_joints: names of the hand's joints (only these are moved).
        table_height: table top z [m] (world = robot base frame).
        clearance: lowest allowed height of any finger geom above the table top [m].
        iterations: Gauss-Newton steps per violating row.
        arm_sites: {site name: lowest allowed height of the site above the table top [m]}
            for sites the arm's joints (the columns not in ``hand_joints``) lift.
        arm_link_clearance: lowest allowed height [m] of the arm links' collision geoms
            above the table top (None: links not checked); the first arm site (the flange)
            is held while they are lifted.
        arm_assist: a too-low finger point is lifted by the finger's joints AND the arm's
            (one damped least-squares step over both: a finger joint costs
            ``FINGER_LEVER`` [m/rad] of lift, the flange's motion ``ARM_ASSIST_WEIGHT``
            per metre), so that a finger whose own joints lift it poorly (a small
            vertical Jacobian) is carried up by the wrist instead of being driven to its
            joint limits in one row; False: the finger's joints only (minimum norm).
    """

    def __init__(self, model: mujoco.MjModel, joint_names, tip_sites, table_height: float, hand_joints, *,
                 clearance: float = 0.002, iterations: int = 8, arm_sites: dict[str, float] | None = None,
                 arm_link_clearance: float | None = None, arm_assist: bool = False) -> None:
        self.m = model
        self.d = mujoco.MjData(model)
        self.table = float(table_height)
        self.iterations = int(iterations)
        names = list(joint_names)
        hand = set(hand_joints)
        jids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names])
        if (jids < 0).any():
            raise ConfigError(f"TableClearance: joints {[n for n, j in zip(names, jids, strict=True) if j < 0]} "
                              "are not in the model")
        self.qadr = model.jnt_qposadr[jids]
        self.dadr = model.jnt_dofadr[jids]
        self.lo = model.jnt_range[jids, 0].copy()
        self.hi = model.jnt_range[jids, 1].copy()
        self.fingers = []  # per finger: (site id, [body ids], columns of its joints, clearances)
        for s in tip_sites:
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s)
            if sid < 0:
                raise ConfigError(f"TableClearance: site {s!r} is not in the model")
            b = int(model.site_bodyid[sid])
            cols = []
            bodies = []
            chain = b
            while chain > 0:  # the finger's joints: hand joints on the tip's chain
                own = [int(np.flatnonzero(jids == j)[0])
                       for j in range(model.body_jntadr[chain], model.body_jntadr[chain] + model.body_jntnum[chain])
                       if j in jids and names[int(np.flatnonzero(jids == j)[0])] in hand]
                if not own:
                    break
                cols += own
                bodies.append(chain)
                chain = int(model.body_parentid[chain])
            if not cols:
                raise ConfigError(f"TableClearance: no hand joint moves site {s!r}")
            geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies
                     and (model.geom_contype[g] or model.geom_conaffinity[g])]
            self.fingers.append((geoms, np.array(sorted(cols))))
        self.clearance = float(clearance)
        self._jac = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        arm_cols = np.array([i for i, n in enumerate(names) if n not in hand], dtype=int)
        self.arm_sites = []  # (site id, clearance)
        for name, c in (arm_sites or {}).items():
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
            if sid < 0:
                raise ConfigError(f"TableClearance: arm site {name!r} is not in the model")
            if not arm_cols.size:
                raise ConfigError(f"TableClearance: arm site {name!r} given, but no arm joint moves it")
            self.arm_sites.append((int(sid), float(c)))
        self.arm_cols = arm_cols
        self.arm_assist = bool(arm_assist) and arm_cols.size > 0
        self.link_geoms: list[int] = []
        self.link_clearance = None if arm_link_clearance is None else float(arm_link_clearance)
        if self.link_clearance is not None and arm_cols.size:
            arm_bodies = {int(model.jnt_bodyid[jids[c]]) for c in arm_cols[1:]}  # the first link stays
            self.link_geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in arm_bodies
                               and (model.geom_contype[g] or model.geom_conaffinity[g])]

    def _lowest_point(self, g: int) -> tuple[float, np.ndarray]:
        """Height [m] and world position of geom ``g``'s lowest point (current kinematics)."""
        return geom_lowest_point(self.m, self.d, g)

    def arm_site_gap(self, q: np.ndarray) -> float:
        """Smallest (site height − table − its clearance) over the arm sites at targets
        ``q`` (n,) [m] (inf without arm sites); negative means a site is too low."""
        if not self.arm_sites:
            return float("inf")
        self._set(q)
        return min(float(self.d.site_xpos[sid][2]) - self.table - c for sid, c in self.arm_sites)

    def _lift_arm(self, q: np.ndarray) -> bool:
        """Lift every too-low arm site of the current kinematics (``q`` set) by arm joints."""
        touched = False
        cols = self.arm_cols
        for sid, c in self.arm_sites:
            for _ in range(self.iterations):
                gap = float(self.d.site_xpos[sid][2]) - self.table - c
                if gap >= -1e-5:
                    break
                mujoco.mj_jacSite(self.m, self.d, self._jac, self._jacr, sid)
                J = np.concatenate([self._jac[:, self.dadr[cols]], self._jacr[:, self.dadr[cols]]])
                e = np.array([0.0, 0.0, -gap * 1.05, 0.0, 0.0, 0.0])
                dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
                q[cols] = np.clip(q[cols] + dq, self.lo[cols], self.hi[cols])
                self._set(q)
                touched = True
        return touched

    #: weight of the flange's pose [1/m, 1/rad] against the link point's height [1/m] while
    #: a link is lifted (large: the arm's self-motion alone, which asks for large joint
    #: motions per centimetre and made the exported episodes jump).
    LINK_HOLD_WEIGHT = 0.2

    def link_gap(self, q: np.ndarray) -> float:
        """Smallest (height − table − link clearance) over the arm links' geoms at targets
        ``q`` (n,) [m] (inf when links are not checked)."""
        if not self.link_geoms:
            return float("inf")
        self._set(q)
        clear = self.link_clearance or 0.0  # link_geoms is non-empty only when it is set
        return min(self._lowest_point(g)[0] for g in self.link_geoms) - self.table - clear

    def _lift_links(self, q: np.ndarray) -> bool:
        """Lift the lowest too-low arm link point by the arm's joints, the flange held
        (current kinematics, ``q`` set)."""
        touched = False
        cols = self.dadr[self.arm_cols]
        hold = self.arm_sites[0][0] if self.arm_sites else None
        jp = np.zeros((3, self.m.nv))
        for _ in range(2 * self.iterations):
            worst = None
            for g in self.link_geoms:
                z, p = self._lowest_point(g)
                gap = z - self.table - (self.link_clearance or 0.0)  # set whenever link_geoms is
                if gap < -1e-5 and (worst is None or gap < worst[0]):
                    worst = (gap, g, p)
            if worst is None:
                break
            gap, g, p = worst
            mujoco.mj_jac(self.m, self.d, jp, None, p, int(self.m.geom_bodyid[g]))
            jz = jp[2, cols]
            # argmin |jz dq + gap·1.05|² + w² |J_flange dq|² + λ |dq|²: the lift traded against
            # moving the flange (a 7-joint arm has one self-motion, too weak alone)
            H = np.outer(jz, jz) + 1e-3 * np.eye(cols.size)
            if hold is not None:
                mujoco.mj_jacSite(self.m, self.d, self._jac, self._jacr, hold)
                Jf = np.concatenate([self._jac[:, cols], self._jacr[:, cols]])
                H += self.LINK_HOLD_WEIGHT ** 2 * (Jf.T @ Jf)
            dq = np.linalg.solve(H, jz * (-gap * 1.05))
            if float(np.abs(dq).max()) < 1e-7:
                break
            ac = self.arm_cols
            q[ac] = np.clip(q[ac] + dq, self.lo[ac], self.hi[ac])
            self._set(q)
            touched = True
        return touched

    #: lift [m] per radian below which a finger joint is dearer than moving the wrist
    #: (arm_assist): the finger's own joints lift it where their lever is longer
    FINGER_LEVER = 0.02
    #: weight [1/m, 1/rad] of the flange's motion in an arm-assisted finger lift
    ARM_ASSIST_WEIGHT = 1.0

    def _lift_with_arm(self, q: np.ndarray, cols: np.ndarray, gap: float) -> bool:
        """One damped least-squares step lifting the point whose Jacobian is in
        ``self._jac`` by ``-gap`` × 1.2 over the finger's joints ``cols`` and the arm's
        (``arm_assist``); False when the step is nil."""
        fd, ad = self.dadr[cols], self.dadr[self.arm_cols]
        jz = np.concatenate([self._jac[2, fd], self._jac[2, ad]])
        k, na = fd.size, ad.size
        H = np.outer(jz, jz)
        H[:k, :k] += self.FINGER_LEVER ** 2 * np.eye(k)
        hold = self.arm_sites[0][0] if self.arm_sites else None
        Ha = 1e-4 * np.eye(na)
        if hold is not None:  # jz is copied out above, so the flange's Jacobian may reuse the buffers
            mujoco.mj_jacSite(self.m, self.d, self._jac, self._jacr, hold)
            Jf = np.concatenate([self._jac[:, ad], self._jacr[:, ad]])
            # the flange lifted straight up costs 1 % of its other motions: the wrist rises
            # where the finger's lever is short
            Jf_other = Jf[[0, 1, 3, 4, 5]]
            Ha += self.ARM_ASSIST_WEIGHT ** 2 * (Jf_other.T @ Jf_other) + 1e-2 * np.outer(Jf[2], Jf[2])
        H[k:, k:] += Ha
        dq = np.linalg.solve(H, jz * (-gap * 1.2))
        if float(np.abs(dq).max()) < 1e-8:
            return False
        q[cols] = np.clip(q[cols] + dq[:k], self.lo[cols], self.hi[cols])
        ac = self.arm_cols
        q[ac] = np.clip(q[ac] + dq[k:], self.lo[ac], self.hi[ac])
        self._set(q)
        return True

    def lowest(self, q: np.ndarray) -> float:
        """Smallest (height − table − clearance) over every finger geom at targets ``q``
        (n,) [m]; negative means a geom is too low."""
        self._set(q)
        return min(self._lowest_point(g)[0] - self.table - self.clearance for geoms, _ in self.fingers for g in geoms)

    def _set(self, q: np.ndarray) -> None:
        self.d.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)  # cdof, for the Jacobians

    def project(self, ctrl: np.ndarray) -> tuple[np.ndarray, int]:
        """``ctrl`` (rows, n) with every too-low arm site and finger lifted; returns (new
        ctrl, rows changed)."""
        out = np.array(ctrl, dtype=float, copy=True)
        changed = 0
        for r in range(out.shape[0]):
            q = out[r]
            self._set(q)
            touched = self._lift_arm(q) if self.arm_sites else False
            if self.link_geoms:
                touched = self._lift_links(q) or touched
            for geoms, cols in self.fingers:
                for _ in range(self.iterations):
                    worst = None
                    for g in geoms:
                        z, p = self._lowest_point(g)
                        gap = z - self.table - self.clearance
                        if gap < -1e-5 and (worst is None or gap < worst[0]):
                            worst = (gap, g, p)
                    if worst is None:
                        break
                    gap, g, p = worst
                    mujoco.mj_jac(self.m, self.d, self._jac, None, p, int(self.m.geom_bodyid[g]))
                    if self.arm_assist:
                        if not self._lift_with_arm(q, cols, gap):
                            break
                        touched = True
                        continue
                    jz = self._jac[2, self.dadr[cols]]
                    nn = float(jz @ jz)
                    if nn < 1e-10:
                        break
                    q[cols] = np.clip(q[cols] + jz * (-gap * 1.2) / nn, self.lo[cols], self.hi[cols])
                    self._set(q)
                    touched = True
            changed += touched
        return out, changed
