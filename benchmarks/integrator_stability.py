"""Is ``implicitfast`` safe for the object scenes? A squeezing-grasp stress test on MuJoCo CPU.

``spider_deploy.scene.SCENE_INTEGRATOR`` is ``implicit`` because a light bottle diverged
with ``implicitfast`` at dt = 0.01 s (gyroscopic term). MuJoCo 4 integrates the
gyroscopic term of a *standalone free body* (the object) implicitly in both integrators,
so the two should only differ in the robot's Coriolis derivatives. This script checks
that on the pipeline's own scene: for each integrator and object density it rolls out

* ``ref``      the IK reference controls (guidance off),
* ``guided``   the same with the contact guidance at full strength wherever the demo's
               contact flags are on (fingertips pulled into the object),
* ``squeeze``  the reference with every finger flexion target pushed ``--squeeze`` rad
               further closed from the first frame in which all four fingertips touch,
               guidance on (a hard squeezing grasp),
* ``noisy``    ``--samples`` rollouts of the squeeze controls plus the optimizer's noise
               (4 knots, σ 0.03 rad arm, 0.15 rad fingers, linearly interpolated),

from the problem's initial state over the whole demo, and reports divergences (NaN or
MuJoCo's bad-acceleration reset), the largest object angular and linear speed, the
object's peak lift, its mean position error against the demo and the largest per-step jump in angular speed.

Usage (problem file from ``benchmarks/retarget_speed.py prepare``)::

    python benchmarks/integrator_stability.py --problem .whl/bench2/dexmv.npz \\
        --density-scale 1 0.5 0.25 --samples 32
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time
from collections.abc import Sequence

import mujoco
import mujoco.rollout
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

__all__ = ["main", "scene_variant", "stress_controls"]

_INTEGRATORS = {"implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
                "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}
#: finger flexion joints (closing = toward the upper limit) of the Allegro hand
_FLEX = tuple(f"{f}_j{k}" for f in ("index", "middle", "ring") for k in (1, 2, 3)) + ("thumb_j2", "thumb_j3")


def scene_variant(problem, *, integrator: str | None = None, density_scale: float = 1.0,
                  angular_damping: float = 0.0, pyramidal: bool = False):
    """A copy of ``problem`` with another integrator, the object's mass and inertia scaled
    by ``density_scale``, optionally a damping [N m s/rad] on the object's free joint and
    optionally the pyramidal cone with impratio 1 (the scenes' settings before 2026-12-13)."""
    spec = problem.spec.copy()
    if integrator is not None:
        spec.option.integrator = _INTEGRATORS[integrator]
    if pyramidal:
        spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
        spec.option.impratio = 1.0
    body = spec.body(problem.object_body_name)
    body.mass = float(body.mass) * density_scale
    body.inertia = [float(x) * density_scale for x in body.inertia]
    if angular_damping:
        j = spec.joint(problem.object_joint_name)
        j.damping = [angular_damping, 0.0, 0.0]
    model = spec.compile()
    return dataclasses.replace(problem, spec=spec, model=model)


def stress_controls(problem, rm, kind: str, *, squeeze: float, samples: int, seed: int) -> np.ndarray:
    """(n, T, nu_total) controls for scenario ``kind`` (see the module docstring)."""
    T = problem.ctrl_ref.shape[0]
    m = rm.model
    u = np.zeros((T, m.nu))
    u[:, rm.robot_actuator_ids] = problem.ctrl_ref
    gate = np.asarray(problem.contact_flags, float) if problem.contact_flags is not None else np.zeros((T, 0))
    if kind in ("guided", "squeeze", "noisy") and rm.n_guides:
        u[:, rm.guide_actuator_ids] = gate
    if kind in ("squeeze", "noisy"):
        allc = np.flatnonzero(gate.astype(bool).all(axis=1)) if gate.size else np.zeros(0, int)
        t0 = int(allc[0]) if allc.size else T // 2
        names = list(problem.actuator_names)
        for jn in _FLEX:
            a = int(rm.robot_actuator_ids[names.index(jn)])
            u[t0:, a] += squeeze
    out = np.repeat(u[None], samples if kind == "noisy" else 1, axis=0)
    if kind == "noisy":
        rng = np.random.default_rng(seed)
        names = list(problem.actuator_names)
        sig = np.array([0.15 if not n.startswith(("panda", "fr3")) else 0.03 for n in names])
        knots = np.linspace(0, T - 1, 5).round().astype(int)
        noise_k = rng.normal(size=(samples, knots.size, len(names))) * sig
        noise_k[:, 0] = 0.0
        noise = np.stack([np.stack([np.interp(np.arange(T), knots, noise_k[s, :, j]) for j in range(len(names))], 1)
                          for s in range(samples)])
        out[:, :, rm.robot_actuator_ids] += noise
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    lim = m.actuator_ctrllimited.astype(bool)
    out[..., lim] = np.clip(out[..., lim], lo[lim], hi[lim])
    return out


def _run(rm, problem, ctrl: np.ndarray) -> dict:
    m = rm.model
    n, T, _ = ctrl.shape
    d = mujoco.MjData(m)
    x0 = np.asarray(problem.initial_state.physics, float)
    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    if x0.size != mujoco.mj_stateSize(m, spec):
        raise SystemExit("initial state does not match the model (FULLPHYSICS)")
    init = np.repeat(x0[None], n, axis=0)
    t0 = time.perf_counter()
    state, _ = mujoco.rollout.rollout(m, d, init, ctrl, nstep=T)
    wall = time.perf_counter() - t0
    qv = state[..., rm.obj_qvel_index]
    qp = state[..., rm.obj_qpos_index]
    times = state[..., 0]
    expect = x0[0] + m.opt.timestep * np.arange(1, T + 1)
    diverged = ~np.all(np.isfinite(state), axis=(1, 2)) | np.any(np.abs(times - expect) > 1e-6, axis=1)
    ok = ~diverged
    w = np.linalg.norm(qv[..., 3:], axis=-1)
    v = np.linalg.norm(qv[..., :3], axis=-1)
    dw = np.abs(np.diff(w, axis=1))
    lift = np.max(qp[..., 2], axis=1) - x0[rm.obj_qpos_index[2]]
    err = np.mean(np.linalg.norm(qp[..., :3] - problem.object_ref[None, :T, :3], axis=-1), axis=1)
    r = {"n": n, "diverged": int(diverged.sum()), "steps_per_s": n * T / wall}
    if ok.any():
        r.update(max_w=float(np.nanmax(w[ok])), max_v=float(np.nanmax(v[ok])), max_dw=float(np.nanmax(dw[ok])),
                 lift_med=float(np.median(lift[ok])), lift_min=float(np.min(lift[ok])),
                 err_med=float(np.median(err[ok])))
    return r


def main(argv: Sequence[str] | None = None) -> int:
    from retarget_speed import load_problem

    from retarget.backends.base import build_rollout_model
    from retarget.config import preset

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problem", required=True)
    ap.add_argument("--density-scale", type=float, nargs="+", default=[1.0, 0.5])
    ap.add_argument("--integrators", nargs="+", default=["implicit", "implicitfast"])
    ap.add_argument("--angular-damping", type=float, default=0.0)
    ap.add_argument("--pyramidal", action="store_true", help="pyramidal cone, impratio 1")
    ap.add_argument("--squeeze", type=float, default=0.3, help="extra finger flexion [rad]")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    prob0, _, _ = load_problem(args.problem)
    cfg = preset("paper")
    cone = "pyramidal, impratio 1" if args.pyramidal else (
        f"{mujoco.mjtCone(prob0.model.opt.cone).name}, impratio {prob0.model.opt.impratio:g}")
    print(f"problem {args.problem}: object mass {prob0.model.body_mass[-1]:.3f} kg, dt {prob0.dt} s, cone {cone}")
    print("| integrator | density × | mass [kg] | scenario | rollouts | diverged | max |ω| [rad/s] | "
          "max Δ|ω| per step | max |v| [m/s] | peak lift median / min [cm] | obj err vs demo, median [cm] | steps/s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for ds in args.density_scale:
        for integ in args.integrators:
            prob = scene_variant(prob0, integrator=integ, density_scale=ds, angular_damping=args.angular_damping,
                                 pyramidal=args.pyramidal)
            rm = build_rollout_model(prob, cfg.cost, cfg.guidance)
            mass = float(rm.model.body_mass[rm.object_body_id])
            for kind in ("ref", "guided", "squeeze", "noisy"):
                u = stress_controls(prob, rm, kind, squeeze=args.squeeze, samples=args.samples, seed=args.seed)
                r = _run(rm, prob, u)
                if "max_w" in r:
                    tail = (f"{r['max_w']:.1f} | {r['max_dw']:.1f} | {r['max_v']:.2f} | "
                            f"{100 * r['lift_med']:.1f} / {100 * r['lift_min']:.1f} | {100 * r['err_med']:.1f} | "
                            f"{r['steps_per_s']:.0f} |")
                else:
                    tail = f"— | — | — | — | — | {r['steps_per_s']:.0f} |"
                print(f"| {integ} | {ds:g} | {mass:.3f} | {kind} | {r['n']} | {r['diverged']} | {tail}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
