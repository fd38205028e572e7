"""Does the kinematic reference reach the object where the demo touches it? Where does the
limit smoothing move it?

Prepares a demo as ``retarget`` does (placement, contacts, retiming, IK) and reports, no
physics involved:

* every 0.1 s of the reference, with the object at its demo pose: the demo's contact flags
  (index, middle, ring, thumb), each fingertip link's signed distance to the object [cm]
  (negative: inside) and the three closest other robot links;
* with ``--summary`` (one or more demos, or a folder of them): per demo, the deepest
  penetration of the robot's links other than the fingertip pads into the object and into
  the table along the reference (every 20 ms) and how long some link is more than 2 mm
  inside the object, the deepest before the demo's first contact (the approach) and of the
  palm, the pads' mean distance to the object where the demo flags contact;
* with ``--window T0 T1``: per joint, the largest difference between the reference and the
  same IK without the limit smoothing in that window, the per-frame solution's fastest
  joints there, and ``--joints`` sampled every 25 ms (raw and smoothed).

::

    python benchmarks/reference_check.py DEMO [--duration S] [--ik KEY=JSON ...] [--raw]
        [--window T0 T1 [--joints panda_joint5,index_j1]]
    python benchmarks/reference_check.py --summary DEMO_OR_FOLDER ... [--default] [--ik KEY=JSON ...]

``--ik`` overrides an ``IKConfig`` field (as ``retarget --set ik.KEY=JSON``), ``--retime`` a
``RetimeConfig`` field; ``--raw``
prints the distances of the IK solution without the limit smoothing.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

_RETIME: dict = {}


def _pipeline(demo, duration, ik):
    from retarget.kinematic import IKConfig
    from retarget.pipeline import PipelineConfig, prepare
    from retarget.retime import RetimeConfig

    return prepare(demo, PipelineConfig(duration=duration, ik=IKConfig(**ik), retime=RetimeConfig(**_RETIME)))


def _geoms(problem) -> tuple[list[int], list[int], list[int]]:
    """The colliding geoms of the object, of the world body (table) and of the robot."""
    import mujoco

    m = problem.model
    ob = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, problem.object_body_name)
    collide = (m.geom_contype | m.geom_conaffinity) != 0
    body = m.geom_bodyid
    return ([g for g in range(m.ngeom) if body[g] == ob and collide[g]],
            [g for g in range(m.ngeom) if body[g] == 0 and collide[g]],
            [g for g in range(m.ngeom) if body[g] not in (0, ob) and collide[g]])


def distances(prep) -> None:
    """The contact flags and the hand links' signed distances to the object along the reference."""
    import mujoco

    p = prep.problem
    m = p.model
    d = mujoco.MjData(m)
    obj_geoms, _table, robot_geoms = _geoms(p)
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


