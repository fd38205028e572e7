"""Which of a perturbed twin's differences stops the plan? One factor at a time.

``spider-deploy dry-run EP --perturb K`` draws K twins that differ from the nominal one in
everything at once (object mass, friction, hand servo gain, arm stiffness, gear friction,
the object's start offset and turn, the hand's latency: :mod:`hardware.perturb`). This
replays each of those K draws again with only one group of its values kept (the others at
the nominal twin's), so a stop can be put on the factor that causes it::

    python benchmarks/perturb_factors.py EPISODE.npz [--k 5] [--seed 0] [--only offset,latency]
        [--hand-bound RAD]

One line per twin: the full draw, then each factor alone — ``ok`` (completed) or ``STOP``
with the stop reason, the peak hand tracking error (the streamer's monitor bound is
0.4 rad) and the object's final error against the plan. ``--hand-bound`` plays with
another bound of that monitor (a look at what the monitor prevents, not a setting; ``--only
""`` for the full draws alone). Lockstep dry-runs on the MuJoCo twin, one per cell.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

GROUPS = {
    "mass": ("object_mass_scale",),
    "friction": ("friction_scale",),
    "servo": ("hand_servo_scale",),
    "arm": ("arm_stiffness_scale",),
    "gear": ("hand_gear_friction_scale",),
    "offset": ("object_offset_xy_m", "object_yaw_rad"),
    "latency": ("hand_latency_s",),
}
NOMINAL = dict(object_mass_scale=1.0, friction_scale=1.0, hand_servo_scale=1.0, arm_stiffness_scale=1.0,
               hand_gear_friction_scale=1.0, object_offset_xy_m=(0.0, 0.0), object_yaw_rad=0.0, hand_latency_s=0.0)


def only(p, group: str):
    """Draw ``p`` with every value outside ``group`` set to the nominal twin's."""
    keep = GROUPS[group]
    return dataclasses.replace(p, **{k: v for k, v in NOMINAL.items() if k not in keep})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episode")
    ap.add_argument("--k", type=int, default=5, help="twins (as dry-run --perturb K; default 5)")
    ap.add_argument("--seed", type=int, default=0, help="their seed (as --perturb-seed; default 0)")
    ap.add_argument("--only", default=",".join(GROUPS), help=f"factor groups, comma separated (of {list(GROUPS)})")
    ap.add_argument("--hand-bound", type=float, default=None, metavar="RAD",
                    help="the hand tracking monitor's bound (default: the streamer's, 0.4 rad)")
    ap.add_argument("--json", default=None, help="also write the cells as JSON")
    args = ap.parse_args(argv)
    groups = [g for g in args.only.split(",") if g]
    bad = sorted(set(groups) - set(GROUPS))
    if bad:
        ap.error(f"--only {bad}: unknown; valid: {list(GROUPS)}")

    from hardware.perturb import PerturbationDistribution, perturbed_twin, sample_perturbations
    from hardware.session import dry_run
    from hardware.stream_types import StreamConfig
    from spider_deploy.formats.episode import load_episode

    config = None if args.hand_bound is None else StreamConfig(hand_track_err_max_rad=args.hand_bound)

    ep = load_episode(args.episode)
    rows = []
    for p in sample_perturbations(PerturbationDistribution(), args.k, args.seed):
        cells = {}
        for g in ["all", *groups]:
            q = p if g == "all" else only(p, g)
            model, dyn, pose = perturbed_twin(ep, q)
            res = dry_run(ep, log_path=None, config=config, dynamics=dyn, model=model, object_start_pose=pose)
            s = res.stream
            cells[g] = {"completed": bool(s.completed), "stop_reason": s.stop_reason,
                        "hand_track_err_max_rad": float(s.hand_track_err_max_rad),
                        "object_pos_err_final_m": res.object_pos_err_final_m}
        rows.append({"twin": p.to_dict(), "cells": cells})
        print(f"twin {p.index}: " + " | ".join(
            f"{g} {'ok' if c['completed'] else 'STOP ' + str(c['stop_reason'])} {c['hand_track_err_max_rad']:.2f} rad"
            f" obj {100 * c['object_pos_err_final_m']:.1f} cm"
            for g, c in cells.items()), flush=True)
    for g in ["all", *groups]:
        n = sum(1 for r in rows if not r["cells"][g]["completed"])
        print(f"{g:9s} stops {n} of {len(rows)}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"episode": args.episode, "k": args.k, "seed": args.seed, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
