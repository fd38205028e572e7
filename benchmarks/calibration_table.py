"""Table registration accuracy: synthetic marks with noise, and interactive runs on the twin.

    python benchmarks/calibration_table.py [--trials 2000] [--twin-runs 3] [--json out.json]

* **synthetic**: for each mark layout, ``--trials`` random table frames (yaw uniform, tilt
  0..3 deg, origin in the workspace); every coordinate of every mark measured with
  Gaussian noise of ``--noise-mm`` (default 0.5 mm per axis, 0.87 mm in 3D); the frame is
  fitted (:func:`calibration.frames.fit_table_frame`) and compared with the true one:
  origin error [mm] and rotation error [deg], 50th / 95th percentile and worst.
* **twin**: ``--twin-runs`` interactive sessions (:func:`calibration.table.record_marks`)
  against the twin: the arm jogged through the Franka driver (the twin's server, 1 kHz),
  the hand held by the Allegro driver over the virtual CAN bus, the index pad touching
  each mark from above; the operator (:class:`calibration.rig.ScriptedOperator`) aims
  with ``--aim-mm`` of error per horizontal axis. Layout: 6 marks on a 0.36 m x 0.3 m grid,
  yaw 15 deg, origin (0.57, 0, 0) m. Reports the frame errors, the residual RMS and the
  recorded-vs-aimed error (what the driver chain adds).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from calibration.frames import Mark, fit_table_frame, rotation_angle
from calibration.probe import ArmProbe, JogConfig, ToolKinematics, tool_for
from calibration.rig import POINTING_HAND_Q, ScriptedOperator, TwinRig
from calibration.table import record_marks

LAYOUTS = {
    "4 corners, 0.3 x 0.2 m": {f"{i}{j}": (0.15 * i, 0.1 * j, 0.0) for i in (-1, 1) for j in (-1, 1)},
    "3 x 2 grid, 0.36 x 0.3 m": {f"{i}{j}": (0.18 * i, 0.15 * j, 0.0) for i in (-1, 0, 1) for j in (-1, 1)},
    "3 x 3 grid, 0.6 x 0.4 m": {f"{i}{j}": (0.3 * i, 0.2 * j, 0.0) for i in (-1, 0, 1) for j in (-1, 0, 1)},
}
TWIN_SHEET = {"LF": (-0.18, -0.15, 0.0), "RF": (0.18, -0.15, 0.0), "RB": (0.18, 0.15, 0.0),
              "LB": (-0.18, 0.15, 0.0), "CF": (0.0, -0.15, 0.0), "CB": (0.0, 0.15, 0.0)}


def frame(yaw: float, tilt: float, origin) -> np.ndarray:
    cy, sy, ct, st = math.cos(yaw), math.sin(yaw), math.cos(tilt), math.sin(tilt)
    T = np.eye(4)
    T[:3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, ct, -st], [0, st, ct]])
    T[:3, 3] = origin
    return T


def errors(Ta: np.ndarray, Tb: np.ndarray) -> tuple[float, float]:
    return (float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])) * 1e3,
            math.degrees(rotation_angle(Ta[:3, :3], Tb[:3, :3])))


def synthetic(trials: int, noise: float, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for name, sheet in LAYOUTS.items():
        et, er = [], []
        for _ in range(trials):
            T = frame(rng.uniform(-math.pi, math.pi), math.radians(rng.uniform(0, 3)),
                      rng.uniform([0.3, -0.3, -0.05], [0.7, 0.3, 0.05]))
            marks = [Mark(n, p, tuple(T[:3, :3] @ np.array(p) + T[:3, 3] + noise * rng.standard_normal(3)))
                     for n, p in sheet.items()]
            a, b = errors(fit_table_frame(marks).T_base_table, T)
            et.append(a)
            er.append(b)
        out[name] = {"origin_mm": [float(x) for x in np.percentile(et, [50, 95, 100])],
                     "rotation_deg": [float(x) for x in np.percentile(er, [50, 95, 100])]}
    return out


def twin_run(seed: int, aim: float) -> dict:
    T = frame(math.radians(15.0), 0.0, (0.57, 0.0, 0.0))
    truth = {n: T[:3, :3] @ np.array(p) + T[:3, 3] for n, p in TWIN_SHEET.items()}
    t0 = time.perf_counter()
    with TwinRig("franka_allegro", hand_q=np.array(POINTING_HAND_Q)) as rig:
        rig.hold(0.3)
        robot = rig.robot
        kin = ToolKinematics(robot, tool_for(robot, "index_tip"), hand_q=rig.hand_q)
        probe = ArmProbe(rig.arm, kin, JogConfig(max_step_m=0.1, tool_speed_m_s=0.1, limit_fraction=0.3,
                                                 settle_s=0.1, measure_cycles=50), on_cycle=rig.spin)
        op = ScriptedOperator(rig, kin.tool.site, kin.tool.probe_radius_m, truth, aim_sigma_m=aim, seed=seed)
        recorded = record_marks(probe, [Mark(n, p) for n, p in TWIN_SHEET.items()], op, op.log.append)
        twin_s = rig.twin.time
    fit = fit_table_frame(recorded)
    a, b = errors(fit.T_base_table, T)
    chain = max(float(np.linalg.norm(np.array(m.base_xyz) - op.aim[m.name])) for m in recorded)
    return {"seed": seed, "origin_mm": a, "rotation_deg": b, "residual_rms_mm": fit.rms_m * 1e3,
            "recorded_vs_aimed_max_mm": chain * 1e3, "commands": len(op.lines), "twin_s": twin_s,
            "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--noise-mm", type=float, default=0.5)
    ap.add_argument("--twin-runs", type=int, default=3)
    ap.add_argument("--aim-mm", type=float, default=0.5)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    res = {"synthetic": synthetic(a.trials, a.noise_mm * 1e-3), "noise_mm_per_axis": a.noise_mm}
    print(f"synthetic: {a.trials} frames, {a.noise_mm} mm noise per coordinate (p50 / p95 / worst)")
    for name, r in res["synthetic"].items():
        o, q = r["origin_mm"], r["rotation_deg"]
        print(f"  {name:<26} origin {o[0]:.3f} / {o[1]:.3f} / {o[2]:.3f} mm   "
              f"rotation {q[0]:.3f} / {q[1]:.3f} / {q[2]:.3f} deg")
    runs = [twin_run(s, a.aim_mm * 1e-3) for s in range(a.twin_runs)]
    res["twin"] = runs
    print(f"twin, interactive through the drivers, operator aim error {a.aim_mm} mm per axis:")
    for r in runs:
        print(f"  seed {r['seed']}: origin {r['origin_mm']:.3f} mm, rotation {r['rotation_deg']:.3f} deg, "
              f"residual rms {r['residual_rms_mm']:.3f} mm, recorded vs aimed <= {r['recorded_vs_aimed_max_mm']:.3f} mm, "
              f"{r['commands']} commands, {r['twin_s']:.1f} s twin time, {r['wall_s']:.1f} s wall")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
