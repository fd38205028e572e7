"""The embedded default demo: a right hand picks up a box, lifts it, puts it down, lets go.

Generated procedurally (no external data), deterministic for a given seed, written in
HOI-npz v1. The scene:

* **Box** :data:`BOX_SIZE` = 5.5 x 7 x 8 cm (x × y × z), a closed triangle mesh with
  outward counter-clockwise faces, its frame at the box centre. It starts upright on the
  table (z = 0) with its centre above the world origin.
* **Hand**: the skeleton of :mod:`spider_deploy.demos.hand` (human MANO-21 bone lengths
  close to the DexMV figures). Grasp: from above, thumb on the box's −x face opposing index
  and middle on the +x face, fingertips ending ON the surface (1 mm outside); ring and
  pinky curled clear of the box. The grasp posture is solved once (Levenberg–Marquardt on
  fingertip targets, keeping every other joint centre and bone clear of the box and the
  table).
* **Motion** (30 fps, 5.7 s): rest, approach to a pre-grasp pose above the box, descend,
  close the fingers, lift 10 cm, hold, carry down to a spot 5 cm over in +y turned 20°
  about the vertical, settle, open, retreat. Every segment is a minimum-jerk profile;
  orientation by slerp. While grasped (lift start to place end) the box follows the hand
  rigidly; otherwise it rests on the table. A seeded physiological tremor (8–12 Hz,
  ~0.3 mm) is added to the wrist while the hand moves freely or carries the box (not while
  it holds the box on the table).
"""

from __future__ import annotations

import functools
import os
import pathlib

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.demos.hand import PARAM_LIMITS, hand_keypoints
from spider_deploy.errors import ConfigError
from spider_deploy.formats.demo import Demo, save_hoi_npz

__all__ = [
    "BOX_SIZE",
    "CONTACT_FINGERS",
    "DEFAULT_DEMO_FPS",
    "DEFAULT_DEMO_PHASES",
    "LIFT_HEIGHT",
    "box_mesh",
    "box_signed_distance",
    "make_default_demo",
    "write_default_demo",
]

BOX_SIZE = (0.055, 0.070, 0.080)  # [m] x (grasp width), y, z (height)
LIFT_HEIGHT = 0.10  # [m]
DEFAULT_DEMO_FPS = 30.0
CONTACT_FINGERS = ("thumb", "index", "middle")
PathLike = str | os.PathLike

# (name, start, end) [s]
DEFAULT_DEMO_PHASES = (
    ("rest", 0.0, 0.3),
    ("approach", 0.3, 1.3),
    ("descend", 1.3, 1.7),
    ("close", 1.7, 2.1),
    ("hold", 2.1, 2.3),
    ("lift", 2.3, 3.2),
    ("hold_air", 3.2, 3.6),
    ("place", 3.6, 4.5),
    ("settle", 4.5, 4.7),
    ("release", 4.7, 5.1),
    ("retreat", 5.1, 5.7),
)
_PH = {name: (a, b) for name, a, b in DEFAULT_DEMO_PHASES}

_HALF = np.array(BOX_SIZE) / 2.0
_TIP_GAP = 0.001  # fingertips end this far outside the surface [m]
_PLACE_SHIFT = np.array([0.0, 0.05, 0.0])  # [m]
_PLACE_YAW = np.deg2rad(20.0)
_PRE_LIFT = 0.07  # pre-grasp wrist offset above the grasp pose [m]
_APPROACH_ARC = 0.05  # extra height of the approach path half-way [m]


# --- box ------------------------------------------------------------------------------


