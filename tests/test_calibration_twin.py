"""Twin identification: the excitation episode, the parameters' mapping onto the twin, the
replay of a log through the twin's drivers, a fit of hidden parameters, the twin-dynamics
file's record, and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

import hardware
from calibration.excite import ExcitationConfig, excitation_episode
from calibration.identify import (
    LATENCY_GRID_S,
    PARAMETERS,
    IdentifyConfig,
    conditioning,
    dynamics_for,
    identify,
    latency_search,
    play_index,
    prediction_error,
    replay,
)
from calibration.rig import twin_hand_factory
from hardware.twin.allegro_firmware import FaultInjection, FirmwareConfig, firmware_for
from spider_deploy.cli import main
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.episode import load_episode
from spider_deploy.formats.execlog import load_execlog
from spider_deploy.formats.twin_dynamics import (
    TwinDynamics,
    load_twin_dynamics,
    load_twin_dynamics_record,
    save_twin_dynamics,
)
from spider_deploy.robots import get_robot_spec

ROBOT = get_robot_spec("franka_allegro")
SHORT = ExcitationConfig(duration_s=2.6, hold_s=0.5, ramp_s=0.4)


def test_the_excitation_is_safe_and_rests_at_both_ends():
    ep = excitation_episode("franka_allegro")
    rep = hardware.preflight(ep, ROBOT)
    assert rep.ok, rep.to_text()
    lim = ROBOT.limits()
    q = ep.q
    assert np.all(q >= lim["lower"] + 0.04) and np.all(q <= lim["upper"] - 0.04)
    v = np.abs(np.diff(q, axis=0)) / ep.dt
    assert np.all(v.max(axis=0) <= 0.5 * lim["vel"] + 1e-9)
    hold = int(0.5 / ep.dt)
    assert np.ptp(q[:hold], axis=0).max() == 0.0 and np.ptp(q[-hold:], axis=0).max() == 0.0
    moving = np.ptp(q, axis=0)
    hand = moving[len(ROBOT.arm_joints):]
    assert np.all(moving > 0.01) and hand.max() > 0.3  # every joint moves, the fingers a lot
    # abduction joints move together (fingers never close in on each other)
    j0 = [ROBOT.joint_names.index(n) for n in ("index_j0", "middle_j0", "ring_j0")]
    assert np.allclose(np.diff(q[:, j0], axis=1) - np.diff(q[0, j0]), 0.0, atol=1e-12)
    assert not np.array_equal(excitation_episode("franka_allegro", ExcitationConfig(seed=1)).q, q)
    with pytest.raises(ConfigError, match="do not fit in"):
        ExcitationConfig(duration_s=1.0)


def test_parameters_map_onto_the_twin_and_its_firmware():
    d = dynamics_for({"hand_torque_scale": 1.2, "hand_damping": 0.07, "hand_latency_s": 0.002,
                      "arm_stiffness_scale": 0.5, "arm_frictionloss": 0.3})
    assert d.hand_damping == (0.07,) * 16 and d.arm_frictionloss == (0.3,) * 7
    assert d.impedance_stiffness[0] == pytest.approx(1500.0)
    fw, faults = firmware_for(d)
    assert fw.max_torque_nm == pytest.approx(0.84) and faults.delay_s == pytest.approx(0.002)
    assert firmware_for(None) == (FirmwareConfig(), FaultInjection())
    with pytest.raises(ConfigError, match=r"unknown twin parameter\(s\) \['hand_mass'\]"):
        dynamics_for({"hand_mass": 1.0})
    with pytest.raises(ConfigError, match="hand_torque_scale 9.0 outside"):
        TwinDynamics(hand_torque_scale=9.0)
    with pytest.raises(ConfigError, match=r"IdentifyConfig: unknown parameter\(s\) \['x'\]"):
        IdentifyConfig(parameters=("x",))


def test_the_latency_search_walks_the_profile_from_a_biased_start():
    """The coarse pass (at wrong continuous values) points at 5 ms; the profile (each latency's
    own fit) is lowest at 3 ms. The descent reaches it, measures both neighbours, and goes on
    only as far as the confidence bound reaches."""
    truth = np.array([9.0, 5.0, 2.0, 0.3, 1.5, 4.0, 8.0, 12.0, 17.0, 23.0, 30.0])
    coarse = [20.0, 19.0, 18.0, 17.5, 17.2, 17.0, 17.3, 18.0, 19.0, 20.0, 21.0]
    calls = []

    def profile_at(i, near):
        calls.append((i, near))
        return float(truth[i])

    best, prof = latency_search(profile_at, coarse, LATENCY_GRID_S)
    assert best == 3 and set(prof) == {2, 3, 4, 5} and calls[0] == (5, None)
    assert all(near is not None and abs(near - i) == 1 for i, near in calls[1:])  # warm starts from a neighbour
    # a bound wide enough to hold 2 ms and 4 ms: their outer neighbours get measured too
    best, prof = latency_search(lambda i, near: float(truth[i]), coarse, LATENCY_GRID_S, bound=lambda o: o + 1.8)
    assert best == 3 and set(prof) == {1, 2, 3, 4, 5}
    with pytest.raises(ConfigError, match="3 coarse values for 11 grid points"):
        latency_search(profile_at, [1.0, 2.0, 3.0])


def test_conditioning_names_the_combination_the_data_cannot_separate():
    rng = np.random.default_rng(0)
    a, b, c = rng.normal(size=(3, 500))
    J = np.stack([a, 2.0 * a + 1e-3 * b, c, 5 * b], axis=1)  # columns 0 and 1 act (almost) alike
    out = conditioning(J, ["p", "q", "r", "s"], {"hand": [0, 1], "arm": [2, 3]})
    assert out["hand"]["condition"] > 1e3 and out["arm"]["condition"] < 2.0
    w = out["hand"]["weakest"]
    assert abs(abs(w["p"]) - abs(w["q"])) < 1e-3 and w["p"] * w["q"] < 0  # p up, q down: the residual keeps
    dead = conditioning(np.zeros((10, 1)), ["p"], {"hand": [0]})
    assert dead["hand"]["unexcited"] == ["p"] and dead["hand"]["condition"] == np.inf


@pytest.fixture(scope="module")
def hidden_logs(tmp_path_factory):
    """Two short excitation logs (seeds 0 and 1) of a twin with hidden hand parameters."""
    hidden = {"hand_torque_scale": 0.75, "hand_damping": 0.065, "hand_latency_s": 0.003}
    dyn = dynamics_for(hidden)
    d = tmp_path_factory.mktemp("twinlogs")
    paths = []
    for seed in (0, 1):
        ep = excitation_episode("franka_allegro", ExcitationConfig(duration_s=SHORT.duration_s, hold_s=SHORT.hold_s,
                                                                   ramp_s=SHORT.ramp_s, seed=seed))
        p = d / f"excite{seed}.npz"
        res = hardware.dry_run(ep, log_path=str(p), dynamics=dyn, hand_factory=twin_hand_factory(dyn))
        assert res.stream.completed
        paths.append(p)
    return hidden, paths


def test_the_replay_reproduces_the_twins_own_log(hidden_logs):
    hidden, paths = hidden_logs
    log = load_execlog(paths[0])
    same = prediction_error(log, replay(log, dynamics_for(hidden)))
    nominal = prediction_error(log, replay(log, None))
    print(f"replay with the hidden parameters {same}, with the nominal ones {nominal}")
    assert same["hand_rms_rad"] < 1e-4 and same["arm_rms_rad"] < 1e-5
    assert nominal["hand_rms_rad"] > 20 * same["hand_rms_rad"]
    assert play_index(log) > 0


@pytest.mark.slow
def test_hidden_parameters_are_fitted_back(hidden_logs):
    """A twin's hand hidden at -25 % torque, +30 % damping, 3 ms latency: fitted back from one
    short log within 10 %; the held-out log's prediction error drops >= 5x."""
    hidden, paths = hidden_logs
    fit_log, held = load_execlog(paths[0]), load_execlog(paths[1])
    res = identify([fit_log], IdentifyConfig(parameters=tuple(hidden), max_iter=10, workers=2))
    for k, h in hidden.items():
        assert res.identifiable[k], res.why_not
        assert abs(res.values[k] - h) < 0.1 * h, (k, res.values[k], h)
        lo, hi = res.ci95[k]
        assert lo <= res.values[k] <= hi
    before = prediction_error(held, replay(held, dynamics_for({k: PARAMETERS[k].nominal for k in hidden})))
    after = prediction_error(held, replay(held, res.dynamics))
    assert before["hand_rms_rad"] > 5 * after["hand_rms_rad"], (before, after)
    assert min(res.latency_profile, key=res.latency_profile.__getitem__) == pytest.approx(hidden["hand_latency_s"])
    assert res.conditioning["hand"]["condition"] < 100, res.conditioning
    rec = res.record(["excite0.npz"])
    assert set(rec["parameters"]) == set(hidden) and rec["logs"] == ["excite0.npz"]
    assert rec["conditioning"]["hand"]["condition"] == res.conditioning["hand"]["condition"]


