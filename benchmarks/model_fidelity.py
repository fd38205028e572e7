"""Fidelity of the project's own robot models (not a test; prints figures to quote).

For each robot: kinematic agreement with MuJoCo Menagerie at random joint configurations
(flange vs Menagerie's attachment_site, fingertips in the palm frame), MuJoCo vs Pinocchio
agreement of every site on the same MJCF, and the model's size.

    MENAGERIE_ROOT=../shared/menagerie python benchmarks/model_fidelity.py [--n 1000] [--seed 0]

Without MENAGERIE_ROOT it uses ../shared/menagerie next to the repository when present.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import mujoco
import numpy as np

from spider_deploy.robots import get_robot_spec, robot_names
from spider_deploy.robots.fidelity import kinematic_fidelity
from spider_deploy.robots.models import (
    load_model,
    pinocchio_model,
    pinocchio_q_indices,
)


def pinocchio_agreement(robot: str, n: int, seed: int) -> tuple[float, float]:
    """Max site position [m] and rotation-matrix entry differences, MuJoCo vs Pinocchio."""
    import pinocchio as pin

    rs = get_robot_spec(robot)
    m = load_model(robot)
    d = mujoco.MjData(m)
    pm = pinocchio_model(robot)
    pd = pm.createData()
    qi = pinocchio_q_indices(pm, robot)
    sites = ((rs.flange_site,) if rs.flange_site else ()) + (rs.palm_site,) + rs.fingertip_sites
    fids = [pm.getFrameId(s, pin.FrameType.OP_FRAME) for s in sites]
    lim = rs.limits()
    rng = np.random.default_rng(seed)
    worst_p = worst_r = 0.0
    for q in rng.uniform(lim["lower"], lim["upper"], size=(n, rs.n_joints)):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        qp = np.zeros(pm.nq)
        qp[qi] = q
        pin.framesForwardKinematics(pm, pd, qp)
        for s, f in zip(sites, fids, strict=True):
            worst_p = max(worst_p, float(np.linalg.norm(pd.oMf[f].translation - d.site_xpos[m.site(s).id])))
            worst_r = max(worst_r, float(np.abs(pd.oMf[f].rotation - d.site_xmat[m.site(s).id].reshape(3, 3)).max()))
    return worst_p, worst_r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1000, help="random configurations per robot (default 1000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robots", nargs="*", default=list(robot_names()))
    args = ap.parse_args()
    shared = pathlib.Path(__file__).resolve().parents[2] / "shared" / "menagerie"
    if not os.environ.get("MENAGERIE_ROOT") and shared.is_dir():
        os.environ["MENAGERIE_ROOT"] = str(shared)
    print(f"mujoco {mujoco.__version__}; {args.n} configurations per robot, seed {args.seed}")
    for robot in args.robots:
        t0 = time.perf_counter()
        m = load_model(robot)
        r = kinematic_fidelity(robot, n_configs=args.n, seed=args.seed)
        pin_p, pin_r = pinocchio_agreement(robot, args.n, args.seed)
        print(f"\n{robot}: nq {m.nq}, nu {m.nu}, geoms {m.ngeom}, bodies {m.nbody}, mass {m.body_subtreemass[0]:.3f} kg")
        if "flange_pos_max" in r:
            print(f"  flange vs Menagerie {r['arm_reference']}:attachment_site: "
                  f"max pos error {r['flange_pos_max']:.3e} m, max rot error {r['flange_rot_max_deg']:.3e} deg")
        by_site = ", ".join(f"{k} {v:.1e}" for k, v in r["fingertip_max_by_site"].items())
        print(f"  fingertips in palm frame vs Menagerie {r['hand_reference']}: max {r['fingertip_max']:.3e} m ({by_site})")
        print(f"  MuJoCo vs Pinocchio (same MJCF), all sites: max pos {pin_p:.1e} m, max rot entry {pin_r:.1e}")
        print(f"  ({time.perf_counter() - t0:.2f} s)")


if __name__ == "__main__":
    main()
