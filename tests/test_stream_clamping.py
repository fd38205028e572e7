"""A target beyond a joint's streamed range is clamped by the filters, and the run says so:
counted per joint (ticks, largest excess), in the result, the report, the execution log
and the command's summary. (Before, the report said 0 limit violations and nothing else.)"""

from __future__ import annotations

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from hardware.session import dry_run
from hardware.stream_types import StreamConfig, clamp_total
from spider_deploy.formats.execlog import load_execlog
from spider_deploy.robots import get_robot_spec

ROBOT = get_robot_spec("franka_allegro")


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(duration=1.0, model_identity="project")


def _closest(episode, cols):
    """Per column of ``cols``: the smallest distance [rad] of the episode to a limit."""
    lim = ROBOT.limits()
    q = np.asarray(episode.q)[:, cols]
    return np.minimum(q - lim["lower"][cols], lim["upper"][cols] - q).min(axis=0)


def test_clamped_targets_are_counted_reported_and_logged(episode, tmp_path):
    d_arm = _closest(episode, np.arange(7))
    j = int(np.argmin(d_arm))
    excess = 0.02
    margin = float(d_arm[j] + excess)  # the joint closest to a limit comes `excess` beyond the range
    log = tmp_path / "log.npz"
    res = dry_run(episode, log_path=str(log), config=StreamConfig(position_margin_rad=margin), check=False,
                  start_arm_q=np.asarray(episode.q[0, :7]), settle_s=0.05)
    rep = res.report()
    name = ROBOT.arm.joint_names[j]
    assert rep["completed"], rep["faults"]
    assert rep["limit_violations"] == 0  # the commands stayed within the limits ...
    assert name in rep["clamped"], rep["clamped"]  # ... because the target was clamped, which is said
    c = rep["clamped"][name]
    assert c["ticks"] > 10
    # the smoothed spline differs a little from the samples: the excess is close to the planted one
    assert excess - 0.005 < c["max_excess_rad"] < excess + 0.005
    # every other arm joint stays within the range by more than the planted excess
    for n in rep["clamped"]:
        assert n == name or n in ROBOT.hand.joint_names, rep["clamped"]
    tot = rep["clamped_total"]
    assert tot == clamp_total(rep["clamped"]) and tot["joints"] == len(rep["clamped"])
    assert tot["joint_ticks"] >= c["ticks"] and tot["max_excess_rad"] >= c["max_excess_rad"]
    # the execution log has the first clamp of the joint and the summary
    texts = [e[3] for e in load_execlog(log).events]
    assert any(t.startswith(f"target clamped: {name}") for t in texts), texts
    assert any(t.startswith("clamped: ") and name in t for t in texts), texts


def test_hand_clamps_counted_per_joint(episode, tmp_path):
    d_hand = _closest(episode, np.arange(7, 23))
    k = int(np.argmin(d_hand))
    margin = float(d_hand[k] + 0.03)
    res = dry_run(episode, log_path=None, config=StreamConfig(hand_position_margin_rad=margin), check=False,
                  start_arm_q=np.asarray(episode.q[0, :7]), settle_s=0.05)
    rep = res.report()
    name = ROBOT.hand.joint_names[k]
    assert name in rep["clamped"] and rep["clamped"][name]["ticks"] > 0, rep["clamped"]
    assert rep["clamped"][name]["max_excess_rad"] > 0.02
    assert not any(n in ROBOT.arm.joint_names for n in rep["clamped"])


def test_no_clamp_no_entry(episode, tmp_path):
    res = dry_run(episode, log_path=None, config=StreamConfig(), start_arm_q=np.asarray(episode.q[0, :7]),
                  settle_s=0.05)
    rep = res.report()
    assert rep["completed"] and rep["clamped"] == {}
    assert rep["clamped_total"] == {"joint_ticks": 0, "joints": 0, "max_excess_rad": 0.0}


def test_summary_prints_the_clamps(capsys):
    from spider_deploy.commands.hw import _print_clamped

    _print_clamped({"clamped": {}, "clamped_total": {}})
    assert capsys.readouterr().out == ""
    clamped = {"panda_joint4": {"ticks": 12, "max_excess_rad": 0.0213}}
    _print_clamped({"clamped": clamped, "clamped_total": clamp_total(clamped)})
    out = capsys.readouterr().out
    assert "clamped: 12 joint-tick(s) on 1 joint(s), at most 0.0213 rad" in out
    assert "panda_joint4: 12 tick(s), at most 0.0213 rad" in out
