"""Quaternion and pose maths shared by every stage.

Conventions (the whole project uses them):

* Quaternions are ``(w, x, y, z)`` (scalar first, MuJoCo's order), Hamilton product.
  ``q`` maps vectors of the body frame into the parent frame: ``v_parent = R(q) @ v_body``.
* ``quat_multiply(a, b)`` is the rotation "first ``b``, then ``a``": ``R(a ∘ b) = R(a) R(b)``.
* A pose is a 7-vector ``(x, y, z, qw, qx, qy, qz)`` [m] mapping body to parent:
  ``p_parent = R(q) @ p_body + xyz`` (the same layout as HOI-npz and SPIDER).
* Rotation vectors (axis-angle, "log") are ``angle * unit_axis`` [rad], angle in [0, π].

Every function is vectorised over leading dimensions (``(..., 4)``, ``(..., 7)``,
``(..., 3, 3)``) and returns float64 arrays. Shape errors raise :class:`ValueError` (these are
programming errors, not user-facing data errors; the file loaders check data first).
"""

from __future__ import annotations

import numpy as np

from spider_deploy.errors import FormatError

__all__ = [
    "IDENTITY_POSE",
    "IDENTITY_QUAT",
    "interpolate_linear",
    "interpolate_poses",
    "matrix_to_pose",
    "matrix_to_quat",
    "pose_apply",
    "pose_inverse",
    "pose_multiply",
    "pose_to_matrix",
    "quat_angle",
    "quat_canonical",
    "quat_conjugate",
    "quat_continuous",
    "quat_exp",
    "quat_from_axis_angle",
    "quat_inverse",
    "quat_log",
    "quat_multiply",
    "quat_normalize",
    "quat_rotate",
    "quat_slerp",
    "quat_to_matrix",
    "resample_times",
    "split_pose",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
]

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])
IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])

_SMALL = 1e-12


