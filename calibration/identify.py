"""Twin identification: fit the twin's dynamics to execution logs, with confidence intervals.

**Replay** (:func:`replay`): the twin predicts a log by doing what the robot was told. From
the start of the log's playback (its ``phase play`` event) the twin — the real drivers
against the twin's Franka server and the emulated Allegro firmware on a virtual CAN bus,
:class:`calibration.rig.TwinRig` — starts in the logged state (arm at the commanded pose,
hand at the measured pose, held 0.3 s at the logged hand target), then receives the
logged commands tick by tick: ``arm_q_cmd`` to the arm driver, ``hand_q_cmd`` to the hand
driver. What its drivers measure is the prediction of ``arm_q_meas`` / ``hand_q_meas``.
The replay needs a log without object contact (the excitation episode,
:mod:`calibration.excite`): the twin's object is placed out of the way.

**Parameters** (:data:`PARAMETERS`): one number per effect, shared by the joints of a
group (each joint keeps its model's pattern where the model has one):

==========================  ====================================================  ===========
name                        what                                                  unit
==========================  ====================================================  ===========
``hand_torque_scale``       joint torque per PWM over the spec's 0.7 N·m at full  1
``hand_damping``            viscous damping of each hand joint (MuJoCo)           N·m·s/rad
``hand_armature``           reflected rotor inertia of each hand joint            kg·m²
``hand_gear_coulomb_nm``    dry friction of each hand gear                        N·m
``hand_latency_s``          delay of the hand's position reports to the host      s
``arm_stiffness_scale``     the arm impedance controller's stiffness / default    1
``arm_damping_scale``       its damping / default                                 1
``arm_frictionloss``        dry friction of each arm joint                        N·m
==========================  ====================================================  ===========

**Fit** (:func:`identify`): weighted least squares of the prediction errors
(hand / ``hand_weight_rad``, arm / ``arm_weight_rad``, on every ``stride``-th tick) over
the chosen parameters, with MuJoCo's Levenberg–Marquardt solver
(:func:`mujoco.minimize.least_squares`, box bounds, finite-difference Jacobian; the
columns of one Jacobian are replays run in parallel processes). At the solution the
Jacobian ``J`` gives the covariance ``σ² (JᵀJ)⁻¹`` with ``σ²`` the residual variance per
degree of freedom, widened by the residuals' autocorrelation time τ of the hand and of the
arm (:func:`autocorrelation_time`: the residuals left after a fit are correlated over many
ticks — encoder quantization of a smooth motion — so they hold about 1/τ as many
independent samples as ticks; without it the intervals excluded the hidden values), hence
1-σ standard errors and 95 % intervals (± 1.96 σ). A parameter
whose interval is wider than ``identifiable_rel`` of its value (or whose column of ``J``
is nearly a combination of the others) is reported as not identifiable from these logs.

Effects the replay cannot separate are not separate parameters: the gear's viscous
friction and the joint's damping act alike (only their sum shows: ``hand_damping``
absorbs it), the gear's dry friction and the joint's ``frictionloss`` too
(``hand_gear_coulomb_nm``). ``mujoco.sysid`` (present in MuJoCo 4.0.1 as an optional
extra: it needs scipy, absl, colorama … not installed here) rolls out MuJoCo models with
actuators and sensors; the twin's servo loops live in the drivers and the firmware
emulation, outside the MjModel, so the replay here is the twin itself and the solver is
``mujoco.minimize``.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.execlog import PLAY_EVENT, ExecLog
from spider_deploy.formats.twin_dynamics import TwinDynamics

__all__ = ["LATENCY_GRID_S", "PARAMETERS", "IdentifyConfig", "Identification", "Parameter", "Prediction",
           "conditioning", "dynamics_for", "identify", "latency_search", "prediction_error", "replay"]


@dataclass(frozen=True)
class Parameter:
    """One identifiable effect: its nominal value (the twin's default), bounds and unit."""

    name: str
    nominal: float
    lower: float
    upper: float
    unit: str


PARAMETERS: dict[str, Parameter] = {p.name: p for p in (
    Parameter("hand_torque_scale", 1.0, 0.3, 3.0, "1"),
    Parameter("hand_damping", 0.05, 0.0, 0.5, "N·m·s/rad"),
    Parameter("hand_armature", 0.002, 1e-4, 0.02, "kg·m²"),
    Parameter("hand_gear_coulomb_nm", 0.01, 0.0, 0.1, "N·m"),
    Parameter("hand_latency_s", 0.0, 0.0, 0.02, "s"),
    Parameter("arm_stiffness_scale", 1.0, 0.3, 3.0, "1"),
    Parameter("arm_damping_scale", 1.0, 0.2, 5.0, "1"),
    Parameter("arm_frictionloss", 0.0, 0.0, 5.0, "N·m"),
)}


def dynamics_for(values: Mapping[str, float], base: TwinDynamics | None = None) -> TwinDynamics:
    """The :class:`TwinDynamics` with ``values`` (names of :data:`PARAMETERS`) applied on ``base``."""
    import dataclasses

    from spider_deploy.robots.franka import (
        FRANKA_DEFAULT_JOINT_DAMPING,
        FRANKA_DEFAULT_JOINT_STIFFNESS,
    )

    bad = sorted(set(values) - set(PARAMETERS))
    if bad:
        raise ConfigError(f"unknown twin parameter(s) {bad}; valid: {sorted(PARAMETERS)}")
    d = base or TwinDynamics()
    ch: dict[str, Any] = {}
    for k, v in values.items():
        v = float(v)
        if k == "hand_torque_scale":
            ch[k] = v
        elif k in ("hand_damping", "hand_armature"):
            ch[k] = (v,) * 16
        elif k in ("hand_gear_coulomb_nm", "hand_latency_s"):
            ch[k] = v
        elif k == "arm_stiffness_scale":
            ch["impedance_stiffness"] = tuple(v * x for x in FRANKA_DEFAULT_JOINT_STIFFNESS)
        elif k == "arm_damping_scale":
            ch["impedance_damping"] = tuple(v * x for x in FRANKA_DEFAULT_JOINT_DAMPING)
        elif k == "arm_frictionloss":
            ch[k] = (v,) * 7
    return dataclasses.replace(d, **ch)


@dataclass(frozen=True)
class Prediction:
    """A replay's prediction of a log from its playback start: tick indices (M,) into the
    log and the predicted measured joints [rad] (M, 7) and (M, 16)."""

    ticks: np.ndarray
    arm_q: np.ndarray
    hand_q: np.ndarray


def play_index(log: ExecLog) -> int:
    """Index of the first tick of the log's playback (its ``phase play`` event)."""
    t_play = next((e[0] for e in log.events if e[2] == "stream" and e[3] == PLAY_EVENT), None)
    if t_play is None:
        raise FormatError("execution log has no 'phase play' event: the playback never started")
    return int(np.searchsorted(log.t, t_play - 1e-9))


def hand_period_ticks(log: ExecLog) -> int:
    """The streamer's hand period in ticks (its config in the log's header; default 3)."""
    import json

    try:
        return max(1, int(json.loads(log.header.config).get("hand_period_ticks", 3)))
    except (ValueError, TypeError, AttributeError):
        return 3


def replay(log: ExecLog, dynamics: TwinDynamics | None = None, *, settle_s: float = 0.3,
           phase: int = 0) -> Prediction:
    """The twin's prediction of ``log`` with ``dynamics`` (see the module docstring).

    The streamer reads the hand driver's state on every ``hand_period``-th tick (the log
    holds it in between), so the replay does the same. When the hand's position cycles fall
    relative to those ticks is not in the log; ``phase`` (0 .. hand_period − 1 cycles held
    before the start) chooses it (on the twin's own logs it changes the prediction by
    0.003 mrad)."""
    from calibration.rig import TwinRig
    from hardware.franka.driver import ARM_OK
    from hardware.twin.allegro_firmware import firmware_for

    h = log.header
    k0 = play_index(log)
    fw, faults = firmware_for(dynamics)
    arm_cmd, hand_cmd = np.asarray(log.arm_q_cmd), np.asarray(log.hand_q_cmd)
    n = log.n_ticks - k0
    arm_out = np.empty((n, arm_cmd.shape[1]))
    hand_out = np.empty((n, hand_cmd.shape[1]))
    # at tick k the log holds the state the robot measured after command k-1, then command k
    with TwinRig(h.robot_name, arm_q=arm_cmd[k0 - 1], hand_q=np.asarray(log.hand_q_meas[k0]), dynamics=dynamics,
                 firmware=fw, faults=faults) as rig:
        hand, arm = rig.hand, rig.arm
        hand.set_target(hand_cmd[k0])
        rig.hold(settle_s + 0.001 * phase)
        st = arm.start()
        period = hand_period_ticks(log)
        sample = np.rint(np.asarray(log.t) / log.header.tick_dt).astype(np.int64) % period == 0
        arm.write(np.asarray(st.q_d))
        last = hand_cmd[k0]
        for i in range(n):
            k = k0 + i
            if arm.read() != ARM_OK:
                raise ConfigError(f"replay: the twin's arm stopped at log tick {k} ({arm.fault}); these "
                                  "parameters make the twin unable to follow the log")
            rig.spin()
            if arm.state is None:  # read() returned ARM_OK: a state was read
                raise ConfigError(f"replay: the twin's arm gave no state at log tick {k}")
            arm_out[i] = arm.state.q
            hand_out[i] = hand.state().q if sample[k] or i == 0 else hand_out[i - 1]
            if not np.array_equal(hand_cmd[k], last):
                hand.set_target(hand_cmd[k])
                last = hand_cmd[k]
            if arm.write(arm_cmd[k], finished=k + 1 >= log.n_ticks) != ARM_OK:
                raise ConfigError(f"replay: the twin's arm refused the command of log tick {k} ({arm.fault})")
    return Prediction(np.arange(k0, log.n_ticks), arm_out, hand_out)


WARMUP_S = 0.4  # [s] of the replay left out of every comparison: the twin settles from the logged state


def _compared(pred: Prediction, log: ExecLog) -> slice:
    k = int(np.searchsorted(np.asarray(log.t)[pred.ticks], log.t[pred.ticks[0]] + WARMUP_S - 1e-9))
    return slice(k, None)


def prediction_error(log: ExecLog, pred: Prediction) -> dict[str, float]:
    """RMS and max prediction errors [rad] of the arm and the hand over the replayed ticks
    (after :data:`WARMUP_S`)."""
    s = _compared(pred, log)
    ea = (pred.arm_q - np.asarray(log.arm_q_meas)[pred.ticks])[s]
    eh = (pred.hand_q - np.asarray(log.hand_q_meas)[pred.ticks])[s]
    return {"arm_rms_rad": float(np.sqrt(np.mean(ea ** 2))), "arm_max_rad": float(np.max(np.abs(ea))),
            "hand_rms_rad": float(np.sqrt(np.mean(eh ** 2))), "hand_max_rad": float(np.max(np.abs(eh)))}


@dataclass(frozen=True)
class IdentifyConfig:
    """What to fit and how. Weights [rad] divide the prediction errors of each subsystem."""

    parameters: tuple[str, ...] = tuple(PARAMETERS)
    start: Mapping[str, float] = field(default_factory=dict)  # default: the nominal values
    hand_weight_rad: float = 0.01
    arm_weight_rad: float = 1e-4
    stride: int = 3
    max_iter: int = 12  # Levenberg–Marquardt iterations of the final fit
    workers: int = 0  # processes for the Jacobian's replays (0: one per CPU)
    identifiable_rel: float = 0.1  # a 95 % interval wider than this fraction of the value: not identifiable
    fd_step: float = 0.05  # finite-difference step of each parameter, as a fraction of its scale
    profile_iter: int = 4  # iterations of the fit at each latency the latency search visits

    def __post_init__(self) -> None:
        bad = sorted(set(self.parameters) - set(PARAMETERS)) + sorted(set(self.start) - set(PARAMETERS))
        if bad:
            raise ConfigError(f"IdentifyConfig: unknown parameter(s) {bad}; valid: {sorted(PARAMETERS)}")
        if not self.parameters:
            raise ConfigError("IdentifyConfig.parameters: choose at least one")
        for k in ("hand_weight_rad", "arm_weight_rad", "identifiable_rel", "fd_step"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"IdentifyConfig.{k} {v} must be finite and > 0")
        if self.stride < 1 or self.max_iter < 1 or self.profile_iter < 1 or self.workers < 0:
            raise ConfigError("IdentifyConfig: stride, max_iter and profile_iter must be >= 1, workers >= 0")
        if not self.fd_step <= 0.5:
            raise ConfigError(f"IdentifyConfig.fd_step {self.fd_step} must be <= 0.5 (a fraction of the scale)")


@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify`: values, standard errors, 95 % intervals per parameter,
    which are identifiable (and why not), the dynamics, and the prediction errors before
    (start values) and after on every log."""

    values: dict[str, float]
    start: dict[str, float]
    std: dict[str, float]
    ci95: dict[str, tuple[float, float]]
    identifiable: dict[str, bool]
    why_not: dict[str, str]
    dynamics: TwinDynamics
    error_before: list[dict[str, float]]
    error_after: list[dict[str, float]]
    iterations: int
    replays: int
    latency_profile: dict[float, float] = field(default_factory=dict)  # latency [s] -> hand objective
    conditioning: dict[str, dict[str, Any]] = field(default_factory=dict)  # per subsystem, see identify()

    def record(self, log_names: Sequence[str]) -> dict[str, Any]:
        """The twin-dynamics file's ``fit`` record."""
        return {
            "method": "mujoco.minimize.least_squares on replays of the logs through the twin's drivers",
            "logs": list(log_names),
            "parameters": {k: {"value": self.values[k], "start": self.start[k], "std": self.std[k],
                               "ci95": list(self.ci95[k]), "identifiable": self.identifiable[k],
                               **({"why_not": self.why_not[k]} if k in self.why_not else {})}
                           for k in self.values},
            "prediction_error_before": self.error_before, "prediction_error_after": self.error_after,
            "iterations": self.iterations, "replays": self.replays,
            **({"latency_profile": [[k, v] for k, v in sorted(self.latency_profile.items())]}
               if self.latency_profile else {}),
            **({"conditioning": self.conditioning} if self.conditioning else {}),
        }


def _residual_of(log: ExecLog, pred: Prediction, cfg: IdentifyConfig) -> np.ndarray:
    s = slice(_compared(pred, log).start, None, cfg.stride)
    ea = (pred.arm_q - np.asarray(log.arm_q_meas)[pred.ticks])[s] / cfg.arm_weight_rad
    eh = (pred.hand_q - np.asarray(log.hand_q_meas)[pred.ticks])[s] / cfg.hand_weight_rad
    return np.concatenate([eh.ravel(), ea.ravel()])


def _one(args: tuple[list[ExecLog], dict[str, float], TwinDynamics | None, IdentifyConfig]) -> np.ndarray:
    logs, values, base, cfg = args
    dyn = dynamics_for(values, base)
    try:
        return np.concatenate([_residual_of(lg, replay(lg, dyn), cfg) for lg in logs])
    except ConfigError:
        return np.array([])  # the twin could not follow: a huge residual (below)


#: The fit stops when a step is shorter than this [parameter scales] (far inside any 95 % interval).
#: Its regularizer (on the Jacobian's unit-scaled columns) grows ×√10 per rejected step from 1e-3
#: up to 1e2, where the step is 1 % of Gauss–Newton's: near the minimum the encoder counts' rounding
#: makes the objective flat in steps, and every rejection costs a replay (MuJoCo's default, ×1.26
#: from 1e-6 to 1e8, spends up to 140).
XTOL = 1e-4

#: Latencies the fit considers [s]: the twin delivers frames at its 1 ms steps, so a latency is
#: a whole number of steps; the residual is a step function of it (no derivative to follow).
LATENCY_GRID_S = tuple(round(0.001 * i, 6) for i in range(11))


def latency_search(profile_at: Callable[[int, int | None], float], coarse: Sequence[float],
                   grid: Sequence[float] = LATENCY_GRID_S,
                   bound: Callable[[float], float] | None = None) -> tuple[int, dict[int, float]]:
    """Minimize a profile over the indices of ``grid`` by descent from the best of ``coarse``.

    ``coarse``: one cheap objective per grid point (the residual at fixed continuous values;
    it picks the starting index). ``profile_at(i, j)`` is the profile's value at index ``i``
    (the objective minimized over the continuous parameters), ``j`` the visited index to warm
    start from (None the first time). The search visits the neighbours of the best visited
    index until both of its neighbours are visited and worse, then, when ``bound(value)`` is
    given (the largest objective still inside the confidence bound of the best value), goes on outwards while a
    visited index inside the bound has an unvisited neighbour, so that the interval's edges
    are measured. Returns the best index and the visited profile ``{index: value}``. A profile
    with several local minima may end in one that is not the lowest; the coarse start makes
    that less likely."""
    if len(coarse) != len(grid) or not grid:
        raise ConfigError(f"latency_search: {len(coarse)} coarse values for {len(grid)} grid points")
    prof: dict[int, float] = {}
    i0 = int(np.argmin(np.asarray(coarse, dtype=float)))
    prof[i0] = float(profile_at(i0, None))
    while True:
        best = min(prof, key=prof.__getitem__)
        todo = [j for j in (best - 1, best + 1) if 0 <= j < len(grid) and j not in prof]
        if not todo and bound is not None:
            lim = float(bound(prof[best]))
            todo = sorted({j for i, v in prof.items() if v <= lim for j in (i - 1, i + 1)
                           if 0 <= j < len(grid) and j not in prof}, key=lambda j: abs(j - best))[:1]
        if not todo:
            return best, prof
        j = todo[0]
        near = min((i for i in prof), key=lambda i: (abs(i - j), prof[i]))
        prof[j] = float(profile_at(j, near))


def autocorrelation_time(series: np.ndarray, max_lag: int = 200) -> float:
    """Integrated autocorrelation time τ [samples] of residual series (m, k) (time down the
    rows, one column per joint): 1 + 2 Σ ρ_lag, the sum stopped at the first lag whose
    variance-weighted correlation is ≤ 0 (or ``max_lag``). τ = 1 for white residuals; the
    variance of a least-squares estimate from correlated residuals is about τ times the one
    computed as if they were independent (the effective number of samples is m / τ)."""
    x = np.asarray(series, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    x = x - x.mean(axis=0)
    m = x.shape[0]
    var = float(np.sum(x * x))
    if m < 3 or var <= 0.0:
        return 1.0
    tau = 1.0
    for lag in range(1, min(max_lag, m - 1) + 1):
        rho = float(np.sum(x[lag:] * x[:-lag])) / var
        if rho <= 0.0:
            break
        tau += 2.0 * rho
    return tau


def _residual_blocks(r: np.ndarray, logs: Sequence[ExecLog], cfg: IdentifyConfig) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The stacked residual ``r`` back into per-log (m, n_joints) blocks: (hand blocks, arm blocks)."""
    hand, arm = [], []
    i = 0
    for lg in logs:
        k0 = play_index(lg)
        m = len(range(int(np.searchsorted(lg.t[k0:], lg.t[k0] + WARMUP_S - 1e-9)), lg.n_ticks - k0, cfg.stride))
        nh, na = len(lg.header.hand_joint_names), len(lg.header.arm_joint_names)
        hand.append(r[i:i + m * nh].reshape(m, nh))
        i += m * nh
        arm.append(r[i:i + m * na].reshape(m, na))
        i += m * na
    return hand, arm


def conditioning(J: np.ndarray, names: Sequence[str], groups: Mapping[str, Sequence[int]]) -> dict[str, dict[str, Any]]:
    """How well each subsystem's columns of ``J`` (residual rows × ``names``) are separated.

    Per group (column indices): the columns normalized to unit length, their singular values,
    the condition number (largest / smallest) and the weakest direction (the right singular
    vector of the smallest singular value: a unit vector over the group's parameters, in
    units of each parameter's scale; the combination of parameter changes the residual
    hardly sees). A condition number near 1 means independent effects; above ~100 the weakest
    combination is poorly fixed by the data (its entries name the parameters that trade)."""
    out: dict[str, dict[str, Any]] = {}
    for g, idx in groups.items():
        idx = list(idx)
        if not idx:
            continue
        A = J[:, idx]
        norms = np.linalg.norm(A, axis=0)
        if np.any(norms <= 0):
            dead = [names[idx[k]] for k in np.flatnonzero(norms <= 0)]
            out[g] = {"condition": math.inf, "singular_values": [], "weakest": {n: 1.0 for n in dead},
                      "unexcited": dead}
            continue
        _, sv, vt = np.linalg.svd(A / norms, full_matrices=False)
        v = vt[-1] * np.sign(vt[-1][np.argmax(np.abs(vt[-1]))])
        out[g] = {"condition": float(sv[0] / max(sv[-1], 1e-300)), "singular_values": [float(x) for x in sv],
                  "weakest": {names[i]: float(c) for i, c in zip(idx, v, strict=True)}}
    return out


def identify(logs: Sequence[ExecLog], config: IdentifyConfig | None = None, *,
             base: TwinDynamics | None = None, progress: Any = None) -> Identification:
    """Fit the parameters to ``logs`` (see the module docstring). ``progress(text)`` gets a
    line per iteration.

    Continuous parameters: Levenberg–Marquardt (:func:`mujoco.minimize.least_squares`) in
    units of each parameter's scale (its nominal value, or a tenth of its upper bound where the
    nominal is 0), with a forward-difference Jacobian of step ``fd_step`` scales. The step is
    large on purpose: the hand reports its positions in encoder counts (8.9e-5 rad), and a
    0.1 % change of a hand parameter moves most samples by less than a count, so a small step
    measures the rounding rather than the slope. One shortcut: the hand's parameters act on
    the hand's measurements and the arm's on the arm's (their cross blocks are taken as
    zero), so one replay perturbs a hand and an arm parameter at once and gives both columns.

    ``hand_latency_s`` is a whole number of twin steps and makes the residual a step
    function: it is found by a profile search (:func:`latency_search` on
    :data:`LATENCY_GRID_S`): a coarse pass at the start values (one replay per latency) picks
    where to begin, then every latency visited gets its own fit of the continuous parameters
    (``profile_iter`` iterations, warm-started from the nearest visited latency), and the
    search walks to the neighbour whose profile is lower until both neighbours are worse.
    The final fit (``max_iter`` iterations) runs at that latency. Its interval is where the
    profile (the hand's part of the objective) stays within the 95 % profile-likelihood bound
    (χ²₁ = 3.84 σ²) of the best, ± half a step.

    At the solution the Jacobian's conditioning per subsystem (:func:`conditioning`) says
    which combinations of parameters the logs cannot tell apart; it is in the result and in
    the reasons of parameters found not identifiable.
    """
    from mujoco import minimize

    cfg = config or IdentifyConfig()
    if not logs:
        raise ConfigError("identify: give at least one execution log")
    names = list(cfg.parameters)
    start = {k: float(cfg.start.get(k, PARAMETERS[k].nominal)) for k in names}
    cont = [k for k in names if k != "hand_latency_s"]
    fit_latency = "hand_latency_s" in start
    lat_now = [start.get("hand_latency_s")]
    lo = np.array([PARAMETERS[k].lower for k in cont])
    hi = np.array([PARAMETERS[k].upper for k in cont])
    scale = np.array([max(abs(PARAMETERS[k].nominal), 0.1 * PARAMETERS[k].upper) for k in cont])
    lo_s, hi_s = lo / scale, hi / scale
    x = np.clip(np.array([start[k] for k in cont]) / scale, lo_s, hi_s)
    workers = cfg.workers or os.cpu_count() or 1
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork")) \
        if workers > 1 else None
    hand_i = [i for i, k in enumerate(cont) if k.startswith("hand_")]
    arm_i = [i for i, k in enumerate(cont) if not k.startswith("hand_")]
    count = [0]
    rows: list[bool] = []
    for lg in logs:
        k0 = play_index(lg)
        m = len(range(int(np.searchsorted(lg.t[k0:], lg.t[k0] + WARMUP_S - 1e-9)), lg.n_ticks - k0, cfg.stride))
        rows += [True] * (m * len(lg.header.hand_joint_names)) + [False] * (m * len(lg.header.arm_joint_names))
    hand_rows = np.array(rows)
    cache: dict[tuple[bytes, float | None], np.ndarray] = {}

    def values_of(xs: np.ndarray, lat: float | None) -> dict[str, float]:
        v = dict(zip(cont, np.ravel(xs) * scale, strict=True))
        if lat is not None:
            v["hand_latency_s"] = lat
        return {k: float(val) for k, val in v.items()}

    def run(points: list[tuple[np.ndarray, float | None]]) -> np.ndarray:
        """Residual columns (rows, len(points)) at (scaled x, latency) points; replays cached."""
        keys = [(np.ascontiguousarray(np.ravel(xs), dtype=float).tobytes(), lat) for xs, lat in points]
        new = list(dict.fromkeys(k for k in keys if k not in cache))
        jobs = [(list(logs), values_of(np.frombuffer(k[0]), k[1]), base, cfg) for k in new]
        outs = list(pool.map(_one, jobs)) if pool is not None and len(jobs) > 1 else [_one(a) for a in jobs]
        count[0] += len(jobs)
        n = hand_rows.size
        for k, o in zip(new, outs, strict=True):
            cache[k] = o if o.size == n else np.full(n, 1e3)
        return np.stack([cache[k] for k in keys], axis=1)

    def evaluate(X: np.ndarray) -> np.ndarray:
        X = X.reshape(len(cont), -1)
        return run([(X[:, j], lat_now[0]) for j in range(X.shape[1])])

    def jacobian(xv: np.ndarray, r: np.ndarray) -> np.ndarray:
        xv, r = xv.reshape(-1), r.reshape(-1)
        step = np.full(len(cont), cfg.fd_step)
        step = np.where(xv + step > hi_s, -step, step)
        pairs = [(hand_i[k] if k < len(hand_i) else None, arm_i[k] if k < len(arm_i) else None)
                 for k in range(max(len(hand_i), len(arm_i)))]
        X = np.repeat(xv[:, None], len(pairs), axis=1)
        for c, pair in enumerate(pairs):
            for i in pair:
                if i is not None:
                    X[i, c] += step[i]
        R = evaluate(X)
        J = np.zeros((r.size, len(cont)))
        for c, (h, a) in enumerate(pairs):
            if h is not None:
                J[hand_rows, h] = (R[hand_rows, c] - r[hand_rows]) / step[h]
            if a is not None:
                J[~hand_rows, a] = (R[~hand_rows, c] - r[~hand_rows]) / step[a]
        return J

    iterations = [0]

    def log_iter(trace: list) -> None:
        if progress is not None and (len(trace) > 1 or iterations[0] == 0):  # a fit starts where the last ended
            it = trace[-1]
            v = values_of(np.ravel(it.candidate), lat_now[0])
            progress(f"iteration {iterations[0] + len(trace) - 1}: objective {float(np.ravel(it.objective)[0]):.6g}, "
                     + ", ".join(f"{k} {val:.5g}" for k, val in v.items()))

    def fit_continuous(x_start: np.ndarray, max_iter: int) -> np.ndarray:
        if not cont:
            return x_start
        xs, trace = minimize.least_squares(x_start, evaluate, bounds=[lo_s, hi_s], jacobian=jacobian, verbose=0,
                                           max_iter=max_iter, iter_callback=log_iter, x_scale="jac", xtol=XTOL,
                                           mu_min=1e-3, mu_max=1e2, mu_factor=10.0 ** 0.5)
        iterations[0] += len(trace) - 1  # the trace ends with a log of the end point
        return np.ravel(xs)

    def hand_objective(xs: np.ndarray, lat: float | None) -> float:
        rr = run([(xs, lat)])[:, 0]
        return float(np.sum(rr[hand_rows] ** 2))

    def s2_hand(obj: float) -> float:
        return obj / max(1, int(hand_rows.sum()) - len(hand_i) - 1)

    grid = LATENCY_GRID_S
    profile: dict[float, float] = {}
    try:
        before = [prediction_error(lg, replay(lg, dynamics_for(start, base))) for lg in logs]
        if fit_latency:
            R = run([(x, L) for L in grid])  # coarse: the start values at every latency
            coarse = [float(np.sum(R[hand_rows, j] ** 2)) for j in range(len(grid))]
            if progress is not None:
                progress("latency at the start values: " + ", ".join(f"{L * 1e3:.0f} ms {o:.4g}"
                                                                     for L, o in zip(grid, coarse, strict=True)))
            fitted: dict[int, np.ndarray] = {}

            def profile_at(i: int, near: int | None) -> float:
                lat_now[0] = grid[i]
                xs = fit_continuous(x if near is None else fitted[near], cfg.profile_iter)
                fitted[i] = xs
                obj = hand_objective(xs, grid[i])
                if progress is not None:
                    progress(f"latency {grid[i] * 1e3:.0f} ms: hand objective {obj:.6g} after the fit")
                return obj

            best, prof_i = latency_search(profile_at, coarse, grid, bound=lambda o: o + 3.84 * s2_hand(o))
            prof_obj = prof_i[best]
            profile = {grid[i]: v for i, v in sorted(prof_i.items())}
            lat_now[0] = grid[best]
            x = fitted[best]
        x = fit_continuous(x, cfg.max_iter)
        r = run([(x, lat_now[0])])[:, 0]
        J = jacobian(x, r) if cont else np.zeros((r.size, 0))
    finally:
        if pool is not None:
            pool.shutdown()
    latency = lat_now[0]
    values = values_of(x, latency)
    n_free = len(cont) + (1 if fit_latency else 0)
    sigma2 = float(np.sum(r ** 2)) / max(1, r.size - n_free)
    cond = conditioning(J, cont, {"hand": hand_i, "arm": arm_i}) if cont else {}
    cov = np.linalg.pinv(J.T @ J) * sigma2 if cont else np.zeros((0, 0))
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0)) * scale if cont else np.zeros(0)
    # the residuals left are correlated in time (encoder quantization of a smooth motion,
    # unmodelled slow effects): widen each subsystem's errors by √τ, its autocorrelation time
    tau = {"hand": 1.0, "arm": 1.0}
    if cont and r.size == int(hand_rows.size):
        hb, ab = _residual_blocks(r, logs, cfg)
        w = [b.size for b in hb]
        tau["hand"] = max(1.0, float(np.average([autocorrelation_time(b) for b in hb], weights=w)))
        w = [b.size for b in ab]
        tau["arm"] = max(1.0, float(np.average([autocorrelation_time(b) for b in ab], weights=w)))
        sd = sd * np.sqrt([tau["hand"] if k.startswith("hand_") else tau["arm"] for k in cont])
    for g in ("hand", "arm"):
        if g in cond:
            cond[g] = dict(cond[g], autocorrelation_time=tau[g])
    dd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(dd, dd) if cont else cov
    std: dict[str, float] = {}
    ci: dict[str, tuple[float, float]] = {}
    ident: dict[str, bool] = {}
    why: dict[str, str] = {}
    for i, k in enumerate(cont):
        v = values[k]
        half = 1.96 * float(sd[i])
        ref = max(abs(v), 0.1 * PARAMETERS[k].upper)
        std[k], ci[k] = float(sd[i]), (v - half, v + half)
        ident[k] = half <= cfg.identifiable_rel * ref
        if not ident[k]:
            partners = [cont[j] for j in range(len(cont)) if j != i and abs(corr[i, j]) > 0.9]
            c = cond.get("hand" if k.startswith("hand_") else "arm", {})
            weak = ", ".join(f"{n} {w:+.2f}" for n, w in c.get("weakest", {}).items() if abs(w) > 0.3)
            why[k] = (f"95 % interval ±{half:.3g} {PARAMETERS[k].unit} is wider than {cfg.identifiable_rel:.0%} of "
                      f"{ref:.4g}" + (f"; correlated with {', '.join(partners)} (|r| > 0.9)" if partners
                                      else "; the logs barely excite it")
                      + (f"; condition number {c['condition']:.3g}, weakest combination {weak}" if weak else ""))
    if fit_latency:
        inside = [L for L, o in profile.items() if o - prof_obj <= 3.84 * s2_hand(prof_obj)] or [float(latency or 0.0)]
        step = grid[1] - grid[0]
        lo_l, hi_l = max(0.0, min(inside) - step / 2), max(inside) + step / 2
        std["hand_latency_s"] = (hi_l - lo_l) / (2 * 1.96)
        ci["hand_latency_s"] = (lo_l, hi_l)
        ident["hand_latency_s"] = len(inside) == 1
        if not ident["hand_latency_s"]:
            why["hand_latency_s"] = (f"latencies {', '.join(f'{L * 1e3:.0f}' for L in inside)} ms fit within the 95 % "
                                     "bound: the logs do not tell them apart")
    dyn = dynamics_for(values, base)
    after = [prediction_error(lg, replay(lg, dyn)) for lg in logs]
    return Identification(values, start, {k: std[k] for k in names}, {k: ci[k] for k in names},
                          {k: bool(ident[k]) for k in names}, why, dyn, before, after, iterations[0],
                          count[0] + 2 * len(logs), profile, cond)
