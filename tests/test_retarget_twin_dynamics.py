"""retarget --twin-dynamics: a fitted twin is the centre of the retargeting world — the
scene takes its values (exactly the named fields), the variations' latency is centred on
its hand latency, a file of another robot is refused, the report and the episode record it."""

from __future__ import annotations

import hashlib
import json

import mujoco
import numpy as np
import pytest

from retarget.config import VariationConfig
from retarget.pipeline import PipelineConfig
from retarget.robust import VariationSet, sample_variations
from retarget.twin_centre import TwinCentre, apply_twin_dynamics, centre_latency, load_twin_centre
from spider_deploy.cli import main
from spider_deploy.errors import ConfigError
from spider_deploy.formats.twin_dynamics import TwinDynamics, save_twin_dynamics
from spider_deploy.robots import get_robot_spec
from spider_deploy.scene import OBJECT_BODY, ObjectSpec, TableSpec, build_scene

ROBOT = get_robot_spec("franka_allegro")
HAND = ROBOT.hand.joint_names
ARM = ROBOT.arm.joint_names

FITTED = TwinDynamics(
    hand_damping=tuple(0.04 + 0.001 * i for i in range(16)),
    hand_armature=tuple(0.003 + 0.0001 * i for i in range(16)),
    hand_gear_coulomb_nm=0.025,
    hand_torque_scale=0.8,
    hand_latency_s=0.012,
    arm_frictionloss=(0.5, 0.4, 0.3, 0.3, 0.2, 0.1, 0.1),
    arm_armature=(0.2, 0.2, 0.2, 0.2, 0.1, 0.1, 0.1),
    impedance_stiffness=(3300.0, 3300.0, 3300.0, 2750.0, 2750.0, 2200.0, 2200.0),
    object_mass=0.25,
    object_friction=(0.7, 0.01, 0.0002),
)


