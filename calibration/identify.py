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
degree of freedom, hence 1-σ standard errors and 95 % intervals (± 1.96 σ). A parameter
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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats.execlog import PLAY_EVENT, ExecLog
from spider_deploy.formats.twin_dynamics import TwinDynamics

__all__ = ["PARAMETERS", "IdentifyConfig", "Identification", "Parameter", "Prediction", "dynamics_for",
           "identify", "prediction_error", "replay"]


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
    max_iter: int = 12
    workers: int = 0  # processes for the Jacobian's replays (0: one per CPU)
    identifiable_rel: float = 0.1  # a 95 % interval wider than this fraction of the value: not identifiable

    def __post_init__(self) -> None:
        bad = sorted(set(self.parameters) - set(PARAMETERS)) + sorted(set(self.start) - set(PARAMETERS))
        if bad:
            raise ConfigError(f"IdentifyConfig: unknown parameter(s) {bad}; valid: {sorted(PARAMETERS)}")
        if not self.parameters:
            raise ConfigError("IdentifyConfig.parameters: choose at least one")
        for k in ("hand_weight_rad", "arm_weight_rad", "identifiable_rel"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"IdentifyConfig.{k} {v} must be finite and > 0")
        if self.stride < 1 or self.max_iter < 1 or self.workers < 0:
            raise ConfigError("IdentifyConfig: stride and max_iter must be >= 1, workers >= 0")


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


#: Latencies the fit tries [s]: the twin delivers frames at its 1 ms steps, so a latency is a
#: whole number of steps and is searched on this grid (the other parameters by least squares).
LATENCY_GRID_S = tuple(round(0.001 * i, 6) for i in range(11))


def identify(logs: Sequence[ExecLog], config: IdentifyConfig | None = None, *,
             base: TwinDynamics | None = None, progress: Any = None) -> Identification:
    """Fit the parameters to ``logs`` (see the module docstring). ``progress(text)`` gets a
    line per iteration.

    Continuous parameters: Levenberg–Marquardt (:func:`mujoco.minimize.least_squares`) with a
    finite-difference Jacobian and one shortcut: the hand's parameters act on the hand's
    measurements and the arm's on the arm's (their cross blocks are taken as zero), so one
    replay perturbs a hand and an arm parameter at once and gives both columns.
    ``hand_latency_s`` is a whole number of twin steps: it is chosen on
    :data:`LATENCY_GRID_S` (one replay per candidate at the current continuous values) before
    the continuous fit and after it, the continuous fit repeated when it changes; its interval is where the objective stays
    within the 95 % profile-likelihood bound (χ²₁ = 3.84 σ²) of the best, ± half a step.
    """
    from mujoco import minimize

    cfg = config or IdentifyConfig()
    if not logs:
        raise ConfigError("identify: give at least one execution log")
    names = list(cfg.parameters)
    start = {k: float(cfg.start.get(k, PARAMETERS[k].nominal)) for k in names}
    cont = [k for k in names if k != "hand_latency_s"]
    latency = start.get("hand_latency_s")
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

    def values_of(xs: np.ndarray, lat: float | None) -> dict[str, float]:
        v = dict(zip(cont, xs * scale, strict=True))
        if lat is not None:
            v["hand_latency_s"] = lat
        return {k: float(val) for k, val in v.items()}

    def run(value_sets: list[dict[str, float]]) -> np.ndarray:
        jobs = [(list(logs), v, base, cfg) for v in value_sets]
        outs = list(pool.map(_one, jobs)) if pool is not None and len(jobs) > 1 else [_one(a) for a in jobs]
        count[0] += len(jobs)
        n = hand_rows.size
        return np.stack([o if o.size == n else np.full(n, 1e3) for o in outs], axis=1)

    def evaluate(X: np.ndarray) -> np.ndarray:
        X = X.reshape(len(cont), -1)
        return run([values_of(X[:, j], latency) for j in range(X.shape[1])])

    def jacobian(xv: np.ndarray, r: np.ndarray) -> np.ndarray:
        xv, r = xv.reshape(-1), r.reshape(-1)
        step = 1e-3 * np.maximum(1.0, np.abs(xv))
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
        iterations[0] += 1
        if progress is not None:
            it = trace[-1]
            v = values_of(np.ravel(it.candidate), latency)
            progress(f"iteration {iterations[0]}: objective {float(np.ravel(it.objective)[0]):.6g}, "
                     + ", ".join(f"{k} {val:.5g}" for k, val in v.items()))

    def fit_continuous(x_start: np.ndarray) -> np.ndarray:
        if not cont:
            return x_start
        xs, _ = minimize.least_squares(x_start, evaluate, bounds=[lo_s, hi_s], jacobian=jacobian, verbose=0,
                                       max_iter=cfg.max_iter, iter_callback=log_iter, x_scale="jac")
        return xs

    profile: dict[float, float] = {}

    def grid(xs: np.ndarray) -> float:
        nonlocal profile
        R = run([values_of(xs, L) for L in LATENCY_GRID_S])
        profile = {L: float(np.sum(R[hand_rows, j] ** 2)) for j, L in enumerate(LATENCY_GRID_S)}  # the hand's part
        if progress is not None:
            progress("latency profile: " + ", ".join(f"{L * 1e3:.0f} ms {o:.4g}" for L, o in profile.items()))
        return min(profile, key=profile.__getitem__)

    try:
        before = [prediction_error(lg, replay(lg, dynamics_for(start, base))) for lg in logs]
        if latency is not None:
            latency = grid(x)  # the latency first: it shifts the whole hand response
        x = fit_continuous(x)
        for _ in range(2 if latency is not None else 0):
            best = grid(x)
            if best == latency:
                break
            latency = best
            x = fit_continuous(x)
        r = evaluate(x[:, None]).reshape(-1) if cont else run([values_of(x, latency)]).reshape(-1)
        J = jacobian(x, r) if cont else np.zeros((r.size, 0))
    finally:
        if pool is not None:
            pool.shutdown()
    values = values_of(x, latency)
    n_free = len(cont) + (1 if latency is not None else 0)
    sigma2 = float(np.sum(r ** 2)) / max(1, r.size - n_free)
    JtJ = J.T @ J
    cov = np.linalg.pinv(JtJ) * sigma2 if cont else np.zeros((0, 0))
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0)) * scale if cont else np.zeros(0)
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
            why[k] = (f"95 % interval ±{half:.3g} {PARAMETERS[k].unit} is wider than {cfg.identifiable_rel:.0%} of "
                      f"{ref:.4g}" + (f"; correlated with {', '.join(partners)} (|r| > 0.9)" if partners
                                      else "; the logs barely excite it"))
    if latency is not None:
        best_obj = profile.get(latency, float(np.sum(r[hand_rows] ** 2)))
        s2h = float(np.sum(r[hand_rows] ** 2)) / max(1, int(hand_rows.sum()) - len(hand_i) - 1)
        inside = [L for L, o in profile.items() if o - best_obj <= 3.84 * s2h] or [latency]
        step = LATENCY_GRID_S[1] - LATENCY_GRID_S[0]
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
                          count[0] + 2 * len(logs))
