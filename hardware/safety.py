"""Safety: pre-flight checks of an episode, and fault injection for dry-runs.

Pre-flight (:func:`preflight`) runs before anything moves and collects **every**
violation (it does not stop at the first):

* ``model_identity``: the episode was made for the robot model the deployment uses
  (name and sha256), and it names every joint of the robot;
* ``nonfinite``: no NaN / inf in the joint targets, velocities or object poses;
* ``position``: every joint target inside its limits with a margin (arm
  ``position_margin_rad``; hand ``hand_position_margin_rad``, 0 by default: the Allegro has no
  soft limits and its driver clamps targets to the joint range, so a finger target on its
  stop is harmless — retargeting often puts extended fingers exactly there);
* ``smoothing``: the streamer's smoothing of the samples (Gaussian, ``smoothing_s``) moves
  no target more than the tolerance;
* ``velocity`` / ``acceleration`` / ``jerk``: the episode smoothed and interpolated exactly
  as the streamer does (C² spline, :class:`spider_deploy.trajectory.SplineTrack`), sampled at 1 kHz (arm)
  and 333 Hz (hand) of playback time with the ``speed`` scale, differentiated by backward
  differences, within ``limit_fraction`` of the spec's limits (FR3: position-dependent
  velocity limit);
* ``table_clearance``: fingertip sites and the flange above the table plane (with the
  clearances), and the lowest point of every arm link's collision geometry at least
  ``arm_link_clearance_m`` above it, by forward kinematics of the robot model at every
  sample (plans whose wrist housing, ``panda_link6``, sat 2.4–4.2 cm inside the table
  passed the site checks and stopped on the twin's joint reflex while homing);
* ``workspace``: those sites inside the workspace box (robot base frame);
* ``contact_load``: the force the plan's contacts put on the robot (the episode's
  ``contact_wrench``, summed over links), low-pass filtered like the robot's external-wrench
  estimate, within ``contact_force_fraction`` of the arm's Cartesian collision-reflex
  thresholds: above them the real robot stops itself mid-grasp (``cartesian_reflex``).

Each :class:`Violation` names the check, the joint or site, the worst value, its time, the
limit and how many samples violate. The CLI prints them and exits 2.

Fault injection (:func:`parse_fault_spec`, :class:`FaultInjector`): ``KIND@T`` items,
comma separated, ``T`` in seconds of playback time, trigger real faults in the twin or the
streamer so that each ends in a controlled stop:

=============  =====================================================================
``hand``       the twin's Allegro firmware goes silent (the driver's watchdog faults)
``collision``  an 80 N push on the hand: the robot's collision reflex (arm error)
``comm``       the next 25 arm commands are lost: communication_constraints_violation
``track``      1.5 × the motor torque against one finger joint: hand tracking error
``overrun``    every tick from T takes 1.5 × the compute budget longer: loop overrun streak
``sigint``     SIGINT to this process (as Ctrl-C)       ``sigterm``  SIGTERM
``estop``      the e-stop callback fires
``heavy=F``    the twin's object becomes F × heavier than the plan's (default 10, F in
               (1, 50]; at ``@0``: from the start of the playback, before any grasp)
=============  =====================================================================
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.robots.spec import RobotSpec
from spider_deploy.trajectory import WRENCH_ESTIMATE_FILTER_S, SplineTrack

__all__ = [
    "FAULT_KINDS",
    "FaultInjector",
    "FaultSpec",
    "PreflightConfig",
    "PreflightReport",
    "Violation",
    "parse_fault_spec",
    "preflight",
]

ARM_TICK = 0.001  # [s]


# --- pre-flight -------------------------------------------------------------------------


@dataclass(frozen=True)
class PreflightConfig:
    """Pre-flight limits. Fractions of the spec's limits; distances [m]; angles [rad]."""

    speed: float = 1.0  # playback time scale (velocity × s, acceleration × s², jerk × s³)
    smoothing_s: float = 0.01  # the streamer's smoothing of the samples (Gaussian σ) [s]
    smoothing_tolerance_arm_rad: float = 0.01  # largest change the smoothing may make
    smoothing_tolerance_hand_rad: float = 0.05
    position_margin_rad: float = 0.02  # arm (and virtual wrist) joints
    hand_position_margin_rad: float = 0.0
    limit_fraction: float = 0.9  # of velocity / acceleration / jerk (the streamer's filter limits)
    tip_clearance_m: float = 0.0  # fingertip sites above the table plane by at least this
    flange_clearance_m: float = 0.05
    arm_link_clearance_m: float = 0.005  # lowest point of every arm link's collision geoms [m]
    workspace_min: tuple[float, float, float] = (-0.3, -0.85, -0.05)  # [m], robot base frame
    workspace_max: tuple[float, float, float] = (1.0, 0.85, 1.3)
    hand_period_s: float = 0.003
    check_model_identity: bool = True
    # the arm's Cartesian reflex thresholds (force x, y, z [N]); None: the driver's defaults
    # (hardware.franka.driver.FrankaArmConfig.upper_force_thresholds)
    contact_force_limit_n: tuple[float, float, float] | None = None
    contact_force_fraction: float = 1.0
    contact_force_filter_s: float = WRENCH_ESTIMATE_FILTER_S  # the robot's estimate (as the twin's)

    #: the safe range of every margin, tolerance and period: (field, low, high, low included).
    #: A negative margin or clearance would pass real violations; NaN fails every range.
    RANGES = (("position_margin_rad", 0.0, 0.5, True), ("hand_position_margin_rad", 0.0, 0.5, True),
              ("smoothing_s", 0.0, 0.5, True), ("smoothing_tolerance_arm_rad", 0.0, 0.5, False),
              ("smoothing_tolerance_hand_rad", 0.0, 0.5, False), ("tip_clearance_m", 0.0, 0.5, True),
              ("flange_clearance_m", 0.0, 0.5, True), ("arm_link_clearance_m", 0.0, 0.5, True),
              ("hand_period_s", 0.0, 0.1, False))

    def __post_init__(self) -> None:
        for name, lo, hi, closed in self.RANGES:
            v = getattr(self, name)
            if not ((lo <= v if closed else lo < v) and v <= hi):
                raise ConfigError(f"PreflightConfig.{name} {v} must be in {'[' if closed else '('}{lo:g}, {hi:g}]")
        if not 0 < self.contact_force_fraction <= 1:
            raise ConfigError(f"PreflightConfig.contact_force_fraction {self.contact_force_fraction} must be in (0, 1]")
        if self.contact_force_limit_n is not None and (len(self.contact_force_limit_n) != 3
                                                       or not all(v > 0 for v in self.contact_force_limit_n)):
            raise ConfigError(f"PreflightConfig.contact_force_limit_n {self.contact_force_limit_n} must be 3 values > 0")
        if not self.contact_force_filter_s >= 0:
            raise ConfigError(f"PreflightConfig.contact_force_filter_s {self.contact_force_filter_s} must be >= 0")
        if not 0 < self.speed <= 2:
            raise ConfigError(f"PreflightConfig.speed {self.speed} must be in (0, 2]")
        if not 0 < self.limit_fraction <= 1:
            raise ConfigError(f"PreflightConfig.limit_fraction {self.limit_fraction} must be in (0, 1]")
        if any(a >= b for a, b in zip(self.workspace_min, self.workspace_max, strict=True)):
            raise ConfigError(f"PreflightConfig: workspace_min {self.workspace_min} must be < workspace_max {self.workspace_max}")