def test_twin_dynamics_record_round_trip_and_validation(tmp_path):
    p = save_twin_dynamics(dynamics_for({"hand_damping": 0.06}), tmp_path / "t.json", robot_name="franka_allegro",
                           created_utc="2026-12-18T10:00:00Z", fit={"parameters": {"hand_damping": {"value": 0.06}}})
    rec = load_twin_dynamics_record(p)
    assert rec.robot_name == "franka_allegro" and rec.fit["parameters"]["hand_damping"]["value"] == 0.06
    assert load_twin_dynamics(p).hand_damping == (0.06,) * 16
    raw = json.loads(p.read_text())
    for key, val, msg in (("robot_name", "ur5", "unknown robot 'ur5'"), ("created_utc", "noon", "is not a date"),
                          ("fit", [], "fit must be a JSON object"), ("fit", {"a": {"b": [1, "x", None]}}, None)):
        bad = dict(raw, **{key: val})
        q = tmp_path / "bad.json"
        q.write_text(json.dumps(bad))
        if msg is None:
            assert load_twin_dynamics_record(q).fit == val
        else:
            with pytest.raises(FormatError, match=msg):
                load_twin_dynamics(q)


def test_cli_excite_and_twin(tmp_path, hidden_logs, capsys):
    out = tmp_path / "excite.npz"
    assert main(["calibrate", "excite", "-o", str(out), "--duration", "3"]) == 0
    assert "pre-flight: OK" in capsys.readouterr().out
    assert load_episode(out).times[-1] == pytest.approx(3.0)
    assert main(["calibrate", "excite", "-o", str(out)]) == 2  # exists
    hidden, paths = hidden_logs
    twin = tmp_path / "twin.json"
    assert main(["calibrate", "twin", "--log", str(paths[0]), "--log", str(paths[1]), "--params",
                 "hand_damping", "--max-iter", "3", "--workers", "1", "-o", str(twin)]) == 0
    text = capsys.readouterr().out
    assert "prediction error (held-out)" in text and "excite1.npz" in text
    rec = load_twin_dynamics_record(twin)
    assert rec.robot_name == "franka_allegro" and rec.fit["logs"] == ["excite0.npz"]
    assert rec.fit["held_out"][0]["log"] == "excite1.npz"
    assert rec.dynamics.hand_damping[0] > PARAMETERS["hand_damping"].nominal  # moved toward the hidden 0.065
    assert main(["calibrate", "show", str(twin)]) == 0
    shown = capsys.readouterr().out
    assert shown.startswith("twin dynamics for franka_allegro") and "hand_damping" in shown and "held-out" in shown


def test_autocorrelation_time_of_white_and_correlated_residuals():
    """τ ≈ 1 for white residuals, ≈ (1 + φ) / (1 − φ) for an AR(1) series, and the blocks of
    a stacked residual come back per log and joint."""
    from calibration.identify import autocorrelation_time

    rng = np.random.default_rng(0)
    assert autocorrelation_time(rng.normal(size=(4000, 4))) < 1.2
    ar = np.zeros(40000)
    e = rng.normal(size=ar.size)
    for i in range(1, ar.size):
        ar[i] = 0.8 * ar[i - 1] + e[i]
    assert autocorrelation_time(ar) == pytest.approx(9.0, rel=0.25)
    # a staircase (a quantized ramp) is correlated over a whole step
    assert autocorrelation_time(np.repeat(rng.normal(size=400), 20)) > 10
    assert autocorrelation_time(np.zeros(10)) == 1.0
