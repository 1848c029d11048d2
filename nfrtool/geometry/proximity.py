"""Closest points on a triangle mesh (barycentric), the one proximity query, and the one trajectory
embedding (a moving point's fixed place on a moving template, :func:`embed_trajectories`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from nfrtool.geometry.mesh import face_normals, unique_rows

__all__ = ['Correspondence', 'closest_points', 'embed_trajectories']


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
    _, inv, counts = unique_rows(key, return_inverse=True, return_counts=True)
    return (counts[inv.reshape(-1)] == 1).reshape(3, -1).T


def _on_boundary(bm: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(Q,) bool: the point at ``bary`` (Q, 3) lies on a boundary edge of its triangle, whose
    boundary flags are ``bm`` (Q, 3): on edge k (corners k, k+1) the opposite corner's (k+2) vanishes."""
    on_b = np.zeros(len(bary), bool)
    for kk in range(3):
        on_b |= bm[:, kk] & (bary[:, (kk + 2) % 3] < 1e-6)
    return on_b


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
        return Correspondence(best_t, best_b, q, best_d, _on_boundary(self.bmask[best_t], best_b))


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, k: int = 8) -> Correspondence:
    """Closest point on the mesh (vertices (V,3), faces (F,3)) for each of points (Q,3)."""
    return Surface(vertices, faces).query(points, k=k)


# --------------------------------------------------------------------------- trajectory embedding

def _stack_frames(x: np.ndarray) -> np.ndarray:
    """Positions (N, V, 3) -> trajectories (V, 3N): each point's coordinates in every frame."""
    return np.ascontiguousarray(np.transpose(x, (1, 0, 2)).reshape(x.shape[1], 3 * len(x)))


def _embed_fast(a: np.ndarray, b: np.ndarray, tfaces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(triangle (V,), bary (V, 3), squared distance (V,)) of trajectories a (V, 3N) on the template
    trajectories b (Vt, 3N): among the triangles incident to the nearest template vertex, the one
    whose clamped 2x2 least-squares point (u, w clipped to [0, 1], rescaled when u + w > 1) is nearest."""
    V = len(a)
    _, near = cKDTree(b).query(a)
    Ft = len(tfaces)  # incident triangles of each template vertex (sparse rows)
    vf = sp.csr_matrix((np.ones(3 * Ft), (tfaces.reshape(-1), np.repeat(np.arange(Ft), 3))), shape=(len(b), Ft))
    best_t = np.zeros(V, np.int64)
    best_b = np.zeros((V, 3))
    best_d = np.full(V, np.inf)
    rows = vf[near]
    counts = np.diff(rows.indptr)
    for k in range(int(counts.max()) if len(counts) else 0):
        vi = np.flatnonzero(counts > k)
        t = rows.indices[rows.indptr[vi] + k]
        c0, c1, c2 = (b[tfaces[t, j]] for j in range(3))
        e1, e2, d = c1 - c0, c2 - c0, a[vi] - c0
        # 2x2 least squares for (u, w): point = c0 + u e1 + w e2, then clamp to the triangle
        A11, A12, A22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
        b1, b2 = (e1 * d).sum(1), (e2 * d).sum(1)
        det = np.maximum(A11 * A22 - A12 ** 2, 1e-30)
        u = np.clip((A22 * b1 - A12 * b2) / det, 0, 1)
        w = np.clip((A11 * b2 - A12 * b1) / det, 0, 1)
        ssum = u + w
        over = ssum > 1
        u[over], w[over] = u[over] / ssum[over], w[over] / ssum[over]
        bb = np.stack([1 - u - w, u, w], 1)
        dist = (((c0 + u[:, None] * e1 + w[:, None] * e2) - a[vi]) ** 2).sum(1)
        m = dist < best_d[vi]
        best_d[vi[m]], best_t[vi[m]], best_b[vi[m]] = dist[m], t[m], bb[m]
    return best_t, best_b, best_d


def embed_trajectories(frames: np.ndarray, posed_template: np.ndarray, template_faces: np.ndarray,
                       boundary_mask: np.ndarray | None = None, method: str = "exact", k: int = 8) -> Correspondence:
    """Each mesh vertex's fixed place on a moving template: the template triangle and barycentric
    coordinates whose point follows the vertex best over the frames, i.e. the closest point in the
    stacked 3N-dimensional trajectory space (the point-triangle test needs only dot products).

    frames (N, V, 3): the mesh vertices in N frames; posed_template (N, Vt, 3): the template in the
    same frames (same frame and units); template_faces (Ft, 3); boundary_mask (Ft, 3) bool: the
    template's boundary edges (:func:`boundary_edge_mask`; None: computed).

    ``method``: ``"exact"`` (the rig fit's tracking, :func:`nfrtool.rigfit.expressions.fit_expressions`):
    the exact closest point on the ``k`` triangles with the nearest centroids (:class:`Surface`);
    ``"fast"`` (the source-neutral estimate, :func:`nfrtool.backends.common.estimate_neutral`): the
    best of the triangles incident to the nearest template vertex, each by a clamped 2x2 least
    squares (no centroid tree; not the exact closest point off a triangle's interior). The two agree
    where a vertex projects inside its triangle; elsewhere they may pick another triangle.

    Returns a :class:`Correspondence` whose ``distance`` is the RMS over the frames (units), whose
    ``point`` is the stacked (V, 3N) trajectory point and ``on_boundary`` as for closest points.
    """
    ns = len(frames)
    T, Q = _stack_frames(posed_template), _stack_frames(frames)
    if method == "exact":
        c = Surface(T, template_faces, boundary_mask).query(Q, k=k)
        c.distance = c.distance / np.sqrt(ns)
        return c
    if method != "fast":
        raise ValueError(f"embed_trajectories: method {method!r} is not 'exact' or 'fast'")
    f = np.asarray(template_faces, np.int64)
    tri, bary, d2 = _embed_fast(Q, T, f)
    bm = boundary_edge_mask(f) if boundary_mask is None else boundary_mask
    point = np.einsum("nk,nkd->nd", bary, T[f[tri]])
    return Correspondence(tri, bary, point, np.sqrt(d2 / ns), _on_boundary(bm[tri], bary))
