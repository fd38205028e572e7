"""End to end: a short retarget of the default demo (ci preset), determinism, the CLI, feasibility."""

from __future__ import annotations

import argparse
import json

import mujoco
import numpy as np
import pytest

from retarget.feasibility import FeasibilityConfig, divergent_segments, inverse_dynamics, replay
from retarget.pipeline import PipelineConfig, report_keys, retarget, truncate_demo
from spider_deploy.demos.default import make_default_demo
from spider_deploy.formats import load_episode, load_kinref, save_episode


@pytest.fixture(scope="module")
def demo():
    return make_default_demo(seed=0)


@pytest.fixture(scope="module")
def short_run(demo):
    """~1 s of the default demo (rest and approach) with the ci preset."""
    cfg = PipelineConfig(preset="ci", duration=1.0, seed=3, refine=False)
    return retarget(demo, cfg, command="test")


def test_short_retarget_writes_a_valid_episode_and_report(short_run, tmp_path):
    out = short_run
    r = out.report
    for k in report_keys():
        assert k in r, k
    for k in ("success_spider", "success_strict", "object_pos_err_mean_m", "object_rot_err_mean_rad",
              "object_pos_err_final_m", "lift_ratio"):
        assert k in r["ik_only"], k
    assert r["robot"] == "franka_allegro" and r["backend"] == "cpu" and r["preset"] == "ci"
    # the approach touches nothing: no contact load on the robot
    assert r["contact_load"]["axes"] == ["x", "y", "z"] and max(r["contact_load"]["peak_n"]) < 1.0
    assert r["frames"] == 31 and r["sim_steps"] > 0 and r["wall_s"] > 0
    # the object rests during the first second: both trajectories keep it in place
    assert r["object_pos_err_mean_m"] < 0.01 and r["ik_only"]["object_pos_err_mean_m"] < 0.01
    ep = out.episode
    assert ep.dt == pytest.approx(0.005)
    assert ep.q.shape == (201, 23) and ep.joint_names == out.prepared.kin.names
    assert np.all(np.isfinite(ep.tau_ff))
    lim = out.prepared.kin.spec.limits()
    assert np.all(ep.q >= lim["lower"] - 1e-9) and np.all(ep.q <= lim["upper"] + 1e-9)
    path = save_episode(ep, tmp_path / "ep.npz")
    back = load_episode(path)
    np.testing.assert_array_equal(back.q, ep.q)
    assert json.loads(back.metrics)["frames"] == 31
    prov = json.loads(back.provenance)
    assert prov["demo_hash"] == make_default_demo(0).content_hash and prov["command"] == "test"
    assert truncate_demo(make_default_demo(0), 1.0).n_frames == 31
    kr = out.kinref
    assert kr.qpos.shape == (201, 23) and kr.residual_names[:2] == ("palm_pos", "palm_rot")
    # the IK follows the human palm while the hand moves slowly (the first 0.3 s); the faster
    # reach after it asks the arm for up to 6x its acceleration limits, and the reference is
    # the limit-respecting smoothing of the IK (IKConfig.limit_fraction), within the limits
    assert kr.residual("palm_pos")[: int(round(0.3 / ep.dt))].max() < 0.02
    lim_rep = out.report["ik"]["limits"]
    assert lim_rep["ok"] and max(lim_rep["acc_peak_of_limit"].values()) <= 0.8 + 1e-6


def test_a_stretch_without_contact_is_not_a_success(short_run):
    """The first second of the default demo (rest, approach) touches nothing: the object
    rests and is tracked perfectly, but nothing was manipulated, so neither rule holds."""
    r = short_run.report
    assert r["tracking_spider"] and r["ik_only"]["tracking_spider"]
    assert r["success_spider"] is False and r["success_strict"] is False
    assert r["contact_check"]["demo_contact_s"] == 0.0 and "nothing is manipulated" in r["contact_check"]["reason"]
    # the export's own check of the pre-flight's margins
    assert r["export"]["deployable"]["ok"], r["export"]["deployable"]["violations"]


