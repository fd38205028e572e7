"""Cost of Rerun logging in the 1 kHz execution loop: the figures.

    /tmp/venv/bin/python benchmarks/rerun_push.py [--seconds 10] [--model] [--json out.json]

A 1 kHz loop on the wall clock (``spider_deploy.clock.WallClock.sleep_until``) pushes every
tick of a franka_allegro execution (23 joints, commanded + measured, twin object pose,
compute time; CAN frames at the Allegro's 4 x 333 Hz from a second thread) into
:class:`spider_deploy.viz.exec_log.ExecutionRerunLogger`, which writes an ``.rrd`` from its
worker thread. Measured:

* ``push`` cost per call [µs]: p50 / p99 / p99.9 / max (wall time around the call);
* tick lateness [µs] (how late each tick starts vs its 1 ms deadline): p50 / p99 / max
  and ticks later than 0.5 ms, WITH the logger and, in a second run, WITHOUT it (the
  same loop doing everything but ``push``): the difference is what logging costs the loop,
  including the worker's share of the GIL and CPU;
* worker busy share (time spent writing / run time), batches, longest batch, dropped
  ticks, file size.

``--model`` also draws the robot in 3D (forward kinematics of the measured joints at
30 Hz on the worker), the most expensive worker option.

``--dry-run`` instead runs the REAL streamer on the MuJoCo twin in real time
(``hardware.dry_run(realtime=True)``, a 2 s franka_allegro episode) twice: with the
plain execution log, and with :class:`~spider_deploy.viz.exec_log.ExecLogTee` (execution
log + live Rerun recording incl. the twin scene in 3D), and compares the streamer's own
tick compute time and period jitter [µs].
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from spider_deploy.clock import WallClock
from spider_deploy.robots import get_robot_spec
from spider_deploy.viz.exec_log import ExecutionRerunLogger


def _pct(a: np.ndarray, qs=(50, 99, 99.9)) -> dict[str, float]:
    out = {f"p{q:g}": float(np.percentile(a, q)) for q in qs}
    out["max"] = float(np.max(a))
    return out


def run(seconds: float, with_logger: bool, model: bool, out_dir: Path) -> dict:
    spec = get_robot_spec("franka_allegro")
    names = spec.joint_names
    n = int(seconds * 1000)
    home = spec.home
    lg = None
    if with_logger:
        kw = {}
        if model:
            from spider_deploy.robots.models import load_model

            kw["model"] = load_model("franka_allegro")
        lg = ExecutionRerunLogger(out_dir / f"push_{'model' if model else 'plain'}.rrd", names, **kw)
    stop = threading.Event()

    def can_rx() -> None:  # the Allegro's position reports: 4 frames every 3 ms
        k = 0
        while not stop.is_set():
            time.sleep(0.003)
            if lg is not None:
                t = k * 0.003
                for f in range(4):
                    lg.can_frame(t, 0x400 + f)
            k += 1

    th = threading.Thread(target=can_rx, name="bench-can-rx")
    th.start()
    clock = WallClock()
    push_dt = np.zeros(n)
    late = np.zeros(n)
    q_cmd = np.empty(len(names))
    q_meas = np.empty(len(names))
    obj = np.array([0.5, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0])
    t_start = clock.now() + 0.01
    for k in range(n):
        deadline = t_start + k * 1e-3
        clock.sleep_until(deadline)
        late[k] = clock.now() - deadline
        t = k * 1e-3
        # a little work standing in for the streamer's tick
        np.add(home, 0.1 * np.sin(t), out=q_cmd)
        np.subtract(q_cmd, 1e-3, out=q_meas)
        obj[2] = 0.05 + 0.01 * t
        if lg is not None:
            t0 = time.perf_counter()
            lg.push(t, q_cmd, q_meas, object_pose=obj, compute_s=late[k], overrun=late[k] > 1e-3)
            push_dt[k] = time.perf_counter() - t0
    run_s = clock.now() - t_start
    stop.set()
    th.join()
    res: dict = {"with_logger": with_logger, "model": model, "ticks": n, "seconds": run_s,
                 "late_us": {k: v * 1e6 for k, v in _pct(late).items()},
                 "ticks_late_over_500us": int((late > 5e-4).sum())}
    if lg is not None:
        t0 = time.perf_counter()
        st = lg.close()
        res["close_s"] = time.perf_counter() - t0
        res["push_us"] = {k: v * 1e6 for k, v in _pct(push_dt).items()}
        res["worker_busy_share"] = st.worker_busy_s / run_s
        res.update(batches=st.batches, max_batch_ms=st.max_batch_s * 1e3, dropped=st.dropped, logged=st.logged,
                   rrd_kib=(out_dir / f"push_{'model' if model else 'plain'}.rrd").stat().st_size / 1024)
    return res


def _episode(seconds: float):
    from spider_deploy.formats import Episode, ModelIdentity
    from spider_deploy.robots.models import model_identity, robot_mjspec

    spec = get_robot_spec("franka_allegro")
    dt = 0.01
    t = np.arange(int(round(seconds / dt)) + 1) * dt
    s = 0.5 * (1 - np.cos(2 * np.pi * t / seconds))
    amp = np.zeros(spec.n_joints)
    amp[:7] = 0.2
    amp[7:] = 0.3
    lim = spec.limits()
    q = np.clip(spec.home + s[:, None] * amp, lim["lower"] + 0.03, lim["upper"] - 0.03)
    ident = model_identity(robot_mjspec("franka_allegro"))
    tips = spec.fingertip_sites
    return Episode(dt=dt, times=t, joint_names=spec.joint_names, q=q, qd=np.gradient(q, dt, axis=0),
                   tau_ff=np.zeros_like(q), object_pose=np.tile([0.55, 0.25, 0.025, 1.0, 0, 0, 0], (t.size, 1)),
                   tip_names=tips, tip_contact=np.zeros((t.size, len(tips)), dtype=bool), contact_links=(),
                   contact_wrench=np.zeros((t.size, 0, 6)), robot_name="franka_allegro",
                   model=ModelIdentity(ident["name"], ident["sha256"]), placement=np.array([0, 0, 0, 1.0, 0, 0, 0]),
                   table_height=0.0, provenance={"demo_hash": "0" * 64, "tool_version": "bench"})


def run_dry(seconds: float, with_rerun: bool, out_dir: Path) -> dict:
    from hardware import dry_run
    from hardware.twin.twin import build_twin_model
    from spider_deploy.formats import execlog as execlog_mod
    from spider_deploy.viz.exec_log import ExecLogTee

    ep = _episode(seconds)
    tees = []
    real = execlog_mod.ExecLogWriter
    if with_rerun:
        model = build_twin_model("franka_allegro", object_pose=ep.object_pose[0])

        def factory(path, header, **kw):
            names = tuple(header.arm_joint_names) + tuple(header.hand_joint_names)
            tee = ExecLogTee(real(path, header, **kw),
                             ExecutionRerunLogger(out_dir / "dry.rrd", names, model=model, object_body="object"))
            tees.append(tee)
            return tee

        execlog_mod.ExecLogWriter = factory
    try:
        res = dry_run(ep, log_path=str(out_dir / f"dry_{with_rerun}.npz"), realtime=True)
    finally:
        execlog_mod.ExecLogWriter = real
    r = res.stream
    out = {"with_rerun": with_rerun, "stop_reason": r.stop_reason, "ticks": r.ticks, "overruns": r.overruns,
           "missed_cycles": r.missed_cycles, "compute_us": r.compute_us, "period_jitter_us": r.period_jitter_us}
    if tees:
        st = tees[0].rerun_stats
        out.update(rerun_logged=st.logged, rerun_dropped=st.dropped, worker_busy_s=st.worker_busy_s,
                   rrd_kib=(out_dir / "dry.rrd").stat().st_size / 1024)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--model", action="store_true", help="also draw the robot in 3D (FK on the worker)")
    ap.add_argument("--dry-run", action="store_true", help="the real streamer on the twin, in real time")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        if args.dry_run:
            secs = min(args.seconds, 4.0)
            out = {"without_rerun": run_dry(secs, False, Path(d)), "with_rerun": run_dry(secs, True, Path(d))}
        else:
            out = {"without_logger": run(args.seconds, False, False, Path(d)),
                   "with_logger": run(args.seconds, True, args.model, Path(d))}
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
