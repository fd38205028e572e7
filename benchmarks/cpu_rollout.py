"""Steps/s of the CPU rollout backend vs raw ``mujoco.rollout`` (franka_allegro + box).

Usage::

    python benchmarks/cpu_rollout.py [--samples 64 128 256] [--steps 160] [--threads 2]
                                     [--variations 1] [--repeat 3]
                                     [--cone pyramidal|elliptic] [--impratio 1]

Scene: the project's own ``franka_allegro`` model (primitive collision geometry) at the
arm's home pose, a table plane and a free 6×6×10 cm box next to the hand, dt 0.01 s.
Controls: home + N(0, 0.05 rad) per step. "raw" is one ``mujoco.rollout.Rollout`` call
on the scene model (no warm-start, no sensors, no cost); "backend" is
:meth:`CpuBackend.rollout` (cost sensors, guidance actuators, ``H + 1`` steps, warm-start,
costs in numpy) counted as S·V·H steps. Best of ``--repeat`` runs (the machine is shared).
"""

from __future__ import annotations

import argparse
import time

import mujoco
import mujoco.rollout
import numpy as np

from retarget.backends.cpu import CpuBackend
from retarget.config import preset
from retarget.problem import RetargetProblem
from spider_deploy.config import replace
from spider_deploy.robots import get_robot_spec
from spider_deploy.robots.models import robot_mjspec


def scene(robot: str = "franka_allegro", cone: str = "pyramidal", impratio: float = 1.0
          ) -> tuple[mujoco.MjSpec, mujoco.MjModel, np.ndarray]:
    spec = robot_mjspec(robot, timestep=0.01)
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.impratio = impratio
    w = spec.worldbody
    w.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1])
    o = w.add_body(name="object", pos=[0.45, 0.0, 0.05])
    o.add_freejoint(name="object_free")
    o.add_geom(name="box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.05], mass=0.4)
    m = spec.compile()
    return spec, m, get_robot_spec(robot).home


def problem(n_rows: int, cone: str = "pyramidal", impratio: float = 1.0) -> RetargetProblem:
    spec, m, home = scene(cone=cone, impratio=impratio)
    rs = get_robot_spec("franka_allegro")
    d = mujoco.MjData(m)
    q = np.tile(home, (n_rows, 1))
    for i, n in enumerate(rs.joint_names):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = home[i]
    mujoco.mj_forward(m, d)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "palm")
    pq = np.empty(4)
    mujoco.mju_mat2Quat(pq, d.site_xmat[sid])
    palm = np.tile(np.concatenate([d.site_xpos[sid], pq]), (n_rows, 1))
    obj = np.tile([0.45, 0.0, 0.05, 1, 0, 0, 0], (n_rows, 1))
    tips = rs.fingertip_sites
    return RetargetProblem(
        model=m, spec=spec, ctrl_ref=q, qpos_robot_ref=q, object_ref=obj, palm_ref=palm,
        robot_joint_names=rs.joint_names, palm_site_name="palm", object_body_name="object",
        object_joint_name="object_free", tip_site_names=tips,
        contact_flags=np.ones((n_rows, len(tips)), bool),
        contact_points_obj=np.zeros((len(tips), 3)),
    )


def bench_raw(m: mujoco.MjModel, state: np.ndarray, ctrl: np.ndarray, nthread: int, repeat: int) -> float:
    datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
    best = np.inf
    with mujoco.rollout.Rollout(nthread=nthread) as pool:
        for _ in range(repeat):
            t = time.perf_counter()
            pool.rollout(m, datas, np.tile(state, (ctrl.shape[0], 1)), ctrl)
            best = min(best, time.perf_counter() - t)
    return ctrl.shape[0] * ctrl.shape[1] / best


def bench_backend(p: RetargetProblem, S: int, H: int, V: int, nthread: int, ctrl: np.ndarray,
                  repeat: int, guidance: float) -> tuple[float, float]:
    cfg = replace(preset("cpu"), n_samples=S, horizon=H * 0.01, tick=min(0.4, H * 0.01), n_threads=nthread,
                  variations={"n_variations": V})
    best = np.inf
    with CpuBackend(p, cfg) as be:
        be.set_tick(p.window(0, H))
        for _ in range(repeat):
            t = time.perf_counter()
            be.rollout(ctrl, guidance_scale=guidance)
            best = min(best, time.perf_counter() - t)
        # share of the time spent in numpy (costs) rather than physics
        t = time.perf_counter()
        be._costs(be._state, be._sens, 0.0, False)
        cost_t = time.perf_counter() - t
    return S * V * H / best, cost_t / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variations", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cone", choices=["pyramidal", "elliptic"], default="pyramidal")
    ap.add_argument("--impratio", type=float, default=1.0)
    args = ap.parse_args()
    H = args.steps
    p = problem(H + 2, args.cone, args.impratio)
    m = p.model
    state = p.initial_state.physics
    rng = np.random.default_rng(0)
    rs = get_robot_spec("franka_allegro")
    print(f"franka_allegro + box: nq {m.nq}, nv {m.nv}, nu {m.nu}, ngeom {m.ngeom}, dt {m.opt.timestep} s, "
          f"{args.threads} threads, {H} steps, {args.cone} cone, impratio {args.impratio}, MuJoCo {mujoco.__version__}")
    print(f"{'samples':>8} {'worlds':>7} {'raw steps/s':>12} {'backend steps/s':>16} {'guided':>10} {'cost share':>11}")
    for S in args.samples:
        u = np.clip(rs.home + 0.05 * rng.standard_normal((S, H, len(rs.joint_names))), *p.ctrl_range)
        raw = bench_raw(m, state, u, args.threads, args.repeat)
        be, share = bench_backend(p, S, H, args.variations, args.threads, u, args.repeat, 0.0)
        beg, _ = bench_backend(p, S, H, args.variations, args.threads, u, args.repeat, 1.0)
        print(f"{S:>8} {S * args.variations:>7} {raw:>12.0f} {be:>16.0f} {beg:>10.0f} {share:>10.0%}")


if __name__ == "__main__":
    main()