def test_a_demo_whose_hand_never_reaches_the_object_is_refused(demo, tmp_path, capsys):
    """The hand 1 km from the object: no fingertip ever touches it, there is nothing to
    retarget (exit 2, naming the closest approach), never a success."""
    import dataclasses

    from spider_deploy.cli import main
    from spider_deploy.errors import FormatError
    from spider_deploy.formats.demo import save_hoi_npz

    off = np.array([1000.0, 0.0, 0.0])
    far = dataclasses.replace(
        demo, wrist_pose=np.concatenate([demo.wrist_pose[:, :3] + off, demo.wrist_pose[:, 3:]], axis=1),
        fingertips=demo.fingertips + off,
        right_keypoints=None if demo.right_keypoints is None else demo.right_keypoints + off)
    with pytest.raises(FormatError, match="nothing to retarget"):
        retarget(far, PipelineConfig(preset="ci", duration=1.0))
    path = save_hoi_npz(far, tmp_path / "far.npz")
    code = main(["retarget", str(path), "-o", str(tmp_path / "ep.npz"), "--preset", "ci", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "no fingertip touches the object" in err and "999.8 m" in err
    assert not (tmp_path / "ep.npz").exists()


def test_the_episode_records_the_variations_and_their_seed(short_run):
    """The ci preset's two worlds: the drawn values, the seed they were drawn with, the
    distribution and the score, in the episode and the report."""
    from retarget.robust import VARIATION_FIELDS, VariationSet, sample_variations

    var = short_run.episode.variations_data
    assert var["seed"] == 3 and var["optimizer_seed"] == 3 and var["names"] == list(VARIATION_FIELDS)
    assert var["distribution"]["n_variations"] == 2 and var["score"] == "worst"
    redrawn = sample_variations(PipelineConfig(preset="ci", seed=3).optimizer_config().variations)
    np.testing.assert_allclose(VariationSet(np.array(var["values"])).values, redrawn.values)
    assert short_run.report["variations"] == var
    assert 3 in short_run.episode.seeds.tolist()


def test_same_seed_same_episode(short_run, demo):
    cfg = PipelineConfig(preset="ci", duration=1.0, seed=3, refine=False)
    again = retarget(demo, cfg, placement=short_run.prepared.placement)
    np.testing.assert_array_equal(again.episode.q, short_run.episode.q)
    np.testing.assert_array_equal(again.final.object_pose, short_run.final.object_pose)


def test_feasibility_replay_wrenches_and_inverse_dynamics(short_run):
    prep = short_run.prepared
    pb = prep.problem
    rep = replay(pb, pb.ctrl_ref[:-1])
    np.testing.assert_allclose(rep.object_pose, short_run.ik_only.object_pose)  # replay is deterministic
    assert rep.contact_wrench.shape[0] == pb.n_rows and rep.tip_contact.shape == (pb.n_rows, 4)
    # at rest (row 0, zero velocity and acceleration) the inverse dynamics is the gravity load:
    # compare with MuJoCo's bias force of the robot alone (no gravity compensation)
    from spider_deploy.robots import models

    m = models.load_model("franka_allegro")
    m.body_gravcomp[:] = 0.0
    d = mujoco.MjData(m)
    q = pb.qpos_robot_ref[0]
    for i, n in enumerate(prep.kin.names):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = q[i]
    mujoco.mj_forward(m, d)
    dofs = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in prep.kin.names]
    tau = inverse_dynamics(prep.kin, q[None], np.zeros((1, 23)), np.zeros((1, 23)))[0]
    np.testing.assert_allclose(tau, d.qfrc_bias[dofs], atol=1e-3)
    feas = short_run.feasibility
    assert feas.penetration_ok and feas.max_penetration_m["robot_object"] < 0.006


def test_divergent_segments():
    N = 100
    demo = np.zeros((N, 2), bool)
    demo[20:80] = True
    sim = demo.copy()
    sim[40:70, :] = False  # both tips lose the object for 0.3 s
    err = np.zeros(N)
    segs = divergent_segments(sim, demo, err, 0.01, FeasibilityConfig(window=0.1, min_segment=0.1))
    assert len(segs) == 1 and 35 <= segs[0][0] <= 45 and 65 <= segs[0][1] <= 75
    err[90:] = 0.05  # the object drifts away at the end
    segs = divergent_segments(demo, demo, err, 0.01, FeasibilityConfig(min_segment=0.05))
    assert segs == [(90, 100)]


def test_cli_writes_every_artifact(tmp_path, short_run):
    from spider_deploy.commands.retarget import add_retarget_parser, retarget_main
    from spider_deploy.formats.placement import save_placement

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    add_retarget_parser(sub)
    pl = save_placement(short_run.prepared.placement, tmp_path / "pl.json")
    ep = tmp_path / "out" / "episode.npz"
    rp = tmp_path / "out" / "report.json"
    argv = ["retarget", "default", "-o", str(ep), "--report", str(rp), "--preset", "ci", "--duration", "0.5",
            "--placement", str(pl), "--no-refine", "--quiet", "--set", "targets.grip_depth=0.015"]
    args = parser.parse_args(argv)
    code = retarget_main(args)
    rep = json.loads(rp.read_text())
    assert code == (0 if rep["success_spider"] else 1)
    assert ep.is_file() and (tmp_path / "out" / "episode.kinref.npz").is_file()
    assert (tmp_path / "out" / "episode.placement.json").is_file() and rp.with_suffix(".png").is_file()
    assert load_kinref(tmp_path / "out" / "episode.kinref.npz").robot_name == "franka_allegro"
    assert rep["frames"] == 16 and rep["preset"] == "ci"
    assert rep["timings_s"]["ik_cached"] is False
    # a second run reuses the cached kinematic reference (same demo, model, clock, settings)
    q1 = load_episode(ep).q
    code2 = retarget_main(parser.parse_args([*argv, "--force"]))  # the outputs exist now
    rep2 = json.loads(rp.read_text())
    assert rep2["timings_s"]["ik_cached"] is True and code2 == code
    np.testing.assert_allclose(load_episode(ep).q, q1, atol=1e-12)  # the same episode from the cache
    with pytest.raises(SystemExit):
        parser.parse_args(["retarget", "default", "-o", str(ep), "--robot", "nope"])


def test_cached_kinref_must_fit(short_run, demo):
    import dataclasses

    from retarget.pipeline import kinref_matches
    from spider_deploy.errors import ConfigError

    cfg = PipelineConfig(preset="ci", duration=1.0, seed=3, refine=False)
    kr = short_run.kinref
    assert kinref_matches(kr, demo, cfg) is None
    assert "clock" in kinref_matches(kr, demo, dataclasses.replace(cfg, duration=0.5))
    other = make_default_demo(seed=1)
    assert "demo hash" in kinref_matches(kr, other, cfg)
    assert "robot" in kinref_matches(kr, demo, dataclasses.replace(cfg, robot="allegro_floating"))
    from retarget.kinematic import IKConfig

    assert "settings" in kinref_matches(kr, demo, dataclasses.replace(cfg, ik=IKConfig(iterations=9)))
    with pytest.raises(ConfigError, match="does not fit"):
        retarget(other, cfg, kinref=kr)


def test_physics_inputs_round_trip_a_file_and_name_bad_fields(short_run, tmp_path):
    """The GPU benchmark runs the pipeline's physics stage from a file: the inputs survive
    an npz without pickle, and a broken one is refused naming the field."""
    from retarget.physics_stage import PhysicsInputs
    from spider_deploy.errors import ConfigError, FormatError

    prep = short_run.prepared
    inp = PhysicsInputs.from_prepared(prep)
    assert inp.control_names == prep.kin.names
    lim = prep.kin.spec.limits()
    assert np.all(inp.control_limits["lower"] >= lim["lower"]) and np.all(inp.control_limits["upper"] <= lim["upper"])
    np.savez(tmp_path / "p.npz", **inp.to_arrays())
    z = np.load(tmp_path / "p.npz", allow_pickle=False)
    back = PhysicsInputs.from_arrays(z)
    assert back.control_names == inp.control_names and back.hand_joint_names == inp.hand_joint_names
    for k in ("lower", "upper", "vel", "acc", "jerk"):
        np.testing.assert_array_equal(back.control_limits[k], inp.control_limits[k])
    # the same metrics as the pipeline's evaluation of its own replay
    m = back.evaluate(short_run.ik_only)
    assert m.object_pos_err_mean_m == pytest.approx(short_run.ik_only_metrics.object_pos_err_mean_m, abs=1e-12)
    # the commit filter keeps the fingers above the table and within the limits' fraction
    f = back.commit_filter(prep.problem, PipelineConfig(preset="ci").optimizer_config())
    plan = np.repeat(prep.problem.ctrl_ref[:1], 20, axis=0)
    plan[10:] += 0.3  # a step: the filter must smooth it
    out = f(prep.problem.ctrl_ref[:3], plan)
    assert out.shape == plan.shape and np.abs(np.diff(out, axis=0)).max() < 0.3
    arrays = inp.to_arrays()
    del arrays["phys_limit_jerk"]
    with pytest.raises(FormatError, match="phys_limit_jerk"):
        PhysicsInputs.from_arrays(arrays)
    bad = dict(inp.control_limits, vel=inp.control_limits["vel"][:-1])
    with pytest.raises(ConfigError, match="vel"):
        PhysicsInputs(inp.control_names, inp.hand_joint_names, bad, inp.torque_limits, inp.table_height,
                      inp.demo_times, inp.demo_object_pose)


def test_a_plan_made_elsewhere_exports_like_the_pipelines_own(demo, short_run):
    """``retarget(plan=...)`` (the GPU benchmark's plans) replays, checks and exports a given
    plan exactly as the pipeline exports its own optimized plan; a wrong plan is refused."""
    from spider_deploy.errors import ConfigError

    cfg = PipelineConfig(preset="ci", duration=1.0, seed=3, refine=False)
    plan = short_run.result.ctrl
    out = retarget(demo, cfg, plan=plan, kinref=short_run.kinref)
    assert out.result is None and json.loads(out.episode.provenance)["plan"] == "given"
    np.testing.assert_allclose(out.episode.q, short_run.episode.q, atol=1e-12)
    assert out.metrics.object_pos_err_mean_m == pytest.approx(short_run.metrics.object_pos_err_mean_m, abs=1e-12)
    with pytest.raises(ConfigError, match="plan must be finite"):
        retarget(demo, cfg, plan=plan[:-1], kinref=short_run.kinref)
    bad = plan.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ConfigError, match="plan must be finite"):
        retarget(demo, cfg, plan=bad, kinref=short_run.kinref)


