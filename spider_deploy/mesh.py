"""Object meshes: signed distance, mass properties, and cached convex decomposition.

All arrays are in the mesh's own frame, metres. A mesh is ``vertices`` (V, 3) float and
``faces`` (F, 3) int, counter-clockwise seen from outside (normals point out), as in
HOI-npz v1. Signed distance is negative inside a closed mesh.

* :class:`MeshSDF` — vectorized point-to-mesh signed distance, closest surface point and
  outward normal. The sign uses angle-weighted pseudo-normals (Bærentzen & Aanæs), which
  is exact for closed, consistently oriented meshes; distances are exact (a bounding-sphere
  cull picks the candidate triangles, with a full fallback when the cull cannot prove it
  found the closest one).
* :func:`mass_properties` — volume, centre of mass and inertia of a closed mesh of uniform
  density (divergence theorem over signed tetrahedra).
* :func:`convex_decomposition` — collision pieces from CoACD, cached on disk by a hash of
  the mesh and the parameters (``$SPIDER_DEPLOY_CACHE`` or ``~/.cache/spider-deploy``).
"""

from __future__ import annotations

import hashlib
import os
import pathlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.objects import DEFAULT_CONVEX

__all__ = [
    "ConvexPiece",
    "MassProperties",
    "MeshSDF",
    "cache_dir",
    "convex_decomposition",
    "mass_properties",
    "mesh_hash",
    "validate_mesh",
]

