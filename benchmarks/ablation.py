"""Ablation of the retargeting method on the available demos.

Usage::

    python benchmarks/ablation.py [--demos default ../shared/demos/dexmv_mustard.npz]
                                  [--preset cpu] [--seed 0] [--duration S] [--json OUT.json]

Variants (each the full pipeline; the placement is searched once per demo and reused):

* ``ik_only``: the kinematic reference executed open loop (no optimization);
* ``sampling``: sampling MPC without annealing (noise scale constant over iterations),
  no contact guidance, nominal world only;
* ``annealing``: + annealed noise (the preset's schedule);
* ``guidance``: + virtual contact guidance (the curriculum);
* ``variations``: + dynamics variations (at least 2 worlds, worst case);
* ``full``: the preset exactly as configured, plus the pipeline's refinement of the first
  divergent stretch (what ``spider-deploy retarget`` runs).

Prints, per demo and variant: SPIDER / strict success, object position error mean / final
[cm], rotation error mean [rad], lift ratio and wall time; ``--json`` also writes them.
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
        "full": {},  # the preset as it is, with the pipeline's refinement
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demos", nargs="+", default=["default", "../shared/demos/dexmv_mustard.npz"])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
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

            demo, name = make_default_demo(a.seed), "default"
        else:
            p = pathlib.Path(spec)
            if not p.is_file():
                console.print(f"[yellow]skipped {spec}: file not found[/yellow]")
                continue
            from spider_deploy.formats import load_demo

            demo, name = load_demo(p), p.stem
        placement = None
        results[name] = {}
        for vname, over in variants.items():
            data = {"preset": a.preset, "seed": a.seed, **over}
            if a.duration is not None:
                data["duration"] = a.duration
            cfg = from_dict(PipelineConfig, data)
            t0 = time.perf_counter()
            out = retarget(demo, cfg, placement=placement)
            placement = out.prepared.placement
            r = out.report
            results[name][vname] = {
                "success_spider": r["success_spider"], "success_strict": r["success_strict"],
                "pos_err_mean_m": r["object_pos_err_mean_m"], "pos_err_final_m": r["object_pos_err_final_m"],
                "rot_err_mean_rad": r["object_rot_err_mean_rad"], "lift_ratio": r["lift_ratio"],
                "wall_s": time.perf_counter() - t0,
            }
            console.print(f"{name} / {vname}: {results[name][vname]}")
    for name, rows in results.items():
        t = Table(title=f"ablation: {name} (preset {a.preset}, seed {a.seed})")
        for c in ("variant", "SPIDER", "strict", "pos mean [cm]", "pos final [cm]", "rot mean [rad]", "lift", "wall [s]"):
            t.add_column(c, justify="right" if c != "variant" else "left")

        def f(v, scale=1.0, fmt="{:.2f}"):
            return "-" if v is None else fmt.format(v * scale)

        for vname, m in rows.items():
            t.add_row(vname, "yes" if m["success_spider"] else "no", "yes" if m["success_strict"] else "no",
                      f(m["pos_err_mean_m"], 100), f(m["pos_err_final_m"], 100), f(m["rot_err_mean_rad"]),
                      f(m["lift_ratio"]), f(m["wall_s"], 1, "{:.0f}"))
        console.print(t)
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
