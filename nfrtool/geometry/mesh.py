"""Mesh arrays: normals, areas, edges and boundary loops, connected components, edge stretch and the one mesh validator."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from nfrtool.core.errors import MeshError

EPS = 1e-20


# --------------------------------------------------------------------------- basic quantities

def face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(…, F, 3) un-normalised face normals (e1 x e2, length = 2 x area). Batched over leading axes."""
    v = np.asarray(vertices)
    p0, p1, p2 = v[..., faces[:, 0], :], v[..., faces[:, 1], :], v[..., faces[:, 2], :]
    return np.cross(p1 - p0, p2 - p0)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(…, F) triangle areas, in squared vertex units."""
    return 0.5 * np.linalg.norm(face_cross(vertices, faces), axis=-1)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) barycentric vertex areas (a third of the adjacent triangles' areas), units^2."""
    f = np.asarray(faces, np.int64)
    a = face_areas(np.asarray(vertices, np.float64), f)
    return np.bincount(f.reshape(-1), np.repeat(a / 3.0, 3), minlength=len(vertices))


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(…, F, 3) unit face normals; zero for degenerate faces."""
    c = face_cross(vertices, faces)
    n = np.linalg.norm(c, axis=-1, keepdims=True)
    return np.where(n > EPS, c / np.maximum(n, EPS), 0.0)


def face_centroids(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(…, F, 3) triangle centroids."""
    v = np.asarray(vertices)
    return (v[..., faces[:, 0], :] + v[..., faces[:, 1], :] + v[..., faces[:, 2], :]) / 3.0


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) or (B, V, 3) unit vertex normals, area-weighted average of incident faces."""
    v = np.asarray(vertices, dtype=np.float64)
    c = face_cross(v, faces)  # area-weighted
    V = v.shape[-2]
    scatter = vertex_face_matrix(faces, V)
    if v.ndim == 2:
        n = scatter @ c
    else:
        n = np.einsum("vf,bfk->bvk", scatter.toarray(), c) if V * len(faces) < 4e7 else \
            np.stack([scatter @ ci for ci in c])
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > EPS, n / np.maximum(norm, EPS), 0.0)


def vertex_face_matrix(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    F = len(faces)
    rows = faces.reshape(-1)
    cols = np.repeat(np.arange(F), 3)
    return sp.csr_matrix((np.ones(3 * F), (rows, cols)), shape=(n_vertices, F))


def unique_rows(a: np.ndarray, return_inverse: bool = False, return_counts: bool = False):
    """``np.unique(a, axis=0, ...)`` of non-negative integer rows (N, k): the same rows in the same
    (lexicographic) order, the inverse (N,) and the counts, from one int64 key per row (a 1-D sort:
    ~20x faster on the millions of edges of a large scan). Other input: ``np.unique`` itself."""
    a = np.asarray(a)
    n = len(a)
    k = a.shape[1] if a.ndim == 2 else 0
    m = int(a.max()) + 1 if n and k else 0
    if not (n and k and np.issubdtype(a.dtype, np.integer) and int(a.min()) >= 0 and m ** k < 2 ** 62):
        res = np.unique(a, axis=0, return_inverse=return_inverse, return_counts=return_counts)
        if return_inverse:
            res = (res[0], res[1].reshape(-1), *res[2:])
        return res
    key = a[:, 0].astype(np.int64)
    for j in range(1, k):
        key = key * m + a[:, j]
    order = np.argsort(key, kind="stable")
    sk = key[order]
    new = np.empty(n, bool)
    new[0] = True
    np.not_equal(sk[1:], sk[:-1], out=new[1:])
    out = [a[order[new]]]
    if return_inverse:
        inv = np.empty(n, np.int64)
        inv[order] = np.cumsum(new) - 1
        out.append(inv)
    if return_counts:
        out.append(np.diff(np.append(np.flatnonzero(new), n)))
    return tuple(out) if len(out) > 1 else out[0]


def used_vertices(faces: np.ndarray, n_vertices: int = 0) -> np.ndarray:
    """The vertex ids ``faces`` uses, sorted (``np.unique(faces)`` of non-negative ids, in O(F))."""
    f = np.asarray(faces).reshape(-1)
    return np.flatnonzero(np.bincount(f, minlength=n_vertices)) if len(f) else np.zeros(0, np.int64)


def edges_with_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) and how many faces share each."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    uniq, counts = unique_rows(e, return_counts=True)
    return uniq, counts


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops as ordered vertex index arrays (edges used by exactly one face)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, counts = unique_rows(key, return_inverse=True, return_counts=True)
    bnd = e[counts[inv.reshape(-1)] == 1]
    nxt: dict[int, int] = {}
    for a, b in bnd:
        nxt.setdefault(int(a), int(b))
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, cur = [], start
        while cur not in seen and cur in nxt:
            seen.add(cur)
            loop.append(cur)
            cur = nxt[cur]
        if len(loop) >= 3:
            loops.append(np.array(loop))
    return loops



@dataclass
class EdgeStretch:
    """Edge stretch of posed shapes against their rest mesh (see :func:`edge_stretch`).

    ratio (…, E) posed / rest length of every edge (``edges`` (E, 2), each once);
    count (…,) int: edges longer than ``threshold`` x their rest length; worst (…,): the
    largest ratio.
    """

    edges: np.ndarray
    ratio: np.ndarray
    count: np.ndarray
    worst: np.ndarray
    threshold: float


def edge_stretch(rest: np.ndarray, posed: np.ndarray, faces: np.ndarray, threshold: float = 3.0) -> EdgeStretch:
    """How much posed shapes stretch the mesh's edges (the "spike" check of blendshapes/retargets).

    rest (V, 3), posed (V, 3) or (N, V, 3) same topology and units, faces (F, 3). Every
    undirected edge is counted once; edges of zero rest length are ignored (ratio 1).
    Returns an :class:`EdgeStretch` (count and worst per posed shape).
    """
    r = np.asarray(rest, np.float64)
    x = np.asarray(posed, np.float64)
    e, _ = edges_with_counts(np.asarray(faces, np.int64))
    l0 = np.linalg.norm(r[e[:, 0]] - r[e[:, 1]], axis=-1)
    l1 = np.linalg.norm(x[..., e[:, 0], :] - x[..., e[:, 1], :], axis=-1)
    ok = l0 > EPS
    ratio = np.where(ok, l1 / np.where(ok, l0, 1.0), 1.0)
    return EdgeStretch(e, ratio, (ratio > threshold).sum(axis=-1), ratio.max(axis=-1, initial=0.0), float(threshold))

# --------------------------------------------------------------------------- validation

#: a face is of zero area below this fraction of the squared bounding-box extent
ZERO_AREA = 1e-14


@dataclass
class ValidationReport:
    """Counts of problems found in a mesh. ``usable`` is False only for hard errors."""

    n_vertices: int
    n_faces: int
    degenerate_faces: int = 0  # repeated vertex index
    zero_area_faces: int = 0
    unreferenced_vertices: int = 0
    non_manifold_edges: int = 0
    boundary_edges: int = 0
    duplicate_faces: int = 0
    components: int = 0
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def check_positions(vertices: np.ndarray, faces: np.ndarray, path: str | Path | None = None) -> None:
    """The checks that depend on positions only (cheap per frame of a sequence): finite
    coordinates, and not every face of zero area. Raises :class:`MeshError` naming ``path``."""
    v = np.asarray(vertices)
    bad = ~np.all(np.isfinite(v), axis=1)
    if bad.any():
        raise MeshError(f"{int(bad.sum())} vertices with NaN/inf coordinates (first: vertex {int(np.argmax(bad))})", path)
    f = np.asarray(faces)
    if f.size:
        scale = float(np.max(v.max(0) - v.min(0))) or 1.0
        if np.all(face_areas(v, f) <= ZERO_AREA * scale * scale):
            raise MeshError("every face has zero area", path)


def check_arrays(vertices: np.ndarray, faces: np.ndarray, path: str | Path | None = None,
                 require_faces: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The one structural check of mesh arrays: vertices (V, 3) with V >= 3 and finite, faces
    (F, 3) indexing them (F >= 1 unless ``require_faces`` is False). Returns (float64 vertices,
    int64 faces); raises :class:`MeshError` (bad data) naming ``path`` (a file or a label)."""
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"vertices must be (V, 3), got {v.shape}", path)
    if len(v) < 3:
        raise MeshError(f"only {len(v)} vertices: not a surface", path)
    bad = ~np.all(np.isfinite(v), axis=1)
    if bad.any():
        raise MeshError(f"{int(bad.sum())} vertices with NaN/inf coordinates (first: vertex {int(np.argmax(bad))})", path)
    if f.size == 0:
        if require_faces:
            raise MeshError("no faces (a point cloud, not a mesh)", path)
        return v.astype(np.float64, copy=False), np.zeros((0, 3), np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"faces must be (F, 3), got {f.shape}", path)
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"face index out of range (max {int(f.max())}, {len(v)} vertices)", path)
    return v.astype(np.float64, copy=False), f.astype(np.int64, copy=False)


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, path: str | Path | None = None,
                  require_faces: bool = True) -> ValidationReport:
    """Check a mesh; raise :class:`MeshError` where it is unusable, else report counts.

    Hard errors (:func:`check_arrays`, :func:`check_positions`): fewer than 3 vertices,
    non-finite coordinates, no faces, indices out of range, no face with non-zero area.
    Everything else is counted in the report.
    """
    v, f = check_arrays(vertices, faces, path, require_faces)
    if len(f) == 0:
        return ValidationReport(len(v), 0)
    rep = ValidationReport(len(v), len(f))
    rep.degenerate_faces = int(np.sum((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])))
    area = face_areas(v, f)
    scale = float(np.max(v.max(0) - v.min(0))) or 1.0
    rep.zero_area_faces = int(np.sum(area <= ZERO_AREA * scale * scale))
    if rep.zero_area_faces == len(f):
        raise MeshError("every face has zero area", path)
    rep.unreferenced_vertices = int(len(v) - len(used_vertices(f, len(v))))
    _, counts = edges_with_counts(f)
    rep.non_manifold_edges = int(np.sum(counts > 2))
    rep.boundary_edges = int(np.sum(counts == 1))
    rep.duplicate_faces = int(len(f) - len(unique_rows(np.sort(f, axis=1))))
    rep.components = connected_components(f, len(v))[0]
    for name in ("degenerate_faces", "zero_area_faces", "unreferenced_vertices", "non_manifold_edges", "duplicate_faces"):
        if getattr(rep, name):
            rep.warnings.append(f"{getattr(rep, name)} {name.replace('_', ' ')}")
    return rep


def connected_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """(number of components among referenced vertices, per-vertex label; -1 for unreferenced)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    _, labels = csgraph.connected_components(adj, directed=False)
    used = np.zeros(n_vertices, bool)
    used[faces.reshape(-1)] = True
    labels = labels.astype(np.int64)
    labels[~used] = -1
    uniq, relabel = np.unique(labels[used], return_inverse=True)
    labels[used] = relabel
    return len(uniq), labels
