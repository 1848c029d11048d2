"""Sealed lips: a mouth modelled without an opening, split along the landmarks' lip line.

A head whose lips are one continuous surface (many game avatars) cannot open its mouth: every
triangle across the lip contact would stretch into a sheet on jawOpen. Before such a head is rigged,
:func:`split_sealed_lips` cuts its surface along the lip line the face landmarks found (the inner lip
contours, Multi-PIE 60-67, between the mouth corners 48 and 54):

1. the path of mesh edges from the vertex nearest one mouth corner to the one nearest the other that
   stays closest to that line (Dijkstra over the edges near the mouth, each edge costing its length
   times ``1 + (distance of its midpoint to the line / tolerance)^2``), without detours through one
   triangle;
2. every vertex inside the path is duplicated, and the triangles below the path (their centroids,
   against the path, in the canonical frame: face +z, up +y) take the copies. The corners stay shared, so the slit closes there.

The new vertices are appended after the input's (its own vertex ids are unchanged); the split mesh
then has a mouth slit like any head modelled with one, and standardization treats it so.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from nfrtool.exchange.mesh import Mesh
from nfrtool.geometry.align import apply_matrix
from nfrtool.geometry.mesh import boundary_loops
from nfrtool.geometry.paths import distance_to_polyline, path_along_line

__all__ = ["LipSplitParams", "LIP_SPLIT", "lip_line", "split_sealed_lips", "split_along_path"]


@dataclass(frozen=True)
class LipSplitParams:
    """Tunables of :func:`split_sealed_lips` (lengths relative to the mouth width, corner to corner).

    region: edges whose midpoints lie farther than this from the lip line are not searched;
    tolerance: an edge this far from the line costs twice its length; max_deviation: a path whose
    vertices stray farther than this from the line (mean) is not taken (the landmarks and the
    surface disagree); min_edges: fewer path edges than this is no split; seam_offset: each copy
    moves this share of the way towards its lower triangles (coincident vertices would be merged again)."""

    region: float = 0.35
    tolerance: float = 0.04
    max_deviation: float = 0.08
    min_edges: int = 4
    seam_offset: float = 1e-3


LIP_SPLIT = LipSplitParams()


def lip_line(landmarks: np.ndarray) -> np.ndarray | None:
    """(K, 3) the lip contact line, right mouth corner (48) to left (54), from (68, 3) landmarks:
    the corners and the means of the facing inner-contour points (61/67, 62/66, 63/65); None when
    a corner is missing."""
    L = np.asarray(landmarks, np.float64)
    if not np.isfinite(L[[48, 54]]).all():
        return None
    pts = [L[48]]
    for a, b in ((61, 67), (62, 66), (63, 65)):
        m = np.nanmean(L[[a, b]], axis=0) if np.isfinite(L[[a, b]]).any() else None
        if m is not None and np.isfinite(m).all():
            pts.append(m)
    pts.append(L[54])
    return np.asarray(pts)


def split_along_path(faces: np.ndarray, n_vertices: int, path: np.ndarray, below: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Split a mesh along a vertex path: (new faces (F, 3), duplicated vertex ids (K,)).

    ``path`` (P,) vertex ids corner to corner; its interior vertices are duplicated (copy k has id
    ``n_vertices + k``), and every face flagged ``below`` (F,) bool that uses one takes the copy."""
    inner = np.asarray(path[1:-1], np.int64)
    new_id = np.full(n_vertices, -1, np.int64)
    new_id[inner] = n_vertices + np.arange(len(inner))
    F = np.array(faces, np.int64, copy=True)
    sel = below[:, None] & (new_id[F] >= 0)
    F[sel] = new_id[F[sel]]
    return F, inner