@dataclass
class Violation:
    """One violated (check, joint or site): the worst sample and how many samples."""

    check: str
    subject: str
    value: float | None
    limit: float | None
    unit: str
    t: float | None  # episode time of the worst sample [s]
    count: int = 1
    first_t: float | None = None
    detail: str = ""

    def message(self) -> str:
        if self.value is None:
            return f"{self.check}: {self.subject}: {self.detail}"
        when = "" if self.t is None else f" at t={self.t:.3f} s"
        extra = "" if self.count <= 1 else f" ({self.count} samples from t={self.first_t:.3f} s)"
        what = {"table_clearance": "height above the table", "workspace": "position",
                "contact_load": "on the robot"}.get(self.check, self.check)
        rel = "below" if self.check == "table_clearance" else "exceeds"
        return (f"{self.subject} {what} {self.value:.6g} {self.unit} {rel} limit {self.limit:.6g} {self.unit}"
                f"{when}{extra}{(' — ' + self.detail) if self.detail else ''}")


@dataclass
class PreflightReport:
    """Result of :func:`preflight`: ``ok`` when no check failed. ``episode_hash`` (the
    checked episode's :attr:`~spider_deploy.formats.episode.Episode.content_hash`) and
    ``config`` say what it is a report of: the streamer moves an episode only with a passing
    report of that episode for its own settings."""

    ok: bool
    violations: list[Violation]
    checks: list[str]
    summary: dict[str, Any] = field(default_factory=dict)
    episode_hash: str = ""
    config: PreflightConfig | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "checks": list(self.checks), "summary": dict(self.summary),
                "violations": [dict(dataclasses.asdict(v), message=v.message()) for v in self.violations]}

    def to_text(self) -> str:
        s = self.summary
        head = (f"pre-flight: {'OK' if self.ok else 'FAILED'} — episode {s.get('duration_s', 0):.3f} s "
                f"({s.get('samples', 0)} samples), robot {s.get('robot', '?')}, speed {s.get('speed', 1.0)}; "
                f"checks: {', '.join(self.checks)}")
        if self.ok:
            return head
        lines = [head, f"{len(self.violations)} violation(s):"]
        lines += [f"  - [{v.check}] {v.message()}" for v in self.violations]
        return "\n".join(lines)


