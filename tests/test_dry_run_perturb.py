"""Perturbed twins (``hardware.perturb``, ``dry-run --perturb``) and honest dry-run reports
(``twin_vs_demo``; a stopped run's object error against the plan at the stop's time)."""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from hardware.perturb import (
    OPTIMIZER_DEFAULT_RANGES,
    PerturbationDistribution,
    draw_perturbation,
    optimizer_ranges,
    perturbed_twin,
    sample_perturbations,
    wider_than,
)
from spider_deploy.errors import ConfigError

OBJ0 = np.array([0.55, 0.0, 0.03, 1.0, 0.0, 0.0, 0.0])


def _moving_plan_episode(duration: float = 1.0, dx: float = 0.1):
    """A synthetic episode whose PLANNED object slides ``dx`` [m] along x over the episode
    (the hand never reaches it, so the twin's object stays at its start)."""
    ep = synthetic_episode(duration=duration, model_identity="project")
    s = (np.asarray(ep.times) - ep.times[0]) / duration
    obj = np.tile(OBJ0, (len(s), 1))
    obj[:, 0] += dx * s
    return dataclasses.replace(ep, object_pose=obj)


# --- the sampler ---------------------------------------------------------------------------


def test_sampler_seeded_and_reproducible():
    d = PerturbationDistribution()
    a, b = sample_perturbations(d, 4, seed=7), sample_perturbations(d, 4, seed=7)
    assert a == b
    assert sample_perturbations(d, 2, seed=7) == a[:2]  # the first K of a larger K are the same twins
    assert sample_perturbations(d, 4, seed=8) != a
    assert len({p.seed for p in a}) == 4
    for p in a:  # one twin rerun alone from its own seed
        assert draw_perturbation(d, p.seed, p.index) == p


def test_draws_lie_in_the_stated_ranges_and_reach_beyond_the_optimizers():
    d = PerturbationDistribution()
    draws = sample_perturbations(d, 100, seed=0)
    for name in ("object_mass_scale", "friction_scale", "hand_servo_scale", "arm_stiffness_scale",
                 "hand_gear_friction_scale", "hand_latency_s"):
        v = np.array([getattr(p, name) for p in draws])
        lo, hi = getattr(d, name)
        assert v.min() >= lo and v.max() <= hi, name
        olo, ohi = OPTIMIZER_DEFAULT_RANGES[name]
        assert v.min() < olo or v.max() > ohi, f"{name}: no draw outside the optimizer's range"
    r = np.array([math.hypot(*p.object_offset_xy_m) for p in draws])
    assert r.max() <= d.object_offset_m + 1e-12 and r.max() > OPTIMIZER_DEFAULT_RANGES["object_offset_m"][1]
    yaw = np.array([p.object_yaw_rad for p in draws])
    assert np.abs(yaw).max() <= d.object_yaw_rad and yaw.min() < 0 < yaw.max()


def test_ranges_wider_than_the_optimizers():
    from retarget.config import VariationConfig
    from retarget.pipeline import PipelineConfig

    vc, dt = VariationConfig(), PipelineConfig().dt
    # the documented copy of the optimizer's defaults is the optimizer's
    assert OPTIMIZER_DEFAULT_RANGES["object_mass_scale"] == vc.mass_scale
    assert OPTIMIZER_DEFAULT_RANGES["friction_scale"] == vc.friction_scale
    assert OPTIMIZER_DEFAULT_RANGES["hand_servo_scale"] == OPTIMIZER_DEFAULT_RANGES["arm_stiffness_scale"] == vc.kp_scale
    assert OPTIMIZER_DEFAULT_RANGES["object_offset_m"] == (0.0, vc.object_offset)
    assert OPTIMIZER_DEFAULT_RANGES["hand_latency_s"] == pytest.approx((vc.latency_steps[0] * dt, vc.latency_steps[1] * dt))
    assert all(wider_than(PerturbationDistribution(), OPTIMIZER_DEFAULT_RANGES).values())
    # an episode's recorded distribution is read (latency steps at the episode's step)
    ep = dataclasses.replace(synthetic_episode(duration=0.2, dt=0.005),
                             variations={"distribution": dataclasses.asdict(vc)})
    got, src = optimizer_ranges(ep)
    assert src == "the episode" and set(got) == set(OPTIMIZER_DEFAULT_RANGES)
    for k, v in OPTIMIZER_DEFAULT_RANGES.items():
        assert got[k] == pytest.approx(v), k
    # a distribution narrower than the optimizer's is reported as such
    narrow = PerturbationDistribution(object_mass_scale=(0.9, 1.1))
    assert not wider_than(narrow, OPTIMIZER_DEFAULT_RANGES)["object_mass_scale"]


def test_bad_distribution_and_counts_refused():
    with pytest.raises(ConfigError, match="object_mass_scale"):
        PerturbationDistribution(object_mass_scale=(2.0, 1.0))
    with pytest.raises(ConfigError, match="hand_latency_s"):
        PerturbationDistribution(hand_latency_s=(0.0, 0.2))
    with pytest.raises(ConfigError, match="K 0"):
        sample_perturbations(PerturbationDistribution(), 0)
    with pytest.raises(ConfigError, match="seed"):
        sample_perturbations(PerturbationDistribution(), 2, seed=-1)