def _scene():
    v = np.array([[x, y, z] for x in (-0.03, 0.03) for y in (-0.03, 0.03) for z in (-0.03, 0.03)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                  [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    obj = ObjectSpec.from_mesh("box", v, f, np.array([0.55, 0.0, 0.03, 1.0, 0.0, 0.0, 0.0]), density=500.0)
    return build_scene("franka_allegro", obj, table=TableSpec(height=0.0), timestep=0.005)


def _fields(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every model array the twin's dynamics could touch (and their neighbours)."""
    return {k: np.array(getattr(m, k), copy=True) for k in (
        "dof_damping", "dof_frictionloss", "dof_armature", "jnt_actfrcrange", "actuator_gainprm", "actuator_biasprm",
        "actuator_forcerange", "body_mass", "body_inertia", "geom_friction", "body_pos", "geom_size", "jnt_range",
        "actuator_ctrlrange")}


def _ids(m, kind, names):
    return np.array([mujoco.mj_name2id(m, kind, n) for n in names])


def test_apply_changes_exactly_the_named_fields():
    sc = _scene()
    before = _fields(sc.compile())
    centre = TwinCentre(FITTED, "franka_allegro", gear_compensation_nm=0.01)
    rec = apply_twin_dynamics(sc.spec, centre, ROBOT, latency_dt=0.005)
    m = sc.compile()
    after = _fields(m)
    J = mujoco.mjtObj.mjOBJ_JOINT
    hd = m.jnt_dofadr[_ids(m, J, HAND)]
    ad = m.jnt_dofadr[_ids(m, J, ARM)]
    hj = _ids(m, J, HAND)
    ha = _ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, HAND)
    aa = _ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, ARM)
    ob = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
    og = np.flatnonzero(m.geom_bodyid == ob)
    want = {k: v.copy() for k, v in before.items()}
    want["dof_damping"][hd] = FITTED.hand_damping
    # the gear's dry friction less the driver's compensation (0.025 - 0.01) on every hand joint
    want["dof_frictionloss"][hd] = before["dof_frictionloss"][hd] + 0.015
    want["dof_frictionloss"][ad] = FITTED.arm_frictionloss
    want["dof_armature"][hd] = FITTED.hand_armature
    want["dof_armature"][ad] = FITTED.arm_armature
    want["jnt_actfrcrange"][hj] *= 0.8
    want["actuator_gainprm"][ha, 0] *= 0.8
    want["actuator_biasprm"][ha, 1:3] *= 0.8
    want["actuator_forcerange"][ha] *= 0.8
    want["actuator_gainprm"][aa, 0] = FITTED.impedance_stiffness
    want["actuator_biasprm"][aa, 1] = -np.array(FITTED.impedance_stiffness)
    want["body_mass"][ob] = 0.25
    want["body_inertia"][ob] *= 0.25 / before["body_mass"][ob]
    want["geom_friction"][og] = FITTED.object_friction
    for k in want:
        np.testing.assert_allclose(after[k], want[k], rtol=1e-12, atol=1e-15, err_msg=k)
    assert after["body_mass"][ob] != before["body_mass"][ob]  # the edit did something
    assert set(rec["applied"]) == {"hand_damping", "hand_gear_coulomb_nm", "hand_armature", "hand_torque_scale",
                                   "arm_frictionloss", "arm_armature", "impedance_stiffness", "object_mass",
                                   "object_friction", "hand_latency_s"}
    assert rec["applied"]["hand_gear_coulomb_nm"] == pytest.approx(0.015)
    assert rec["applied"]["hand_latency_s"]["nominal_steps"] == 2  # round(0.012 / 0.005)
    assert rec["clipped"] == {} and rec["robot_name"] == "franka_allegro"


def test_compensation_beyond_the_fitted_friction_is_clipped_and_the_default_file_changes_nothing():
    sc = _scene()
    before = _fields(sc.compile())
    rec = apply_twin_dynamics(sc.spec, TwinCentre(TwinDynamics(hand_gear_coulomb_nm=0.004), gear_compensation_nm=0.01),
                              ROBOT)
    after = _fields(sc.compile())
    for k in before:
        np.testing.assert_array_equal(after[k], before[k], err_msg=k)
    assert rec["applied"] == {"hand_gear_coulomb_nm": 0.0} and rec["clipped"] == {"hand_gear_coulomb_nm": 0.006}
    sc2 = _scene()
    rec2 = apply_twin_dynamics(sc2.spec, TwinDynamics(), ROBOT)  # Franka's default impedance: the scene's already
    assert rec2["applied"] == {}
    for k in before:
        np.testing.assert_array_equal(_fields(sc2.compile())[k], before[k], err_msg=k)


def test_arm_fields_for_a_robot_without_an_arm_are_refused():
    sc = build_scene("allegro_floating", None, timestep=0.005)
    with pytest.raises(ConfigError, match="arm_frictionloss"):
        apply_twin_dynamics(sc.spec, TwinDynamics(arm_frictionloss=(0.1,) * 7), get_robot_spec("allegro_floating"))


def test_a_file_of_another_robot_is_refused(tmp_path):
    p = tmp_path / "twin.json"
    save_twin_dynamics(FITTED, p, robot_name="fr3_allegro", created_utc="2026-12-24T10:00:00Z")
    with pytest.raises(ConfigError, match="robot_name is 'fr3_allegro', the run's robot 'franka_allegro'"):
        load_twin_centre(p, robot="franka_allegro")
    c = load_twin_centre(p, robot="fr3_allegro")
    assert c.sha256 == hashlib.sha256(p.read_bytes()).hexdigest() and c.created_utc == "2026-12-24T10:00:00Z"
    with pytest.raises(ConfigError, match="fr3_allegro"):
        PipelineConfig(robot="franka_allegro", twin_dynamics=c)


def test_latency_centred_in_the_variation_set():
    vc = VariationConfig(n_variations=9, latency_steps=(0, 2), seed=1)
    assert centre_latency(vc, 1).latency_steps == (0, 2)
    assert centre_latency(vc, 3).latency_steps == (2, 4)
    assert centre_latency(vc, 0).latency_steps == (0, 1)
    assert centre_latency(VariationConfig(latency_steps=(0, 3)), 4).latency_steps == (3, 6)
    cfg = PipelineConfig(preset="cpu", dt=0.005, twin_dynamics=TwinCentre(FITTED, "franka_allegro"))
    var = cfg.optimizer_config().variations
    assert var.latency_steps == (1, 3) and var.nominal_latency_steps == 2  # 12 ms at 5 ms: 2 steps
    vs = sample_variations(var)
    lat = vs.latency
    assert lat[0] == 2 and set(lat[1:]) <= {1, 2, 3} and set(lat[1:]) == {1, 2, 3}
    assert np.mean(lat[1:]) == pytest.approx(2.0, abs=0.5)
    np.testing.assert_array_equal(vs.values[0, :5], [1, 1, 1, 0, 0])
    # without a twin nothing moves: the same draws as before, row 0 without latency
    plain = PipelineConfig(preset="cpu", dt=0.005).optimizer_config().variations
    assert plain.nominal_latency_steps == 0 and plain.latency_steps == (0, 2)
    np.testing.assert_array_equal(sample_variations(plain).values[1:, :5], vs.values[1:, :5])
    assert sample_variations(plain).latency[0] == 0
    # the nominal world may carry a latency, never other factors
    assert VariationSet.nominal(2).latency.tolist() == [2]
    with pytest.raises(ConfigError, match="nominal"):
        VariationSet(np.array([[1.0, 1.1, 1, 0, 0, 2]]))
    with pytest.raises(ConfigError, match="latency"):
        VariationSet(np.array([[1.0, 1, 1, 0, 0, 1.5]]))


def test_cli_records_the_twin_file_in_the_report_and_the_episode(tmp_path, capsys):
    from spider_deploy.formats.episode import load_episode

    twin = tmp_path / "twin.json"
    save_twin_dynamics(FITTED, twin, robot_name="franka_allegro", created_utc="2026-12-24T09:30:00Z")
    ep, rp = tmp_path / "ep.npz", tmp_path / "ep.json"
    code = main(["retarget", "default", "-o", str(ep), "--report", str(rp), "--preset", "ci", "--duration", "0.5",
                 "--quiet", "--ik-only", "--twin-dynamics", str(twin)])
    assert code in (0, 1)
    assert "twin dynamics" in capsys.readouterr().out
    rep = json.loads(rp.read_text())
    rec = rep["scene"]["twin_dynamics"]
    assert rec["sha256"] == hashlib.sha256(twin.read_bytes()).hexdigest()
    assert rec["robot_name"] == "franka_allegro" and rec["created_utc"] == "2026-12-24T09:30:00Z"
    assert "object_mass" in rec["applied"] and "hand_torque_scale" in rec["applied"]
    # the driver's default compensation (the prior, 0.01 N·m) off the fitted 0.025 N·m
    assert rec["gear_compensation_nm"] == pytest.approx(0.01)
    assert rec["applied"]["hand_gear_coulomb_nm"] == pytest.approx(0.015)
    assert "hand_latency_s" in rec["not_applied"]  # --ik-only: no variations to centre
    assert rep["variations"]["twin_dynamics"] == rec
    assert load_episode(ep).variations_data["twin_dynamics"] == rec
    # another robot's file: refused before any work, naming both
    other = tmp_path / "fr3.json"
    save_twin_dynamics(FITTED, other, robot_name="fr3_allegro")
    code = main(["retarget", "default", "-o", str(tmp_path / "ep2.npz"), "--preset", "ci", "--duration", "0.5",
                 "--quiet", "--ik-only", "--twin-dynamics", str(other)])
    err = capsys.readouterr().err
    assert code == 2 and "robot_name is 'fr3_allegro'" in err and "franka_allegro" in err
    assert not (tmp_path / "ep2.npz").exists()


def test_cli_optimizes_around_the_twin_latency(tmp_path):
    """A physics run (ci preset, two worlds): the nominal world carries the twin's 2 steps,
    the drawn one lies in the range centred on them; the episode records both and the file."""
    from spider_deploy.formats.episode import load_episode

    twin = tmp_path / "twin.json"
    save_twin_dynamics(TwinDynamics(hand_latency_s=0.012, hand_torque_scale=0.9), twin, robot_name="franka_allegro")
    ep = tmp_path / "ep.npz"
    code = main(["retarget", "default", "-o", str(ep), "--preset", "ci", "--duration", "0.5", "--quiet",
                 "--threads", "1", "--twin-dynamics", str(twin)])
    assert code in (0, 1)
    var = load_episode(ep).variations_data
    lat = [row[var["names"].index("latency")] for row in var["values"]]
    assert lat[0] == 2 and all(1 <= v <= 3 for v in lat[1:]) and len(lat) == 2
    assert var["distribution"]["latency_steps"] == [1, 3] and var["distribution"]["nominal_latency_steps"] == 2
    assert var["twin_dynamics"]["applied"]["hand_latency_s"]["nominal_steps"] == 2
    assert var["twin_dynamics"]["applied"]["hand_torque_scale"] == pytest.approx(0.9)
