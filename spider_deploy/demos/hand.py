"""A procedural right-hand skeleton with MANO-21 keypoints (for generated demonstrations).

The skeleton is rigid: bone lengths are human figures close to those of the DexMV
sequence in ``shared/demos`` (wrist→middle MCP 9.3 cm). Joint centres of the MCPs and the
thumb CMC are fixed in the palm frame of :func:`spider_deploy.formats.palm_frame_from_keypoints`
(+x toward the fingers, +z out of the palm, +y toward the pinky), and the model is built so
that its palm frame is exactly the wrist pose given to :func:`hand_keypoints`.

Pose parameters, :data:`N_HAND_PARAMS` = 17 per frame [rad]:

* thumb (0..4): ``alpha`` (metacarpal swing in the palm plane toward the thumb side),
  ``beta`` (metacarpal lift toward the palm side), ``roll`` (turn of the flexion plane about
  the metacarpal), ``mcp`` and ``ip`` flexion;
* index, middle, ring, pinky (5 + 3f ..): ``abd`` (spread about the palm normal, + toward
  the pinky), ``mcp`` and ``pip`` flexion toward the palm; the DIP flexes with
  :data:`DIP_PIP_RATIO` times the PIP (the human coupling).
"""

from __future__ import annotations

import numpy as np

from spider_deploy import geometry as geo

__all__ = [
    "BONES",
    "DIP_PIP_RATIO",
    "HAND_PARAM_NAMES",
    "N_HAND_PARAMS",
    "PARAM_LIMITS",
    "ROOTS",
    "hand_keypoints",
    "hand_keypoints_local",
]

# bone lengths [m] per finger (thumb→pinky): wrist→root, then outward to the tip
BONES = np.array([
    [0.0374, 0.0309, 0.0273, 0.0327],
    [0.0881, 0.0330, 0.0224, 0.0236],
    [0.0927, 0.0317, 0.0235, 0.0234],
    [0.0843, 0.0287, 0.0253, 0.0248],
    [0.0804, 0.0214, 0.0192, 0.0178],
])
# root joints (thumb CMC, finger MCPs) in the palm frame: height above the palm plane [m]
# and direction in the palm plane (x, y); scaled so that |root| == BONES[:, 0]. The index
# and pinky MCPs share one height, so the palm frame of the model is exactly its own frame.
_ROOT_Z = np.array([0.0182, 0.0057, 0.0, 0.0030, 0.0057])
_ROOT_XY = np.array([
    [2.25, -2.37],   # thumb CMC: toward the thumb side (and lifted toward the palm)
    [8.50, -2.24],   # index MCP
    [9.27, 0.00],    # middle MCP: on +x by definition of the palm frame
    [8.13, 2.10],    # ring MCP
    [6.93, 4.05],    # pinky MCP
])
_r_xy = np.sqrt(BONES[:, 0] ** 2 - _ROOT_Z**2)[:, None] * _ROOT_XY / np.linalg.norm(_ROOT_XY, axis=1, keepdims=True)
ROOTS = np.concatenate([_r_xy, _ROOT_Z[:, None]], axis=1)
DIP_PIP_RATIO = 0.7
N_HAND_PARAMS = 17
HAND_PARAM_NAMES = ("thumb_alpha", "thumb_beta", "thumb_roll", "thumb_mcp", "thumb_ip") + tuple(
    f"{f}_{j}" for f in ("index", "middle", "ring", "pinky") for j in ("abd", "mcp", "pip")
)
# (lower, upper) [rad] of each parameter
PARAM_LIMITS = np.array(
    [[-0.2, 1.4], [-0.2, 1.4], [-1.0, 1.0], [-0.3, 1.2], [-0.3, 1.4]]
    + [[-0.35, 0.35], [-0.3, 1.6], [0.0, 1.8]] * 4
)


def _finger_dirs() -> np.ndarray:
    d = ROOTS[1:].copy()
    d[:, 2] = 0.0
    return d / np.linalg.norm(d, axis=1, keepdims=True)


_FDIR = _finger_dirs()
_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])
# thumb flexes toward the middle of the palm: the pinky side and the palm side
_THUMB_FLEX_HINT = np.array([0.0, 1.0, 0.6]) / np.linalg.norm([0.0, 1.0, 0.6])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def hand_keypoints_local(params: np.ndarray) -> np.ndarray:
    """MANO-21 keypoints (..., 21, 3) [m] in the palm frame for parameters (..., 17)."""
    p = np.asarray(params, dtype=np.float64)
    if p.shape[-1] != N_HAND_PARAMS:
        raise ValueError(f"hand_keypoints_local: expected (..., {N_HAND_PARAMS}) parameters, got {p.shape}")
    out = np.zeros(p.shape[:-1] + (21, 3))
    # thumb
    a, b, roll, f1, f2 = (p[..., i, None] for i in range(5))
    u1 = np.cos(b) * (np.cos(a) * _X - np.sin(a) * _Y) + np.sin(b) * _Z
    f0 = _unit(_THUMB_FLEX_HINT - np.sum(_THUMB_FLEX_HINT * u1, axis=-1, keepdims=True) * u1)
    f = np.cos(roll) * f0 + np.sin(roll) * np.cross(u1, f0)
    u2 = np.cos(f1) * u1 + np.sin(f1) * f
    u3 = np.cos(f1 + f2) * u1 + np.sin(f1 + f2) * f
    out[..., 1, :] = ROOTS[0]
    out[..., 2, :] = out[..., 1, :] + BONES[0, 1] * u1
    out[..., 3, :] = out[..., 2, :] + BONES[0, 2] * u2
    out[..., 4, :] = out[..., 3, :] + BONES[0, 3] * u3
    # fingers: planar chains, flexing toward +z (the palm side)
    for k in range(4):
        abd, m, pip = (p[..., 5 + 3 * k + i, None] for i in range(3))
        d0 = _FDIR[k]
        lat = np.cross(_Z, d0)  # in-plane, toward +y for a finger along +x
        d = np.cos(abd) * d0 + np.sin(abd) * lat
        phis = (m, m + pip, m + pip * (1.0 + DIP_PIP_RATIO))
        j = 4 * (k + 1) + 1
        out[..., j, :] = ROOTS[k + 1]
        for s in range(3):
            out[..., j + s + 1, :] = out[..., j + s, :] + BONES[k + 1, s + 1] * (np.cos(phis[s]) * d + np.sin(phis[s]) * _Z)
    return out


def hand_keypoints(wrist_pose: np.ndarray, params: np.ndarray) -> np.ndarray:
    """MANO-21 keypoints (..., 21, 3) [m] in the world for wrist poses (..., 7) and parameters (..., 17).

    The palm frame of the result (as derived by ``palm_frame_from_keypoints``) equals
    ``wrist_pose``.
    """
    local = hand_keypoints_local(params)
    wp = np.asarray(wrist_pose, dtype=np.float64)
    return geo.pose_apply(wp[..., None, :], local)
