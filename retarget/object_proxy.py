"""The object as the IK sees it: :class:`ObjectProxy`, its convex pieces as half-spaces,
with the approximate signed distance of points and of boxes (the hand's links) to them.

Units: m; everything in the object frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ObjectProxy"]


@dataclass(frozen=True, eq=False)
class ObjectProxy:
    """Convex pieces of the object as half-spaces, for hand-object non-penetration.

    ``normals`` (P, F, 3) outward unit normals and ``offsets`` (P, F) of each piece's face
    planes in the object frame, padded with repeats. The signed distance of a point to a
    piece is approximated by ``max_f (n_f · p − d_f)``: exact inside, a lower bound outside.
    """

    normals: np.ndarray
    offsets: np.ndarray

    @staticmethod
    def from_pieces(pieces) -> ObjectProxy:
        """From :class:`spider_deploy.mesh.ConvexPiece` hulls (vertices, faces)."""
        ns, ds = [], []
        for pc in pieces:
            v, f = np.asarray(pc.vertices, float), np.asarray(pc.faces, int)
            a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
            n = np.cross(b - a, c - a)
            ln = np.linalg.norm(n, axis=1)
            keep = ln > 1e-12
            n = n[keep] / ln[keep, None]
            cen = v.mean(0)
            d = np.einsum("ij,ij->i", n, a[keep])
            flip = np.einsum("ij,j->i", n, cen) > d  # make normals point away from the centroid
            n[flip] *= -1
            d[flip] *= -1
            ns.append(n)
            ds.append(d)
        m = max(len(n) for n in ns)
        normals = np.stack([np.concatenate([n, np.repeat(n[:1], m - len(n), 0)]) for n in ns])
        offsets = np.stack([np.concatenate([d, np.repeat(d[:1], m - len(d), 0)]) for d in ds])
        return ObjectProxy(normals, offsets)

    def box_distance(self, centres_obj: np.ndarray, edges_obj: np.ndarray,
                     reach: float = np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Approximate signed distance of boxes to the union of the pieces (object frame).

        Boxes: centres (B, 3) and half-edge vectors (B, 3, 3) (row i: half size i times
        axis i). Per piece, the largest over its face planes of the box's deepest corner's
        plane distance ``n · c − d − Σ_i |n · e_i|`` (separating planes among the piece's
        faces: exact when a face separates them or the box is inside, a lower bound
        otherwise); the smallest over the pieces. Boxes whose centre is farther than
        ``reach`` plus their half diagonal from every piece are left out. Returns the boxes
        kept (K,) (indices), their binding corner (K,) (0..7: bit 2, 1, 0 set where the
        corner is at + e_0, e_1, e_2), distance (K,) and the binding plane's normal (K, 3).
        """
        N = self.normals.reshape(-1, 3)
        D = self.offsets.reshape(-1)
        P, F = self.offsets.shape
        if np.isfinite(reach):
            dc, _ = self.distance(centres_obj)
            keep = np.nonzero(dc - np.linalg.norm(edges_obj.sum(axis=1), axis=1) < reach)[0]
            if keep.size < len(centres_obj):
                centres_obj, edges_obj = centres_obj[keep], edges_obj[keep]
        else:
            keep = np.arange(len(centres_obj))
        B = len(keep)
        if B == 0:
            z = np.zeros(0, int)
            return z, z, np.zeros(0), np.zeros((0, 3))
        ne = edges_obj.reshape(-1, 3) @ N.T  # (B * 3, P F)
        s = centres_obj @ N.T - D - np.abs(ne).reshape(B, 3, -1).sum(axis=1)  # (B, P F)
        s = s.reshape(B, P, F)
        j = np.argmax(s, axis=2)  # (B, P) binding plane per piece
        sp = np.take_along_axis(s, j[..., None], axis=2)[..., 0]
        p = np.argmin(sp, axis=1)
        b = np.arange(B)
        plane = p * F + j[b, p]
        neg = ne.reshape(B, 3, -1)[b, :, plane] < 0  # (B, 3): the deepest corner is at + e_i
        corner = 4 * neg[:, 0] + 2 * neg[:, 1] + neg[:, 2]
        return keep, corner.astype(int), sp[b, p], N[plane]

    def distance(self, points_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Approximate signed distance (K,) of points (K, 3) (object frame) to the union of
        the pieces, and the outward normal (K, 3) of the closest piece's binding plane."""
        P, F = self.offsets.shape
        s = (points_obj @ self.normals.reshape(-1, 3).T - self.offsets.reshape(-1)).reshape(-1, P, F)
        j = np.argmax(s, axis=2)  # binding plane per piece
        sp = np.take_along_axis(s, j[..., None], axis=2)[..., 0]  # (K, P)
        p = np.argmin(sp, axis=1)
        k = np.arange(points_obj.shape[0])
        return sp[k, p], self.normals[p, j[k, p]]
