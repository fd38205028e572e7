"""Does the kinematic reference reach the object where the demo touches it? Where does the
limit smoothing move it?

Prepares a demo as ``retarget`` does (placement, contacts, retiming, IK) and reports, no
physics involved:

* every 0.1 s of the reference, with the object at its demo pose: the demo's contact flags
  (index, middle, ring, thumb), each fingertip link's signed distance to the object [cm]
  (negative: inside) and the three closest other robot links;
* with ``--window T0 T1``: per joint, the largest difference between the reference and the
  same IK without the limit smoothing in that window, the per-frame solution's fastest
  joints there, and ``--joints`` sampled every 25 ms (raw and smoothed).

::

    python benchmarks/reference_check.py DEMO [--duration S] [--ik KEY=JSON ...] [--raw]
        [--window T0 T1 [--joints panda_joint5,index_j1]]

``--ik`` overrides an ``IKConfig`` field (as ``retarget --set ik.KEY=JSON``); ``--raw``
prints the distances of the IK solution without the limit smoothing.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def _pipeline(demo, duration, ik):
    from retarget.kinematic import IKConfig
    from retarget.pipeline import PipelineConfig, prepare

    return prepare(demo, PipelineConfig(duration=duration, ik=IKConfig(**ik)))


def distances(prep) -> None:
    """The contact flags and the hand links' signed distances to the object along the reference."""
    import mujoco

    p = prep.problem
    m = p.model
    d = mujoco.MjData(m)
    ob = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, p.object_body_name)
    collide = (m.geom_contype | m.geom_conaffinity) != 0
    obj_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == ob and collide[g]]
    robot_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] not in (0, ob) and collide[g]]
    fromto = np.zeros(6)
    step = max(1, round(0.1 / p.dt))
    for t in range(0, p.qpos_robot_ref.shape[0], step):
        d.qpos[p.qpos_adr] = p.qpos_robot_ref[t]
        d.qpos[p.object_qpos_adr:p.object_qpos_adr + 7] = p.object_ref[t]
        mujoco.mj_forward(m, d)
        best: dict[str, float] = {}
        for g in robot_geoms:
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g]))
            dist = min(mujoco.mj_geomDistance(m, d, g, og, 0.1, fromto) for og in obj_geoms)
            best[name] = min(dist, best.get(name, np.inf))
        tips = " ".join(f"{f[0]}:{100 * best.get(f + '_distal', 0.1):+.1f}" for f in ("index", "middle", "ring", "thumb"))
        others = sorted((kv for kv in best.items() if "distal" not in kv[0]), key=lambda kv: kv[1])[:3]
        flags = "" if p.contact_flags is None else "".join("1" if f else "0" for f in p.contact_flags[t])
        print(f"t={t * p.dt:5.2f} flags {flags} tips cm {tips} | "
              + " ".join(f"{k.replace('link', '')}:{100 * v:+.1f}" for k, v in others))


def shift(smoothed, raw, t0: float, t1: float, joints: list[str]) -> None:
    """What the limit smoothing changed in [t0, t1]: per joint, and the raw solution's speeds."""
    qa, qb = smoothed.reference.q, raw.reference.q
    names = list(smoothed.reference.joint_names)
    dt = smoothed.reference.dt
    r0, r1 = int(round(t0 / dt)), int(round(t1 / dt))
    diff = np.abs(qa[r0:r1] - qb[r0:r1]).max(axis=0)
    for j in np.argsort(-diff)[:8]:
        print(f"{names[j]:14s} max |smoothed - raw| {diff[j]:.3f} rad in {t0}-{t1} s")
    v = np.abs(np.diff(qb, axis=0))[r0:r1] / dt
    fast = np.argsort(-v.max(axis=0))[:6]
    print("raw per-frame solution, fastest joints [rad/s]:", {names[j]: round(float(v[:, j].max()), 1) for j in fast})
    k = max(1, round(0.025 / dt))
    for jn in joints:
        j = names.index(jn)
        print(f"{jn} raw every 25 ms", np.round(qb[r0:r1:k, j], 2).tolist())
        print(f"{jn} smoothed        ", np.round(qa[r0:r1:k, j], 2).tolist())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo")
    ap.add_argument("--duration", type=float, default=None, help="only the first S seconds of the demo")
    ap.add_argument("--ik", action="append", default=[], metavar="KEY=JSON", help="IKConfig override (repeatable)")
    ap.add_argument("--raw", action="store_true", help="distances of the IK without the limit smoothing")
    ap.add_argument("--window", type=float, nargs=2, default=None, metavar=("T0", "T1"))
    ap.add_argument("--joints", default="", help="with --window: joints to print, comma separated")
    args = ap.parse_args(argv)
    ik = {}
    for it in args.ik:
        key, sep, val = it.partition("=")
        if not sep:
            ap.error(f"--ik {it!r}: expected KEY=JSON")
        ik[key] = json.loads(val)

    from spider_deploy.formats.demo import load_demo

    demo = load_demo(args.demo)
    smoothed = _pipeline(demo, args.duration, ik)
    raw = _pipeline(demo, args.duration, {**ik, "limit_fraction": 0.0}) if args.raw or args.window else None
    print(f"tips {smoothed.problem.tip_site_names}; reference {'without' if args.raw else 'with'} the limit smoothing")
    distances(raw if args.raw else smoothed)
    if args.window:
        shift(smoothed, raw, args.window[0], args.window[1], [j for j in args.joints.split(",") if j])
    return 0


if __name__ == "__main__":
    sys.exit(main())
