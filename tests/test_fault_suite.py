"""The fault suite on the twin (lockstep, seeded): every fault the issue lists, each run
through the real drivers (the Allegro driver on a virtual CAN bus to the emulated
firmware, the Franka driver on the twin's server).

Every case: the run ends as it must (a controlled stop whose ``stop_reason`` names the
fault, or — for a fault the drivers are built to ride out, such as 1 % CAN loss — the
episode completed with the fault counted), zero limit violations in what was sent (the
robot's own checks over the logged commands, the stop included), the drivers shut down
(no thread left, the CAN bus closed) and the execution log complete up to the end of the
run, with the fault in it. Faults already covered elsewhere with these checks:
``tests/test_stream_faults.py`` (hand silent, collision, communication violation,
tracking, overrun, SIGINT / SIGTERM at one time, e-stop); the driver-level CAN faults in
``tests/test_allegro_faults.py``. Episodes of 1 s, about 1 s of wall time per case.

The heavier object (``heavy``) needs a plan that grasps one: the default demo's episode
retargeted with the default preset (``tests/data/default_seed0.episode.npz``, 5.7 s: the box
grasped at 1.7-2.1 s, lifted 10 cm at 2.3-3.2 s, placed at 3.6-4.5 s), about 3 s per case.
"""

from __future__ import annotations

import dataclasses
import errno
import pathlib
import threading

import numpy as np
import pytest
from test_stream_standins import project_identity, synthetic_episode

from hardware.franka.limits import JointMotionChecker
from hardware.robots import allegro_twin
from hardware.safety import FaultSpec, parse_fault_spec
from hardware.session import dry_run, execlog_writer
from hardware.stream_types import StreamConfig
from spider_deploy.errors import ConfigError
from spider_deploy.formats import ModelIdentity, load_episode
from spider_deploy.formats.execlog import ExecLogWriter, load_execlog
from spider_deploy.robots.franka import PANDA

COMM = {"communication_constraints_violation"}


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(duration=1.0, model_identity="project")


class _Rig:
    """Records the hand driver and firmware a dry-run builds (to check them afterwards)."""

    def __init__(self):
        self.driver = self.firmware = None

    def __call__(self, twin):
        drv, fw, close = allegro_twin(twin)
        self.driver, self.firmware = drv, fw
        return drv, fw, close


def _run(episode, tmp_path, faults=(), *, log_sink=None, **cfg):
    log = tmp_path / "log.npz"
    rig = _Rig()
    before = set(threading.enumerate())
    res = dry_run(episode, log_path=str(log), config=StreamConfig(**cfg), faults=list(faults),
                  start_arm_q=np.asarray(episode.q[0, :7]), settle_s=0.05, hand_factory=rig, log_sink=log_sink)
    rep = res.report()
    # drivers shut down: no thread of the run left, the hand's CAN bus closed
    left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    assert not left, left
    bus = rig.driver._bus
    assert bus is None or getattr(bus, "_is_shutdown", True), bus
    return rep, log, rig


def _commands_pass_the_robots_checks(arm_q_cmd):
    ch = JointMotionChecker(PANDA)
    ch.reset(arm_q_cmd[0])
    bad = [k for k, q in enumerate(arm_q_cmd[1:]) if ch.check(q)]
    assert not bad, f"tick {bad[0]}: {ch.describe()}"


def _check_stop(rep, log_path, reason, text, *, complete=True):
    """A controlled stop named ``reason`` (its fault's text contains ``text``), no limit
    violation, the log complete to the end of the run and holding the fault."""
    assert rep["stop_reason"] == reason, (rep["stop_reason"], rep["faults"])
    assert not rep["completed"]
    assert rep["limit_violations"] == 0
    assert rep["faults"] and rep["faults"][0]["level"] == "fault"
    assert text in rep["faults"][0]["text"], rep["faults"][0]
    log = load_execlog(log_path)
    assert log.complete is complete
    assert log.n_ticks == rep["ticks"]
    np.testing.assert_allclose(np.diff(log.t), 1e-3, atol=1e-9)  # every tick, none lost
    assert [f[3] for f in log.faults][:1] == [rep["faults"][0]["text"]]
    assert any(e[3].startswith("hand hold") for e in log.events)
    _commands_pass_the_robots_checks(log.arm_q_cmd)
    return log


