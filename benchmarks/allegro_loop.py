"""Allegro v4 host loop on the twin, in lockstep over the virtual CAN bus: the figures.

    /tmp/venv/bin/python benchmarks/allegro_loop.py [--seconds 4] [--model hand_only|allegro_floating] [--json out.json]

Measures, with the real driver code against the emulated firmware and the MuJoCo hand
(default the hand-only model, palm fixed, fingers horizontal = worst case for gravity;
1 kHz physics; position broadcasts every 3 ms of sim time):

* hold at a target pose: steady-state error per joint (max over the last 0.5 s) [rad],
  with and without gravity compensation;
* tracking of a finger trajectory (index and middle fingers flex and extend, 0.5 Hz,
  1 - cos profile, with velocity feed-forward): RMS and max error per moving joint [rad];
* bus load per 3 ms period: bits on the wire of every frame (CAN 2.0A: 47 + 8 n bits
  incl. interframe space; plus the exact stuff bits of each frame computed from its bit
  stream and CRC-15) and the share of 1 Mbit/s;
* ``spin_once`` compute time: p50 / p99 of the calls that ran a control cycle, and of all
  calls [µs], as thread CPU time and wall time (wall includes preemption by other
  processes; both include python-can's virtual bus, which deep-copies every frame sent).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import uuid

import can
import numpy as np

from hardware.allegro import AllegroDriver, AllegroDriverConfig, MujocoGravityModel, SpinStatus
from hardware.allegro import protocol as P
from hardware.twin.allegro_firmware import HandTwin
from hardware.twin.hand_plant import build_hand_model
from spider_deploy.clock import SimClock
from spider_deploy.robots.allegro import ALLEGRO_V4_RIGHT as SPEC

MOVING = ("index_j1", "index_j2", "index_j3", "middle_j1", "middle_j2", "middle_j3")
AMPLITUDE = (0.8, 0.9, 0.7, 0.8, 0.9, 0.7)  # [rad]


MODEL = {"name": "hand_only"}


def _model():
    if MODEL["name"] == "hand_only":
        return build_hand_model()
    from spider_deploy.robots.models import load_model

    return load_model("allegro_floating", hand_actuation="torque", timestep=0.001)


def _rig(gravity: bool):
    name = f"bench-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    twin = HandTwin(name, clock=clock, model=_model())
    g = MujocoGravityModel(twin.model) if gravity else None
    drv = AllegroDriver(AllegroDriverConfig(channel=name, gravity_compensation=gravity), clock,
                        advance=twin.step, gravity=g)
    return name, clock, twin, drv


def hold_error(gravity: bool, seconds: float = 1.5) -> np.ndarray:
    """Per-joint max |target - q| [rad] over the last 0.5 s of holding a pose."""
    _, clock, twin, drv = _rig(gravity)
    with twin, drv:
        lo, hi = SPEC.as_arrays()["lower"], SPEC.as_arrays()["upper"]
        target = lo + 0.35 * (hi - lo)  # a pose away from the start and the limits
        drv.set_target(target)
        errs = []

        def after() -> None:
            drv.spin_once()
            if clock.now() > seconds - 0.5:
                errs.append(np.abs(target - twin.q()))

        twin.run(seconds, after)
        drv.raise_if_fault()
    return np.max(errs, axis=0)


def finger_trajectory(q0: np.ndarray, t: float, freq: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Targets and velocity feed-forward (16,) at time ``t`` [s] after the start."""
    w = 2 * np.pi * freq
    q, qd = q0.copy(), np.zeros(16)
    idx = [SPEC.joint_names.index(n) for n in MOVING]
    a = np.asarray(AMPLITUDE)
    q[idx] = q0[idx] + a * 0.5 * (1 - np.cos(w * t))
    qd[idx] = a * 0.5 * w * np.sin(w * t)
    return q, qd


def tracking(seconds: float, gravity: bool = True) -> dict:
    """Tracking errors and spin_once timing (no extra listener on the bus)."""
    _, clock, twin, drv = _rig(gravity)
    spin_all, spin_cycle, err = [], [], []
    with twin, drv:
        q0 = drv.state().q.copy()
        t0 = clock.now()
        c0 = drv.stats().cycles

        def after() -> None:
            q, qd = finger_trajectory(q0, clock.now() - t0)
            drv.set_target(q, qd)
            s, c = time.perf_counter(), time.thread_time()
            st = drv.spin_once()
            dt, dc = time.perf_counter() - s, time.thread_time() - c
            spin_all.append((dt, dc))
            if st == SpinStatus.CYCLE:
                spin_cycle.append((dt, dc))
            err.append(q - twin.q())

        twin.run(seconds, after)
        stats = drv.stats()
        drv.raise_if_fault()
    e = np.asarray(err)[int(0.2 / twin.dt):]  # skip the first 0.2 s
    idx = [SPEC.joint_names.index(n) for n in MOVING]
    return {
        "joints": list(MOVING),
        "rms": np.sqrt(np.mean(e[:, idx] ** 2, axis=0)).tolist(),
        "max": np.max(np.abs(e[:, idx]), axis=0).tolist(),
        "still_joints_max": float(np.max(np.abs(np.delete(e, idx, axis=1)))),
        "spin_us": {  # wall and thread CPU time of spin_once [µs]
            f"{which}_{clock_name}_{p}": 1e6 * float(np.percentile(np.asarray(v)[:, k], p))
            for which, v in (("cycle", spin_cycle), ("all", spin_all))
            for k, clock_name in ((0, "wall"), (1, "cpu"))
            for p in (50, 99)
        },
        "cycles": stats.cycles - c0,
        "rate_hz": stats.rate_hz,
    }


