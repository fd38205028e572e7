"""Safety checks cannot be switched off or fooled (docs/reliability.md, "Safety").

Margins and fractions outside their safe ranges are refused, naming the option; an
episode's checksum catches an edited file (a swapped column, a relabelled robot); the
joint order is the spec's; ``play`` is told the robot and needs a terminal to confirm.
"""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from hardware.safety import PreflightConfig
from spider_deploy.cli import main
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.episode import load_episode, save_episode


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    p = tmp_path_factory.mktemp("ep") / "good.npz"
    save_episode(synthetic_episode(duration=0.8, model_identity="project"), p)
    return p


@pytest.fixture
def no_motion(monkeypatch):
    import hardware

    moved = []
    monkeypatch.setattr(hardware, "play", lambda *a, **k: moved.append(1), raising=False)
    return moved


def _entries(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("field, value", [
    ("position_margin_rad", -0.1), ("hand_position_margin_rad", -0.01), ("tip_clearance_m", -0.02),
    ("flange_clearance_m", -0.05), ("smoothing_s", -0.01), ("limit_fraction", 1.5), ("limit_fraction", 0.0),
    ("position_margin_rad", float("nan")), ("smoothing_tolerance_arm_rad", 0.0),
])
def test_preflight_config_refuses_unsafe_values(field, value):
    with pytest.raises(ConfigError, match=f"PreflightConfig.{field}"):
        PreflightConfig(**{field: value})


@pytest.mark.parametrize("command", ["check", "dry-run", "play"])
@pytest.mark.parametrize("option, value, words", [
    ("--position-margin", "-0.1", "--position-margin -0.1: outside the safe range [0, 0.5] rad"),
    ("--hand-position-margin", "-0.2", "--hand-position-margin -0.2: outside the safe range [0, 0.5] rad"),
    ("--limit-fraction", "1.2", "--limit-fraction 1.2: outside the safe range (0, 1]"),
    ("--limit-fraction", "0", "--limit-fraction 0: outside the safe range (0, 1]"),
    ("--speed", "-1", "--speed -1: outside the safe range (0, 2]"),
])
def test_unsafe_options_are_refused(good, tmp_path, capsys, no_motion, command, option, value, words):
    extra = {"check": [], "dry-run": ["--log", str(tmp_path / "l.npz"), "--report", str(tmp_path / "r.json")],
             "play": ["--robot", "franka_allegro", "--arm", "franka:1.2.3.4", "--hand", "can:virtual:x", "--yes"]}
    assert main([command, str(good), option, value, *extra[command]]) == 2
    captured = capsys.readouterr()
    assert words in captured.err and "pre-flight" not in captured.out  # refused before the checks ran
    assert not no_motion and list(tmp_path.iterdir()) == []


def test_a_negative_margin_no_longer_hides_a_violation(tmp_path, capsys):
    ep = synthetic_episode(duration=0.8, model_identity="project")
    q = np.array(ep.q)
    q[40, 0] = 2.885  # panda_joint1 12 mrad from its limit 2.8973: inside the 20 mrad margin
    p = save_episode(dataclasses.replace(ep, q=q), tmp_path / "near.npz")
    assert main(["check", str(p)]) == 2 and "panda_joint1 position" in capsys.readouterr().out
    assert main(["check", str(p), "--position-margin", "-0.05"]) == 2
    assert "--position-margin" in capsys.readouterr().err


def test_the_checksum_catches_an_edited_file(good, tmp_path):
    e = _entries(good)
    assert "content_sha256" in e
    swapped = dict(e, q=e["q"][:, [1, 0] + list(range(2, e["q"].shape[1]))])  # two columns swapped
    np.savez(tmp_path / "swapped.npz", **swapped)
    with pytest.raises(FormatError, match=r"swapped\.npz: field 'content_sha256' .* does not match the content"):
        load_episode(tmp_path / "swapped.npz")
    rehashed = dict(e, model_sha256=np.array("0" * 64))  # another model's hash written in
    np.savez(tmp_path / "rehashed.npz", **rehashed)
    with pytest.raises(FormatError, match="content_sha256"):
        load_episode(tmp_path / "rehashed.npz")
    np.savez(tmp_path / "relabelled.npz", **dict(e, robot_name=np.array("fr3_allegro")))
    with pytest.raises(FormatError, match="field 'joint_names' does not match robot 'fr3_allegro'"):
        load_episode(tmp_path / "relabelled.npz")


def test_files_without_a_checksum(good, tmp_path):
    e = _entries(good)
    del e["content_sha256"]
    np.savez(tmp_path / "old.npz", **e)
    with pytest.raises(FormatError, match="field 'content_sha256' is missing"):
        load_episode(tmp_path / "old.npz")
    ep = load_episode(tmp_path / "old.npz", require_checksum=False)  # the explicit way to read it
    assert load_episode(save_episode(ep, tmp_path / "resaved.npz")).content_hash == ep.content_hash


def test_columns_follow_the_spec_order(good, tmp_path):
    ep = load_episode(good)
    names = list(ep.joint_names)
    order = [1, 0] + list(range(2, len(names)))
    with pytest.raises(FormatError, match=r"field 'joint_names' is not the franka_allegro joint order: column 0 is "
                                          r"'panda_joint2', expected 'panda_joint1'"):
        dataclasses.replace(ep, joint_names=tuple(names[i] for i in order), q=ep.q[:, order], qd=ep.qd[:, order],
                            tau_ff=ep.tau_ff[:, order])


def _relabelled_to_fr3(good, tmp_path):
    """A Panda episode carried over to the FR3 with everything the project computes: names,
    the FR3 model's hash and a fresh checksum. Only the operator knows which robot it is."""
    from test_stream_standins import project_identity

    from spider_deploy.formats import ModelIdentity

    ep = synthetic_episode(duration=2.0, model_identity="project")  # slow enough for the FR3's limits too
    fr3 = tuple(n.replace("panda_", "fr3_") for n in ep.joint_names)
    return save_episode(dataclasses.replace(ep, robot_name="fr3_allegro", joint_names=fr3,
                                            model=ModelIdentity(*project_identity("fr3_allegro"))),
                        tmp_path / "as_fr3.npz")


def test_play_checks_the_named_robot(good, tmp_path, capsys, no_motion, monkeypatch):
    base = ["--arm", "franka:1.2.3.4", "--hand", "can:virtual:x", "--yes", "--log", str(tmp_path / "l.npz")]
    with pytest.raises(SystemExit):  # --robot is required
        main(["play", str(good), *base])
    assert "--robot" in capsys.readouterr().err
    p = _relabelled_to_fr3(good, tmp_path)
    assert main(["check", str(p)]) == 0  # the file alone cannot tell
    capsys.readouterr()
    assert main(["play", str(p), "--robot", "franka_allegro", *base]) == 2  # the robot being moved is a Panda
    out = capsys.readouterr().out
    assert "episode is for robot 'fr3_allegro', deploying to 'franka_allegro'" in out
    assert not no_motion


def test_piped_yes_never_confirms(good, tmp_path, capsys, no_motion, monkeypatch):
    monkeypatch.setattr("sys.stdin", io.StringIO("yes\n"))  # `echo yes | spider-deploy play ...`
    rc = main(["play", str(good), "--robot", "franka_allegro", "--arm", "franka:1.2.3.4", "--hand", "can:virtual:x",
               "--log", str(tmp_path / "l.npz")])
    assert rc == 2 and "needs a terminal" in capsys.readouterr().err and not no_motion