def box_mesh(size: tuple[float, float, float] = BOX_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Closed box centred at the origin: vertices (8, 3) [m], faces (12, 3) int32, CCW outward."""
    h = np.asarray(size, dtype=np.float64) / 2.0
    v = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64) * h
    # vertex index = 4*ix + 2*iy + iz with i* in {0: -, 1: +}
    quads = [
        (0, 1, 3, 2),  # -x
        (4, 6, 7, 5),  # +x
        (0, 4, 5, 1),  # -y
        (2, 3, 7, 6),  # +y
        (0, 2, 6, 4),  # -z
        (1, 5, 7, 3),  # +z
    ]
    f = []
    for a, b, c, d in quads:
        f += [(a, b, c), (a, c, d)]
    return v, np.array(f, dtype=np.int32)


def box_signed_distance(points: np.ndarray, size: tuple[float, float, float] = BOX_SIZE) -> np.ndarray:
    """Signed distance (...) [m] of points (..., 3) in the box frame to the box surface (− inside)."""
    q = np.abs(np.asarray(points, dtype=np.float64)) - np.asarray(size) / 2.0
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


# --- grasp ----------------------------------------------------------------------------

# fingertip targets in the box frame: thumb on -x, index and middle on +x (index on the
# thumb side, which is box +y for a palm-down hand with fingers along +x)
_TARGETS = np.array([
    [-_HALF[0] - _TIP_GAP, 0.004, 0.012],
    [_HALF[0] + _TIP_GAP, 0.012, 0.012],
    [_HALF[0] + _TIP_GAP, -0.008, 0.010],
])
_TIP_IDX = np.array([4, 8, 12])
# clearance [m] required from the box for each keypoint (joint centres sit inside fingers)
_CLEAR = np.full(21, 0.009)
_CLEAR[[0]] = 0.02
_CLEAR[[1, 5, 9, 13, 17]] = 0.013
_CLEAR[_TIP_IDX] = 0.0  # the contact tips are targets, not obstacles
_NOMINAL = np.array([0.6, 0.6, 0.0, 0.4, 0.4] + [0.0, 0.6, 0.8] * 2 + [0.05, 1.2, 1.3, 0.1, 1.2, 1.3])
_RELAXED = np.array([0.5, 0.3, 0.0, 0.25, 0.3, -0.05, 0.35, 0.5, 0.0, 0.4, 0.55, 0.05, 0.45, 0.6, 0.1, 0.5, 0.6])


def _wrist_from_x(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x[..., :3], geo.quat_exp(x[..., 3:6])], axis=-1)


_BONE_A = np.array([[0, 4 * f + 1, 4 * f + 2, 4 * f + 3][b] for f in range(5) for b in range(4)])
_BONE_B = np.array([[4 * f + 1, 4 * f + 2, 4 * f + 3, 4 * f + 4][b] for f in range(5) for b in range(4)])
# palm surface points as weights over keypoints: (w+i+p)/3, (w+m)/2, (i+m+r+p)/4, (w+c+i)/3, (m+r)/2, (w+p)/2
_PALM_W = np.zeros((6, 21))
for _row, _idx in enumerate([(0, 5, 17), (0, 9), (5, 9, 13, 17), (0, 1, 5), (9, 13), (0, 17)]):
    _PALM_W[_row, list(_idx)] = 1.0 / len(_idx)


def _bone_points(kp: np.ndarray) -> np.ndarray:
    """Midpoints of every bone (..., 20, 3), finger-major (thumb→pinky, palm outwards)."""
    return 0.5 * (kp[..., _BONE_A, :] + kp[..., _BONE_B, :])


def _palm_points(kp: np.ndarray) -> np.ndarray:
    """Points on the palm (..., 6, 3) between the wrist, the MCPs and the thumb CMC."""
    return np.einsum("pk,...kc->...pc", _PALM_W, kp)


_YAW_W = 0.3
_BONE_CLEAR = np.full(20, 0.008)
_BONE_CLEAR[[3, 7, 11]] = 0.0  # distal bones of the contact fingers end at the target
_BONE_CLEAR[[0, 4, 8, 12, 16]] = 0.013  # bones inside the palm


def _residuals(x: np.ndarray) -> np.ndarray:
    """Grasp residuals (..., R) of wrist-in-box-frame + hand parameters x (..., 23)."""
    wrist = _wrist_from_x(x)
    params = x[..., 6:]
    kp = hand_keypoints(wrist, params)  # box frame
    bones = _bone_points(kp)
    lead = x.shape[:-1]
    r = [80.0 * (kp[..., _TIP_IDX, :] - _TARGETS).reshape(lead + (-1,))]
    r.append(60.0 * np.maximum(0.0, _CLEAR - box_signed_distance(kp)) * (_CLEAR > 0))
    r.append(60.0 * np.maximum(0.0, _BONE_CLEAR - box_signed_distance(bones)) * (_BONE_CLEAR > 0))
    r.append(60.0 * np.maximum(0.0, 0.016 - box_signed_distance(_palm_points(kp))))
    # table (the box bottom is at z = -h_z in the box frame): keep the hand 1.2 cm above it
    z = np.concatenate([kp[..., 2], bones[..., 2]], axis=-1)
    r.append(60.0 * np.maximum(0.0, (-_HALF[2] + 0.012) - z))
    lo, hi = PARAM_LIMITS[:, 0], PARAM_LIMITS[:, 1]
    r.append(30.0 * (np.maximum(0.0, lo - params) + np.maximum(0.0, params - hi)))
    r.append(0.08 * (params - _NOMINAL))
    # palm roughly facing down (palm normal = +z of the palm frame)
    zp = geo.quat_rotate(wrist[..., 3:], np.array([0.0, 0.0, 1.0]))
    r.append(0.15 * (zp[..., 2:3] + 0.85))
    # fingers pointing roughly along the box's +x (the hand reaches straight over the box)
    xp = geo.quat_rotate(wrist[..., 3:], np.array([1.0, 0.0, 0.0]))
    r.append(_YAW_W * xp[..., 1:2])
    return np.concatenate(r, axis=-1)


def _lm(fun, x0: np.ndarray, iters: int = 100, rtol: float = 1e-7) -> np.ndarray:
    """Levenberg–Marquardt; ``fun`` maps (..., n) to (..., R) so the Jacobian is one batch."""
    x = x0.astype(np.float64).copy()
    r = fun(x)
    cost = r @ r
    lam = 1e-2
    eps = 1e-6
    for _ in range(iters):
        J = ((fun(x + eps * np.eye(x.size)) - r) / eps).T
        g = J.T @ r
        H = J.T @ J
        for _ in range(10):
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), -g)
            rn = fun(x + step)
            cn = rn @ rn
            if cn < cost:
                break
            lam *= 4.0
        else:
            return x
        done = cost - cn < rtol * cost
        x, r, cost = x + step, rn, cn
        lam = max(lam / 3.0, 1e-7)
        if done:
            break
    return x


@functools.lru_cache(maxsize=1)
def _grasp() -> tuple[np.ndarray, np.ndarray]:
    """Grasp wrist pose in the box frame (7,) and hand parameters (17,)."""
    # start from a previous solution (palm down, fingers along +x pitched ~25 degrees down,
    # wrist behind and above the box); LM then refines it to the targets above
    x0 = np.array([-0.063, -0.033, 0.116, -2.943, -0.053, 0.653,
                   0.642, 0.748, -0.323, 0.484, 0.409,
                   0.085, 0.351, 0.662, -0.27, 0.471, 0.661, 0.012, 1.27, 1.376, 0.1, 1.2, 1.3])
    x = _lm(_residuals, x0)
    return _wrist_from_x(x), x[6:].copy()


# --- motion ---------------------------------------------------------------------------


def _minjerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u)


def _phase_u(t: np.ndarray, name: str) -> np.ndarray:
    a, b = _PH[name]
    return _minjerk((t - a) / (b - a))


def _pose_lerp(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64)
    p = (1.0 - s)[:, None] * a[:3] + s[:, None] * b[:3]
    q = geo.quat_slerp(np.broadcast_to(a[3:], (s.size, 4)), np.broadcast_to(b[3:], (s.size, 4)), s)
    return np.concatenate([p, q], axis=1)


def _tremor(t: np.ndarray, seed: int) -> np.ndarray:
    """Smooth physiological tremor (T, 3) [m]: a few 8–12 Hz sinusoids, ~0.3 mm RMS per axis."""
    rng = np.random.default_rng(seed)
    out = np.zeros((t.size, 3))
    for _ in range(4):
        f = rng.uniform(8.0, 12.0)
        amp = rng.uniform(0.1e-3, 0.25e-3, size=3)
        ph = rng.uniform(0.0, 2 * np.pi, size=3)
        out += amp * np.sin(2 * np.pi * f * t[:, None] + ph)
    return out


def _ramp(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return _minjerk((t - t0) / (t1 - t0))


def _preshape(grasp: np.ndarray) -> np.ndarray:
    """Open hand shaped for the grasp (17,): the human pre-grasp aperture.

    The thumb swings out toward its side and lifts a little with its joints nearly straight;
    index and middle open to 35 %, ring and pinky to 60 % of their grasp flexion; index and
    pinky spread a little. Closing from here to the grasp in joint space keeps every joint
    centre and bone outside the box (checked by the tests).
    """
    p = grasp.copy()
    p[0] += 0.5
    p[1] *= 1.15
    p[3:5] *= 0.3
    for k in range(4):
        p[5 + 3 * k + 1 : 5 + 3 * k + 3] *= 0.35 if k < 2 else 0.6
    p[5] -= 0.08
    p[14] += 0.08
    return p


@functools.lru_cache(maxsize=8)
def make_default_demo(seed: int = 0) -> Demo:
    """The default demo (see the module docstring); deterministic for a given ``seed``.

    ``seed`` drives only the tremor. Returns a validated, immutable :class:`Demo` (cached).
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"make_default_demo: seed {seed!r} must be an integer >= 0")
    fps = DEFAULT_DEMO_FPS
    T = int(round(DEFAULT_DEMO_PHASES[-1][2] * fps))
    t = np.arange(T) / fps
    grasp_w, grasp_p = _grasp()
    open_p = _preshape(grasp_p)

    box0 = np.array([0.0, 0.0, _HALF[2], 1.0, 0.0, 0.0, 0.0])
    box_air = box0 + np.array([0.0, 0.0, LIFT_HEIGHT, 0, 0, 0, 0])
    box1 = np.concatenate([box0[:3] + _PLACE_SHIFT, geo.quat_exp(np.array([0.0, 0.0, _PLACE_YAW]))])

    def above(box: np.ndarray, dz: float) -> np.ndarray:
        lifted = box + np.array([0.0, 0.0, dz, 0, 0, 0, 0])
        return geo.pose_multiply(lifted, grasp_w)

    w_grasp0 = geo.pose_multiply(box0, grasp_w)
    w_pre0 = above(box0, _PRE_LIFT)
    w_grasp1 = geo.pose_multiply(box1, grasp_w)
    w_post1 = geo.pose_multiply(
        box1 + np.array([0.0, 0.0, 0.08, 0, 0, 0, 0]), geo.pose_multiply(
            np.array([-0.03, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), grasp_w))
    # start: hand resting in the air off to the side, palm down, fingers relaxed
    start_q = geo.quat_multiply(geo.quat_exp(np.array([0.0, 0.0, -0.35])), w_pre0[3:])
    start_q = geo.quat_multiply(start_q, geo.quat_exp(np.array([0.0, 0.25, 0.0])))  # flatter pitch
    w_start = np.concatenate([[-0.28, -0.10, 0.10], start_q])

    # box trajectory while attached: lift straight up, then carry down to the new spot
    box = np.repeat(box0[None], T, axis=0)
    s_lift = _phase_u(t, "lift")
    s_place = _phase_u(t, "place")
    lift = _pose_lerp(box0, box_air, s_lift)
    down = _pose_lerp(box_air, box1, s_place)
    box = np.where((t >= _PH["lift"][0])[:, None], lift, box)
    box = np.where((t >= _PH["place"][0])[:, None], down, box)
    attached = (t >= _PH["lift"][0]) & (t <= _PH["place"][1])

    # wrist: piecewise minimum-jerk segments
    wrist = np.empty((T, 7))
    seg = [
        ("approach", w_start, w_pre0),
        ("descend", w_pre0, w_grasp0),
        ("retreat", w_grasp1, w_post1),
    ]
    wrist[:] = w_start
    for name, a, b in seg:
        a0 = _PH[name][0]
        m = t >= a0
        wrist[m] = _pose_lerp(a, b, _phase_u(t[m], name))
    # the approach arcs upward (peak +_APPROACH_ARC half-way), clearing the box on the way in
    s_app_w = _phase_u(t, "approach")
    arc = (t >= _PH["approach"][0]) & (t < _PH["descend"][0])
    wrist[arc, 2] += _APPROACH_ARC * 4.0 * s_app_w[arc] * (1.0 - s_app_w[arc])
    hold0 = (t >= _PH["descend"][1]) & (t < _PH["lift"][0])
    wrist[hold0] = w_grasp0
    wrist[attached] = geo.pose_multiply(box[attached], grasp_w)
    hold1 = (t > _PH["place"][1]) & (t < _PH["retreat"][0])
    wrist[hold1] = w_grasp1

    # fingers: relaxed -> open (approach), open -> grasp (close), grasp -> open (release)
    s_app = _phase_u(t, "approach")[:, None]
    s_close = _phase_u(t, "close")[:, None]
    s_rel = _phase_u(t, "release")[:, None]
    params = (1 - s_app) * _RELAXED + s_app * open_p
    params = np.where(t[:, None] >= _PH["close"][0], (1 - s_close) * open_p + s_close * grasp_p, params)
    params = np.where(t[:, None] >= _PH["release"][0], (1 - s_rel) * grasp_p + s_rel * open_p, params)

    # tremor: on while the hand moves freely or carries the box, off while it holds the box
    # on the table (smooth on/off ramps)
    env = (1.0 - _ramp(t, _PH["descend"][0], _PH["descend"][1])) + _ramp(t, _PH["lift"][0], _PH["lift"][0] + 0.3)
    env = env - _ramp(t, _PH["place"][1] - 0.3, _PH["place"][1]) + _ramp(t, _PH["release"][1], _PH["retreat"][1])
    env = np.clip(env, 0.0, 1.0)
    trem = _tremor(t, seed) * env[:, None]
    wrist = wrist.copy()
    wrist[:, :3] += trem
    box = box.copy()
    # the attached box shakes with the hand
    box[attached, :3] += trem[attached]

    kp = hand_keypoints(wrist, params)
    v, f = box_mesh()
    sx, sy, sz = (round(100 * s, 1) for s in BOX_SIZE)
    return Demo.from_keypoints(
        kp,
        fps=fps,
        object_pose=box,
        object_name=f"box_{sx:g}x{sy:g}x{sz:g}cm",
        object_vertices=v,
        object_faces=f,
        table_height=0.0,
        source=f"spider-deploy procedural default demo v1 (spider_deploy.demos.default, seed={seed})",
        license="Apache-2.0 (generated by spider-deploy; no third-party data)",
        processing="\n".join(
            [f"phases [s]: {', '.join(f'{n} {a:g}-{b:g}' for n, a, b in DEFAULT_DEMO_PHASES)}",
             f"box {BOX_SIZE} m on the table z=0; grasp: thumb on -x face, index+middle on +x face, "
             f"tips {_TIP_GAP * 1000:g} mm outside the surface",
             f"lift {LIFT_HEIGHT:g} m, placed {_PLACE_SHIFT[1]:g} m over in +y turned {np.rad2deg(_PLACE_YAW):g} deg",
             "minimum-jerk segments, slerp for rotations; box rigidly attached to the hand from lift to place",
             f"tremor seed {seed}: 4 sinusoids 8-12 Hz, 0.1-0.25 mm each, off while the box is held on the table"]),
    )


def write_default_demo(path: PathLike, seed: int = 0) -> pathlib.Path:
    """Write the default demo as HOI-npz v1 to ``path`` (atomically). Returns the path."""
    return save_hoi_npz(make_default_demo(seed), path)
