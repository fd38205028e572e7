"""What does the optimizer's commit filter do to a plan that it would otherwise keep?

Every tick the optimizer commits goes through ``PhysicsInputs.commit_filter``: the table
clearance (fingers, the flange and the arm links lifted above the table), the smoothing
within the limits that continues the executed controls, the clearance again. The IK-only
replay (``benchmarks/servo_lag.py``) plays the reference without it. Per demo, after
preparing it as ``retarget`` does (placement, contacts, retiming, IK), no optimizer run:

* the reference's clearance: the share of rows with an arm link, the flange or a finger
  geom under its clearance, the deepest of each [cm], and the largest change the
  clearance's projection makes on the arm's and the hand's joints [rad];
* the IK-only replay of the reference and of the arm's servo feed-forward
  (``FeedforwardConfig`` with ``max_offset_hand=0``), each as it is and committed tick by
  tick through the filter, as the optimizer would commit them if it kept its incoming plan
  every tick; the feed-forward also through the smoothing only and the clearance only.
  Figures: object position error mean / final [cm], rotation mean [rad], lift ratio,
  contact share (as ``servo_lag.py``).

::

    python benchmarks/commit_filter.py DEMO_OR_FOLDER ... [--default] [--ff KEY=JSON ...] [--ik KEY=JSON ...]
        [--json OUT]

``--ik`` overrides an ``IKConfig`` field (as ``retarget --set ik.KEY=JSON``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import numpy as np

PARTS = ("both", "smoothing", "clearance")


def committed(prep, ctrl: np.ndarray, opt_cfg, part: str = "both", inputs=None) -> np.ndarray:
    """``ctrl`` (rows, nu) committed tick by tick through the commit filter (``part``: the
    whole filter, its smoothing or its clearance), the incoming plan kept every tick: the
    plan is the last commit's tail plus the next tick of ``ctrl``, as in the optimizer.
    ``inputs``: the prepared demo's ``PhysicsInputs`` (made here when None)."""
    from retarget.optimizer import _HISTORY_ROWS, smooth_commit
    from retarget.physics_stage import PhysicsInputs

    if part not in PARTS:
        raise ValueError(f"part {part!r} not in {PARTS}")
    p = prep.problem
    inputs = PhysicsInputs.from_prepared(prep) if inputs is None else inputs
    if part == "both":
        f = inputs.commit_filter(p, opt_cfg)
    elif part == "smoothing":
        def f(executed, plan):
            return smooth_commit(executed, plan, p.dt, opt_cfg, inputs.control_limits)
    else:
        clr = inputs.clearance(p.model, p.tip_site_names)

        def f(executed, plan):
            return clr.project(plan)[0]
    lo, hi = p.ctrl_range
    H, T = opt_cfg.horizon_steps(p.dt), opt_cfg.tick_steps(p.dt)

    def rows(a: int, b: int) -> np.ndarray:
        return ctrl[np.minimum(np.arange(a, b), len(ctrl) - 1)]

    executed = np.asarray(p.initial_state.ctrl_history, float)[-1:].copy()
    plan, out = rows(0, H).copy(), []
    for tick in range(-(-p.n_steps // T)):
        s, h = tick * T, min(T, p.n_steps - tick * T)
        best = np.asarray(f(executed, np.clip(plan, lo, hi)), float)
        executed = np.concatenate([executed, best[:h]])[-_HISTORY_ROWS:]
        out.append(best[:h])
        plan = np.clip(np.concatenate([best[T:], rows(s + H, s + H + T)])[:H], lo, hi)
    c = np.concatenate(out)
    return np.concatenate([c, c[-1:]])


def clearance_rows(prep, inputs) -> dict:
    """The reference's clearance figures (module docstring); ``inputs``: its ``PhysicsInputs``."""
    p = prep.problem
    clr = inputs.clearance(p.model, p.tip_site_names)
    c = p.ctrl_ref
    gaps = {"arm_link": np.array([clr.link_gap(q) for q in c]), "flange": np.array([clr.arm_site_gap(q) for q in c]),
            "finger": np.array([clr.lowest(q) for q in c])}
    proj, n = clr.project(c)
    hand = set(inputs.hand_joint_names)
    cols = {"arm": [i for i, nm in enumerate(inputs.control_names) if nm not in hand],
            "hand": [i for i, nm in enumerate(inputs.control_names) if nm in hand]}
    d = np.abs(proj - c)
    out = {f"{k}_rows_low": float(np.mean(g < -1e-5)) for k, g in gaps.items()}
    out.update({f"{k}_deepest_m": float(min(0.0, g.min())) for k, g in gaps.items()})
    out.update({f"{k}_change_max_rad": float(d[:, v].max()) if v else 0.0 for k, v in cols.items()})
    out["rows_projected"] = int(n)
    return out


def _fmt(r: dict) -> str:
    lift = "-" if r["lift_ratio"] is None else f"{r['lift_ratio']:.2f}"
    share = "-" if r["contact_share"] is None else f"{r['contact_share']:.2f}"
    return f"{r['pos_mean_m'] * 100:.1f} / {r['pos_final_m'] * 100:.1f}, {r['rot_mean_rad']:.2f}, {lift}, {share}"


def main(argv=None) -> int:
    from bench_args import load_demos, parse_overrides
    from servo_lag import play

    from retarget.config import FeedforwardConfig
    from retarget.optimizer import feedforward_controls
    from retarget.physics_stage import PhysicsInputs
    from retarget.pipeline import PipelineConfig, prepare

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("demos", nargs="*", help="demo files or folders of them")
    ap.add_argument("--default", action="store_true", help="the embedded default demo too")
    ap.add_argument("--ff", action="append", default=[], metavar="KEY=JSON",
                    help="FeedforwardConfig override (repeatable; default: the arm only, max_offset_hand=0)")
    ap.add_argument("--ik", action="append", default=[], metavar="KEY=JSON", help="IKConfig override (repeatable)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    ik = parse_overrides(ap, "--ik", args.ik)
    ffc = FeedforwardConfig(**{"enabled": True, "max_offset_hand": 0.0, **parse_overrides(ap, "--ff", args.ff)})
    demos = load_demos(args.demos, args.default)
    if not demos:
        ap.error("no demos")
    cfg = PipelineConfig()
    if ik:
        try:
            cfg = dataclasses.replace(cfg, ik=dataclasses.replace(cfg.ik, **ik))
        except TypeError as err:
            ap.error(f"--ik: {err}")
    opt_cfg = cfg.optimizer_config()
    print("| demo | rows too low: arm link / flange / finger (deepest cm) | projection's largest change arm / hand rad "
          "| reference | through the filter | feed-forward | through the filter | smoothing only | clearance only |")
    print("|---" * 9 + "|")
    out = {}
    for name, demo in demos:
        prep = prepare(demo, cfg)
        p = prep.problem
        inputs = PhysicsInputs.from_prepared(prep)
        clr = clearance_rows(prep, inputs)
        ff = feedforward_controls(p, ffc)
        plays = {"reference": play(prep, p.ctrl_ref),
                 "reference_filtered": play(prep, committed(prep, p.ctrl_ref, opt_cfg, inputs=inputs)),
                 "feedforward": play(prep, ff)}
        for part in PARTS:
            plays[f"feedforward_{part}"] = play(prep, committed(prep, ff, opt_cfg, part, inputs))
        out[name] = {"clearance": clr, **{k: {kk: vv for kk, vv in r.items() if not kk.startswith("_")}
                                          for k, r in plays.items()}}
        low = " / ".join(f"{clr[f'{k}_rows_low'] * 100:.1f} % ({clr[f'{k}_deepest_m'] * 100:.1f})"
                         for k in ("arm_link", "flange", "finger"))
        print(f"| {name} | {low} | {clr['arm_change_max_rad']:.3f} / {clr['hand_change_max_rad']:.3f} | "
              + " | ".join(_fmt(plays[k]) for k in ("reference", "reference_filtered", "feedforward", "feedforward_both",
                                                     "feedforward_smoothing", "feedforward_clearance")) + " |", flush=True)
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps({"feedforward": dataclasses.asdict(ffc), "ik": ik, "demos": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
