"""Every fault ends in a controlled stop: no limit violation during the stop, a complete log."""

from __future__ import annotations

import numpy as np
import pytest
from test_stream_standins import synthetic_episode

from hardware.franka.limits import JointMotionChecker
from hardware.safety import FaultSpec
from hardware.session import dry_run
from hardware.stream_types import StreamConfig
from spider_deploy.formats.execlog import load_execlog
from spider_deploy.robots.franka import PANDA


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(duration=1.0, model_identity="project")


def _run(episode, tmp_path, faults, **cfg):
    log = tmp_path / "log.npz"
    config = StreamConfig(**cfg)
    res = dry_run(episode, log_path=str(log), config=config, faults=faults,
                  start_arm_q=np.asarray(episode.q[0, :7]), settle_s=0.05)
    return res.report(), load_execlog(log)


EXPECTED = {
    "hand": ("hand_fault", None),
    "collision": ("arm_error", {"joint_reflex", "cartesian_reflex"}),
    "comm": ("arm_error", {"communication_constraints_violation"}),
    "track": ("tracking_error", None),
    "overrun": ("overrun", None),
    "sigint": ("signal:SIGINT", None),
    "sigterm": ("signal:SIGTERM", None),
    "estop": ("estop", None),
}


@pytest.mark.parametrize("kind", list(EXPECTED))
def test_fault_ends_in_a_controlled_stop(episode, tmp_path, kind):
    rep, log = _run(episode, tmp_path, [FaultSpec(kind, 0.3)])
    reason, flags = EXPECTED[kind]
    assert rep["stop_reason"] == reason, rep["faults"]
    assert not rep["completed"]
    assert rep["limit_violations"] == 0
    assert len(rep["faults"]) == 1 and rep["faults"][0]["level"] == "fault"
    t_fault = rep["faults"][0]["t"]
    t_play = next(e["t"] for e in rep["events"] if e["text"] == "phase play")
    assert 0.3 <= t_fault - t_play < 0.45  # detected promptly after the injection
    # the log is complete, closed, and holds the fault
    assert log.complete and log.n_ticks == rep["ticks"]
    assert [f[3] for f in log.faults] == [rep["faults"][0]["text"]]
    assert any(e[3].startswith("hand hold") for e in log.events)
    # the commanded stream, stop included, passes the robot's own checks
    ch = JointMotionChecker(PANDA)
    ch.reset(log.arm_q_cmd[0])
    bad = [k for k, q in enumerate(log.arm_q_cmd[1:]) if ch.check(q)]
    assert not bad, f"tick {bad[0]}: {ch.describe()}"
    if flags is None:
        # the streamer stopped the arm itself: at rest, motion finished, robot without error
        assert rep["server"]["errors"] == []
        v_end = np.abs(np.diff(log.arm_q_cmd[-2:], axis=0)).max() / 1e-3  # mean over the last ms
        assert v_end < 1e-2
        assert rep["ticks"] * 1e-3 - t_fault < 0.3  # the stop took < 0.3 s
    else:
        assert set(rep["server"]["errors"]) & flags, rep["server"]


def test_hand_release_on_stop(episode, tmp_path):
    rep, log = _run(episode, tmp_path, [FaultSpec("estop", 0.2)], hand_on_stop="release")
    assert rep["stop_reason"] == "estop" and rep["limit_violations"] == 0
    assert any(e[3] == "hand release" for e in log.events)


def test_arm_tracking_error_bound(episode, tmp_path):
    """A push below the collision thresholds that still drags the arm off its command.

    With Franka's default joint stiffness the 12 N push deflects the arm by 1.7 mrad (the
    unpushed episode tracks within 0.5 mrad), so the bound is 1 mrad."""
    from hardware import streamer as S

    orig = S.Streamer.__init__
    pushed = {}

    def hook(streamer, t_play):
        if t_play >= 0.3 and not pushed:
            pushed["t"] = t_play
            streamer.arm.robot.twin.push_body("palm", np.array([0.0, 12.0, 0.0]))

    def patched(self, *a, **kw):
        kw["hooks"] = list(kw.get("hooks", ())) + [hook]
        orig(self, *a, **kw)

    S.Streamer.__init__ = patched
    try:
        rep, log = _run(episode, tmp_path, [], arm_track_err_max_rad=0.001)
    finally:
        S.Streamer.__init__ = orig
    assert rep["stop_reason"] == "tracking_error", rep["faults"]
    assert "arm tracking error" in rep["faults"][0]["text"]
    assert rep["limit_violations"] == 0 and log.complete


def test_hand_fault_mid_motion_brakes_the_moving_arm(tmp_path):
    """A fault raised by the hand's monitor after the tick's arm update must still brake the
    arm: the motion may end only once the braking filter reports it, never while moving."""
    ep = synthetic_episode(duration=1.2, arm_amp=(0.4, -0.3, 0.3, 0.35, 0.4, -0.4, 0.5), model_identity="project")
    for t_fault in (0.35, 0.45, 0.5, 0.55):
        rep, log = _run(ep, tmp_path, [FaultSpec("track", t_fault)])
        assert rep["stop_reason"] == "tracking_error", rep["faults"]
        assert rep["server"]["errors"] == [], (t_fault, rep["server"])
        t_stop = rep["faults"][0]["t"]
        v_fault = np.abs(np.diff(log.arm_q_cmd, axis=0)).max(axis=1) / 1e-3
        k = int(round(t_stop / 1e-3)) - 1
        assert v_fault[k - 1] > 0.05  # the arm was moving when the fault came
        assert rep["ticks"] * 1e-3 - t_stop > 0.01  # ... so the stop took time: it braked
        assert v_fault[-1] < 1e-2
