"""Closest points on a triangle mesh (barycentric), the one proximity query."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from nfrtool.geometry.mesh import face_normals

__all__ = ['Correspondence', 'closest_points']


# --------------------------------------------------------------------------- closest points

@dataclass
class Correspondence:
    """Closest point on a triangle mesh for each query point.

    triangle (Q,) int64 face index; bary (Q, 3) barycentric coordinates on that face;
    point (Q, 3) the closest point; distance (Q,) in the vertices' units (cm);
    on_boundary (Q,) bool: the closest point lies on a boundary edge of the mesh.
    """

    triangle: np.ndarray
    bary: np.ndarray
    point: np.ndarray
    distance: np.ndarray
    on_boundary: np.ndarray


def _closest_bary(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (n, 3) of the closest point on triangles T (n, 3, 3) to p (n, 3)."""
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    den = va + vb + vc
    den = np.where(np.abs(den) < 1e-30, 1e-30, den)
    v, w = vb / den, vc / den
    bary = np.stack([1 - v - w, v, w], 1)
    n = len(p)
    z, o = np.zeros(n), np.ones(n)

    def put(mask, bb):
        bary[mask] = bb[mask]

    def sdiv(x, y):
        return x / np.where(y == 0, 1.0, y)

    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = sdiv(d1, d1 - d3)
    put(m, np.stack([1 - t, t, z], 1))
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = sdiv(d2, d2 - d6)
    put(m, np.stack([1 - t, z, t], 1))
    m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t = sdiv(d4 - d3, (d4 - d3) + (d5 - d6))
    put(m, np.stack([z, 1 - t, t], 1))
    put((d1 <= 0) & (d2 <= 0), np.stack([o, z, z], 1))
    put((d3 >= 0) & (d4 <= d3), np.stack([z, o, z], 1))
    put((d6 >= 0) & (d5 <= d6), np.stack([z, z, o], 1))
    return bary


def boundary_edge_mask(faces: np.ndarray) -> np.ndarray:
    """(F, 3) bool: edge k of face f (corners k, k+1) is a boundary edge."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return (counts[inv.reshape(-1)] == 1).reshape(3, -1).T


class Surface:
    """A triangle mesh prepared for closest-point queries (KD-tree on face centroids)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, bmask: np.ndarray | None = None):
        self.v = np.asarray(vertices, np.float64)
        self.f = np.asarray(faces, np.int64)
        self.tri = self.v[self.f]
        self.tree = cKDTree(self.tri.mean(axis=1))
        self.bmask = boundary_edge_mask(self.f) if bmask is None else bmask
        e = np.linalg.norm(self.tri - np.roll(self.tri, 1, axis=1), axis=2)
        self.max_edge = float(e.max()) if len(e) else 0.0
        self._fn = None
        self._subs: dict = {}
        self._sub_labels = None

    def without_label(self, labels: np.ndarray, bad: int):
        """(sub-surface, triangle ids) of the triangles with no vertex labelled ``bad``
        (boundary flags of the full mesh kept); None when every triangle qualifies or none does."""
        if labels is not self._sub_labels:
            self._subs, self._sub_labels = {}, labels
        if bad not in self._subs:
            keep = ~np.any(np.asarray(labels)[self.f] == bad, axis=1)
            if keep.all() or not keep.any():
                self._subs[bad] = None
            else:
                idx = np.flatnonzero(keep)
                self._subs[bad] = (Surface(self.v, self.f[idx], self.bmask[idx]), idx)
        return self._subs[bad]

    @property
    def face_normals(self) -> np.ndarray:
        if self._fn is None:
            self._fn = face_normals(self.v, self.f)
        return self._fn

    def query(self, p: np.ndarray, k: int = 8) -> Correspondence:
        p = np.asarray(p, np.float64)
        k = int(min(k, len(self.f)))
        _, cand = self.tree.query(p, k=k)
        cand = cand.reshape(len(p), k)
        best_d = np.full(len(p), np.inf)
        best_t = np.zeros(len(p), np.int64)
        best_b = np.zeros((len(p), 3))
        for j in range(k):
            t = cand[:, j]
            T = self.tri[t]
            b = _closest_bary(T, p)
            d = np.linalg.norm(np.einsum("nk,nkd->nd", b, T) - p, axis=1)
            m = d < best_d
            best_d[m], best_t[m], best_b[m] = d[m], t[m], b[m]
        q = np.einsum("nk,nkd->nd", best_b, self.tri[best_t])
        # on edge k (corners k, k+1) <=> bary of the opposite corner (k+2) vanishes
        bm = self.bmask[best_t]
        on_b = np.zeros(len(p), bool)
        for kk in range(3):
            on_b |= bm[:, kk] & (best_b[:, (kk + 2) % 3] < 1e-6)
        return Correspondence(best_t, best_b, q, best_d, on_b)


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, k: int = 8) -> Correspondence:
    """Closest point on the mesh (vertices (V,3), faces (F,3)) for each of points (Q,3)."""
    return Surface(vertices, faces).query(points, k=k)