def test_the_export_keeps_a_plan_by_its_strict_success_or_its_score():
    """The export tries lighter smoothing until its re-simulation keeps the plan: a strict
    plan must stay strict; a plan that was not strict must not score worse by more than
    EXPORT_KEEP_SCORE (an 8 Hz export that knocked a held wine glass over, 10.3 -> 22.9 cm,
    used to be taken because the plan was not strict)."""
    from retarget.evaluate import TrackingMetrics
    from retarget.physics_stage import score
    from retarget.pipeline import EXPORT_KEEP_SCORE, export_keeps

    def m(pos, final, strict):
        return TrackingMetrics(pos, final, final, 0.4, 0.4, 0.4, 0.0, 0.1, 0.0, strict, strict, strict, strict)

    plan = m(0.103, 0.038, False)
    assert not export_keeps(plan, m(0.229, 0.194, False))
    assert export_keeps(plan, m(0.104, 0.038, False))
    edge = m(0.103 + EXPORT_KEEP_SCORE * 0.99, 0.038, False)
    assert score(edge) - score(plan) < EXPORT_KEEP_SCORE and export_keeps(plan, edge)
    assert not export_keeps(plan, m(0.103 + EXPORT_KEEP_SCORE * 1.01, 0.038, False))
    # a strict plan: only strict success counts (a better score without it does not)
    strict = m(0.012, 0.03, True)
    assert export_keeps(strict, m(0.015, 0.035, True))
    assert not export_keeps(strict, m(0.011, 0.02, False))