def _grouped(check: str, names: Sequence[str], values: np.ndarray, limits: np.ndarray, bad: np.ndarray,
             times: np.ndarray, unit: str, *, lower_is_bad: bool = False) -> list[Violation]:
    """One Violation per column with any ``bad`` sample: worst value, its time, count."""
    out = []
    for j in np.nonzero(bad.any(axis=0))[0]:
        rows = np.nonzero(bad[:, j])[0]
        if lower_is_bad:
            k = rows[int(np.argmin(values[rows, j]))]
        else:
            k = rows[int(np.argmax(np.abs(values[rows, j]) - np.abs(limits[rows, j])))]
        out.append(Violation(check, names[int(j)], float(values[k, j]), float(limits[k, j]), unit, float(times[k]),
                             int(rows.size), float(times[rows[0]])))
    return out


def _identity_of(robot: RobotSpec) -> tuple[str, str] | str:
    """(name, sha256) of the project's model of ``robot``, or an error text."""
    try:
        from spider_deploy.robots.models import model_identity, robot_mjspec
    except ImportError as err:
        return f"robot models are not available ({err})"
    try:
        ident = model_identity(robot_mjspec(robot.name))
    except Exception as err:  # noqa: BLE001 - reported as a violation, not raised
        return f"cannot build the model of {robot.name}: {err}"
    return ident["name"], ident["sha256"]


