"""How far does the simulated robot trail its reference, and does that knock the object?

Prepares each demo as ``retarget`` does (placement, contacts, retiming, IK) and plays the
reference open loop in the physics scene (the IK-only baseline) twice: with the reference
joint positions as the servo targets (``ctrl_ref``, what the optimizer starts from by
default) and with the servo feed-forward of :class:`retarget.config.FeedforwardConfig`
(targets that make the position servos follow the reference in free space). Per demo:
object position error mean / final against the demo, rotation error mean, lift ratio, the
share of the demo's contact time in which the robot touches the object, success (strict /
SPIDER rule), and the fingertips' largest lag behind the reference before the demo's first
contact and the robot's first touch of the object (the approach, where the lag decides
where the hand meets the object).

With ``--trace DEMO``: every 0.1 s of one demo, the contact flags, the object's distance
from its demo pose and height, the fingertips' largest lag, their mean distance from the
object centre in the reference and in the replay, and the robot links touching the object.

::

    python benchmarks/servo_lag.py DEMO_OR_FOLDER ... [--default] [--ff KEY=JSON ...]
    python benchmarks/servo_lag.py --trace DEMO [--ff KEY=JSON ...] [--feedforward]

``--ff`` overrides a ``FeedforwardConfig`` field (e.g. ``max_offset_hand=0``: the arm only).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import mujoco
import numpy as np


def _tip_positions(problem, qpos: np.ndarray, sites: list[int]) -> np.ndarray:
    m = problem.model
    d = mujoco.MjData(m)
    out = np.empty((len(qpos), len(sites), 3))
    for t, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        out[t] = d.site_xpos[sites]
    return out


def _reference_qpos(problem, rep_qpos: np.ndarray) -> np.ndarray:
    """The replay's qpos rows with the robot and the object at their reference."""
    ref = rep_qpos.copy()
    n = len(problem.qpos_robot_ref)
    rows = np.minimum(np.arange(len(ref)), n - 1)
    ref[:, problem.qpos_adr] = problem.qpos_robot_ref[rows]
    a = problem.object_qpos_adr
    ref[:, a:a + 7] = problem.object_ref[np.minimum(rows, len(problem.object_ref) - 1)]
    return ref


def play(prep, ctrl: np.ndarray) -> dict:
    """IK-only replay of ``ctrl``; the figures of the module docstring."""
    from retarget.evaluate import check_contacts, evaluate_tracking
    from retarget.feasibility import replay
    from retarget.pipeline import robot_touches_object

    p = prep.problem
    rep = replay(p, ctrl[:-1])
    dr = prep.demo_robot
    met = evaluate_tracking(rep.times - rep.times[0], rep.object_pose, dr.times, dr.object_pose,
                            vertices=dr.object_vertices)
    touch = robot_touches_object(rep)
    met = met.with_contacts(check_contacts(p.contact_flags, touch, p.dt))
    sites = [mujoco.mj_name2id(p.model, mujoco.mjtObj.mjOBJ_SITE, s) for s in p.tip_site_names]
    flags = p.contact_flags
    first = len(rep.times)
    if flags is not None and flags.any():
        first = int(np.argmax(flags.any(axis=1)))
    if touch.any():  # a link blocked by the object lags for that reason, not the servo's
        first = min(first, int(np.argmax(touch)))
    tips = _tip_positions(p, rep.qpos[:first], sites)
    tips_ref = _tip_positions(p, _reference_qpos(p, rep.qpos[:first]), sites)
    lag = float(np.linalg.norm(tips - tips_ref, axis=2).max()) if first else 0.0
    d = met.to_dict()
    cc = d.get("contact_check") or {}
    return {"pos_mean_m": d["object_pos_err_mean_m"], "pos_final_m": d["object_pos_err_final_m"],
            "rot_mean_rad": d["object_rot_err_mean_rad"], "lift_ratio": d.get("lift_ratio"),
            "contact_share": cc.get("share"), "strict": bool(d.get("success_strict")),
            "spider": bool(d.get("success_spider")), "approach_tip_lag_max_m": lag, "_rep": rep}