def summary(prep, every_s: float = 0.02) -> dict:
    """Penetrations of the reference (see the module docstring), one dict per demo."""
    import mujoco

    p = prep.problem
    m = p.model
    d = mujoco.MjData(m)
    obj_geoms, table, robot = _geoms(p)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in robot]
    pads = [g for g, n in zip(robot, names, strict=True) if n.endswith("_tip_pad")]
    links = [g for g in robot if g not in pads]
    fromto = np.zeros(6)
    step = max(1, round(every_s / p.dt))
    deep_obj, deep_tab, inside_n, pad_d = 0.0, 0.0, 0, []
    worst, worst_tab = "", ""
    deep_app, deep_palm = 0.0, 0.0
    palm = [g for g, n in zip(robot, names, strict=True) if n.startswith("palm")]
    frames = range(0, p.qpos_robot_ref.shape[0], step)
    for t in frames:
        d.qpos[p.qpos_adr] = p.qpos_robot_ref[t]
        d.qpos[p.object_qpos_adr:p.object_qpos_adr + 7] = p.object_ref[t]
        mujoco.mj_forward(m, d)
        dmin = np.inf
        for g in links:
            dist = min(mujoco.mj_geomDistance(m, d, g, og, 0.05, fromto) for og in obj_geoms)
            if dist < dmin:
                dmin = dist
                if -dist > deep_obj:
                    worst = f"{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)} t={t * p.dt:.2f}"
            for tg in table:
                dt_ = -mujoco.mj_geomDistance(m, d, g, tg, 0.05, fromto)
                if dt_ > deep_tab:
                    deep_tab = dt_
                    worst_tab = f"{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)} t={t * p.dt:.2f}"
        deep_obj = max(deep_obj, -dmin)
        if p.contact_flags is not None and not p.contact_flags[: t + 1].any():
            deep_app = max(deep_app, -dmin)  # before the demo's first contact: the approach
        if palm:
            deep_palm = max(deep_palm, -min(mujoco.mj_geomDistance(m, d, g, og, 0.05, fromto)
                                            for g in palm for og in obj_geoms))
        inside_n += int(dmin < -0.002)
        if p.contact_flags is not None:
            for k, g in enumerate(pads):
                if k < p.contact_flags.shape[1] and p.contact_flags[t, k]:
                    pad_d.append(min(mujoco.mj_geomDistance(m, d, g, og, 0.1, fromto) for og in obj_geoms))
    return {"link_in_object_cm": 100 * deep_obj, "worst": worst, "link_inside_s": inside_n * step * p.dt,
            "link_in_table_cm": 100 * deep_tab, "worst_table": worst_tab,
            "approach_in_object_cm": 100 * deep_app, "palm_in_object_cm": 100 * deep_palm,
            "pad_contact_gap_cm": 100 * float(np.mean(pad_d)) if pad_d else float("nan")}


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
    ap.add_argument("demo", nargs="*", help="demo file (with --summary: files or folders)")
    ap.add_argument("--summary", action="store_true", help="penetrations of the reference, per demo")
    ap.add_argument("--default", action="store_true", help="with --summary: also the embedded default demo")
    ap.add_argument("--duration", type=float, default=None, help="only the first S seconds of the demo")
    ap.add_argument("--ik", action="append", default=[], metavar="KEY=JSON", help="IKConfig override (repeatable)")
    ap.add_argument("--retime", action="append", default=[], metavar="KEY=JSON",
                    help="RetimeConfig override (repeatable)")
    ap.add_argument("--raw", action="store_true", help="distances of the IK without the limit smoothing")
    ap.add_argument("--window", type=float, nargs=2, default=None, metavar=("T0", "T1"))
    ap.add_argument("--joints", default="", help="with --window: joints to print, comma separated")
    args = ap.parse_args(argv)
    from bench_args import load_demos, parse_overrides

    ik = parse_overrides(ap, "--ik", args.ik)
    _RETIME.update(parse_overrides(ap, "--retime", args.retime))

    from spider_deploy.formats.demo import load_demo

    if args.summary:
        rows = load_demos(args.demo, args.default)
        print("| demo | link in object cm (worst) | link > 2 mm inside s | before contact cm | palm cm "
              "| link in table cm (worst) | pad gap at contact cm |")
        print("|---|---|---|---|---|---|---|")
        tot = []
        for name, demo in rows:
            r = summary(_pipeline(demo, args.duration, ik))
            tot.append(r)
            print(f"| {name} | {r['link_in_object_cm']:.2f} ({r['worst']}) | {r['link_inside_s']:.2f} | "
                  f"{r['approach_in_object_cm']:.2f} | {r['palm_in_object_cm']:.2f} | "
                  f"{r['link_in_table_cm']:.2f} ({r['worst_table']}) | {r['pad_contact_gap_cm']:.2f} |", flush=True)
        print(f"| mean | {np.mean([r['link_in_object_cm'] for r in tot]):.2f} | "
              f"{np.mean([r['link_inside_s'] for r in tot]):.2f} | {np.mean([r['approach_in_object_cm'] for r in tot]):.2f} | "
              f"{np.mean([r['palm_in_object_cm'] for r in tot]):.2f} | {np.mean([r['link_in_table_cm'] for r in tot]):.2f} | "
              f"{np.nanmean([r['pad_contact_gap_cm'] for r in tot]):.2f} |")
        return 0
    if len(args.demo) != 1:
        ap.error("one demo (several only with --summary)")
    demo = load_demo(args.demo[0])
    smoothed = _pipeline(demo, args.duration, ik)
    raw = _pipeline(demo, args.duration, {**ik, "limit_fraction": 0.0}) if args.raw or args.window else None
    print(f"tips {smoothed.problem.tip_site_names}; reference {'without' if args.raw else 'with'} the limit smoothing")
    distances(raw if args.raw else smoothed)
    if args.window:
        shift(smoothed, raw, args.window[0], args.window[1], [j for j in args.joints.split(",") if j])
    return 0


if __name__ == "__main__":
    sys.exit(main())
