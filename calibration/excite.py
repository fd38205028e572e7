"""An excitation episode: motion that is safe to play and makes the twin's parameters show.

:func:`excitation_episode` builds an :class:`~spider_deploy.formats.episode.Episode` that
starts and ends at rest at a centre pose (the arm at the spec's home, the hand half
closed; ``hold_s`` at rest at each end) and in between moves every joint along a sum of sines with incommensurate
frequencies and per-joint phases, under a smooth window (sin² ramps), so that:

* the hand joints sweep velocity through zero many times at several speeds (Coulomb
  friction, viscous damping), accelerate at several rates (armature), hold against
  gravity in many poses and reach the PWM caps near the peaks (torque scale), and the
  phase of the response to the faster components shows latency;
* the arm joints move a few centimetres at the flange (tracking lag of the impedance
  controller) far from the table.

Amplitudes are scaled down until every joint stays within ``limit_fraction`` of its
velocity, acceleration and jerk limits and ``margin_rad`` inside its position limits;
the abduction joints (``*_j0``) move together and little, so the fingers do not touch each
other. The object is placed out of the way (the episode format needs one). The
episode passes the pre-flight checks (the tests run them).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass

import numpy as np

from spider_deploy import __version__
from spider_deploy.errors import ConfigError
from spider_deploy.formats import ModelIdentity
from spider_deploy.formats.episode import Episode
from spider_deploy.robots import get_robot_spec

__all__ = ["ExcitationConfig", "excitation_episode"]


@dataclass(frozen=True)
class ExcitationConfig:
    """The excitation's shape. Times [s], angles [rad], frequencies [Hz]."""

    duration_s: float = 5.0
    dt: float = 0.01
    ramp_s: float = 0.6
    hold_s: float = 0.5  # at rest at the centre pose before and after (the hand settles)
    hand_amplitude_rad: float = 0.35
    hand_abduction_amplitude_rad: float = 0.08
    hand_frequencies_hz: tuple[float, ...] = (0.37, 0.83, 1.51, 2.63)
    hand_flex_rad: float = 0.6  # centre of the flexion joints
    arm_amplitude_rad: float = 0.06
    arm_frequencies_hz: tuple[float, ...] = (0.29, 0.71)
    limit_fraction: float = 0.5
    margin_rad: float = 0.05
    seed: int = 0

    def __post_init__(self) -> None:
        for k in ("duration_s", "dt", "ramp_s", "limit_fraction"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ExcitationConfig.{k} {v} must be finite and > 0")
        if not 2 * (self.ramp_s + self.hold_s) < self.duration_s:
            raise ConfigError(f"ExcitationConfig: holds and ramps 2 x ({self.hold_s} + {self.ramp_s}) s do not fit "
                              f"in {self.duration_s} s")
        if not self.limit_fraction <= 1:
            raise ConfigError(f"ExcitationConfig.limit_fraction {self.limit_fraction} must be <= 1")
        if not self.hand_frequencies_hz or not self.arm_frequencies_hz:
            raise ConfigError("ExcitationConfig: give at least one frequency for the hand and the arm")


def _window(t: np.ndarray, T: float, ramp: float, hold: float) -> np.ndarray:
    """0 for ``hold`` at both ends, sin² ramps of ``ramp``, 1 in between."""
    u = np.clip(np.minimum(t - hold, T - hold - t) / ramp, 0.0, 1.0)
    return np.sin(0.5 * np.pi * u) ** 2


def _multisine(t: np.ndarray, freqs: tuple[float, ...], phases: np.ndarray) -> np.ndarray:
    """(N,) sum of sines, each of amplitude 1/len(freqs)."""
    return np.sum([np.sin(2 * np.pi * f * t + p) for f, p in zip(freqs, phases, strict=True)], axis=0) / len(freqs)


def excitation_episode(robot_name: str = "franka_allegro", config: ExcitationConfig | None = None) -> Episode:
    """The excitation episode for ``robot_name`` (see the module docstring)."""
    from spider_deploy.robots import model_identity, robot_mjspec

    c = config or ExcitationConfig()
    robot = get_robot_spec(robot_name)
    if robot.arm is None:
        raise ConfigError(f"robot {robot_name} has no arm; the excitation is for arm + hand robots")
    rng = np.random.default_rng(c.seed)
    n_arm = len(robot.arm_joints)
    names = robot.joint_names
    N = int(round(c.duration_s / c.dt)) + 1
    t = np.arange(N) * c.dt
    w = _window(t, t[-1], c.ramp_s, c.hold_s)
    lim = robot.limits()
    centre = robot.home.copy()
    hand_names = robot.hand.joint_names
    for i, n in enumerate(hand_names):
        j = n_arm + i
        if not n.endswith("_j0"):
            centre[j] = float(np.clip(centre[j] + c.hand_flex_rad, lim["lower"][j] + 0.3, lim["upper"][j] - 0.3))
    shape = np.zeros((N, len(names)))
    amp = np.zeros(len(names))
    abd = _multisine(t, c.hand_frequencies_hz[:2], rng.uniform(0, 2 * np.pi, 2))  # all j0 together
    for j in range(len(names)):
        if j < n_arm:
            shape[:, j] = _multisine(t, c.arm_frequencies_hz, rng.uniform(0, 2 * np.pi, len(c.arm_frequencies_hz)))
            amp[j] = c.arm_amplitude_rad
        elif names[j].endswith("_j0"):
            shape[:, j] = abd
            amp[j] = c.hand_abduction_amplitude_rad
        else:
            shape[:, j] = _multisine(t, c.hand_frequencies_hz, rng.uniform(0, 2 * np.pi, len(c.hand_frequencies_hz)))
            amp[j] = c.hand_amplitude_rad
    shape *= w[:, None]
    # scale each joint into its position margin and its velocity / acceleration / jerk limits
    f = c.limit_fraction
    for j in range(len(names)):
        s = shape[:, j]
        room = min(centre[j] - lim["lower"][j], lim["upper"][j] - centre[j]) - c.margin_rad
        if room <= 0:
            raise ConfigError(f"excitation: joint {names[j]} centre {centre[j]:.3f} has no room in its limits")
        a = min(amp[j], room / max(np.max(np.abs(s)), 1e-12))
        for k, key in ((1, "vel"), (2, "acc"), (3, "jerk")):
            d = np.max(np.abs(np.diff(s, n=k))) / c.dt ** k
            if d * a > f * lim[key][j]:
                a = f * lim[key][j] / d
        amp[j] = a
    q = centre + shape * amp
    qd = np.gradient(q, c.dt, axis=0)
    qd[0] = qd[-1] = 0.0
    tips = robot.fingertip_sites
    ident = model_identity(robot_mjspec(robot_name))
    away = np.array([0.0, 0.7, 0.03, 1.0, 0.0, 0.0, 0.0])  # the object, out of reach
    cfg = {"robot": robot_name, **{k: getattr(c, k) for k in c.__dataclass_fields__}}  # no demo: its definition
    return Episode(
        dt=c.dt, times=t, joint_names=names, q=q, qd=qd, tau_ff=np.zeros_like(q),
        object_pose=np.tile(away, (N, 1)), tip_names=tips, tip_contact=np.zeros((N, len(tips)), dtype=bool),
        contact_links=(), contact_wrench=np.zeros((N, 0, 6)), robot_name=robot_name,
        model=ModelIdentity(ident["name"], ident["sha256"]), placement=np.array([0, 0, 0, 1.0, 0, 0, 0]),
        table_height=0.0,
        provenance=json.dumps({"demo_hash": hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest(),
                               "tool_version": __version__, "source": "calibration excitation", "config": cfg}),
    )
