"""How much does the optimizer's commit filter cost the plan it commits, tick by tick?

Every tick the optimizer scores its samples, picks the plan to commit, and then passes it
through ``PhysicsInputs.commit_filter`` (table clearance, smoothing within the limits,
clearance again) before the nominal world executes it: what is executed was not scored.
This runs the first pass of the optimizer (no refinement, the CPU backend) on a prepared
demo and, at every tick, rolls the chosen plan out before and after the filter in the
tick's worlds (one extra rollout per tick: the sample slots hold the filtered plan, then
the unfiltered one). Figures per tick: the aggregated score (CVaR / worst over the
worlds, as the optimizer ranks) of both, their ratio, and the largest change the filter
makes on the executed rows [rad]. The extra rollouts draw no random numbers: the plan is
the one the optimizer makes without them.

::

    python benchmarks/filter_gap.py DEMO [--seed S] [--preset P] [--duration S] [--set KEY=JSON ...]
        [--threads N] [--json OUT]

``--set`` overrides a ``PipelineConfig`` field as ``spider-deploy retarget --set`` does.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np


def measure(prep, opt_cfg, threads: int | None = None) -> dict:
    """The first optimizer pass on ``prep`` (:func:`retarget.pipeline.prepare`) with the
    commit filter measured every tick (module docstring). Returns ``ticks`` (one dict per
    tick: ``start_s``, ``raw``, ``filtered``, ``ratio``, ``change_exec``), ``wall_s`` and the
    optimizer's ``result``."""
    from retarget.backends import make_backend
    from retarget.optimizer import optimize
    from retarget.physics_stage import PhysicsInputs
    from retarget.robust import aggregate
    from spider_deploy.config import replace

    p = prep.problem
    if threads is not None:
        opt_cfg = replace(opt_cfg, n_threads=threads)
    inputs = PhysicsInputs.from_prepared(prep)
    commit = inputs.commit_filter(p, opt_cfg)
    T = opt_cfg.tick_steps(p.dt)
    rows: list[dict] = []
    t0 = time.perf_counter()
    with make_backend("cpu", p, opt_cfg) as be:
        S = be.n_samples
        dtype = getattr(be, "control_dtype", np.float64)

        def measured(executed: np.ndarray, plan: np.ndarray) -> np.ndarray:
            out = np.asarray(commit(executed, plan), dtype=float)
            U = np.repeat(np.asarray(plan, float)[None], S, axis=0)
            U[0] = out
            res = be.rollout(U.astype(dtype), guidance_scale=0.0)
            sc = aggregate(res.costs, opt_cfg.variations)
            raw, filt = float(sc[1]), float(sc[0])
            rows.append({"start_s": round(len(rows) * T * p.dt, 4), "raw": raw, "filtered": filt,
                         "ratio": filt / raw if raw > 0 else float("nan"),
                         "change_exec": float(np.abs(out[:T] - np.asarray(plan)[:T]).max())})
            return out

        result = optimize(p, opt_cfg, backend=be, commit_filter=measured)
    return {"ticks": rows, "n_ticks": len(result.ticks), "wall_s": time.perf_counter() - t0, "result": result}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("demo", help="a demo file, or 'default'")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--duration", type=float, default=None, help="only the first seconds of the demo")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="PipelineConfig override")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    from retarget.files import _config, load_demo_arg
    from retarget.pipeline import prepare
    from spider_deploy.commands.retarget import _overrides  # `retarget --set`'s own parsing

    over = _overrides(args.set)
    if args.duration is not None:
        over["duration"] = args.duration
    cfg = _config("franka_allegro", "cpu", args.preset, args.seed, over)
    prep = prepare(load_demo_arg(args.demo, args.seed), cfg)
    out = measure(prep, cfg.optimizer_config(), args.threads)
    print(f"{'tick start s':>12} {'score':>8} {'filtered':>9} {'ratio':>6} {'change rad':>10}")
    for r in out["ticks"]:
        print(f"{r['start_s']:12.2f} {r['raw']:8.4f} {r['filtered']:9.4f} {r['ratio']:6.3f} {r['change_exec']:10.3f}")
    ratio = np.array([r["ratio"] for r in out["ticks"]])
    print(f"{len(ratio)} ticks: filtered worse by > 10 % on {int(np.sum(ratio > 1.1))}, median ratio "
          f"{np.nanmedian(ratio):.3f}, max {np.nanmax(ratio):.3f}; {out['wall_s']:.0f} s")
    if args.json:
        keep = {k: v for k, v in out.items() if k != "result"}
        pathlib.Path(args.json).write_text(json.dumps(dict(keep, demo=args.demo, seed=args.seed), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