def _check_completed(rep, log_path, *, gaps=False):
    """Completed, no violation, the log complete. ``gaps``: the robot ran cycles on its own
    extrapolation (not in the log): its own checks (the server's errors) are the judge."""
    assert rep["completed"], (rep["stop_reason"], rep["faults"])
    assert rep["limit_violations"] == 0 and rep["faults"] == []
    assert rep["server"]["errors"] == []
    log = load_execlog(log_path)
    assert log.complete and log.n_ticks == rep["ticks"]
    assert any(e[3].startswith("injecting fault") for e in log.events)
    if not gaps:
        _commands_pass_the_robots_checks(log.arm_q_cmd)
    return log


def _t_play(rep):
    return next((e["t"] for e in rep["events"] if e["text"] == "phase play"), None)


# --- faults that must end in a controlled stop ----------------------------------------------

STOPS = {
    # name: (faults, stop_reason, text of the fault, the robot's own error flags or None)
    "homing_hand_silent": ([FaultSpec("hand", 0.05, phase="homing")], "hand_fault", "hand fault", None),
    "homing_network_lost": ([FaultSpec("network", 0.05, phase="homing")], "arm_error", "network", COMM),
    "homing_estop": ([FaultSpec("estop", 0.02, phase="homing")], "estop", "e-stop", None),
    "network_lost": ([FaultSpec("network", 0.3)], "arm_error", "network lost", COMM),
    "stalled_tick": ([FaultSpec("stall", 0.3)], "arm_error", "communication_constraints_violation", COMM),
    "can_bus_error": ([FaultSpec("canbus", 0.3)], "hand_fault", "bus", None),
}


@pytest.mark.parametrize("name", list(STOPS))
def test_fault_ends_in_a_controlled_stop(episode, tmp_path, name):
    faults, reason, text, flags = STOPS[name]
    rep, log_path, rig = _run(episode, tmp_path, faults)
    log = _check_stop(rep, log_path, reason, text)
    t_fault = rep["faults"][0]["t"]
    t_play = _t_play(rep)
    if faults[0].phase == "homing":
        assert t_play is None or t_fault < t_play  # it came while homing
        assert t_fault - faults[0].t < 0.15
    else:
        assert 0.3 <= t_fault - t_play < 0.45
    if flags is None:  # the streamer stopped the arm itself: at rest, the robot without error
        assert rep["server"]["errors"] == []
        assert np.abs(np.diff(log.arm_q_cmd[-2:], axis=0)).max() / 1e-3 < 1e-2
    else:  # the robot stopped itself (it got no command): nothing more was sent
        assert set(rep["server"]["errors"]) & flags, rep["server"]


def test_short_stall_is_ridden_out(episode, tmp_path):
    """A stall shorter than the robot's 20-cycle tolerance: the robot extrapolates, the
    streamer continues from the robot's commanded state, the episode completes."""
    rep, log_path, _ = _run(episode, tmp_path, [FaultSpec("stall", 0.3, 0.008)])
    _check_completed(rep, log_path, gaps=True)
    assert rep["missed_cycles"] == 8 and rep["server"]["missed_cycles"] == 8


# --- CAN faults: ridden out and counted, or a stop ------------------------------------------

CAN = {
    # name: (fault, stop reason or "completed", firmware counter that shows the fault)
    "can_loss_1pc": (FaultSpec("canloss", 0.2, 0.01), "completed", "dropped"),
    "can_loss_10pc": (FaultSpec("canloss", 0.2, 0.10), "completed", "dropped"),
    "can_delay_5ms": (FaultSpec("candelay", 0.2, 0.005), "completed", "delayed"),
    "can_corrupt_5pc": (FaultSpec("cancorrupt", 0.2, 0.05), "completed", "corrupted"),
}


@pytest.mark.parametrize("name", list(CAN))
def test_can_faults(episode, tmp_path, name):
    spec, want, counter = CAN[name]
    rep, log_path, rig = _run(episode, tmp_path, [spec])
    assert getattr(rig.firmware.stats, counter) > 0, rig.firmware.stats
    if want == "completed":
        _check_completed(rep, log_path)
    else:
        _check_stop(rep, log_path, want, "hand")


