"""Ablation of the retargeting method on the available demos.

Usage::

    python benchmarks/ablation.py [--demos default ../shared/demos/dexmv_mustard.npz]
                                  [--preset cpu] [--seeds 0 1 2] [--duration S] [--json OUT.json]

Variants (each the full pipeline; the placement is searched once per demo and reused):

* ``ik_only``: the kinematic reference executed open loop (no optimization);
* ``sampling``: sampling MPC without annealing (noise scale constant over iterations),
  no contact guidance, nominal world only;
* ``annealing``: + annealed noise (the preset's schedule);
* ``guidance``: + virtual contact guidance (the curriculum);
* ``variations``: + dynamics variations (at least 2 worlds, worst case);
* ``full``: the preset exactly as configured, plus the pipeline's refinement of the first
  divergent stretch, which runs WITH contact guidance (what ``spider-deploy retarget`` runs);
* ``full_unguided_refine``: the same, the refinement without guidance (``refine_guidance
  = 0``): the guidance ablation of the shipped pipeline.

Prints, per demo, seed and variant: SPIDER / strict success, object position error mean /
final [cm], rotation error mean [rad], lift ratio and wall time, and with several seeds a
summary per variant (strict successes of the seeds, mean errors); ``--json`` also writes
them (``{demo: {variant: [one record per seed]}}``).
Demos that are not found are skipped with a note.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time


def _variants(preset: str) -> dict[str, dict]:
    from retarget.config import preset as get

    base = get(preset)
    n_var = max(2, base.variations.n_variations)
    off = {"enabled": False}
    on = {"enabled": True}
    one = {"n_variations": 1}
    return {
        "ik_only": {"optimize": False},
        "sampling": {"optimizer_overrides": {"noise": {"final_scale": 1.0}, "guidance": off, "variations": one},
                     "refine": False},
        "annealing": {"optimizer_overrides": {"guidance": off, "variations": one}, "refine": False},
        "guidance": {"optimizer_overrides": {"guidance": on, "variations": one}, "refine": False},
        "variations": {"optimizer_overrides": {"guidance": on, "variations": {"n_variations": n_var}},
                       "refine": False},
        "full": {},  # the preset as it is, with the pipeline's refinement (guided)
        "full_unguided_refine": {"refine_guidance": 0.0},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demos", nargs="+", default=["default", "../shared/demos/dexmv_mustard.npz"])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="optimizer seeds (each variant runs each)")
    ap.add_argument("--duration", type=float, default=None, help="only the first seconds of each demo")
    ap.add_argument("--variants", nargs="+", default=None, help="subset of the variants")
    ap.add_argument("--json", type=pathlib.Path, default=None)
    a = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    from retarget.pipeline import PipelineConfig, retarget
    from spider_deploy.config import from_dict

    variants = _variants(a.preset)
    if a.variants:
        unknown = sorted(set(a.variants) - set(variants))
        if unknown:
            print(f"unknown variant(s) {unknown}; valid: {list(variants)}", file=sys.stderr)
            return 2
        variants = {k: v for k, v in variants.items() if k in a.variants}
    console = Console()
    results: dict[str, dict[str, dict]] = {}
    for spec in a.demos:
        if spec == "default":
            from spider_deploy.demos import make_default_demo

            demo, name = make_default_demo(0), "default"
        else:
            p = pathlib.Path(spec)
            if not p.is_file():
                console.print(f"[yellow]skipped {spec}: file not found[/yellow]")
                continue
            from spider_deploy.formats import load_demo

            demo, name = load_demo(p), p.stem
        placement = None
        results[name] = {v: [] for v in variants}
        for seed in a.seeds:
            for vname, over in variants.items():
                data = {"preset": a.preset, "seed": seed, **over}
                if a.duration is not None:
                    data["duration"] = a.duration
                cfg = from_dict(PipelineConfig, data)
                t0 = time.perf_counter()
                out = retarget(demo, cfg, placement=placement)
                placement = out.prepared.placement
                r = out.report
                rec = {
                    "seed": seed, "success_spider": r["success_spider"], "success_strict": r["success_strict"],
                    "pos_err_mean_m": r["object_pos_err_mean_m"], "pos_err_final_m": r["object_pos_err_final_m"],
                    "rot_err_mean_rad": r["object_rot_err_mean_rad"], "lift_ratio": r["lift_ratio"],
                    "refinement_kept": bool(r.get("refinement", {}).get("kept", False)),
                    "wall_s": time.perf_counter() - t0,
                }
                results[name][vname].append(rec)
                console.print(f"{name} / seed {seed} / {vname}: {rec}")

    def f(v, scale=1.0, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v * scale)

    for name, rows in results.items():
        t = Table(title=f"ablation: {name} (preset {a.preset})")
        for c in ("variant", "seed", "SPIDER", "strict", "pos mean [cm]", "pos final [cm]", "rot mean [rad]", "lift",
                  "refined", "wall [s]"):
            t.add_column(c, justify="right" if c != "variant" else "left")
        for vname, recs in rows.items():
            for m in recs:
                t.add_row(vname, str(m["seed"]), "yes" if m["success_spider"] else "no",
                          "yes" if m["success_strict"] else "no", f(m["pos_err_mean_m"], 100),
                          f(m["pos_err_final_m"], 100), f(m["rot_err_mean_rad"]), f(m["lift_ratio"]),
                          "kept" if m["refinement_kept"] else "-", f(m["wall_s"], 1, "{:.0f}"))
        console.print(t)
        if len(a.seeds) > 1:
            t = Table(title=f"ablation summary: {name} ({len(a.seeds)} seeds)")
            for c in ("variant", "strict", "SPIDER", "pos mean [cm]", "rot mean [rad]", "lift"):
                t.add_column(c, justify="right" if c != "variant" else "left")
            for vname, recs in rows.items():
                def mean(k, recs=recs):
                    return sum((m[k] or 0.0) for m in recs) / len(recs)

                t.add_row(vname, f"{sum(m['success_strict'] for m in recs)}/{len(recs)}",
                          f"{sum(m['success_spider'] for m in recs)}/{len(recs)}", f(mean("pos_err_mean_m"), 100),
                          f(mean("rot_err_mean_rad")), f(mean("lift_ratio")))
            console.print(t)
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
