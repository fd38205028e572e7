"""Twin identification: a twin with hidden, perturbed parameters, fitted back from its logs.

    python benchmarks/calibration_twin.py [--seed 0] [--workers 2] [--json out.json] [--params a,b,...]
        [--max-iter 12] [--profile-iter 4]

1. Hidden parameters: every parameter of :data:`calibration.identify.PARAMETERS` moved
   ±30 % from its nominal value (sign drawn with ``--seed``); the ones whose nominal is 0
   get a value of their own (hand latency 3 ms, arm dry friction 0.5 N·m).
2. Logs: the excitation episode (:func:`calibration.excite.excitation_episode`, seeds 0 and
   1: different phases) dry-run on the twin with the hidden parameters
   (:func:`hardware.dry_run`, the emulated Allegro built by
   :func:`calibration.rig.twin_hand_factory`): seed 0 is fitted, seed 1 held out.
3. Fit (:func:`calibration.identify.identify`), from the nominal values: the hand latency by
   its profile search, the other parameters by Levenberg–Marquardt (``--max-iter`` the final
   fit's iterations, ``--profile-iter`` those at each latency the search visits).
4. Report: per parameter the hidden, start and fitted values, the error in % of the hidden
   value, the 95 % interval and whether it is identifiable; the prediction errors (RMS and
   max, arm and hand) on the held-out log with the nominal and the fitted twin.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import tempfile
import time

import numpy as np

import hardware
from calibration.excite import ExcitationConfig, excitation_episode
from calibration.identify import (
    PARAMETERS,
    IdentifyConfig,
    dynamics_for,
    identify,
    prediction_error,
    replay,
)
from calibration.rig import twin_hand_factory
from spider_deploy.formats.execlog import load_execlog

ZERO_NOMINAL = {"hand_latency_s": 0.003, "arm_frictionloss": 0.5}


def hidden_values(seed: int, names) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    out = {}
    for k in names:
        nom = PARAMETERS[k].nominal
        out[k] = ZERO_NOMINAL[k] if nom == 0 else nom * (1.0 + 0.3 * rng.choice([-1.0, 1.0]))
    return out


def make_log(path: pathlib.Path, seed: int, hidden: dict[str, float], duration: float) -> None:
    dyn = dynamics_for(hidden)
    ep = excitation_episode("franka_allegro", ExcitationConfig(seed=seed, duration_s=duration))
    res = hardware.dry_run(ep, log_path=str(path), dynamics=dyn, hand_factory=twin_hand_factory(dyn))
    if not res.stream.completed:
        raise SystemExit(f"the hidden twin did not complete the excitation: {res.stream.stop_reason}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--params", default=",".join(PARAMETERS))
    ap.add_argument("--max-iter", type=int, default=12)
    ap.add_argument("--profile-iter", type=int, default=4)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    names = tuple(a.params.split(","))
    hidden = hidden_values(a.seed, names)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        fit_p, held_p = pathlib.Path(d) / "fit.npz", pathlib.Path(d) / "held.npz"
        make_log(fit_p, 0, hidden, a.duration)
        make_log(held_p, 1, hidden, a.duration)
        fit_log, held_log = load_execlog(fit_p), load_execlog(held_p)
    t_logs = time.perf_counter() - t0
    print(f"logs: 2 x {fit_log.n_ticks} ticks in {t_logs:.0f} s")
    res = identify([fit_log], IdentifyConfig(parameters=names, workers=a.workers, max_iter=a.max_iter,
                                                  profile_iter=a.profile_iter),
                   progress=lambda s: print("  " + s, flush=True))
    t_fit = time.perf_counter() - t0 - t_logs
    nominal = {k: PARAMETERS[k].nominal for k in names}
    held_before = prediction_error(held_log, replay(held_log, dynamics_for(nominal)))
    held_after = prediction_error(held_log, replay(held_log, res.dynamics))
    rows = []
    print(f"\n{'parameter':<22} {'hidden':>10} {'start':>10} {'fitted':>10} {'error':>8}  {'95 % interval':<24} identifiable")
    for k in names:
        h, f = hidden[k], res.values[k]
        err = 100.0 * (f - h) / h
        lo, hi = res.ci95[k]
        covered = lo <= h <= hi
        rows.append({"parameter": k, "hidden": h, "start": res.start[k], "fitted": f, "error_pct": err,
                     "ci95": [lo, hi], "hidden_in_ci95": covered, "identifiable": res.identifiable[k],
                     "why_not": res.why_not.get(k, "")})
        print(f"{k:<22} {h:>10.5g} {res.start[k]:>10.5g} {f:>10.5g} {err:>7.2f}%  [{lo:.5g}, {hi:.5g}]"
              f"{'' if covered else ' (hidden outside)'}".ljust(92)
              + (" yes" if res.identifiable[k] else f" no: {res.why_not[k]}"))
    n_in = sum(r["hidden_in_ci95"] for r in rows)
    print(f"hidden values inside their 95 % interval: {n_in} of {len(rows)}")
    print("\nprediction error on the held-out log (RMS / max, rad):")
    for name, e in (("nominal twin", held_before), ("fitted twin", held_after)):
        print(f"  {name:<13} hand {e['hand_rms_rad']:.3e} / {e['hand_max_rad']:.3e}   "
              f"arm {e['arm_rms_rad']:.3e} / {e['arm_max_rad']:.3e}")
    ratio = {k: held_before[k] / max(held_after[k], 1e-300) for k in ("hand_rms_rad", "arm_rms_rad")}
    print(f"  drop: hand {ratio['hand_rms_rad']:.1f}x, arm {ratio['arm_rms_rad']:.1f}x")
    if res.latency_profile:
        print("latency profile (hand objective after each latency's fit): "
              + ", ".join(f"{L * 1e3:.0f} ms {o:.4g}" for L, o in sorted(res.latency_profile.items())))
    for g, c in res.conditioning.items():
        print(f"conditioning, {g}: condition number {c['condition']:.3g}, weakest combination "
              + ", ".join(f"{n} {w:+.2f}" for n, w in c["weakest"].items())
              + (f"; residual autocorrelation time {c['autocorrelation_time']:.1f} samples"
                 if "autocorrelation_time" in c else ""))
    print(f"fit: {res.iterations} iterations, {res.replays} replays, {t_fit:.0f} s")
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps({
            "seed": a.seed, "rows": rows, "held_out_before": held_before, "held_out_after": held_after,
            "drop": ratio, "fit_before": res.error_before, "fit_after": res.error_after,
            "iterations": res.iterations, "replays": res.replays, "fit_s": t_fit, "logs_s": t_logs,
            "latency_profile": sorted(res.latency_profile.items()), "conditioning": res.conditioning}, indent=2))


if __name__ == "__main__":
    main()