def _sides(X: np.ndarray, F: np.ndarray, path: np.ndarray) -> np.ndarray:
    """(F,) bool: the triangles below the vertex ``path`` among those touching its interior vertices.

    Those triangles fall apart, across the path's edges, into the two sides (triangles sharing an edge
    that is not on the path are on the same side); the side whose corners off the path lie lower
    (canonical y, on average) is below."""
    from scipy.sparse.csgraph import connected_components

    inner = np.zeros(len(X), bool)
    inner[path[1:-1]] = True
    band = np.flatnonzero(inner[F].any(axis=1))
    on_path = {(min(a, b), max(a, b)) for a, b in zip(path[:-1].tolist(), path[1:].tolist())}
    owner: dict = {}
    rows, cols = [], []
    for k, t in enumerate(F[band].tolist()):
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            key = (min(a, b), max(a, b))
            if key in on_path:
                continue
            if key in owner:
                rows.append(owner[key])
                cols.append(k)
            else:
                owner[key] = k
    G = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(band), len(band)))
    n_parts, part = connected_components(G, directed=False)
    on = np.zeros(len(X), bool)
    on[path] = True
    # each part's height: the mean canonical y of its corners off the path
    height = np.array([np.mean([X[v, 1] for t in F[band[part == c]] for v in t if not on[v]] or [np.inf])
                       for c in range(n_parts)])
    below = np.zeros(len(F), bool)
    if n_parts >= 2:
        low = height < (np.min(height) + np.max(height[np.isfinite(height)])) / 2 if n_parts > 2 \
            else height == height.min()
        for c in np.flatnonzero(low):
            below[band[part == c]] = True
    return below


def split_sealed_lips(mesh: Mesh, matrix: np.ndarray, landmarks: np.ndarray,
                      params: LipSplitParams = LIP_SPLIT) -> tuple[Mesh | None, dict]:
    """Split ``mesh``'s sealed lips (see module docstring). ``matrix`` 4x4: the mesh -> canonical
    frame map; ``landmarks`` (68, 3) canonical, cm. Returns (the split mesh, or None where no split
    was made; a report: ``split``, the path's edges, added vertices, its mean deviation from the
    line (cm), or the ``reason`` it was not split)."""
    line = lip_line(landmarks)
    if line is None:
        return None, {"split": False, "reason": "no mouth corner landmarks"}
    X = apply_matrix(matrix, mesh.vertices)
    F = np.asarray(mesh.faces, np.int64)
    width = float(np.linalg.norm(line[-1] - line[0]))
    path = path_along_line(X, F, line, params.region * width, params.tolerance * width)
    if path is None:
        return None, {"split": False, "reason": "no surface path between the mouth corners"}
    n = len(X)
    dev = float(np.mean(distance_to_polyline(X[path], line)[0]))
    rep = {"path_edges": int(len(path) - 1), "deviation_cm": round(dev, 3)}
    if len(path) - 1 < params.min_edges:
        return None, {"split": False, "reason": f"lip path of {len(path) - 1} edges", **rep}
    if dev > params.max_deviation * width:
        return None, {"split": False, "reason": f"the surface does not follow the lip line ({dev:.2f} cm off)", **rep}
    below = _sides(X, F, path)
    F2, dup = split_along_path(F, n, path, below)
    # the split must open one slit: its copies and the originals both on a boundary
    on_boundary = np.zeros(n + len(dup), bool)
    for lp in boundary_loops(F2):
        on_boundary[lp] = True
    if not (on_boundary[dup].all() and on_boundary[n:].all()):
        return None, {"split": False, "reason": "the lip path does not separate the lips", **rep}
    # each copy moves a hair (``seam_offset`` of the way) towards its lower triangles' other corners:
    # exactly coincident copies would be welded again by the clean-up's duplicate-vertex merge
    V2 = np.concatenate([mesh.vertices, mesh.vertices[dup]])
    uses = F2[(F2 >= n).any(axis=1)]
    acc = np.zeros((len(dup), 3))
    cnt = np.zeros(len(dup))
    for t in uses:
        for c in t[t >= n]:
            others = t[t != c]
            acc[c - n] += V2[others].mean(axis=0)
            cnt[c - n] += 1
    toward = np.where(cnt[:, None] > 0, acc / np.maximum(cnt, 1)[:, None], V2[n:])
    V2[n:] += params.seam_offset * (toward - V2[n:])
    out = Mesh(V2, F2, uv=mesh.uv, face_uv=mesh.face_uv, normals=mesh.normals,  # per-corner indices: unchanged
               face_normals_idx=mesh.face_normals_idx, path=mesh.path, meta=dict(mesh.meta))
    return out, {"split": True, "added_vertices": int(len(dup)), "duplicated": dup.tolist(), **rep}
