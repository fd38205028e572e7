"""Per-tick cost of the streamer, and 1 kHz period jitter in real time.

Three measurements (``python benchmarks/stream_tick.py [--seconds S] [--json OUT]``):

1. ``isolated``: the streamer's loop (spline + ruckig arm/hand filters + the robot's
   limit checks + monitors + execution log) against an ideal arm and hand that answer at
   once, so only the streamer's own compute is timed, per tick from ``readOnce`` returning
   to the next ``readOnce``: wall time (``isolated``) and the thread's CPU time
   (``isolated_cpu``, which leaves out preemption by other processes).
   ``isolated_rerun`` / ``isolated_rerun_cpu``: the same with the live Rerun recording
   (:class:`~spider_deploy.viz.exec_log.ExecLogTee`: execution log + ``.rrd`` written by
   a worker thread while the loop runs; in the dry-runs the log sink
   :class:`~spider_deploy.viz.exec_log.LiveRecording`), with the recording's counters
   (dropped ticks).
2. ``lockstep``: a dry-run on the twin in lockstep (real Allegro driver on the virtual
   CAN bus + emulated firmware): per-tick compute with and without the hand driver's calls.
3. ``realtime``: the same dry-run paced by the wall clock at 1 kHz: period jitter
   (``|period - 1 ms|``) and compute (wall time) per tick; ``realtime_rerun``: the same
   with the live recording.

Every figure carries the 1-minute load average measured just before it (``load_avg``);
the isolated runs also give the compute per streamer phase (``by_phase_us``: homing,
play, finish), from their execution log.

Target: p99 of the streamer's compute < 100 µs (libfranka's budget is ≈ 300 µs).
The machine's load is printed with the figures: on a shared machine every number moves.
``--rt-priority 50`` runs under SCHED_FIFO, as libfranka does with ``RealtimeConfig.kEnforce``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time

import numpy as np

from hardware.franka.types import RobotState
from hardware.session import dry_run, episode_streamer_args
from hardware.stream_types import StreamConfig
from hardware.streamer import Streamer
from spider_deploy.formats import ModelIdentity
from spider_deploy.formats.episode import Episode
from spider_deploy.formats.execlog import ExecLogHeader, ExecLogWriter, load_execlog
from spider_deploy.robots import get_robot_spec


def smooth_episode(robot_name: str, seconds: float, dt: float = 0.01) -> Episode:
    """From the spec's home pose, every joint on a smooth cosine bump (starts/ends at rest)."""
    spec = get_robot_spec(robot_name)
    n = spec.n_joints
    N = int(round(seconds / dt)) + 1
    t = np.arange(N) * dt
    w = 2 * np.pi / seconds
    amp = np.zeros(n)
    amp[:7] = (0.25, -0.15, 0.15, 0.2, 0.25, -0.25, 0.3)
    amp[7:] = 0.3
    q = spec.home + 0.5 * (1 - np.cos(w * t))[:, None] * amp
    qd = 0.5 * w * np.sin(w * t)[:, None] * amp
    lim = spec.limits()
    q = np.clip(q, lim["lower"] + 0.03, lim["upper"] - 0.03)
    tips = spec.fingertip_sites
    from spider_deploy.robots.models import model_identity, robot_mjspec

    ident = model_identity(robot_mjspec(robot_name))
    return Episode(dt=dt, times=t, joint_names=spec.joint_names, q=q, qd=qd, tau_ff=np.zeros((N, n)),
                   object_pose=np.tile([0.55, 0.0, 0.025, 1.0, 0.0, 0.0, 0.0], (N, 1)), tip_names=tips,
                   tip_contact=np.zeros((N, len(tips)), dtype=bool), contact_links=(),
                   contact_wrench=np.zeros((N, 0, 6)), robot_name=robot_name,
                   model=ModelIdentity(ident["name"], ident["sha256"]),
                   placement=np.array([0, 0, 0, 1.0, 0, 0, 0]), table_height=0.0,
                   provenance={"demo_hash": "0" * 64, "tool_version": "benchmark"})


