"""Virtual contact guidance: pull fingertips to their reference contact points, then let go.

SPIDER's key idea (+18 % success in the paper; dead code in the public release). Design:

* For each fingertip k, a **spatial tendon** runs from the fingertip site to a new site
  on the object body at ``contact_points_obj[k]`` (object frame).
* An **affine actuator** drives it: ``force = (−k_p·(L − L_0) − k_d·L̇) · u`` (``gainprm =
  [k_p·L_0, −k_p, −k_d]``, no bias), clipped to ``[−max_force, 0]``: pure tension, equal and
  opposite on fingertip and object (a virtual grasp that drags the object with the hand).
  The gains scale with the object's mass (:meth:`GuidanceConfig.gains`): a fixed force
  cap that suits a heavy bottle flings a light box.
* Its control ``u ∈ [0, 1]`` is ``contact_flag[k, t] × curriculum(i)``: on only where
  the demo says the fingertip touches the object, strong in the first iterations of a
  tick and zero from the release iteration on. With ``u = 0`` the actuator force is
  exactly 0, so the physics are bit-identical to the scene without guidance.
* The last iteration(s) of every tick run with guidance off, the committed plan is
  chosen on those guidance-free returns, and the committed nominal execution always runs
  with guidance off: the final trajectory is feasible without the virtual forces.

These actuators live only in the rollout model built by
:func:`retarget.backends.base.build_rollout_model`: they are never noised, never part
of the optimised controls, never exported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from retarget.config import GuidanceConfig
from spider_deploy.errors import ConfigError

__all__ = [
    "GUIDE_PREFIX",
    "GuidanceElements",
    "add_guidance",
    "curriculum",
    "release_iteration",
    "schedule",
]

GUIDE_PREFIX = "spider_guide_"


@dataclass(frozen=True)
class GuidanceElements:
    """Names of the elements :func:`add_guidance` added, one per fingertip (tip order)."""

    actuator_names: tuple[str, ...]
    tendon_names: tuple[str, ...]
    object_site_names: tuple[str, ...]


def add_guidance(
    spec: mujoco.MjSpec,
    *,
    tip_site_names: tuple[str, ...],
    object_body_name: str,
    contact_points_obj: np.ndarray | None,
    cfg: GuidanceConfig,
    object_mass: float,
    gravity: float = 9.81,
) -> GuidanceElements:
    """Add the guidance tendons and actuators to ``spec`` (in place; pass a copy).

    Args:
        spec: the scene spec (a copy owned by the caller).
        tip_site_names: fingertip sites (existing in ``spec``).
        object_body_name: the object's body.
        contact_points_obj: (n_tips, 3) contact point of each fingertip in the object
            body frame [m]; None is refused (guidance needs them).
        cfg: the guidance config; its gains scale with ``object_mass`` [kg] and
            ``gravity`` [m/s²] (:meth:`GuidanceConfig.gains`).

    Raises:
        ConfigError: unknown site/body names or a bad contact-point array.
    """
    if contact_points_obj is None:
        raise ConfigError(f"contact_points_obj: guidance needs one point per fingertip "
                          f"({len(tip_site_names)}, 3), got None")
    pts = np.asarray(contact_points_obj, dtype=float)
    if pts.shape != (len(tip_site_names), 3) or not np.all(np.isfinite(pts)):
        raise ConfigError(
            f"contact_points_obj: expected finite shape ({len(tip_site_names)}, 3), got {pts.shape}"
        )
    body = spec.body(object_body_name)
    if body is None:
        raise ConfigError(f"guidance: object body {object_body_name!r} not in the scene spec")
    kp, kd, fmax = cfg.gains(object_mass, gravity)
    acts, tendons, sites = [], [], []
    for k, tip in enumerate(tip_site_names):
        if spec.site(tip) is None:
            raise ConfigError(f"guidance: fingertip site {tip!r} not in the scene spec")
        sname = f"{GUIDE_PREFIX}pt_{tip}"
        body.add_site(name=sname, pos=pts[k].tolist(), size=[0.004, 0, 0], group=5)
        tname = f"{GUIDE_PREFIX}tendon_{tip}"
        t = spec.add_tendon(name=tname)
        t.wrap_site(tip)
        t.wrap_site(sname)
        aname = f"{GUIDE_PREFIX}{tip}"
        a = spec.add_actuator(name=aname, target=tname, trntype=mujoco.mjtTrn.mjTRN_TENDON)
        a.gaintype = mujoco.mjtGain.mjGAIN_AFFINE
        gain = np.zeros(len(a.gainprm))
        gain[0], gain[1], gain[2] = kp * cfg.rest_length, -kp, -kd
        a.gainprm = gain
        a.biastype = mujoco.mjtBias.mjBIAS_NONE
        a.ctrllimited = True
        a.ctrlrange = [0.0, 1.0]
        a.forcelimited = True
        a.forcerange = [-fmax, 0.0]
        acts.append(aname)
        tendons.append(tname)
        sites.append(sname)
    return GuidanceElements(tuple(acts), tuple(tendons), tuple(sites))


def release_iteration(cfg: GuidanceConfig, n_iterations: int) -> int:
    """First iteration (0-based) with guidance off: ``round(release_fraction · (N − 1))``.

    Always <= N − 1, so the last iteration is guidance-free; 0 if guidance is disabled.
    """
    if n_iterations < 1:
        raise ConfigError(f"n_iterations must be >= 1, got {n_iterations}")
    if not cfg.enabled or cfg.start == 0:
        return 0
    return min(int(round(cfg.release_fraction * (n_iterations - 1))), n_iterations - 1)


def curriculum(cfg: GuidanceConfig, iteration: int, n_iterations: int) -> float:
    """Guidance scale in [0, 1] at ``iteration`` (0-based) of ``n_iterations``."""
    r = release_iteration(cfg, n_iterations)
    if iteration >= r:
        return 0.0
    x = iteration / r
    if cfg.shape == "linear":
        return cfg.start * (1.0 - x)
    if cfg.shape == "cosine":
        return cfg.start * 0.5 * (1.0 + math.cos(math.pi * x))
    return cfg.start  # "step"


def schedule(cfg: GuidanceConfig, n_iterations: int) -> np.ndarray:
    """(n_iterations,) the curriculum of one tick."""
    return np.array([curriculum(cfg, i, n_iterations) for i in range(n_iterations)])