# --- Ctrl-C and SIGTERM at seeded random points (homing and playback) ----------------------

_RNG = np.random.default_rng(15)
SIGNALS = [(kind, phase, round(float(_RNG.uniform(0.01, 0.9 if phase == "play" else 0.2)), 3))
           for kind in ("sigint", "sigterm") for phase in ("homing", "play", "play")]


@pytest.mark.parametrize("kind,phase,t", SIGNALS)
def test_signals_at_random_points(episode, tmp_path, kind, phase, t):
    rep, log_path, _ = _run(episode, tmp_path, [FaultSpec(kind, t, phase=phase)])
    _check_stop(rep, log_path, f"signal:{kind.upper()}", "stop requested")
    assert rep["server"]["errors"] == []


# --- the log folder fills up, or becomes unwritable, while the log is written --------------


class _QuotaDisk:
    """A simulated disk of ``quota`` bytes under the writer's file-system seam: a write
    past it raises ``OSError(err)``, as the real call would, without root or a small file
    system. ``ENOSPC``: the disk is full (space freed is usable again); any other ``err``
    (``EACCES``: the folder became unwritable) sets ``read_only``, and every later write
    fails too, whatever space is freed — so the outcome does not depend on whether the run
    had rows left to write when it closed."""

    def __init__(self, quota, err=errno.ENOSPC, reserve=4 << 20):
        self.quota, self.used, self.err, self.refused, self.reserve = quota, 0, err, 0, reserve
        self.read_only = False

    def writer(self, path, header, *, overwrite, episode=None, model=None):
        disk = self

        class Writer(ExecLogWriter):
            def _store(self, p, entries, **kw):
                n = sum(np.asarray(v).nbytes for v in entries.values()) + 2048
                if disk.read_only or disk.used + n > disk.quota:
                    disk.refused += 1
                    # a folder that became unwritable stays so, whatever space is freed
                    disk.read_only = disk.err != errno.ENOSPC
                    raise OSError(disk.err, f"{disk.err_name}: simulated", str(p))
                disk.used += n
                super()._store(p, entries, **kw)

            def _reserve(self, p, nbytes):
                disk.used += nbytes
                super()._reserve(p, nbytes)

            def _unlink(self, p):
                disk.used -= p.stat().st_size
                super()._unlink(p)

        return Writer(path, header, overwrite=overwrite, flush_every_s=0.05, block_rows=256,
                      reserve_bytes=self.reserve)

    @property
    def err_name(self):
        return errno.errorcode[self.err]


@pytest.mark.parametrize("reserve,consolidated", [(4 << 20, True), (200_000, False)])
def test_disk_full_while_logging_stops_and_keeps_the_log(episode, tmp_path, reserve, consolidated):
    """The disk fills 0.3 s of ticks into the run: the writer frees its reserve, the stop
    and the fault go into it. With the default 4 MiB reserve the consolidated file fits in
    what the reserve gave back (a complete log); with a small one it does not: the run's
    result says so and the parts folder holds the whole run. (200 kB: the run's ~300 kB of
    chunks never fit in what is left beside them, and the largest chunk, 256 ticks of
    ~115 kB, still fits in the reserve; at 400 kB the consolidated file fitted, or not, by
    a few kB, depending on how the ticks fell into chunks.)"""
    disk = _QuotaDisk(quota=reserve + 300_000, reserve=reserve)
    rep, log_path, _ = _run(episode, tmp_path, log_sink=disk.writer)
    assert disk.refused >= 1
    if consolidated:
        assert rep["log_error"] is None and log_path.is_file()
    else:
        assert rep["log_error"] and "could not be closed" in rep["log_error"]
        assert (tmp_path / "log.npz.parts").is_dir() and not log_path.exists()
    log = _check_stop(rep, log_path, "log_error", "disk is full", complete=consolidated)
    assert log.n_ticks == rep["ticks"]
    assert not (tmp_path / "log.npz.parts" / "reserve.bin").exists()