class _IdealArm:
    """Answers at once; measured = commanded (the streamer's work alone is timed)."""

    def __init__(self, q0: np.ndarray) -> None:
        self.state = RobotState(q=q0.copy(), q_d=q0.copy())
        self.fault = None
        self.cycles = 0
        self.period_ms = 1

    def read_idle(self) -> RobotState:
        return self.state

    def start(self) -> RobotState:
        return self.state

    def read(self) -> int:
        self.cycles += 1
        return 0

    def write(self, q: np.ndarray, finished: bool = False) -> int:
        self.state.q_d[:] = q
        self.state.q[:] = q
        return 0


class _IdealHand:
    fault = None
    running = True

    def __init__(self, q0: np.ndarray) -> None:
        self.q = q0.copy()

    def spin_once(self, timeout: float = 0.0) -> int:
        return 0

    def set_target(self, q, qd_ff=None):
        self.q[:] = q
        return ()

    def state(self):
        return self

    def hold(self) -> None: ...

    def release(self) -> None: ...


def _pct(xs) -> dict[str, float]:
    a = np.asarray(xs, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _by_phase(log_path: str) -> dict[str, dict[str, float]]:
    """Per-tick compute [µs] of each streamer phase (homing, play, ...), from the run's log:
    the playback is what the target is about; homing's phase-synchronized ruckig moves
    cost more per tick but last a fraction of a second."""
    log = load_execlog(log_path)
    t = np.asarray(log.t)
    c = np.asarray(log.compute_s) * 1e6
    marks = [(e[0], e[3].removeprefix("phase ")) for e in log.events if e[2] == "stream" and e[3].startswith("phase ")]
    out = {}
    for (t0, name), (t1, _) in zip(marks, [*marks[1:], (np.inf, "")], strict=True):
        sel = c[(t >= t0) & (t < t1)]
        if sel.size:
            out[name] = {"ticks": int(sel.size), **_pct(sel)}
    return out


def bench_isolated(seconds: float, tmp: str, clock=time.perf_counter, rerun: bool = False,
                   robot: str = "franka_allegro", pause_gc: bool = True) -> dict:
    load = os.getloadavg()[0]
    spec = get_robot_spec(robot)
    ep = smooth_episode(spec.name, seconds)
    arm, hand = _IdealArm(np.array(ep.q[0, :7])), _IdealHand(np.array(ep.q[0, 7:]))
    header = ExecLogHeader(episode_hash=ep.content_hash, robot_name=spec.name, model=ep.model, mode="dry-run",
                           arm_joint_names=spec.arm.joint_names, hand_joint_names=spec.hand.joint_names,
                           start_wall_time=time.time(), has_object_pose=True)
    obj = np.array([0.55, 0.0, 0.025, 1.0, 0.0, 0.0, 0.0])
    name = os.path.join(tmp, f"iso_{clock.__name__}_{'rerun' if rerun else 'plain'}")
    log = ExecLogWriter(name + ".npz", header, overwrite=True)
    if rerun:
        from spider_deploy.viz.exec_log import ExecLogTee, ExecutionRerunLogger

        log = ExecLogTee(log, ExecutionRerunLogger(name + ".rrd", spec.arm.joint_names + spec.hand.joint_names))
    with log:
        st = Streamer(spec, arm=arm, hand=hand, config=StreamConfig(install_signal_handlers=False, pause_gc=pause_gc), log=log,
                      observer=lambda: obj, clock_now=clock, **episode_streamer_args(ep))
        res = st.run()
    out = {"load_avg": load, "ticks": res.ticks, "completed": res.completed, "compute_us": res.compute_us,
           "limit_violations": res.limit_violations, "by_phase_us": _by_phase(name + ".npz")}
    if rerun:
        out["rerun"] = _rerun_counters(log.rerun_stats)
    return out


def _rerun_counters(st) -> dict:
    d = dataclasses.asdict(st) if dataclasses.is_dataclass(st) else dict(st or {})
    keep = ("pushed", "logged", "dropped", "batches", "worker_busy_s", "max_batch_s", "flushes", "sink_errors")
    return {k: d[k] for k in keep if k in d}


def bench_twin(seconds: float, tmp: str, realtime: bool, rerun: bool = False, robot: str = "franka_allegro",
               pause_gc: bool = True) -> dict:
    load = os.getloadavg()[0]
    ep = smooth_episode(robot, seconds)
    name = os.path.join(tmp, f"twin_{realtime}_{rerun}")
    sink = None
    if rerun:
        from spider_deploy.viz.exec_log import LiveRecording

        sink = LiveRecording(name + ".rrd")
    r = dry_run(ep, log_path=name + ".npz", realtime=realtime, config=StreamConfig(install_signal_handlers=False, pause_gc=pause_gc),
                log_sink=sink)
    rep = r.report()
    keep = ("completed", "stop_reason", "ticks", "overruns", "missed_cycles", "limit_violations", "compute_us",
            "stream_compute_us", "hand_io_us", "period_jitter_us", "wall_s")
    out = {"load_avg": load, **{k: rep[k] for k in keep}}
    if rerun:
        out["rerun"] = _rerun_counters(rep["rerun"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="episode length [s]")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--robot", default="franka_allegro", help="franka_allegro (Panda) or fr3_allegro (FR3: "
                    "position-dependent velocity limits)")
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--gc", choices=("pause", "on"), default="pause",
                    help="Python's garbage collector during the runs: paused (the streamer's default) or on")
    ap.add_argument("--skip-twin", action="store_true", help="only the isolated figures")
    ap.add_argument("--no-rerun", action="store_true", help="leave out the runs with the live Rerun recording")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help="run under SCHED_FIFO priority N (as libfranka's RealtimeConfig.kEnforce does; "
                    "needs the privilege; 0 = normal scheduling)")
    args = ap.parse_args(argv)
    run_kw = {"robot": args.robot, "pause_gc": args.gc == "pause"}
    out = {"load_avg_1min_before": os.getloadavg()[0], "cpus": os.cpu_count(), "python": sys.version.split()[0],
           "scheduler": "normal", "robot": args.robot, "gc": args.gc}
    if args.rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
            out["scheduler"] = f"SCHED_FIFO {args.rt_priority}"
        except (PermissionError, AttributeError, OSError) as err:
            out["scheduler"] = f"normal (SCHED_FIFO refused: {err})"
    variants = (False,) if args.no_rerun else (False, True)
    with tempfile.TemporaryDirectory() as tmp:
        bench_isolated(min(args.seconds, 0.5), tmp, **run_kw)  # warm-up (imports, first calls)
        for rr_on in variants:
            sfx = "_rerun" if rr_on else ""
            out["isolated" + sfx] = bench_isolated(args.seconds, tmp, rerun=rr_on, **run_kw)
            # CPU time of the thread per tick: what the streamer costs, without the time other
            # processes of a shared machine take the core away (wall time above includes that)
            out["isolated" + sfx + "_cpu"] = bench_isolated(args.seconds, tmp, clock=time.thread_time, rerun=rr_on,
                                                            **run_kw)
        if not args.skip_twin:
            for rr_on in variants:
                sfx = "_rerun" if rr_on else ""
                out["lockstep" + sfx] = bench_twin(args.seconds, tmp, realtime=False, rerun=rr_on, **run_kw)
                if not args.skip_realtime:
                    out["realtime" + sfx] = bench_twin(args.seconds, tmp, realtime=True, rerun=rr_on, **run_kw)
    out["load_avg_1min_after"] = os.getloadavg()[0]
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