def trace(prep, rep, step_s: float = 0.1) -> None:
    p = prep.problem
    m = p.model
    d = mujoco.MjData(m)
    ob = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, p.object_body_name)
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in p.tip_site_names]
    ref = _reference_qpos(p, rep.qpos)
    every = max(1, round(step_s / p.dt))
    print("t s   flags  object from demo cm  z m (demo)     tip lag max cm  tips-object cm ref / replay  touching")
    for t in range(0, len(rep.times), every):
        d.qpos[:] = ref[t]
        mujoco.mj_kinematics(m, d)
        tref, oref = d.site_xpos[sites].copy(), d.xpos[ob].copy()
        d.qpos[:] = rep.qpos[t]
        mujoco.mj_forward(m, d)
        trep, orep = d.site_xpos[sites].copy(), d.xpos[ob].copy()
        links = set()
        for c in d.contact[:d.ncon]:
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            if ob in (b1, b2):
                o = b2 if b1 == ob else b1
                if o != 0:
                    links.add(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, o))
        fl = "" if p.contact_flags is None else "".join(
            "x" if f else "." for f in p.contact_flags[min(t, len(p.contact_flags) - 1)])
        print(f"{rep.times[t]:5.2f} {fl:6s} {np.linalg.norm(orep - oref) * 100:8.1f}"
              f"            {orep[2]:.3f} ({oref[2]:.3f})  {np.linalg.norm(trep - tref, axis=1).max() * 100:8.1f}"
              f"        {np.linalg.norm(tref - oref, axis=1).mean() * 100:5.1f} / {np.linalg.norm(trep - orep, axis=1).mean() * 100:5.1f}"
              f"      {' '.join(sorted(links))}")


def _fmt(r: dict) -> str:
    ok = "strict" if r["strict"] else ("SPIDER" if r["spider"] else "no")
    return (f"{r['pos_mean_m'] * 100:5.1f} / {r['pos_final_m'] * 100:5.1f} | {r['rot_mean_rad']:.2f} | "
            f"{(r['lift_ratio'] or 0):.2f} | {(r['contact_share'] or 0):.2f} | {ok} | {r['approach_tip_lag_max_m'] * 100:.1f}")


def main(argv=None) -> int:
    from bench_args import load_demos, parse_overrides

    from retarget.config import FeedforwardConfig
    from retarget.optimizer import feedforward_controls
    from retarget.pipeline import PipelineConfig, prepare

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("demos", nargs="*", help="demo files or folders of them")
    ap.add_argument("--default", action="store_true", help="the embedded default demo too")
    ap.add_argument("--trace", metavar="DEMO", help="the time trace of one demo")
    ap.add_argument("--feedforward", action="store_true", help="with --trace: the feed-forward replay")
    ap.add_argument("--ff", action="append", default=[], metavar="KEY=JSON",
                    help="FeedforwardConfig override (repeatable)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    ff = parse_overrides(ap, "--ff", args.ff)
    ffc = FeedforwardConfig(**{"enabled": True, **ff})
    if args.trace:
        (name, demo), = load_demos([args.trace], False)
        prep = prepare(demo, PipelineConfig())
        ctrl = feedforward_controls(prep.problem, ffc) if args.feedforward else prep.problem.ctrl_ref
        r = play(prep, ctrl)
        print(f"{name}: {'feed-forward ' + json.dumps(ff) if args.feedforward else 'reference targets'}: {_fmt(r)}")
        trace(prep, r["_rep"])
        return 0
    rows = load_demos(args.demos, args.default)
    if not rows:
        ap.error("no demos")
    out = {}
    print("| demo | reference targets: pos mean / final cm | rot rad | lift | contact share | success | approach tip lag cm "
          f"| feed-forward {json.dumps(ff) if ff else ''}: pos mean / final cm | rot rad | lift | contact share | success | approach tip lag cm |")
    print("|---" * 13 + "|")
    for name, demo in rows:
        t0 = time.perf_counter()
        prep = prepare(demo, PipelineConfig())
        base = play(prep, prep.problem.ctrl_ref)
        fwd = play(prep, feedforward_controls(prep.problem, ffc))
        out[name] = {k: {kk: vv for kk, vv in r.items() if not kk.startswith("_")} for k, r in
                     (("reference", base), ("feedforward", fwd))}
        print(f"| {name} | {_fmt(base)} | {_fmt(fwd)} |", flush=True)
        out[name]["seconds"] = time.perf_counter() - t0
    for k in ("reference", "feedforward"):
        print(f"mean object error, {k}: {np.mean([v[k]['pos_mean_m'] for v in out.values()]) * 100:.1f} cm; "
              f"strict {sum(v[k]['strict'] for v in out.values())}, SPIDER {sum(v[k]['spider'] for v in out.values())} "
              f"of {len(out)}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps({"feedforward": ff, "demos": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
