"""Raw MuJoCo Warp step rate: the physics limit the optimizer's utilization is measured against.

For one MjModel and a number of worlds, steps every world with seeded random position
targets (a Gaussian walk inside the control range, regenerated on the device at every step)
and reports steps per second (``nworld x steps / wall time``). ``steps_per_graph`` steps
(control kernel + ``mujoco_warp.step``) are captured into ONE graph with
``wp.ScopedCapture`` (a CUDA graph on a GPU, an APIC replay graph on the Warp CPU device),
which is launched until ``nsteps`` steps are done; the first, uncaptured step compiles
the kernels and is timed apart (``compile_s``).

Imports only numpy, mujoco, mujoco_warp and warp (this runs on a bare GPU machine).

CLI::

    python benchmarks/warp_raw.py --scene franka_allegro --nworld 1024 4096 8192 \\
        --nsteps 320 --steps-per-graph 160
    python benchmarks/warp_raw.py --mjcf path/to/scene.xml --nworld 8 --device cpu
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

__all__ = ["RawRate", "measure_raw_rate", "scene_model", "main"]

# Overflows that mean wrong physics (dropped contacts / constraints), not a solver that
# merely used all its iterations.
_PHYSICS_OVERFLOW = int(
    mjw.OverflowType.NEFC
    | mjw.OverflowType.NJMAX_NNZ
    | mjw.OverflowType.BROADPHASE
    | mjw.OverflowType.NARROWPHASE
    | mjw.OverflowType.CCD
    | mjw.OverflowType.NVMAX
    | mjw.OverflowType.EPA_HORIZON
)


@dataclasses.dataclass(frozen=True)
class RawRate:
    """One raw-rate measurement.

    Attributes:
        nworld: worlds stepped in parallel.
        nsteps: steps per world in the timed part.
        steps_per_graph: steps captured in one graph launch.
        seconds: wall time of the timed part [s].
        steps_per_s: nworld * nsteps / seconds [1/s].
        compile_s: wall time of the first (uncaptured) step, kernel compilation included [s].
        capture_s: wall time of the graph capture [s].
        device: Warp device name (GPU model or "CPU").
        naconmax: contacts allocated for all worlds together (mujoco_warp shares one pool).
        max_nacon: largest contact count over all worlds together, sampled at the end of
            each graph launch; max_nefc: largest constraint row count of one world.
        overflow: OR of the physics overflow bits over all worlds (0 = none).
        nan_worlds: worlds whose qpos holds a NaN at the end.
        best_steps_per_s: nworld * steps_per_graph / the fastest single graph launch [1/s]
            (robust against other load on a shared machine).
        niter_mean: solver iterations per world and step, mean over the timed steps
            (NaN unless ``solver_stats``).
        ctrl_std_end: per actuator, the standard deviation of its target over the worlds
            after the last step (0 for an actuator held at its start control).
        niter_batch_max_mean: the largest iteration count over all worlds, per step,
            averaged over the timed steps: what the batch pays, since MuJoCo Warp's solver
            loop (``wp.capture_while``) runs until its slowest world has converged.
    """

    nworld: int
    nsteps: int
    steps_per_graph: int
    seconds: float
    steps_per_s: float
    compile_s: float
    capture_s: float
    device: str
    naconmax: int
    njmax: int
    max_nacon: int
    max_nefc: int
    overflow: int
    nan_worlds: int
    best_steps_per_s: float = float("nan")
    ctrl_std_end: tuple[float, ...] = ()
    niter_mean: float = float("nan")
    niter_batch_max_mean: float = float("nan")


@wp.kernel
def _random_targets(
    seed: int,
    nworld: int,
    counter: wp.array[int],
    center: wp.array[float],
    half_range: wp.array[float],
    lo: wp.array[float],
    hi: wp.array[float],
    std: float,
    active: wp.array[int],
    ctrl: wp.array2d[float],
):
    """ctrl[w, u] <- clip(ctrl[w, u] + std * half_range[u] * N(0, 1) pulled toward center);
    actuators with active[u] == 0 stay at center[u]."""
    w, u = wp.tid()
    nu = center.shape[0]
    if active[u] == 0:
        ctrl[w, u] = center[u]
        return
    state = wp.rand_init(seed, (counter[0] * nworld + w) * nu + u)
    step = std * half_range[u] * wp.randn(state)
    # Mean-reverting walk so targets stay around the nominal pose.
    val = ctrl[w, u] + 0.1 * (center[u] - ctrl[w, u]) + step
    ctrl[w, u] = wp.clamp(val, lo[u], hi[u])


@wp.kernel
def _advance(counter: wp.array[int]):
    counter[0] = counter[0] + 1


@wp.kernel
def _niter_stats(niter: wp.array[int], stats: wp.array[int]):
    """stats[0] += niter[w] (sum over worlds); stats[1] = max(stats[1], niter[w])."""
    w = wp.tid()
    wp.atomic_add(stats, 0, niter[w])
    wp.atomic_max(stats, 1, niter[w])


@wp.kernel
def _niter_fold(stats: wp.array[int]):
    """stats[2] += stats[1] (this step's batch maximum); reset the step's maximum."""
    stats[2] = stats[2] + stats[1]
    stats[1] = 0


def _nominal(mjm: mujoco.MjModel) -> mujoco.MjData:
    """Data at the first keyframe (or qpos0), controls at that keyframe's ctrl."""
    mjd = mujoco.MjData(mjm)
    if mjm.nkey > 0:
        mujoco.mj_resetDataKeyframe(mjm, mjd, 0)
    mujoco.mj_forward(mjm, mjd)
    return mjd


def measure_raw_rate(
    mjm: mujoco.MjModel,
    nworld: int,
    nsteps: int = 320,
    steps_per_graph: int = 160,
    device: str | None = None,
    ctrl_std: float = 0.05,
    seed: int = 0,
    nconmax: int | None = None,
    njmax: int | None = None,
    status: Callable[[str], None] | None = None,
    mjd: mujoco.MjData | None = None,
    solver_stats: bool = False,
    random_actuators: Sequence[int] | None = None,
) -> RawRate:
    """Step ``nworld`` copies of ``mjm`` for ``nsteps`` steps and time it.

    Args:
        mjm: model (host); its first keyframe, if any, is the start state.
        nworld: number of parallel worlds (>= 1).
        nsteps: timed steps per world; rounded up to a multiple of steps_per_graph.
        steps_per_graph: steps captured in one graph (>= 1).
        device: Warp device ("cuda:0", "cpu"); None = Warp's default device.
        ctrl_std: per-step random-walk step as a fraction of each actuator's half range.
        seed: RNG seed for the control noise.
        nconmax: contacts per world (None = mujoco_warp's default guess).
        njmax: constraint rows per world (None = mujoco_warp's default guess).
        status: called with one-line progress messages (e.g. print).
        mjd: start state (its ctrl is the centre of the random targets); default: the
            model's first keyframe (or qpos0).
        solver_stats: also count solver iterations (two tiny kernels per step).
        random_actuators: ids of the actuators that get random targets (default: all);
            the others hold their start control (e.g. the retargeting scene's guidance
            actuators, which the optimizer only drives with the demo's contact gates).

    Returns:
        The measurement.

    Raises:
        ValueError: nworld, nsteps or steps_per_graph below 1.
    """
    for name, val in (("nworld", nworld), ("nsteps", nsteps), ("steps_per_graph", steps_per_graph)):
        if val < 1:
            raise ValueError(f"{name} must be >= 1, got {val}")
    say = status or (lambda _msg: None)
    nlaunch = -(-nsteps // steps_per_graph)
    nsteps = nlaunch * steps_per_graph
    mjd = _nominal(mjm) if mjd is None else mjd
    dev = wp.get_device(device)
    with wp.ScopedDevice(dev):
        m = mjw.put_model(mjm)
        m.opt.warn_overflow = 0  # read the flags instead of printing from kernels
        d = mjw.put_data(mjm, mjd, nworld=nworld, nconmax=nconmax, njmax=njmax)
        lo = np.where(mjm.actuator_ctrllimited, mjm.actuator_ctrlrange[:, 0], -1.0)
        hi = np.where(mjm.actuator_ctrllimited, mjm.actuator_ctrlrange[:, 1], 1.0)
        center = np.clip(mjd.ctrl, lo, hi)
        act = np.ones(mjm.nu, dtype=np.int32)
        if random_actuators is not None:
            act[:] = 0
            act[np.asarray(random_actuators, dtype=int)] = 1
        arrays = {
            "active": wp.array(act, dtype=int),
            "center": wp.array(center, dtype=float),
            "half_range": wp.array(0.5 * (hi - lo), dtype=float),
            "lo": wp.array(lo, dtype=float),
            "hi": wp.array(hi, dtype=float),
        }
        counter = wp.zeros(1, dtype=int)
        stats = wp.zeros(3, dtype=int)

        def one_step():
            if mjm.nu:
                wp.launch(
                    _random_targets,
                    dim=(nworld, mjm.nu),
                    inputs=[seed, nworld, counter, arrays["center"], arrays["half_range"],
                            arrays["lo"], arrays["hi"], ctrl_std, arrays["active"]],
                    outputs=[d.ctrl],
                )
            mjw.step(m, d)
            wp.launch(_advance, dim=1, inputs=[counter])
            if solver_stats:
                wp.launch(_niter_stats, dim=nworld, inputs=[d.solver_niter, stats])
                wp.launch(_niter_fold, dim=1, inputs=[stats])

        say(f"compiling MuJoCo Warp kernels on {dev.name} (first run on a machine: minutes; cached after)")
        t0 = time.perf_counter()
        one_step()
        wp.synchronize_device(dev)
        compile_s = time.perf_counter() - t0
        say(f"compiled in {compile_s:.1f} s; capturing {steps_per_graph} steps per graph")

        t0 = time.perf_counter()
        with wp.ScopedCapture(device=dev) as capture:
            for _ in range(steps_per_graph):
                one_step()
        capture_s = time.perf_counter() - t0
        wp.capture_launch(capture.graph)  # warm-up launch (first replay)
        wp.synchronize_device(dev)

        max_nacon = 0
        max_nefc = 0
        seconds = 0.0
        best = float("inf")
        stats.zero_()
        for _ in range(nlaunch):
            t0 = time.perf_counter()
            wp.capture_launch(capture.graph)
            wp.synchronize_device(dev)
            dt = time.perf_counter() - t0
            seconds += dt
            best = min(best, dt)
            max_nacon = max(max_nacon, int(d.nacon.numpy()[0]))
            max_nefc = max(max_nefc, int(d.nefc.numpy().max()))
        overflow = int(np.bitwise_or.reduce(d.overflow.numpy())) & _PHYSICS_OVERFLOW
        nan_worlds = int(np.isnan(d.qpos.numpy()).any(axis=1).sum())
        st = stats.numpy()
        ctrl_std_end = tuple(float(x) for x in d.ctrl.numpy().std(axis=0))
    extra = {"best_steps_per_s": nworld * steps_per_graph / best, "ctrl_std_end": ctrl_std_end}
    if solver_stats:
        extra.update(niter_mean=float(st[0]) / (nworld * nsteps), niter_batch_max_mean=float(st[2]) / nsteps)
    return RawRate(
        nworld=nworld,
        nsteps=nsteps,
        steps_per_graph=steps_per_graph,
        seconds=seconds,
        steps_per_s=nworld * nsteps / seconds,
        compile_s=compile_s,
        capture_s=capture_s,
        device=dev.name if dev.is_cuda else "CPU",
        naconmax=int(d.naconmax),
        njmax=int(d.njmax),
        max_nacon=max_nacon,
        max_nefc=max_nefc,
        overflow=overflow,
        nan_worlds=nan_worlds,
        **extra,
    )


def scene_model(name: str, timestep: float = 0.01) -> mujoco.MjModel:
    """The retargeting scene ``name`` as built by the project (``spider_deploy``)."""
    try:
        from spider_deploy.robots.models import load_model
    except ImportError as err:  # pragma: no cover - depends on the checkout
        raise SystemExit(f"--scene needs spider_deploy.robots.models ({err}); use --mjcf") from err
    return load_model(name, hand_actuation="position", timestep=timestep)


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--mjcf", help="MJCF file of the scene")
    src.add_argument("--scene", help="project scene name, e.g. franka_allegro")
    p.add_argument("--nworld", type=int, nargs="+", default=[1024])
    p.add_argument("--nsteps", type=int, default=320)
    p.add_argument("--steps-per-graph", type=int, nargs="+", default=[160])
    p.add_argument("--device", default=None, help="Warp device (default: Warp's default)")
    p.add_argument("--nconmax", type=int, default=None)
    p.add_argument("--njmax", type=int, default=None)
    p.add_argument("--json", help="also write the results to this JSON file")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; prints one table row per (nworld, steps_per_graph)."""
    args = _parse(argv)
    mjm = mujoco.MjModel.from_xml_path(args.mjcf) if args.mjcf else scene_model(args.scene)
    print(f"model: nq {mjm.nq} nv {mjm.nv} nu {mjm.nu} ngeom {mjm.ngeom} dt {mjm.opt.timestep:g} s "
          f"cone {mujoco.mjtCone(mjm.opt.cone).name} solver iterations {mjm.opt.iterations}")
    rows = []
    hdr = f"{'nworld':>7} {'spg':>4} {'steps/s':>12} {'compile s':>9} {'capture s':>9} " \
          f"{'nacon/w':>7} {'naconmax/w':>10} {'nefc max':>8} {'njmax':>5} {'overflow':>8} {'nan':>4}  device"
    for nworld in args.nworld:
        for spg in args.steps_per_graph:
            r = measure_raw_rate(mjm, nworld, args.nsteps, spg, args.device,
                                 nconmax=args.nconmax, njmax=args.njmax,
                                 status=lambda s: print("  ..", s, file=sys.stderr, flush=True))
            rows.append(dataclasses.asdict(r))
            if len(rows) == 1:
                print(hdr)
            print(f"{r.nworld:7d} {r.steps_per_graph:4d} {r.steps_per_s:12,.0f} {r.compile_s:9.1f} "
                  f"{r.capture_s:9.1f} {r.max_nacon / r.nworld:7.1f} {r.naconmax // r.nworld:10d} {r.max_nefc:8d} {r.njmax:5d} {r.overflow:8d} "
                  f"{r.nan_worlds:4d}  {r.device}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