def bus_load(seconds: float) -> dict:
    """Every frame on the bus while running (a listener records them), bits per period."""
    name, clock, twin, drv = _rig(True)
    sniffer = can.Bus(interface="virtual", channel=name)
    try:
        with twin, drv:
            while sniffer.recv(0.0) is not None:  # start-up traffic is not part of the figure
                pass
            q0 = drv.state().q.copy()
            t0 = clock.now()

            def after() -> None:
                drv.set_target(*finger_trajectory(q0, clock.now() - t0))
                drv.spin_once()

            twin.run(seconds, after)
            stats = drv.stats()
        frames, bits_exact, bits_nominal = 0, 0, 0
        while True:
            m = sniffer.recv(0.0)
            if m is None:
                break
            frames += 1
            bits_exact += P.frame_bits(m, "exact")
            bits_nominal += P.frame_bits(m)
    finally:
        sniffer.shutdown()
    periods = seconds / (SPEC.position_period_ms * 1e-3)
    bits_per_s = 1e6
    period_bits = SPEC.position_period_ms * 1e-3 * bits_per_s
    return {
        "frames_per_period": frames / periods,
        "bits_per_period_nominal": bits_nominal / periods,
        "bits_per_period_exact": bits_exact / periods,
        "load_nominal": bits_nominal / periods / period_bits,
        "load_exact": bits_exact / periods / period_bits,
        "driver_estimate_nominal": stats.bus_load,
        "driver_estimate_worst_stuffing": stats.bus_load_worst,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="trajectory duration [s of sim time]")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    ap.add_argument("--model", choices=("hand_only", "allegro_floating"), default="hand_only",
                    help="hand_only: palm fixed, fingers horizontal (worst case for gravity); "
                         "allegro_floating: the project model (spider_deploy.robots.models), wrist held")
    args = ap.parse_args()
    MODEL["name"] = args.model
    hold_g = hold_error(True)
    hold_n = hold_error(False)
    tr = tracking(args.seconds)
    bus = bus_load(min(args.seconds, 2.0))
    out = {
        "hold_error_rad": {"gravity_comp": dict(zip(SPEC.joint_names, hold_g.tolist(), strict=True)),
                           "no_gravity_comp": dict(zip(SPEC.joint_names, hold_n.tolist(), strict=True)),
                           "max_gravity_comp": float(hold_g.max()), "max_no_gravity_comp": float(hold_n.max())},
        "tracking": tr,
        "bus": bus,
    }
    print(f"model: {args.model}")
    print(f"hold max error: {hold_g.max():.2e} rad with gravity comp, {hold_n.max():.2e} rad without")
    print("  per joint (gc / no gc): " + ", ".join(
        f"{n} {a:.1e}/{b:.1e}" for n, a, b in zip(SPEC.joint_names, hold_g, hold_n, strict=True)))
    print(f"tracking ({args.seconds:.0f} s, 0.5 Hz flex/extend, with qd feed-forward and gravity comp):")
    for n, r, m in zip(tr["joints"], tr["rms"], tr["max"], strict=True):
        print(f"  {n:<10} rms {r:.4f} rad  max {m:.4f} rad")
    print(f"  still joints max error {tr['still_joints_max']:.4f} rad")
    b = bus
    print(f"bus per 3 ms period: {b['frames_per_period']:.2f} frames, {b['bits_per_period_nominal']:.0f} bits "
          f"nominal / {b['bits_per_period_exact']:.0f} bits with exact stuffing -> "
          f"{100 * b['load_nominal']:.1f} % / {100 * b['load_exact']:.1f} % of 1 Mbit/s "
          f"(driver's own estimate {100 * b['driver_estimate_nominal']:.1f} %, worst-case stuffing "
          f"{100 * b['driver_estimate_worst_stuffing']:.1f} %)")
    s = tr["spin_us"]
    print(f"spin_once with a cycle (4 frames in, loop, 4 frames out): CPU p50 {s['cycle_cpu_50']:.0f} us, "
          f"p99 {s['cycle_cpu_99']:.0f} us; wall p50 {s['cycle_wall_50']:.0f} us, p99 {s['cycle_wall_99']:.0f} us")
    print(f"spin_once, all calls (1 kHz): CPU p50 {s['all_cpu_50']:.0f} us, p99 {s['all_cpu_99']:.0f} us; "
          f"wall p50 {s['all_wall_50']:.0f} us, p99 {s['all_wall_99']:.0f} us; loop rate {tr['rate_hz']:.1f} Hz "
          f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