def test_log_folder_unwritable_mid_run_stops(episode, tmp_path):
    disk = _QuotaDisk(quota=(4 << 20) + 300_000, err=errno.EACCES)
    rep, log_path, _ = _run(episode, tmp_path, log_sink=disk.writer)
    assert rep["stop_reason"] == "log_error" and not rep["completed"], rep["faults"]
    assert "EACCES" in rep["faults"][0]["text"] or "Permission" in rep["faults"][0]["text"]
    assert rep["limit_violations"] == 0 and rep["server"]["errors"] == []
    assert rep["log_errors"] and rep["log_error"]
    # nothing more can be written there: what is on disk is every tick up to the last chunk
    # written before the fault, from the first tick on
    log = load_execlog(log_path)
    assert not log.complete and 0 < log.n_ticks <= int(round(rep["faults"][0]["t"] / 1e-3))
    np.testing.assert_allclose(log.t, 1e-3 * np.arange(1, log.n_ticks + 1), atol=1e-9)
    # the stop itself passed the robot's checks (the result's events are the record)
    assert any(e["text"].startswith("hand hold") for e in rep["events"])


def test_default_sink_unchanged(episode, tmp_path):
    """The default writer holds a reserve and gives it back: a normal run leaves one file."""
    rep, log_path, _ = _run(episode, tmp_path, log_sink=execlog_writer)
    assert rep["completed"] and rep["log_error"] is None and rep["log_errors"] == []
    assert log_path.is_file() and not (tmp_path / "log.npz.parts").exists()


# --- an object heavier than planned (a real grasp) -----------------------------------------

GRASP_EPISODE = pathlib.Path(__file__).parent / "data" / "default_seed0.episode.npz"


def grasp_episode():
    """The default demo's plan (``tests/data/README.md`` says how it was made), for the
    project's current robot model: its identity is stamped anew, and
    :func:`test_grasp_episode_lifts_the_box_on_the_nominal_twin` checks that the plan still
    grasps and lifts the box on the twin (regenerate the file when it does not)."""
    ep = load_episode(GRASP_EPISODE)
    return dataclasses.replace(ep, model=ModelIdentity(*project_identity(ep.robot_name)))


@pytest.fixture(scope="module")
def grasped():
    return grasp_episode()


#: the place phase of the default demo [s of episode time] (``DEFAULT_DEMO_PHASES``)
PLACE = (3.6, 4.5)

HEAVY = {
    # name: (faults, stream settings, stop_reason, text of the fault, the robot's error flags or None)
    # The box slips out of the grasp during the lift; the hand's tracking monitor (0.4 rad)
    # does not see it (the thumb closes 0.34 rad past the plan's expectation), and the empty
    # hand comes down on the box at the place: the robot's Cartesian reflex stops the arm.
    "heavy_object_x2": ([FaultSpec("heavy", 0.0, 2.0)], {}, "arm_error", "cartesian_reflex", {"cartesian_reflex"}),
    "heavy_object_x10": ([FaultSpec("heavy", 0.0, 10.0)], {}, "arm_error", "cartesian_reflex", {"cartesian_reflex"}),
    # with the hand's bound at 0.2 rad the streamer's monitor stops the run in the lift,
    # 1.3 s before the hand reaches the box
    "heavy_object_x10_hand_bound_0.2": ([FaultSpec("heavy", 0.0, 10.0)], {"hand_track_err_max_rad": 0.2},
                                        "tracking_error", "hand tracking error", None),
}


@pytest.mark.slow
def test_grasp_episode_lifts_the_box_on_the_nominal_twin(grasped, tmp_path):
    """The baseline of the heavy cases: at the planned mass the twin grasps, lifts 10 cm and
    places the box within millimetres of the plan, the hand within 0.15 rad of where the
    plan expects it (below the 0.2 rad bound of the last case)."""
    rep, log_path, _ = _run(grasped, tmp_path)
    assert rep["completed"] and rep["stop_reason"] == "completed", rep["faults"]
    assert rep["limit_violations"] == 0 and rep["faults"] == [] and rep["server"]["errors"] == []
    vs = rep["twin_vs_plan"]
    assert vs["ref_lift_m"] > 0.09 and 0.95 < vs["lift_ratio"] < 1.05, vs
    assert vs["pos_err_mean_m"] < 0.003 and rep["object_pos_err_final_m"] < 0.005, vs
    assert rep["hand_track_err_max_rad"] < 0.15
    assert load_execlog(log_path).complete