def test_perturbed_twin_applies_the_draw():
    from hardware.session import episode_twin_model

    ep = synthetic_episode(duration=0.2)
    p = dataclasses.replace(sample_perturbations(PerturbationDistribution(), 1, seed=3)[0],
                            object_offset_xy_m=(0.015, -0.01), object_yaw_rad=0.08, friction_scale=0.5,
                            object_mass_scale=1.8, arm_stiffness_scale=0.7)
    nominal = episode_twin_model(ep)
    model, dyn, pose = perturbed_twin(ep, p)
    np.testing.assert_allclose(model.geom_friction[:, 0], 0.5 * nominal.geom_friction[:, 0])
    np.testing.assert_allclose(pose[:3], OBJ0[:3] + [0.015, -0.01, 0.0])
    assert math.isclose(2 * math.acos(abs(pose[3])), 0.08, abs_tol=1e-9)
    import mujoco

    b = mujoco.mj_name2id(nominal, mujoco.mjtObj.mjOBJ_BODY, "object")
    assert dyn.object_mass == pytest.approx(1.8 * nominal.body_mass[b])
    assert dyn.impedance_stiffness[0] == pytest.approx(0.7 * 3000.0)
    assert dyn.hand_latency_s == pytest.approx(p.hand_latency_s)


# --- honest reports --------------------------------------------------------------------------


def test_twins_in_parallel_processes_give_the_serial_records():
    from hardware.perturb import run_perturbed

    ep = synthetic_episode(duration=0.8, model_identity="project")
    seen = []
    serial = run_perturbed(ep, 3, seed=2, jobs=1)
    par = run_perturbed(ep, 3, seed=2, jobs=3, progress=lambda p, rec: seen.append(p.seed))
    assert seen == [p.seed for p in par.perturbations]  # in draw order
    assert len(par.twins) == 3
    for a, b in zip(serial.twins, par.twins, strict=True):
        a, b = dict(a), dict(b)
        a.pop("wall_s"), b.pop("wall_s")
        assert json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)
    with pytest.raises(ConfigError, match="jobs"):
        run_perturbed(ep, 2, jobs=0)


def test_stopped_run_error_against_the_plan_at_the_stop():
    """A stop at ~0.2 s of a 1 s plan whose object slides 10 cm: the error is the plan's
    displacement at the stop (~2 cm), not the 10 cm to the plan's last pose."""
    from hardware import dry_run, parse_fault_spec

    ep = _moving_plan_episode()
    res = dry_run(ep, log_path=None, faults=parse_fault_spec("estop@0.2"))
    assert not res.stream.completed and res.stream.stop_reason == "estop"
    t = res.object_err_episode_s
    assert 0.15 <= t <= 0.3
    end = np.asarray(res.object_pose_final[:3])
    assert np.linalg.norm(end - OBJ0[:3]) < 6e-3  # the twin's object stayed put (it settles onto the table)
    plan_at_stop = OBJ0[:3] + [0.1 * t, 0.0, 0.0]
    assert res.object_pos_err_final_m == pytest.approx(float(np.linalg.norm(end - plan_at_stop)), abs=1e-9)
    assert res.object_pos_err_final_m < 0.035  # the plan's last pose is 10 cm away
    rep = res.report()
    assert rep["object_err_episode_s"] == t and rep["twin_vs_plan"]["played_s"] == pytest.approx(t)
    assert rep["twin_vs_plan"]["pos_err_final_m"] == pytest.approx(res.object_pos_err_final_m, abs=1e-6)


def _kinref_for(ep, lift: float = 0.05):
    """A kinematic reference of ``ep``'s demo whose object rises ``lift`` [m] over the episode."""
    from spider_deploy.formats.kinref import KinematicReference

    t = np.asarray(ep.times, float) + 2.0  # the demo's own clock need not start at 0
    obj = np.tile(OBJ0, (len(t), 1))
    obj[:, 2] += lift * (t - t[0]) / (t[-1] - t[0])
    return KinematicReference(robot_name=ep.robot_name, model=ep.model, joint_names=tuple(ep.joint_names), times=t,
                              qpos=np.asarray(ep.q), placement=np.asarray(ep.placement), demo_hash=ep.demo_hash,
                              residual_names=("palm_pos",), ik_residuals=np.zeros((len(t), 1)), object_pose=obj)


