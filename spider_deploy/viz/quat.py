"""Quaternion order conversions between MuJoCo / project files and Rerun.

The project (MuJoCo, HOI-npz, episodes) stores quaternions scalar-first, ``(w, x, y, z)``.
Rerun's :class:`rerun.Quaternion` and every ``quaternions=`` / ``quaternion=`` column take
them scalar-last, ``(x, y, z, w)``. Every quaternion that goes to Rerun passes through
:func:`wxyz_to_xyzw`; nothing else in :mod:`spider_deploy.viz` reorders by hand.

Poses are ``(..., 7)`` arrays ``x, y, z [m], qw, qx, qy, qz``.
"""

from __future__ import annotations

import numpy as np

from spider_deploy.errors import FormatError

__all__ = [
    "quat_wxyz_to_matrix",
    "rr_quaternion",
    "split_pose",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
]

_NORM_TOL = 1e-3  # a stored unit quaternion may be off by float32 rounding, not more


def _as_quat(q: np.ndarray, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise FormatError(f"{name}: expected shape (..., 4), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise FormatError(f"{name}: contains NaN or inf")
    return q


def wxyz_to_xyzw(q: np.ndarray, *, normalize: bool = True, name: str = "quaternion") -> np.ndarray:
    """``(..., 4)`` scalar-first (MuJoCo) -> scalar-last (Rerun), float64 copy.

    With ``normalize`` (default) each quaternion is scaled to unit norm; a norm further
    than 1e-3 from 1 (or zero) raises :class:`FormatError` naming ``name``, the worst
    index and its norm: a non-unit quaternion in a file is a bug, not something to paper
    over in a viewer.
    """
    q = _as_quat(q, name)
    if normalize:
        n = np.linalg.norm(q, axis=-1, keepdims=True)
        bad = np.abs(n[..., 0] - 1.0) > _NORM_TOL
        if np.any(bad):
            idx = np.unravel_index(np.argmax(np.abs(n[..., 0] - 1.0)), n.shape[:-1])
            raise FormatError(
                f"{name}: not a unit quaternion at index {tuple(int(i) for i in idx)}: "
                f"norm {float(n[idx][0]):.6f} (tolerance {_NORM_TOL})"
            )
        q = q / n
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def xyzw_to_wxyz(q: np.ndarray, *, name: str = "quaternion") -> np.ndarray:
    """``(..., 4)`` scalar-last (Rerun) -> scalar-first (MuJoCo), float64 copy."""
    q = _as_quat(q, name)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def rr_quaternion(q_wxyz: np.ndarray):  # -> rr.Quaternion
    """One scalar-first quaternion ``(4,)`` as a :class:`rerun.Quaternion`."""
    import rerun as rr

    return rr.Quaternion(xyzw=wxyz_to_xyzw(np.asarray(q_wxyz).reshape(4)))


def split_pose(pose: np.ndarray, *, name: str = "pose") -> tuple[np.ndarray, np.ndarray]:
    """``(..., 7)`` pose -> (translation ``(..., 3)`` [m], Rerun quaternion ``(..., 4)`` xyzw)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape[-1:] != (7,):
        raise FormatError(f"{name}: expected shape (..., 7) (x, y, z, qw, qx, qy, qz), got {pose.shape}")
    return pose[..., :3].copy(), wxyz_to_xyzw(pose[..., 3:], name=f"{name} quaternion")


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of scalar-first unit quaternions ``(..., 4)``.

    Used to place meshes in the matplotlib renderings; the maths follows MuJoCo's
    ``mju_quat2Mat`` (active rotation, ``p_world = R @ p_body + t``).
    """
    q = _as_quat(q, "quaternion")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (q[..., i] for i in range(4))
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r