def _last(a: np.ndarray, n: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != n:
        raise ValueError(f"{name}: expected shape (..., {n}), got {a.shape}")
    return a


# --- quaternions ---------------------------------------------------------------------


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) ``q / |q|`` (..., 4). A zero quaternion raises ValueError."""
    q = _last(q, 4, "quat")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < _SMALL):
        raise ValueError("quat_normalize: zero-norm quaternion")
    return q / n


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate ``(w, -x, -y, -z)`` (..., 4); the inverse of a unit quaternion."""
    q = _last(q, 4, "quat")
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_inverse(q: np.ndarray) -> np.ndarray:
    """Inverse ``conj(q) / |q|^2`` (..., 4); equals the conjugate for unit quaternions."""
    q = _last(q, 4, "quat")
    return quat_conjugate(q) / np.sum(q * q, axis=-1, keepdims=True)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ∘ b`` (..., 4), broadcasting: rotation ``b`` then ``a``."""
    a = _last(a, 4, "quat a")
    b = _last(b, 4, "quat b")
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector(s) ``v`` (..., 3) by unit quaternion(s) ``q`` (..., 4): ``R(q) @ v``."""
    q = _last(q, 4, "quat")
    v = _last(v, 3, "vector")
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of unit quaternion(s) (..., 4) (normalised first)."""
    q = quat_normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4) with w >= 0 of rotation matrix/matrices (..., 3, 3).

    Uses the numerically stable branch on the largest of ``(w, x, y, z)`` (Shepperd).
    The input should be orthonormal; small errors are absorbed by the final normalisation.
    """
    m = np.asarray(m, dtype=np.float64)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quat: expected shape (..., 3, 3), got {m.shape}")
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    # branch w
    s = np.sqrt(np.maximum(1.0 + tr, _SMALL)) * 2.0
    qw = np.stack([0.25 * s, (m[..., 2, 1] - m[..., 1, 2]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s,
                   (m[..., 1, 0] - m[..., 0, 1]) / s], -1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, _SMALL)) * 2.0
    qx = np.stack([(m[..., 2, 1] - m[..., 1, 2]) / s, 0.25 * s, (m[..., 0, 1] + m[..., 1, 0]) / s,
                   (m[..., 0, 2] + m[..., 2, 0]) / s], -1)
    s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, _SMALL)) * 2.0
    qy = np.stack([(m[..., 0, 2] - m[..., 2, 0]) / s, (m[..., 0, 1] + m[..., 1, 0]) / s, 0.25 * s,
                   (m[..., 1, 2] + m[..., 2, 1]) / s], -1)
    s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, _SMALL)) * 2.0
    qz = np.stack([(m[..., 1, 0] - m[..., 0, 1]) / s, (m[..., 0, 2] + m[..., 2, 0]) / s,
                   (m[..., 1, 2] + m[..., 2, 1]) / s, 0.25 * s], -1)
    kk = k[..., None]
    q = np.where(kk == 0, qw, np.where(kk == 1, qx, np.where(kk == 2, qy, qz)))
    return quat_canonical(quat_normalize(q))


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """The representative with ``w >= 0`` of each quaternion (..., 4) (q and -q are one rotation)."""
    q = _last(q, 4, "quat")
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_continuous(q: np.ndarray) -> np.ndarray:
    """Sign-continuous copy of a quaternion sequence (T, ..., 4) along axis 0.

    Each quaternion is negated where needed so that consecutive ones have a non-negative
    dot product; the first one is kept. Required before interpolating element-wise.
    """
    q = _last(q, 4, "quat")
    if q.ndim < 2 or q.shape[0] < 2:
        return q.copy()
    d = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.where(d < 0.0, -1.0, 1.0)
    sign = np.concatenate([np.ones((1,) + flips.shape[1:]), np.cumprod(flips, axis=0)], axis=0)
    return q * sign[..., None]


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Quaternion (..., 4) of rotation by ``angle`` [rad] about ``axis`` (..., 3) (normalised)."""
    axis = _last(axis, 3, "axis")
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(n < _SMALL):
        raise ValueError("quat_from_axis_angle: zero-length axis")
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis / n], axis=-1)


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4) of rotation vector(s) ``angle * axis`` (..., 3) [rad]."""
    rotvec = _last(rotvec, 3, "rotvec")
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle with its Taylor series near 0
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * rotvec], axis=-1)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) [rad] of unit quaternion(s), angle in [0, π] (shortest)."""
    q = quat_canonical(quat_normalize(q))
    w = np.clip(q[..., :1], -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-8
    safe = np.where(small, 1.0, s)
    k = np.where(small, 2.0 / np.where(small, w, 1.0), angle / safe)
    return k * v


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle [rad] in [0, π] between rotations ``a`` and ``b`` (..., 4)."""
    a = quat_normalize(a)
    b = quat_normalize(b)
    d = np.abs(np.sum(a * b, axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation (..., 4) along the shortest arc; ``t`` in [0, 1].

    ``t`` broadcasts against the leading dimensions of ``q0``/``q1``. Nearly equal
    rotations fall back to normalised linear interpolation. The result is a unit
    quaternion in the hemisphere of ``q0`` (``slerp(q0, q1, 0) == q0``).
    """
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0.0, -q1, q1)
    d = np.abs(d)
    close = d > 1.0 - 1e-9
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.where(close, 1.0, np.sin(theta))
    w0 = np.where(close, 1.0 - t, np.sin((1.0 - t) * theta) / sin_t)
    w1 = np.where(close, t, np.sin(t * theta) / sin_t)
    return quat_normalize(w0 * q0 + w1 * q1)


# --- poses ---------------------------------------------------------------------------


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """Homogeneous transform(s) (..., 4, 4) of pose(s) (..., 7) ``xyz + wxyz``."""
    pose = _last(pose, 7, "pose")
    m = np.zeros(pose.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat_to_matrix(pose[..., 3:])
    m[..., :3, 3] = pose[..., :3]
    m[..., 3, 3] = 1.0
    return m


def matrix_to_pose(m: np.ndarray) -> np.ndarray:
    """Pose(s) (..., 7) of homogeneous transform(s) (..., 4, 4) or (..., 3, 4); w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    if m.ndim < 2 or m.shape[-1] != 4 or m.shape[-2] not in (3, 4):
        raise ValueError(f"matrix_to_pose: expected shape (..., 4, 4), got {m.shape}")
    return np.concatenate([m[..., :3, 3], matrix_to_quat(m[..., :3, :3])], axis=-1)


def pose_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Composition ``a ∘ b`` (..., 7): ``T(a ∘ b) = T(a) T(b)`` (b's frame expressed in a's parent)."""
    a = _last(a, 7, "pose a")
    b = _last(b, 7, "pose b")
    q = quat_normalize(quat_multiply(a[..., 3:], b[..., 3:]))
    p = quat_rotate(a[..., 3:], b[..., :3]) + a[..., :3]
    return np.concatenate([p, q], axis=-1)


def pose_inverse(pose: np.ndarray) -> np.ndarray:
    """Inverse pose(s) (..., 7): ``pose_multiply(pose_inverse(p), p) == identity``."""
    pose = _last(pose, 7, "pose")
    qi = quat_conjugate(quat_normalize(pose[..., 3:]))
    return np.concatenate([-quat_rotate(qi, pose[..., :3]), qi], axis=-1)


def pose_apply(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map point(s) (..., 3) from the body frame to the parent frame: ``R p + t``.

    ``pose`` (..., 7) broadcasts against ``points``; e.g. poses (T, 7) and a mesh (V, 3)
    need ``pose[:, None]`` and give (T, V, 3).
    """
    pose = _last(pose, 7, "pose")
    points = _last(points, 3, "points")
    return quat_rotate(quat_normalize(pose[..., 3:]), points) + pose[..., :3]


# --- clocks and interpolation ---------------------------------------------------------


def resample_times(t0: float, t1: float, dt: float) -> np.ndarray:
    """Uniform clock ``t0 + k dt`` for k = 0.. with the last sample <= ``t1`` (+1e-9 s)."""
    if not dt > 0:
        raise ValueError(f"resample_times: dt {dt} must be > 0")
    if not t1 >= t0:
        raise ValueError(f"resample_times: t1 {t1} must be >= t0 {t0}")
    n = int(np.floor((t1 - t0) / dt + 1e-9)) + 1
    return t0 + dt * np.arange(n)


def _bracket(times: np.ndarray, new_times: np.ndarray, extrapolate: str) -> tuple[np.ndarray, np.ndarray]:
    times = np.asarray(times, dtype=np.float64)
    new_times = np.asarray(new_times, dtype=np.float64)
    if times.ndim != 1 or times.size < 1:
        raise ValueError(f"interpolate: times must be (T,) with T >= 1, got {times.shape}")
    if times.size > 1 and not np.all(np.diff(times) > 0):
        raise ValueError("interpolate: times must be strictly increasing")
    if extrapolate not in ("error", "clamp"):
        raise ValueError(f"interpolate: extrapolate must be 'error' or 'clamp', got {extrapolate!r}")
    tol = 1e-9
    if extrapolate == "error" and new_times.size and (
        new_times.min() < times[0] - tol or new_times.max() > times[-1] + tol
    ):
        raise ValueError(
            f"interpolate: query times [{new_times.min():.6f}, {new_times.max():.6f}] s leave the "
            f"data range [{times[0]:.6f}, {times[-1]:.6f}] s (pass extrapolate='clamp' to hold the ends)"
        )
    if times.size == 1:
        return np.zeros(new_times.shape, dtype=int), np.zeros(new_times.shape)
    tq = np.clip(new_times, times[0], times[-1])
    i = np.clip(np.searchsorted(times, tq, side="right") - 1, 0, times.size - 2)
    u = (tq - times[i]) / (times[i + 1] - times[i])
    return i, np.clip(u, 0.0, 1.0)


def interpolate_linear(
    times: np.ndarray, values: np.ndarray, new_times: np.ndarray, *, extrapolate: str = "error"
) -> np.ndarray:
    """Piecewise-linear resampling of ``values`` (T, ...) from ``times`` (T,) to ``new_times`` (M,).

    ``extrapolate='error'`` refuses query times outside ``[times[0], times[-1]]``;
    ``'clamp'`` holds the first/last value. Returns (M, ...).
    """
    values = np.asarray(values, dtype=np.float64)
    if values.shape[:1] != np.shape(times):
        raise ValueError(f"interpolate_linear: values {values.shape} do not match times {np.shape(times)}")
    i, u = _bracket(times, new_times, extrapolate)
    if values.shape[0] == 1:
        return np.repeat(values, np.size(new_times), axis=0)
    u = u.reshape(u.shape + (1,) * (values.ndim - 1))
    return (1.0 - u) * values[i] + u * values[i + 1]


def interpolate_poses(
    times: np.ndarray, poses: np.ndarray, new_times: np.ndarray, *, extrapolate: str = "error"
) -> np.ndarray:
    """Resample poses (T, ..., 7) to ``new_times`` (M,): positions linearly, rotations by slerp.

    The result's quaternions are made sign-continuous over the new clock. Use this (never
    element-wise interpolation of raw quaternions) to compare trajectories on one clock.
    """
    poses = _last(poses, 7, "poses")
    if poses.shape[:1] != np.shape(times):
        raise ValueError(f"interpolate_poses: poses {poses.shape} do not match times {np.shape(times)}")
    i, u = _bracket(times, new_times, extrapolate)
    if poses.shape[0] == 1:
        return np.repeat(poses, np.size(new_times), axis=0)
    uu = u.reshape(u.shape + (1,) * (poses.ndim - 1))
    p = (1.0 - uu) * poses[i, ..., :3] + uu * poses[i + 1, ..., :3]
    q = quat_slerp(poses[i, ..., 3:], poses[i + 1, ..., 3:], u.reshape(u.shape + (1,) * (poses.ndim - 2)))
    return np.concatenate([p, quat_continuous(q)], axis=-1)


# --- quaternion order: the project (MuJoCo, HOI-npz, episodes) stores (w, x, y, z); --------
# --- Rerun's Quaternion and its quaternion columns take (x, y, z, w) ----------------------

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


def split_pose(pose: np.ndarray, *, name: str = "pose") -> tuple[np.ndarray, np.ndarray]:
    """``(..., 7)`` pose -> (translation ``(..., 3)`` [m], Rerun quaternion ``(..., 4)`` xyzw)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape[-1:] != (7,):
        raise FormatError(f"{name}: expected shape (..., 7) (x, y, z, qw, qx, qy, qz), got {pose.shape}")
    return pose[..., :3].copy(), wxyz_to_xyzw(pose[..., 3:], name=f"{name} quaternion")
