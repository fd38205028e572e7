"""Render an image of each Rerun view (demo, retargeting, episode, execution) for the notes.

    PATH=/tmp/venv/bin:$PATH /tmp/venv/bin/python benchmarks/render_views.py --out views/

Builds one recording per stage with the project's own loggers, then opens each ``.rrd`` in
a **headless Rerun viewer** (``rerun --headless``, driven through
``rerun.experimental.ViewerClient``), moves the time cursor to ``--at`` of the timeline
and saves a screenshot ``<stage>_view.png``: what a user sees when they open the file
(default blueprint included). The headless viewer needs the ``rerun`` executable on PATH
and a Vulkan driver; on a machine without a GPU, Mesa's software rasterizer
(``apt install mesa-vulkan-drivers``, "lavapipe") works. Without a viewer
(``--no-viewer``, or it fails to start) the tool still writes the recordings and the PNG
reports, and says so.

The recordings (what each image shows):

* ``demo.rrd``: the shared DexMV mustard-bottle demo (real data) with fingertip-to-surface
  distances and contact flags from ``spider_deploy.mesh.MeshSDF``;
* ``retarget.rrd``: a REAL optimizer run (``retarget.optimizer.optimize``, CPU backend,
  CI-sized budget) on the small pinch-gripper scene of the retargeting tests
  (``tests/test_backend_cpu.pinch_problem``), logged live through
  ``RetargetRecorder.progress_callback`` and ``log_result``; plus ``retarget_report.png``;
* ``episode.rrd``: a synthetic franka_allegro joint-space episode (cosine moves of every
  joint from home; not a retargeting result) with the robot drawn from its MuJoCo model;
* ``execution.rrd``: that episode dry-run on the MuJoCo twin through the real drivers
  (``hardware.dry_run``, lockstep), the execution log converted by ``log_execlog``
  with the twin scene; plus ``execution_report.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED_DEMO = REPO.parent / "shared" / "demos" / "dexmv_mustard.npz"


def build_demo(out: Path) -> Path:
    from spider_deploy.viz.recordings import build_recording

    src = SHARED_DEMO
    if not src.is_file():
        from spider_deploy.demos.default import write_default_demo

        src = write_default_demo(out / "default_demo.npz")
    build_recording(src, out / "demo.rrd", kind="demo")
    return out / "demo.rrd"


def build_retarget(out: Path) -> Path:
    sys.path.insert(0, str(REPO / "tests"))
    from test_backend_cpu import JOINTS, TIPS, pinch_problem  # the retargeting tests' scene

    import spider_deploy.config as C
    from retarget.config import preset
    from retarget.optimizer import optimize
    from spider_deploy.viz.reports import (
        print_tables,
        retarget_figure,
        tracking_stats,
        tracking_table,
    )
    from spider_deploy.viz.retarget_log import RetargetRecorder

    p = pinch_problem(n_rows=101)
    cfg = C.replace(preset("ci"), n_samples=16, horizon=0.4, tick=0.2, max_iterations=4, min_iterations=3,
                    n_threads=2, variations={"n_variations": 2})
    path = out / "retarget.rrd"
    rec = RetargetRecorder(path, joint_names=JOINTS, model=p.model, tip_names=TIPS, ghost_reference=True)
    t_ref = np.arange(p.ctrl_ref.shape[0]) * p.dt
    rec.log_trajectory(t_ref, p.qpos_robot_ref, kind="reference")
    rec.log_demo_target(t_ref, p.object_ref)
    res = optimize(p, cfg, progress=rec.progress_callback())
    rec.log_variations([{"name": f"variation {i}"} for i in range(res.variation_set.n)])
    rec.log_result(res, target_pose=p.object_ref[: res.qpos.shape[0]])
    rec.close()
    n = res.qpos.shape[0]
    adr = [p.model.joint(j).qposadr[0] for j in JOINTS]
    from spider_deploy import geometry as geo

    ep = np.linalg.norm(res.object_pose[:, :3] - p.object_ref[:n, :3], axis=1)
    er = geo.quat_angle(res.object_pose[:, 3:], p.object_ref[:n, 3:])
    retarget_figure(out / "retarget_report.png", times=res.time, object_pos_err=ep, object_rot_err=er,
                    joint_names=JOINTS, q_opt=res.qpos[:, adr], q_ref=p.qpos_robot_ref[:n], title="retargeting (pinch scene)")
    print_tables(tracking_table(tracking_stats(JOINTS, res.time, p.qpos_robot_ref[:n], res.qpos[:, adr]),
                                title="optimized vs IK reference (pinch scene)"))
    return path


def synthetic_episode():
    from spider_deploy.formats import Episode, ModelIdentity
    from spider_deploy.robots import get_robot_spec
    from spider_deploy.robots.models import model_identity, robot_mjspec

    spec = get_robot_spec("franka_allegro")
    dt, dur = 0.01, 3.0
    t = np.arange(int(round(dur / dt)) + 1) * dt
    s = 0.5 * (1 - np.cos(2 * np.pi * t / dur))
    sd = 0.5 * (2 * np.pi / dur) * np.sin(2 * np.pi * t / dur)
    amp = np.zeros(spec.n_joints)
    amp[:7] = [0.4, 0.3, -0.3, 0.4, 0.3, 0.3, 0.5]
    amp[7:] = 0.5
    lim = spec.limits()
    q = np.clip(spec.home + s[:, None] * amp, lim["lower"] + 0.03, lim["upper"] - 0.03)
    ident = model_identity(robot_mjspec("franka_allegro"))
    tips = spec.fingertip_sites
    return Episode(
        dt=dt, times=t, joint_names=spec.joint_names, q=q, qd=sd[:, None] * amp, tau_ff=np.zeros_like(q),
        object_pose=np.tile([0.55, 0.25, 0.025, 1.0, 0.0, 0.0, 0.0], (t.shape[0], 1)), tip_names=tips,
        tip_contact=np.zeros((t.shape[0], len(tips)), dtype=bool), contact_links=(),
        contact_wrench=np.zeros((t.shape[0], 0, 6)), robot_name="franka_allegro",
        model=ModelIdentity(ident["name"], ident["sha256"]), placement=np.array([0, 0, 0, 1.0, 0, 0, 0]),
        table_height=0.0, provenance={"demo_hash": "0" * 64, "tool_version": "render_views (synthetic)"},
        metrics={"note": "synthetic joint-space episode, not a retargeting result"},
    )


def build_episode_and_execution(out: Path) -> tuple[Path, Path]:
    from hardware import dry_run
    from hardware.twin.twin import build_twin_model
    from spider_deploy.formats import load_execlog, save_episode
    from spider_deploy.robots.models import load_model
    from spider_deploy.viz.exec_columns import log_execlog
    from spider_deploy.viz.reports import (
        execlog_figure,
        print_tables,
        tracking_stats,
        tracking_table,
    )
    from spider_deploy.viz.retarget_log import log_episode
    from spider_deploy.viz.rr_util import close_recording, make_blueprint, open_recording
    from spider_deploy.viz.scene_log import model_focus

    ep = synthetic_episode()
    save_episode(ep, out / "episode.npz")
    robot = load_model("franka_allegro")
    rec = open_recording("episode", out / "episode.rrd", blueprint=make_blueprint(
        "episode", joint_names=ep.joint_names, focus=model_focus(robot)))
    log_episode(rec, ep, model=robot)
    close_recording(rec)
    t0 = time.perf_counter()
    res = dry_run(ep, log_path=str(out / "execlog.npz"))
    print(f"dry-run: {res.report()['stop_reason']} in {time.perf_counter() - t0:.1f} s")
    log = load_execlog(out / "execlog.npz")
    model = build_twin_model("franka_allegro", object_pose=ep.object_pose[0])
    names = tuple(log.header.arm_joint_names) + tuple(log.header.hand_joint_names)
    rec = open_recording("execution", out / "execution.rrd", blueprint=make_blueprint(
        "execution", joint_names=names, focus=model_focus(model)))
    log_execlog(rec, log, model=model, episode=ep)
    close_recording(rec)
    execlog_figure(out / "execution_report.png", log, ep)
    n = log.n_ticks
    qc = np.concatenate([log.arm_q_cmd, log.hand_q_cmd], axis=1)
    qm = np.concatenate([log.arm_q_meas, log.hand_q_meas], axis=1)
    print_tables(tracking_table(tracking_stats(names, log.t, qc, qm), title=f"dry-run tracking ({n} ticks)"))
    return out / "episode.rrd", out / "execution.rrd"


def screenshots(rrds: dict[str, Path], out: Path, at: dict[str, float], port: int) -> dict[str, str]:
    from rerun.experimental import ViewerClient

    shots: dict[str, str] = {}
    client = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True)
    try:
        for _ in range(60):
            try:
                client.get_state()
                break
            except Exception:
                time.sleep(0.5)
        for stage, rrd in rrds.items():
            opened = client.open(str(rrd.resolve()))
            time.sleep(2.0)
            if stage in at and opened.store_ids:
                try:
                    client.set_time("episode_time", duration=at[stage], play_state="paused")
                except Exception as err:  # keep the screenshot even if seeking fails
                    print(f"{stage}: could not seek ({err})")
            time.sleep(2.0)
            png = client.take_screenshot()
            p = out / f"{stage}_view.png"
            p.write_bytes(png)
            shots[stage] = str(p)
    finally:
        client.quit()
    return shots


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("views"))
    ap.add_argument("--no-viewer", action="store_true", help="only write recordings and reports")
    ap.add_argument("--port", type=int, default=9931)
    args = ap.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    rrds = {"demo": build_demo(out), "retarget": build_retarget(out)}
    rrds["episode"], rrds["execution"] = build_episode_and_execution(out)
    from spider_deploy.viz.rrd_read import read_rrd

    summary = {k: {"path": str(v), "kib": round(v.stat().st_size / 1024), "entities": len(read_rrd(v).entities)}
               for k, v in rrds.items()}
    if not args.no_viewer:
        at = {"demo": 2.3, "retarget": 0.9, "episode": 1.5, "execution": 3.0}
        try:
            for k, p in screenshots(rrds, out, at, args.port).items():
                summary[k]["screenshot"] = p
        except Exception as err:
            print(f"headless Rerun viewer unavailable ({err}); recordings and reports are written", file=sys.stderr)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