@pytest.mark.slow
@pytest.mark.parametrize("name", list(HEAVY))
def test_heavier_object_than_planned(grasped, tmp_path, name):
    faults, cfg, reason, text, flags = HEAVY[name]
    rep, log_path, _ = _run(grasped, tmp_path, faults, **cfg)
    # a stop that names its cause, no limit violation in what was sent (the robot's own checks
    # over the logged commands, the stop included), the log complete and holding the fault
    log = _check_stop(rep, log_path, reason, text)
    f = faults[0].arg
    events = [e[3] for e in log.events]
    assert f"injecting fault heavy={f}@0.0" in events
    assert any(e.startswith("object mass 0.154 kg -> ") and e.endswith(f"(x{f:g})") for e in events), events
    # the report shows the lost object: never lifted (the plan lifts it 10 cm), several
    # centimetres from the plan's where the run ended
    vs = rep["twin_vs_plan"]
    assert vs["ref_lift_m"] > 0.09 and vs["lift_ratio"] < 0.05, vs
    assert rep["object_pos_err_final_m"] > 0.03, rep["object_pos_err_final_m"]
    t_stop = rep["object_err_episode_s"]  # episode time where the playback stopped
    if flags is None:  # the streamer's monitor: in the lift (2.3-3.2 s), the robot without error
        assert 2.3 < t_stop < 3.2, t_stop
        assert rep["server"]["errors"] == []
        assert np.abs(np.diff(log.arm_q_cmd[-2:], axis=0)).max() / 1e-3 < 1e-2  # the arm at rest
        assert cfg["hand_track_err_max_rad"] < rep["hand_track_err_max_rad"] < 0.3
    else:  # the robot's reflex, once the empty hand pushes on the box while placing it
        assert PLACE[0] < t_stop < PLACE[1], t_stop
        assert set(rep["server"]["errors"]) & flags, rep["server"]
        # the fingers closed on nothing, but within the hand's default bound: the streamer
        # did not stop the run (docs/reliability.md, the heavier object)
        assert 0.3 < rep["hand_track_err_max_rad"] < StreamConfig().hand_track_err_max_rad
    assert rep["arm_track_err_max_rad"] < 0.01  # the arm itself tracked: the load is not felt there


def test_heavy_fault_needs_an_object_and_a_factor_above_one():
    assert FaultSpec("heavy", 0.0).arg == 10.0
    assert parse_fault_spec("heavy=5@0") == [FaultSpec("heavy", 0.0, 5.0)]
    for bad in ("heavy=1@0", "heavy=0.5@0", "heavy=51@0", "heavy=nan@0", "heavy=-2@0"):
        with pytest.raises(ConfigError, match=r"--fault .*heavy.*\(1, 50\]"):
            parse_fault_spec(bad)
    from hardware.safety import FaultInjector

    class _NoObject:
        object_body = -1

    class _Streamer:
        phase, tick = 4, 0

        def event(self, *a):
            pass

    inj = FaultInjector([FaultSpec("heavy", 0.0, 3.0)], twin=_NoObject())
    with pytest.raises(ConfigError, match="heavy.*object"):
        inj(_Streamer(), 0.0)


# --- the fault grammar ------------------------------------------------------------------------


def test_parse_fault_specs_with_values_and_homing():
    specs = parse_fault_spec("canloss=0.01@0.2,network@homing+0.3,stall@1")
    assert specs == [FaultSpec("canloss", 0.2, 0.01), FaultSpec("network", 0.3, None, "homing"),
                     FaultSpec("stall", 1.0)]
    assert specs[2].arg == 0.05
    for bad in ("canloss=2@0.1", "hand=1@0.1", "network@homing+x", "nope@1", "stall@-1"):
        with pytest.raises(ConfigError, match="--fault"):
            parse_fault_spec(bad)