# Closest-feature codes returned by the point-triangle routine.
_FACE, _VA, _VB, _VC, _EAB, _EAC, _EBC = range(7)


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, *, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Checked float64 (V, 3) vertices and int64 (F, 3) faces; raises :class:`FormatError`."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise FormatError(f"{name}.vertices: expected shape (V>=4, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4:
        raise FormatError(f"{name}.faces: expected shape (F>=4, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise FormatError(f"{name}.faces: expected integer indices, got dtype {f.dtype}")
    if not np.all(np.isfinite(v)):
        raise FormatError(f"{name}.vertices: contains NaN or inf")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise FormatError(f"{name}.faces: index range [{f.min()}, {f.max()}] outside [0, {v.shape[0] - 1}]")
    return v, f.astype(np.int64)


def mesh_hash(vertices: np.ndarray, faces: np.ndarray) -> str:
    """sha256 (hex) of the mesh's float64 vertices and int64 faces (little-endian bytes)."""
    v, f = validate_mesh(vertices, faces)
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(v, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(f, dtype="<i8").tobytes())
    return h.hexdigest()


# --- signed distance ----------------------------------------------------------------------


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points on triangles (a, b, c) to points p, all broadcast to (..., 3).

    Returns the closest points (..., 3) and the feature code (...,) (face, vertex or edge).
    Region tests after Ericson, Real-Time Collision Detection, 5.1.5.
    """
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1 = np.einsum("...i,...i->...", ab, ap)
    d2 = np.einsum("...i,...i->...", ac, ap)
    d3 = np.einsum("...i,...i->...", ab, bp)
    d4 = np.einsum("...i,...i->...", ac, bp)
    d5 = np.einsum("...i,...i->...", ab, cp)
    d6 = np.einsum("...i,...i->...", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    den = va + vb + vc
    den = np.where(np.abs(den) < 1e-300, 1e-300, den)
    v = vb / den
    w = vc / den
    out = a + ab * v[..., None] + ac * w[..., None]
    code = np.full(d1.shape, _FACE, dtype=np.int8)

    def put(mask: np.ndarray, pt: np.ndarray, k: int) -> None:
        nonlocal out
        out = np.where(mask[..., None], pt, out)
        code[mask] = k

    with np.errstate(divide="ignore", invalid="ignore"):
        # Order: later assignments win; vertex regions are exclusive of edge regions, so
        # apply edges first, then vertices (matches the early-return order of Ericson).
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        t = np.nan_to_num((d4 - d3) / ((d4 - d3) + (d5 - d6)))
        put(m, b + (c - b) * t[..., None], _EBC)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t = np.nan_to_num(d2 / (d2 - d6))
        put(m, a + ac * t[..., None], _EAC)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t = np.nan_to_num(d1 / (d1 - d3))
        put(m, a + ab * t[..., None], _EAB)
    put((d6 >= 0) & (d5 <= d6), np.broadcast_to(c, out.shape), _VC)
    put((d3 >= 0) & (d4 <= d3), np.broadcast_to(b, out.shape), _VB)
    put((d1 <= 0) & (d2 <= 0), np.broadcast_to(a, out.shape), _VA)
    return out, code


@dataclass(frozen=True)
class SignedDistance:
    """Result of :meth:`MeshSDF.query` for N points."""

    distance: np.ndarray  # (N,) [m], negative inside
    closest: np.ndarray  # (N, 3) closest surface point [m]
    normal: np.ndarray  # (N, 3) unit outward normal at the closest point
    face: np.ndarray  # (N,) index of the triangle holding the closest point


class MeshSDF:
    """Signed distance to a closed triangle mesh (vectorized, exact).

    Args:
        vertices: (V, 3) [m]. faces: (F, 3) counter-clockwise seen from outside.
        candidates: triangles evaluated exactly per point after the bounding-sphere cull.

    Thread-safe after construction (read-only arrays).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, candidates: int = 48) -> None:
        v, f = validate_mesh(vertices, faces)
        self.vertices, self.faces = v, f
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        self._a, self._b, self._c = a, b, c
        n = np.cross(b - a, c - a)
        area2 = np.linalg.norm(n, axis=1)
        good = area2 > 1e-20
        self._fn = np.zeros_like(n)
        self._fn[good] = n[good] / area2[good, None]
        # Bounding spheres: centroid and radius.
        self._cen = (a + b + c) / 3.0
        self._rad = np.sqrt(np.max(np.stack([((x - self._cen) ** 2).sum(1) for x in (a, b, c)]), axis=0))
        # Angle-weighted vertex pseudo-normals.
        vn = np.zeros_like(v)
        for i, (p0, p1, p2) in enumerate(((a, b, c), (b, c, a), (c, a, b))):
            e1, e2 = p1 - p0, p2 - p0
            cosang = np.einsum("ij,ij->i", e1, e2) / np.maximum(
                np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
            ang = np.arccos(np.clip(cosang, -1.0, 1.0))
            np.add.at(vn, f[:, i], self._fn * ang[:, None])
        self._vn = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        # Edge pseudo-normals: sum of the normals of the (two) faces sharing an edge.
        edges = np.stack([f[:, [0, 1]], f[:, [0, 2]], f[:, [1, 2]]], axis=1)  # (F, 3, 2): ab, ac, bc
        key = np.sort(edges, axis=2).reshape(-1, 2)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        en = np.zeros((uniq.shape[0], 3))
        np.add.at(en, inv.ravel(), np.repeat(self._fn, 3, axis=0))
        en_face = en[inv.ravel()].reshape(-1, 3, 3)  # (F, 3 edges, 3)
        self._en = en_face / np.maximum(np.linalg.norm(en_face, axis=2, keepdims=True), 1e-300)
        counts = np.bincount(inv.ravel(), minlength=uniq.shape[0])
        self.closed = bool(np.all(counts == 2))
        self._k = int(min(candidates, f.shape[0]))

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def _exact(self, p: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Best of triangles ``idx`` (N, K) for points p (N, 3): distance, closest, face, code."""
        pt, code = _closest_on_triangles(p[:, None, :], self._a[idx], self._b[idx], self._c[idx])
        d2 = ((pt - p[:, None, :]) ** 2).sum(-1)
        j = np.argmin(d2, axis=1)
        r = np.arange(p.shape[0])
        return np.sqrt(d2[r, j]), pt[r, j], idx[r, j], code[r, j]

    def query(self, points: np.ndarray, *, chunk: int = 256) -> SignedDistance:
        """Signed distance of ``points`` (N, 3) [m] (or (3,)) to the mesh."""
        p = np.asarray(points, dtype=np.float64)
        single = p.ndim == 1
        p = np.atleast_2d(p)
        if p.shape[-1] != 3:
            raise FormatError(f"points: expected shape (N, 3), got {np.shape(points)}")
        n = p.shape[0]
        dist = np.empty(n)
        closest = np.empty((n, 3))
        face = np.empty(n, dtype=np.int64)
        code = np.empty(n, dtype=np.int8)
        k = self._k
        for s in range(0, n, chunk):
            q = p[s:s + chunk]
            lb = np.linalg.norm(q[:, None, :] - self._cen[None], axis=2) - self._rad[None]
            if k < lb.shape[1]:
                idx = np.argpartition(lb, k - 1, axis=1)[:, :k]
                kth = np.take_along_axis(lb, idx, axis=1).max(axis=1)
            else:
                idx = np.broadcast_to(np.arange(lb.shape[1]), lb.shape)
                kth = np.full(q.shape[0], np.inf)
            d, cp, fi, cd = self._exact(q, idx)
            # A triangle outside the candidate set can only be closer if its lower bound is
            # below the best distance found: then evaluate those points against every face.
            redo = np.nonzero(d > kth)[0]
            for i in redo:
                allidx = np.nonzero(lb[i] <= d[i])[0][None, :]
                d[i], cp[i], fi[i], cd[i] = (x[0] for x in self._exact(q[i:i + 1], allidx))
            dist[s:s + chunk], closest[s:s + chunk], face[s:s + chunk], code[s:s + chunk] = d, cp, fi, cd
        # Pseudo-normal of the closest feature gives the sign and the outward normal.
        f = self.faces[face]
        pn = self._fn[face].copy()
        for c_, col in ((_VA, 0), (_VB, 1), (_VC, 2)):
            m = code == c_
            pn[m] = self._vn[f[m, col]]
        for c_, e in ((_EAB, 0), (_EAC, 1), (_EBC, 2)):
            m = code == c_
            pn[m] = self._en[face[m], e]
        diff = p - closest
        sign = np.where(np.einsum("ij,ij->i", diff, pn) < 0.0, -1.0, 1.0)
        sd = sign * dist
        normal = np.where(dist[:, None] > 1e-9, sign[:, None] * diff / np.maximum(dist[:, None], 1e-300), pn)
        if single:
            return SignedDistance(sd[:1], closest[:1], normal[:1], face[:1])
        return SignedDistance(sd, closest, normal, face)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (N,) [m] of ``points`` (N, 3); negative inside."""
        return self.query(points).distance

    def project_outside(self, points: np.ndarray, clearance: float = 0.0) -> np.ndarray:
        """Points (N, 3) moved along the outward normal so their signed distance is at least
        ``clearance`` [m] (may be negative: then points are allowed that deep inside)."""
        r = self.query(points)
        p = np.atleast_2d(np.asarray(points, dtype=np.float64)).copy()
        m = r.distance < clearance
        p[m] = r.closest[m] + r.normal[m] * clearance
        return p


# --- mass properties ----------------------------------------------------------------------


@dataclass(frozen=True)
class MassProperties:
    """Uniform-density solid: ``volume`` [m³], ``mass`` [kg], ``com`` (3,) [m] and the
    inertia tensor ``inertia`` (3, 3) [kg·m²] about the COM, in the mesh frame."""

    volume: float
    mass: float
    com: np.ndarray
    inertia: np.ndarray


def mass_properties(vertices: np.ndarray, faces: np.ndarray, *, density: float | None = None,
                    mass: float | None = None) -> MassProperties:
    """Mass properties of a closed mesh from ``density`` [kg/m³] or a total ``mass`` [kg].

    Exactly one of ``density`` and ``mass`` must be given. Raises :class:`ConfigError` for a
    non-positive value or a mesh with non-positive volume (open or inside-out).
    """
    if (density is None) == (mass is None):
        raise ConfigError("mass_properties: give exactly one of density [kg/m^3] and mass [kg]")
    v, f = validate_mesh(vertices, faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    det = np.einsum("ij,ij->i", a, np.cross(b, c))  # 6 × signed tetra volume (origin apex)
    vol = det.sum() / 6.0
    if not vol > 0:
        raise ConfigError(f"mass_properties: mesh volume {vol:.3e} m^3 must be > 0 (closed, normals out)")
    com = (det[:, None] * (a + b + c)).sum(0) / (24.0 * vol)
    # Second moments ∫ x_i x_j dV over each tetra (0, a, b, c): det/120 (Σ x_i x_j + (Σx)_i (Σx)_j).
    s = a + b + c
    cov = (np.einsum("n,ni,nj->ij", det, a, a) + np.einsum("n,ni,nj->ij", det, b, b)
           + np.einsum("n,ni,nj->ij", det, c, c) + np.einsum("n,ni,nj->ij", det, s, s)) / 120.0
    rho = density if density is not None else mass / vol
    if not rho > 0:
        raise ConfigError(f"mass_properties: density {rho} kg/m^3 must be > 0")
    m = rho * vol
    cov_c = rho * cov - m * np.outer(com, com)  # about the COM
    inertia = np.trace(cov_c) * np.eye(3) - cov_c
    return MassProperties(volume=float(vol), mass=float(m), com=com, inertia=inertia)


# --- convex decomposition -----------------------------------------------------------------


@dataclass(frozen=True)
class ConvexPiece:
    """One convex collision piece: hull ``vertices`` (n, 3) [m] and ``faces`` (m, 3)."""

    vertices: np.ndarray
    faces: np.ndarray


def cache_dir() -> pathlib.Path:
    """Cache root: ``$SPIDER_DEPLOY_CACHE`` or ``~/.cache/spider-deploy``."""
    env = os.environ.get("SPIDER_DEPLOY_CACHE")
    return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "spider-deploy"


def convex_decomposition(vertices: np.ndarray, faces: np.ndarray, *, threshold: float = DEFAULT_CONVEX.threshold,
                         max_hulls: int = DEFAULT_CONVEX.max_hulls,
                         max_hull_vertices: int = DEFAULT_CONVEX.max_hull_vertices, seed: int = 0,
                         cache: pathlib.Path | str | None | bool = None) -> list[ConvexPiece]:
    """Approximate convex decomposition of a closed mesh with CoACD, cached on disk.

    Args:
        threshold: CoACD concavity threshold (smaller = more, tighter pieces).
        max_hulls: at most this many pieces. max_hull_vertices: vertices per hull.
        seed: CoACD's random seed (the result is deterministic given the seed).
        cache: folder of the cache (default :func:`cache_dir`/convex); ``False`` disables it.

    The cache key is the sha256 of the mesh and the parameters, so a changed mesh or
    setting never reuses a stale result. Returns the pieces in CoACD's order.
    """
    v, f = validate_mesh(vertices, faces)
    if not 0 < threshold < 1:
        raise ConfigError(f"convex_decomposition: threshold {threshold} must be in (0, 1)")
    if max_hulls < 1 or max_hull_vertices < 4:
        raise ConfigError(f"convex_decomposition: max_hulls {max_hulls} must be >= 1 and "
                          f"max_hull_vertices {max_hull_vertices} >= 4")
    key = hashlib.sha256(f"{mesh_hash(v, f)}|coacd|{threshold}|{max_hulls}|{max_hull_vertices}|{seed}".encode()).hexdigest()
    path = None
    if cache is not False:
        root = pathlib.Path(cache) if isinstance(cache, (str, pathlib.Path)) else cache_dir() / "convex"
        path = root / f"{key[:32]}.npz"
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    n = int(z["n"])
                    return [ConvexPiece(z[f"v{i}"].copy(), z[f"f{i}"].copy()) for i in range(n)]
            except (OSError, KeyError, ValueError):
                pass  # unreadable cache entry: recompute and overwrite
    import coacd  # imported here: only preprocessing needs it

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(v, f), threshold=threshold, max_convex_hull=max_hulls,
                            preprocess_mode="off", decimate=True, max_ch_vertex=max_hull_vertices,
                            seed=seed)
    pieces = [ConvexPiece(np.asarray(pv, dtype=np.float64), np.asarray(pf, dtype=np.int64)) for pv, pf in parts]
    if not pieces:
        raise FormatError("convex_decomposition: CoACD returned no pieces")
    if path is not None:
        from spider_deploy.files import atomic_write

        arrays: dict[str, Any] = {"n": np.array(len(pieces))}  # Any: numpy types **kwds as allow_pickle too
        for i, pc in enumerate(pieces):
            arrays[f"v{i}"], arrays[f"f{i}"] = pc.vertices, pc.faces
        with atomic_write(path) as fh:  # a new temporary file (never a planted link), then a rename
            np.savez(fh, **arrays)
    return pieces