def test_cli_perturb_report_keys_and_twin_vs_demo(tmp_path, capsys):
    from spider_deploy.cli import main
    from spider_deploy.formats.episode import save_episode
    from spider_deploy.formats.kinref import save_kinref

    ep = synthetic_episode(duration=0.8, model_identity="project")
    path = tmp_path / "ep.npz"
    save_episode(ep, path)
    save_kinref(_kinref_for(ep), tmp_path / "ep.kinref.npz")  # where retarget writes it
    report = tmp_path / "r.json"
    rc = main(["dry-run", str(path), "--log", str(tmp_path / "l.npz"), "--report", str(report), "--no-rrd",
               "--perturb", "2", "--perturb-seed", "5"])
    assert rc == 0
    rep = json.loads(report.read_text())
    pert = rep["perturbed"]
    assert pert["k"] == 2 and pert["seed"] == 5 and 0.0 <= pert["completion_rate"] <= 1.0
    assert len(pert["object_pos_err_final_m"]) == 2 and all(e >= 0 for e in pert["object_pos_err_final_m"])
    assert pert["distribution"] == PerturbationDistribution().to_dict()
    assert all(pert["wider_than_optimizer"].values())
    draws = sample_perturbations(PerturbationDistribution(), 2, seed=5)
    for t, p in zip(pert["twins"], draws, strict=True):
        assert t["seed"] == p.seed and t["object_mass_scale"] == pytest.approx(p.object_mass_scale)
        assert {"completed", "stop_reason", "object_offset_xy_m", "hand_latency_s", "twin_vs_demo"} <= set(t)
        # the twin's object starts offset from the episode's first pose: its error to the plan shows it
        if t["completed"]:
            assert t["object_pos_err_final_m"] == pytest.approx(math.hypot(*p.object_offset_xy_m), abs=6e-3)
    tvd = rep["twin_vs_demo"]
    assert set(("pos_err_mean_m", "pos_err_final_m", "rot_err_mean_rad", "lift_ratio")) <= set(tvd)
    # the demo lifts 5 cm; the twin's object, untouched, stays: final error = the lift, ratio 0
    assert tvd["pos_err_final_m"] == pytest.approx(0.055, abs=3e-3) and tvd["lift_ratio"] == pytest.approx(0, abs=0.05)
    assert 0.025 <= tvd["pos_err_mean_m"] <= 0.032 and tvd["played_s"] == pytest.approx(0.8)
    out = capsys.readouterr().out
    assert "perturbed twins (seed 5):" in out and "twin vs demo:" in out
    # the set benchmark reads the same keys
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import demo_set

    summ = demo_set.dry_run_summary(rep)
    assert summ["perturbed"]["completion_rate"] == pert["completion_rate"]
    assert summ["perturbed"]["object_pos_err_final_m"] == pert["object_pos_err_final_m"]
    assert summ["twin_vs_demo"] == {k: tvd[k] for k in demo_set.TWIN_VS_DEMO_KEYS}


def test_cli_without_kinref_says_why_and_refuses_bad_counts(tmp_path):
    from spider_deploy.cli import main
    from spider_deploy.formats.episode import save_episode

    path = tmp_path / "ep.npz"
    save_episode(synthetic_episode(duration=0.8, model_identity="project"), path)
    args = ["dry-run", str(path), "--log", str(tmp_path / "l.npz"), "--report", str(tmp_path / "r.json"), "--no-rrd"]
    assert main(args + ["--perturb", "-1"]) == 2
    assert main(args + ["--perturb", "1", "--perturb-seed", "-3"]) == 2
    assert main(args) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["twin_vs_demo"] is None and "kinematic reference" in rep["twin_vs_demo_why"]
    assert "perturbed" not in rep


def test_batch_dry_run_runs_the_perturbed_twins(tmp_path):
    """``batch --dry-run-twins K``: the job's dry-run runs K perturbed twins and compares with
    the demo's object from the job's kinematic reference; the summary's mean completion."""
    from spider_deploy.commands.batching.jobs import Settings
    from spider_deploy.commands.batching.summary import summarize
    from spider_deploy.commands.batching.work import KINREF_NAME, PERTURB_SEED, _check_and_dry_run
    from spider_deploy.formats.kinref import save_kinref

    ep = synthetic_episode(duration=0.8, model_identity="project")
    save_kinref(_kinref_for(ep), tmp_path / KINREF_NAME)
    seconds: dict = {}
    out = _check_and_dry_run(ep, tmp_path, Settings(dry_run_twins=2), seconds)
    tw = out["twins"]
    assert tw["requested"] == tw["run"] == 2 and tw["seed"] == PERTURB_SEED and tw["note"] is None
    assert len(tw["object_pos_err_final_m"]) == 2 and 0.0 <= tw["completion_rate"] <= 1.0
    rep = json.loads((tmp_path / "dry_run.json").read_text())
    assert rep["perturbed"]["completion_rate"] == tw["completion_rate"]
    assert out["dry_run"]["twin_vs_demo"]["pos_err_final_m"] == pytest.approx(0.055, abs=3e-3)
    rec = {"job": "a", "status": "done", "frames": 10, "metrics": {}, "preflight": out["preflight"],
           "dry_run": out["dry_run"], "twins": tw}
    s = summarize([rec], ran=["a"], wall_s=1.0)
    assert s["perturbed_completion_rate"] == tw["completion_rate"] and s["perturbed_jobs"] == 1
