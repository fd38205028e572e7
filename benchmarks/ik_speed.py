"""Frames/s of the kinematic reference (IK) on one core.

Usage::

    python benchmarks/ik_speed.py [--demo PATH|default] [--robot franka_allegro] [--repeat 3]
        [--ik KEY=JSON ...]

Builds the IK targets of the demo on the 100 Hz sim clock exactly as the pipeline does
(placement, contacts, grasp adaptation, scaled fingertip targets, projection out of the
object), then times :meth:`retarget.kinematic.IKSolver.solve` — palm pose + 4 fingertips,
smoothness, posture, joint limits, table active set, hand–object half-space terms — and
reports frames/s for the whole sequence (frame 0's multi-start cold solve included) and
for the warm-started frames alone, per wall-clock second and per CPU-second of this
process (the latter is the one-core figure on a shared machine). Best of ``--repeat`` runs;
pinocchio and numpy run single-threaded here (``OMP_NUM_THREADS=1``).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demo", default="default", help="demo file or 'default' (the embedded demo)")
    ap.add_argument("--robot", default="franka_allegro")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--ik", action="append", default=[], metavar="KEY=JSON",
                    help="IKConfig override of the timed solver (repeatable), e.g. link_object_margin=0.002")
    a = ap.parse_args()
    import dataclasses

    from bench_args import parse_overrides

    over = parse_overrides(ap, "--ik", a.ik)

    from retarget.kinematic import IKSolver, IKTargets
    from retarget.pipeline import PipelineConfig, prepare

    if a.demo == "default":
        from spider_deploy.demos import make_default_demo

        demo = make_default_demo(0)
    else:
        from spider_deploy.formats import load_demo

        demo = load_demo(a.demo)
    prep = prepare(demo, PipelineConfig(robot=a.robot))
    ref = prep.reference
    kin = prep.kin
    from retarget.kinematic import ObjectProxy
    from spider_deploy.mesh import convex_decomposition

    proxy = ObjectProxy.from_pieces(convex_decomposition(demo.object_vertices, demo.object_faces))
    tg = IKTargets(palm=ref.palm_target, tips=ref.tip_target, contact=ref.contact_blend,
                   table_height=float(prep.demo_robot.table_height), object_pose=ref.object_pose)
    solver = IKSolver(kin, dataclasses.replace(PipelineConfig().ik, **over), object_proxy=proxy)
    best_all = best_warm = cpu_all = cpu_warm = np.inf
    iters = None
    for _ in range(a.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = solver.solve(tg)
        t_all, c_all = time.perf_counter() - t0, time.process_time() - c0
        # warm frames alone: start from the solution of frame 0
        q = res.q[0]
        t0, c0 = time.perf_counter(), time.process_time()
        for t in range(1, tg.n_frames):
            w = solver.weights(tg.contact[t])
            q, _ = solver.solve_frame(q, tg.palm[t], tg.tips[t], *w, tg.table_height, q, tg.object_pose[t],
                                      solver.cfg.iterations)
        t_warm, c_warm = time.perf_counter() - t0, time.process_time() - c0
        best_all, best_warm = min(best_all, t_all), min(best_warm, t_warm)
        cpu_all, cpu_warm = min(cpu_all, c_all), min(cpu_warm, c_warm)
        iters = res.iterations
    n = tg.n_frames
    print(f"demo {demo.object_name}: {n} frames on the 100 Hz clock, robot {a.robot}")
    print(f"  whole sequence (incl. frame 0 cold start, {iters[0]} iterations): {n / best_all:6.0f} frames/s wall, "
          f"{n / cpu_all:6.0f} per CPU-second")
    print(f"  warm-started frames ({iters[1:].mean():.1f} iterations each):         {(n - 1) / best_warm:6.0f} frames/s wall, "
          f"{(n - 1) / cpu_warm:6.0f} per CPU-second")
    print(f"  palm error mean {res.palm_pos_err.mean() * 1000:.1f} mm / {res.palm_rot_err.mean():.3f} rad, "
          f"fingertip error mean {res.tip_err.mean() * 1000:.1f} mm")


if __name__ == "__main__":
    main()
