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
from spider_deploy.robots.spec import get_robot_spec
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--model", action="store_true", help="also draw the robot in 3D (FK on the worker)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        base = run(args.seconds, False, False, Path(d))
        logged = run(args.seconds, True, args.model, Path(d))
    out = {"without_logger": base, "with_logger": logged}
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