def test_a_stretch_shorter_than_half_a_second_is_refused_before_any_work(demo):
    from retarget.pipeline import prepare
    from spider_deploy.errors import ConfigError, FormatError

    with pytest.raises(ConfigError, match=r"PipelineConfig.duration 0.2 s: retargeting needs at least 0.5 s"):
        PipelineConfig(preset="ci", duration=0.2)
    with pytest.raises(FormatError, match=r"the demo lasts 0.333 s \(10 frames at 30 Hz\); retargeting needs at least 0.5 s"):
        prepare(truncate_demo(demo, 0.3), PipelineConfig(preset="ci"))


def test_the_report_counts_what_the_refinement_ran(demo):
    """A refinement's ticks, iterations and seconds per iteration are in the report, and it
    ran at least the iterations its estimate assumed (the guided floor per tick)."""
    from retarget.physics_stage import least_iterations_per_tick, refinement_config

    cfg = PipelineConfig(preset="ci", duration=1.5, seed=0)
    res = retarget(demo, cfg, command="test")
    ref = res.report["refinement"]
    assert ref["attempted"], ref  # the 1.5 s of the default demo diverges at the grasp (0.8 s)
    assert ref["ticks"] >= 1 and ref["seconds_per_iteration"] > 0
    floor = least_iterations_per_tick(refinement_config(cfg.optimizer_config(), cfg.refine_guidance), guided=True)
    assert ref["iterations"] >= ref["ticks"] * floor
    assert ref["estimate_iteration_factor"] >= 1.0 and ref["estimate_s"] > 0
