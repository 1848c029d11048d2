"""Paths of mesh edges that follow a polyline: the lip line of sealed lips, the lid margins of sealed eyes.

:func:`path_along_line` is a Dijkstra search over the edges near the line, each edge costing its
length times ``1 + (distance of its midpoint to the line / tolerance)^2``, from the vertex nearest
the line's first point to the one nearest its last, without detours through one triangle
(:func:`straighten_path`). Distances are measured in 3-D or, with ``dims=(0, 1)``, in a view's image
plane (a lid margin seen from the front: lifted landmarks can land on the lid's inside).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from nfrtool.geometry.mesh import edges_with_counts

__all__ = ["distance_to_polyline", "path_along_line", "straighten_path"]


def distance_to_polyline(P: np.ndarray, line: np.ndarray, dims=(0, 1, 2)) -> tuple[np.ndarray, np.ndarray]:
    """(distance (N,), signed height (N,): + above the line in the x-y plane) of points P (N, 3) to the
    polyline ``line`` (K, 3), the distance over the coordinates ``dims``."""
    dims = list(dims)
    Q, L = np.asarray(P, np.float64), np.asarray(line, np.float64)
    best = np.full(len(Q), np.inf)
    side = np.zeros(len(Q))
    for a, b in zip(L[:-1], L[1:]):
        ab = b - a
        t = np.clip((Q[:, dims] - a[dims]) @ ab[dims] / max(ab[dims] @ ab[dims], 1e-30), 0.0, 1.0)
        q = a + t[:, None] * ab
        d = np.linalg.norm((Q - q)[:, dims], axis=1)
        closer = d < best
        best[closer] = d[closer]
        cross = ab[0] * (Q[:, 1] - a[1]) - ab[1] * (Q[:, 0] - a[0])  # z of ab x (P - a): + above
        side[closer] = np.sign(cross[closer]) * np.where(ab[0] >= 0, 1.0, -1.0)
    return best, side


def straighten_path(path: np.ndarray, F: np.ndarray) -> np.ndarray:
    """The path without its detours through one triangle: where three consecutive path vertices are one
    triangle's corners, the middle one goes (the path takes that triangle's third edge). A path that
    turns inside a triangle leaves it on neither side, and a cut along it would not separate them."""
    tris = {tuple(sorted(t)) for t in np.asarray(F).tolist()}
    p = list(np.asarray(path).tolist())
    changed = True
    while changed and len(p) > 2:
        changed = False
        for i in range(1, len(p) - 1):
            if tuple(sorted((p[i - 1], p[i], p[i + 1]))) in tris:
                del p[i]
                changed = True
                break
    return np.asarray(p, np.int64)


def path_along_line(X: np.ndarray, F: np.ndarray, line: np.ndarray, region: float, tolerance: float,
                    dims=(0, 1, 2), edge_mask: np.ndarray | None = None) -> np.ndarray | None:
    """(P,) vertex ids of the edge path that follows ``line`` (K, 3) from its first point to its last
    (module docstring), or None when the edges within ``region`` of the line do not join its ends.
    X (V, 3), F (F, 3); ``region``, ``tolerance``: lengths in X's units; ``edge_mask`` (E,) bool over
    :func:`~nfrtool.geometry.mesh.edges_with_counts`'s edges: only those may be used."""
    X = np.asarray(X, np.float64)
    F = np.asarray(F, np.int64)
    e, _ = edges_with_counts(F)
    d_mid, _ = distance_to_polyline(0.5 * (X[e[:, 0]] + X[e[:, 1]]), line, dims)
    near = d_mid < region
    if edge_mask is not None:
        near &= np.asarray(edge_mask, bool)
    if not near.any():
        return None
    e, d_mid = e[near], d_mid[near]
    length = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    cost = length * (1.0 + (d_mid / tolerance) ** 2) + 1e-12
    n = len(X)
    G = sp.coo_matrix((np.concatenate([cost, cost]), (np.concatenate([e[:, 0], e[:, 1]]),
                                                      np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)).tocsr()
    on = np.unique(e)
    L = np.asarray(line, np.float64)
    ends = [int(on[np.argmin(np.linalg.norm((X[on] - L[k])[:, list(dims)], axis=1))]) for k in (0, -1)]
    if ends[0] == ends[1]:
        return None
    dist, pred = dijkstra(G, indices=ends[0], return_predecessors=True)
    if not np.isfinite(dist[ends[1]]):
        return None
    path = [ends[1]]
    while path[-1] != ends[0]:
        path.append(int(pred[path[-1]]))
    return straighten_path(np.asarray(path[::-1], np.int64), F)