def _diffs(p: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.diff(p, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    return v, a, j


def preflight(
    episode: Any,
    robot: RobotSpec,
    *,
    config: PreflightConfig = PreflightConfig(),
    fk_model: Any = None,
    expected_identity: tuple[str, str] | None = None,
) -> PreflightReport:
    """Check ``episode`` (a :class:`~spider_deploy.formats.episode.Episode`) for ``robot``.

    Args:
        fk_model: MjModel of the robot (joint and site names of the spec) for the
            clearance and workspace checks; None builds the project's model
            (``spider_deploy.robots.models.load_model``).
        expected_identity: ``(name, sha256)`` of the deployment's robot model; None
            computes it from the project's model of ``robot``.

    Returns:
        the report (never raises for a violation).
    """
    cfg = config
    # what the report is of (an episode without a hash lets nothing move: it matches none)
    of: dict[str, Any] = {"episode_hash": getattr(episode, "content_hash", ""), "config": cfg}
    V: list[Violation] = []
    checks: list[str] = []
    names = list(episode.joint_names)
    times = np.asarray(episode.times, dtype=float)
    q = np.asarray(episode.q, dtype=float)
    summary = {"robot": robot.name, "samples": int(times.size), "duration_s": float(times[-1] - times[0]),
               "dt": float(episode.dt), "speed": cfg.speed, "limit_fraction": cfg.limit_fraction}

    # model identity and joint names
    checks.append("model_identity")
    if episode.robot_name != robot.name:
        V.append(Violation("model_identity", "robot_name", None, None, "", None,
                           detail=f"episode is for robot {episode.robot_name!r}, deploying to {robot.name!r}"))
    if cfg.check_model_identity:
        ident = expected_identity if expected_identity is not None else _identity_of(robot)
        if isinstance(ident, str):
            V.append(Violation("model_identity", "model", None, None, "", None, detail=ident))
        else:
            en, es = episode.model.name, episode.model.sha256
            if es != ident[1]:
                V.append(Violation("model_identity", "model", None, None, "", None,
                                   detail=f"episode model {en!r} sha256 {es[:12]}… differs from the deployment's "
                                   f"{ident[0]!r} sha256 {ident[1][:12]}…"))
    missing = [n for n in robot.joint_names if n not in names]
    if missing:
        V.append(Violation("model_identity", "joint_names", None, None, "", None,
                           detail=f"episode lacks joint(s) {missing}"))
        return PreflightReport(False, V, checks, summary, **of)
    idx = np.array([names.index(n) for n in robot.joint_names])
    q = q[:, idx]
    jn = robot.joint_names

    # NaN
    checks.append("nonfinite")
    for fname in ("q", "qd", "object_pose"):
        arr = np.asarray(getattr(episode, fname), dtype=float)
        bad = ~np.isfinite(arr)
        if bad.any():
            k, j = (int(x) for x in np.argwhere(bad)[0])
            subj = names[j] if fname in ("q", "qd") else f"object_pose[{j}]"
            V.append(Violation("nonfinite", f"{fname} {subj}", None, None, "", float(times[k]),
                               count=int(bad.sum()), detail=f"{int(bad.sum())} non-finite value(s), first at t={times[k]:.3f} s"))
    if any(v.check == "nonfinite" for v in V):
        return PreflightReport(False, V, checks, summary, **of)

    # positions with margin
    checks.append("position")
    lim = robot.limits()
    margin = np.full(len(jn), cfg.position_margin_rad)
    margin[len(jn) - len(robot.hand.joints):] = cfg.hand_position_margin_rad
    lo = lim["lower"] + margin
    hi = lim["upper"] - margin
    LO, HI = np.broadcast_to(lo, q.shape), np.broadcast_to(hi, q.shape)
    V += _grouped("position", [f"joint {n}" for n in jn], q, np.where(q > HI, HI, LO), (q < LO) | (q > HI), times, "rad")

    # velocity / acceleration / jerk after interpolation, at the streaming rates
    checks += ["velocity", "acceleration", "jerk"]
    qd = np.asarray(episode.qd, dtype=float)[:, idx]
    arm_n = len(robot.arm_joints)
    groups = []
    if arm_n:
        groups.append(("arm", slice(len(robot.wrist_joints), len(robot.wrist_joints) + arm_n), ARM_TICK))
    nh = len(robot.hand.joints)
    groups.append(("hand", slice(q.shape[1] - nh, q.shape[1]), cfg.hand_period_s))
    s = cfg.speed
    checks.append("smoothing")
    for part, sl, dt_tick in groups:
        track = SplineTrack(float(times[0]), float(episode.dt), q[:, sl], qd[0, sl], qd[-1, sl],
                            smoothing_s=cfg.smoothing_s)
        tol = cfg.smoothing_tolerance_arm_rad if part == "arm" else cfg.smoothing_tolerance_hand_rad
        for jd in np.nonzero(track.deviation > tol)[0]:
            V.append(Violation("smoothing", f"joint {jn[sl][jd]}", float(track.deviation[jd]), tol, "rad", None,
                               detail=f"the {cfg.smoothing_s * 1000:.0f} ms smoothing moves the target this much; "
                               "lower --smoothing or fix the episode"))
        k = int(math.floor(track.duration / (s * dt_tick))) + 1
        t_play = np.arange(k) * dt_tick
        t_ep = times[0] + s * t_play
        P, _, _ = track.sample(t_ep)
        if P.shape[0] < 4:
            continue
        vel, acc, jerk = _diffs(P, dt_tick)
        sub_names = [f"joint {n}" for n in jn[sl]]
        f = cfg.limit_fraction
        if robot.arm is not None and sl.start == len(robot.wrist_joints) and arm_n and robot.arm.position_dependent_velocity:
            vlim = robot.arm.velocity_limits(P[1:]) * f
        else:
            vlim = np.broadcast_to(lim["vel"][sl] * f, vel.shape)
        alim = np.broadcast_to(lim["acc"][sl] * f, acc.shape)
        jlim = np.broadcast_to(lim["jerk"][sl] * f, jerk.shape)
        V += _grouped("velocity", sub_names, vel, vlim, np.abs(vel) > vlim, t_ep[1:], "rad/s")
        V += _grouped("acceleration", sub_names, acc, alim, np.abs(acc) > alim, t_ep[2:], "rad/s^2")
        V += _grouped("jerk", sub_names, jerk, jlim, np.abs(jerk) > jlim, t_ep[3:], "rad/s^3")

    # Cartesian: fingertips and flange above the table, inside the workspace box
    checks += ["table_clearance", "workspace"]
    try:
        V += _cartesian_checks(episode, robot, q, times, cfg, fk_model)
    except ConfigError as err:
        V.append(Violation("table_clearance", "model", None, None, "", None, detail=str(err)))
    if robot.arm is not None:
        checks.append("contact_load")
        V += _contact_load(episode, times, cfg)
    summary["violations"] = len(V)
    return PreflightReport(not V, V, checks, summary, **of)


def _contact_load(episode: Any, times: np.ndarray, cfg: PreflightConfig) -> list[Violation]:
    """The plan's contact force on the robot (−Σ_links wrench on the object), filtered by a
    first-order low-pass with ``cfg.contact_force_filter_s`` at the episode's samples, per
    axis against the reflex thresholds."""
    if cfg.contact_force_limit_n is None:
        from hardware.franka.driver import FrankaArmConfig

        limit = np.asarray(FrankaArmConfig().upper_force_thresholds[:3], dtype=float)
    else:
        limit = np.asarray(cfg.contact_force_limit_n, dtype=float)
    from spider_deploy.trajectory import contact_force_on_robot

    w = np.asarray(episode.contact_wrench, dtype=float)
    if w.size == 0:
        return []
    force = contact_force_on_robot(w, float(episode.dt), cfg.contact_force_filter_s)
    lim = np.broadcast_to(limit * cfg.contact_force_fraction, force.shape)
    out = _grouped("contact_load", ["force x", "force y", "force z"], force, lim, np.abs(force) > lim, times, "N")
    for v in out:
        v.detail = ("the plan's contacts push the robot this hard (filtered like the robot's external-wrench "
                    "estimate): the arm's Cartesian collision reflex would stop it here")
    return out


def _cartesian_checks(episode: Any, robot: RobotSpec, q: np.ndarray, times: np.ndarray,
                      cfg: PreflightConfig, fk_model: Any) -> list[Violation]:
    import mujoco

    if fk_model is None:
        try:
            from spider_deploy.robots.models import load_model
        except ImportError as err:
            raise ConfigError(f"no robot model for the clearance checks ({err})") from err
        fk_model = load_model(robot.name)
    m = fk_model
    d = mujoco.MjData(m)
    qadr = []
    for n in robot.joint_names:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        if j < 0:
            raise ConfigError(f"clearance checks: model has no joint {n!r}")
        qadr.append(int(m.jnt_qposadr[j]))
    sites = list(robot.fingertip_sites) + ([robot.flange_site] if robot.flange_site else [])
    sids = []
    for n in sites:
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
        if sid < 0:
            raise ConfigError(f"clearance checks: model has no site {n!r}")
        sids.append(sid)
    qadr_a = np.array(qadr)
    geoms, links = _arm_link_geoms(m, robot)
    pos = np.zeros((q.shape[0], len(sites), 3))
    low = np.zeros((q.shape[0], len(links)))
    for k in range(q.shape[0]):
        d.qpos[qadr_a] = q[k]
        mujoco.mj_kinematics(m, d)
        pos[k] = d.site_xpos[sids]
        if geoms:
            low[k] = _lowest_points(m, d, geoms, len(links))
    out: list[Violation] = []
    table = float(episode.table_height)
    clear = np.array([cfg.tip_clearance_m] * len(robot.fingertip_sites)
                     + ([cfg.flange_clearance_m] if robot.flange_site else []))
    z = pos[:, :, 2] - table
    zlim = np.broadcast_to(clear, z.shape)
    out += _grouped("table_clearance", [f"site {s}" for s in sites], z, zlim, z < zlim, times, "m", lower_is_bad=True)
    if links:
        zl = low - table
        zllim = np.broadcast_to(cfg.arm_link_clearance_m, zl.shape)
        out += _grouped("table_clearance", [f"link {b}" for b in links], zl, zllim, zl < zllim, times, "m",
                        lower_is_bad=True)
    wmin, wmax = np.array(cfg.workspace_min), np.array(cfg.workspace_max)
    for ax, axn in enumerate("xyz"):
        v = pos[:, :, ax]
        lo, hi = wmin[ax], wmax[ax]
        bad = (v < lo) | (v > hi)
        if bad.any():
            lims = np.where(v > hi, hi, lo)
            out += _grouped("workspace", [f"site {s} {axn}" for s in sites], v, lims, bad, times, "m")
    return out


# --- fault injection ----------------------------------------------------------------------

FAULT_KINDS = ("hand", "collision", "comm", "track", "overrun", "sigint", "sigterm", "estop",
               "network", "stall", "canloss", "candelay", "cancorrupt", "canbus", "heavy")
#: the value a kind takes without ``=VALUE``: stall [s] (robot cycles without a command),
#: canloss / cancorrupt (fraction of the hand's frames), candelay [s], heavy (factor of the
#: object's mass)
FAULT_DEFAULTS = {"stall": 0.05, "canloss": 0.1, "candelay": 0.005, "cancorrupt": 0.05, "heavy": 10.0}
#: each value's range (low, high, low included) [the kind's unit]
FAULT_VALUE_RANGES = {"stall": (0.0, 10.0, True), "canloss": (0.0, 1.0, True), "candelay": (0.0, 10.0, True),
                      "cancorrupt": (0.0, 1.0, True), "heavy": (1.0, 50.0, False)}
FAULT_PHASES = ("play", "homing")


@dataclass(frozen=True)
class FaultSpec:
    """Inject fault ``kind`` at time ``t`` [s]: playback time (``phase="play"``), or time
    since the run started (``phase="homing"``: the fault comes while the robot homes).
    ``value``: the kind's parameter (:data:`FAULT_DEFAULTS`), None for its default."""

    kind: str
    t: float
    value: float | None = None
    phase: str = "play"

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ConfigError(f"FaultSpec.kind {self.kind!r}: expected one of {list(FAULT_KINDS)}")
        if self.phase not in FAULT_PHASES:
            raise ConfigError(f"FaultSpec.phase {self.phase!r}: expected one of {list(FAULT_PHASES)}")
        if not (math.isfinite(self.t) and self.t >= 0):
            raise ConfigError(f"FaultSpec.t {self.t}: must be >= 0 s")
        if self.value is not None:
            if self.kind not in FAULT_VALUE_RANGES:
                raise ConfigError(f"FaultSpec {self.kind}={self.value}: a value is taken by "
                                  f"{sorted(FAULT_VALUE_RANGES)} only")
            lo, hi, closed = FAULT_VALUE_RANGES[self.kind]
            v = self.value
            if not (math.isfinite(v) and (lo <= v if closed else lo < v) and v <= hi):
                raise ConfigError(f"FaultSpec {self.kind}={v}: must be in {'[' if closed else '('}{lo:g}, {hi:g}]")

    @property
    def arg(self) -> float:
        """The kind's parameter: ``value``, or its default."""
        return float(FAULT_DEFAULTS.get(self.kind, 0.0) if self.value is None else self.value)


def parse_fault_spec(text: str | None) -> list[FaultSpec]:
    """``"hand@0.5,sigint@1.2,canloss=0.01@0.2,network@homing+0.3"`` → specs
    (``KIND[=VALUE]@[homing+]SECONDS``). Raises ConfigError naming the bad item."""
    if not text:
        return []
    out = []
    for item in text.split(","):
        item = item.strip()
        head, sep, t = item.partition("@")
        kind, eq, value = head.partition("=")
        if not sep or kind not in FAULT_KINDS:
            raise ConfigError(f"--fault {item!r}: expected KIND[=VALUE]@[homing+]SECONDS with KIND one of "
                              f"{list(FAULT_KINDS)}")
        phase = "play"
        if t.startswith("homing+"):
            phase, t = "homing", t[len("homing+"):]
        try:
            tv = float(t)
            vv = float(value) if eq else None
        except ValueError as err:
            raise ConfigError(f"--fault {item!r}: {t!r} (or {value!r}) is not a number") from err
        if not (math.isfinite(tv) and tv >= 0):
            raise ConfigError(f"--fault {item!r}: time must be >= 0 s")
        try:
            out.append(FaultSpec(kind, tv, vv, phase))
        except ConfigError as err:
            raise ConfigError(f"--fault {item!r}: {err}") from err
    return out


class FaultInjector:
    """Streamer hook that triggers the faults of ``specs`` at their playback times.

    Args:
        twin: the :class:`hardware.twin.twin.Twin` (collision push, finger torque).
        server: its Franka server (lost commands).
        firmware: the twin's Allegro firmware (goes silent), optional.
        push_body: body pushed by ``collision``.
    """

    def __init__(self, specs: Sequence[FaultSpec], *, twin: Any = None, server: Any = None,
                 firmware: Any = None, push_body: str | None = None) -> None:
        self.pending = sorted((s for s in specs if s.phase == "play"), key=lambda s: s.t)
        self.homing = sorted((s for s in specs if s.phase == "homing"), key=lambda s: s.t)
        self.fired: list[FaultSpec] = []
        self.twin, self.server, self.firmware = twin, server, firmware
        self.push_body = push_body
        self.estop_on = False
        self.overrun_s = 0.0
        self._next = self.pending[0].t if self.pending else math.inf

    def estop(self) -> bool:
        """The e-stop callback to give the streamer."""
        return self.estop_on

    def __call__(self, streamer: Any, t_play: float) -> None:
        if self.overrun_s > 0:
            end = time.perf_counter() + self.overrun_s
            while time.perf_counter() < end:
                pass
        while self.homing and streamer.tick * 1e-3 >= self.homing[0].t:  # time since the start [s]
            spec = self.homing.pop(0)
            self.fired.append(spec)
            self._fire(spec, streamer)
        if t_play < self._next or streamer.phase < 4:  # only during playback
            return
        while self.pending and self.pending[0].t <= t_play:
            spec = self.pending.pop(0)
            self.fired.append(spec)
            self._fire(spec, streamer)
        self._next = self.pending[0].t if self.pending else math.inf

    def _fire(self, spec: FaultSpec, streamer: Any) -> None:
        k = spec.kind
        where = "homing+" if spec.phase == "homing" else ""
        streamer.event("warning", "inject", f"injecting fault {k}{'' if spec.value is None else f'={spec.value}'}"
                       f"@{where}{spec.t}")
        if k == "hand":
            if self.firmware is None:
                raise ConfigError("fault 'hand' needs the twin's Allegro firmware")
            now = self.firmware.clock.now()
            self.firmware.faults = dataclasses.replace(self.firmware.faults, silent_at=now)
        elif k == "collision":
            if self.twin is None or self.push_body is None:
                raise ConfigError("fault 'collision' needs the twin and a body to push")
            self.twin.push_body(self.push_body, np.array([0.0, 80.0, 0.0]))
        elif k == "comm":
            if self.server is None:
                raise ConfigError("fault 'comm' needs the twin's Franka server")
            self.server.drop_commands = 25
        elif k == "track":
            if self.twin is None:
                raise ConfigError("fault 'track' needs the twin")
            # block the hand joint that is farthest from one of its limits: push it there
            # with more torque than its motor has (an obstacle in the way)
            hand = streamer.robot.hand
            lim = hand.as_arrays()
            q = np.asarray(streamer.hand_cmd)
            to_lo, to_hi = q - lim["lower"], lim["upper"] - q
            j = int(np.argmax(np.maximum(to_lo, to_hi)))
            torque = -1.0 if to_lo[j] >= to_hi[j] else 1.0
            self.twin.disturb_joint(hand.joint_names[j], torque * hand.max_joint_torque * 1.5)
        elif k == "overrun":
            self.overrun_s = 1.5 * streamer.config.compute_budget_s
        elif k in ("sigint", "sigterm"):
            os.kill(os.getpid(), signal.SIGINT if k == "sigint" else signal.SIGTERM)
        elif k == "estop":
            self.estop_on = True
        elif k == "heavy":
            if self.twin is None or getattr(self.twin, "object_body", -1) < 0:
                raise ConfigError("fault 'heavy' needs the twin's object")
            before = self.twin.object_mass()
            self.twin.set_object_mass(before * spec.arg)
            streamer.event("warning", "inject", f"object mass {before:.4g} kg -> {before * spec.arg:.4g} kg "
                           f"(x{spec.arg:g})")
        elif k in ("network", "stall"):
            if self.server is None:
                raise ConfigError(f"fault {k!r} needs the twin's Franka server")
            if k == "network":
                self.server.network_lost = True
            else:
                self.server.stall_cycles = int(round(spec.arg * 1000))
        elif k in ("canloss", "candelay", "cancorrupt"):
            if self.firmware is None:
                raise ConfigError(f"fault {k!r} needs the twin's Allegro firmware")
            field = {"canloss": "drop_fraction", "candelay": "delay_s", "cancorrupt": "corrupt_fraction"}[k]
            self.firmware.faults = dataclasses.replace(self.firmware.faults, start_at=self.firmware.clock.now(),
                                                       **{field: spec.arg})
        elif k == "canbus":
            from hardware.twin.allegro_firmware import FaultyBus

            bus = getattr(streamer.hand, "_bus", None)
            if bus is None or self.firmware is None:
                raise ConfigError("fault 'canbus' needs the Allegro driver on the twin's bus")
            clock = self.firmware.clock
            streamer.hand._bus = FaultyBus(bus, clock, fail_at=clock.now())


def _arm_link_geoms(m: Any, robot: RobotSpec) -> tuple[list[tuple[int, int]], list[str]]:
    """The collision geoms of the arm's links: ([(geom id, link index)], link names). The first
    link is left out: it turns about the base's vertical axis and stands where the robot is
    mounted (on the table plane), whatever the joints do."""
    import mujoco

    if robot.arm is None:
        return [], []
    geoms: list[tuple[int, int]] = []
    links: list[str] = []
    for jn in [j.name for j in robot.arm.joints][1:]:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jn)
        if j < 0:
            continue
        b = int(m.jnt_bodyid[j])
        gs = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == b
              and (m.geom_contype[g] or m.geom_conaffinity[g])]
        if gs:
            geoms += [(g, len(links)) for g in gs]
            links.append(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}")
    return geoms, links


def _lowest_points(m: Any, d: Any, geoms: list[tuple[int, int]], n_links: int) -> np.ndarray:
    """World z [m] (n_links,) of the lowest point of each link's collision geoms at ``d``'s
    kinematics (:func:`spider_deploy.scene.geom_lowest_point`)."""
    from spider_deploy.scene import geom_lowest_point

    out = np.full(n_links, np.inf)
    for g, li in geoms:
        out[li] = min(out[li], geom_lowest_point(m, d, g)[0])
    return out
