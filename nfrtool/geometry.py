"""Differential geometry core: normals, validation, deformation Jacobians, Poisson solve.

Conventions (shared by NFR's decoder and classical deformation transfer):

* vertices (V, 3) float64, faces (F, 3) int64, counter-clockwise = outward.
* The gradient operator ``G`` is a sparse (3F, V) matrix; row ``3f + j`` gives the
  derivative along world axis ``j`` of a piecewise-linear function on face ``f``.
  ``(G @ X)[3f:3f+3].T`` is the in-plane part of face ``f``'s deformation Jacobian.
* A deformation Jacobian ``J[f]`` (3x3) maps rest-frame vectors to deformed vectors:
  ``J[f] @ rest_edge = deformed_edge``. Along the normal it maps the rest normal
  ``n/sqrt|n|`` to the deformed one (Sumner & Popovic 2004), so an undeformed mesh gives
  identity matrices and a rotated mesh gives the exact rotation.
* The Poisson solve only sees the in-plane part (the normal column is annihilated by
  ``G^T``), so full 3x3 and tangent-restricted Jacobians give the same vertices.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .errors import MeshError

_EPS = 1e-20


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
    return np.where(n > _EPS, c / np.maximum(n, _EPS), 0.0)


def face_centroids(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(…, F, 3) triangle centroids."""
    v = np.asarray(vertices)
    return (v[..., faces[:, 0], :] + v[..., faces[:, 1], :] + v[..., faces[:, 2], :]) / 3.0


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) or (B, V, 3) unit vertex normals, area-weighted average of incident faces."""
    v = np.asarray(vertices, dtype=np.float64)
    c = face_cross(v, faces)  # area-weighted
    V = v.shape[-2]
    scatter = _vertex_face_matrix(faces, V)
    if v.ndim == 2:
        n = scatter @ c
    else:
        n = np.einsum("vf,bfk->bvk", scatter.toarray(), c) if V * len(faces) < 4e7 else \
            np.stack([scatter @ ci for ci in c])
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > _EPS, n / np.maximum(norm, _EPS), 0.0)


def _vertex_face_matrix(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    F = len(faces)
    rows = faces.reshape(-1)
    cols = np.repeat(np.arange(F), 3)
    return sp.csr_matrix((np.ones(3 * F), (rows, cols)), shape=(n_vertices, F))


def edges_with_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) and how many faces share each."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq, counts


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops as ordered vertex index arrays (edges used by exactly one face)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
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
    ok = l0 > _EPS
    ratio = np.where(ok, l1 / np.where(ok, l0, 1.0), 1.0)
    return EdgeStretch(e, ratio, (ratio > threshold).sum(axis=-1), ratio.max(axis=-1, initial=0.0), float(threshold))

# --------------------------------------------------------------------------- validation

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


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, path: str | Path | None = None,
                  require_faces: bool = True) -> ValidationReport:
    """Check a mesh; raise :class:`MeshError` where it is unusable, else report counts.

    Hard errors: fewer than 3 vertices, non-finite coordinates, no faces, indices out of
    range, no face with non-zero area. Everything else is counted in the report.
    """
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
        return ValidationReport(len(v), 0)
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"faces must be (F, 3), got {f.shape}", path)
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"face index out of range (max {int(f.max())}, {len(v)} vertices)", path)
    rep = ValidationReport(len(v), len(f))
    rep.degenerate_faces = int(np.sum((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])))
    area = face_areas(v, f)
    scale = float(np.max(v.max(0) - v.min(0))) or 1.0
    rep.zero_area_faces = int(np.sum(area <= 1e-14 * scale * scale))
    if rep.zero_area_faces == len(f):
        raise MeshError("every face has zero area", path)
    rep.unreferenced_vertices = int(len(v) - len(np.unique(f)))
    _, counts = edges_with_counts(f)
    rep.non_manifold_edges = int(np.sum(counts > 2))
    rep.boundary_edges = int(np.sum(counts == 1))
    rep.duplicate_faces = int(len(f) - len(np.unique(np.sort(f, axis=1), axis=0)))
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


# --------------------------------------------------------------------------- operators

def gradient_operator(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Sparse (3F, V) per-face gradient of piecewise-linear functions (see module docstring).

    Degenerate faces get zero rows.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    F = len(f)
    c = face_cross(v, f)
    dbl = np.linalg.norm(c, axis=1)  # 2 * area
    ok = dbl > _EPS
    n = np.where(ok[:, None], c / np.maximum(dbl, _EPS)[:, None], 0.0)
    rows, cols, vals = [], [], []
    for i in range(3):
        a, b = f[:, (i + 1) % 3], f[:, (i + 2) % 3]
        e = v[b] - v[a]  # edge opposite vertex i, counter-clockwise
        g = np.cross(n, e) / np.where(ok, dbl, 1.0)[:, None]
        g[~ok] = 0.0
        for j in range(3):
            rows.append(3 * np.arange(F) + j)
            cols.append(f[:, i])
            vals.append(g[:, j])
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(3 * F, len(v)))


def _frames(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(…, F, 3, 3) matrices with columns [e1, e2, n/sqrt|n|] (Sumner & Popovic)."""
    v = np.asarray(vertices, dtype=np.float64)
    p0, p1, p2 = v[..., faces[:, 0], :], v[..., faces[:, 1], :], v[..., faces[:, 2], :]
    e1, e2 = p1 - p0, p2 - p0
    c = np.cross(e1, e2)
    n = c / np.sqrt(np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), _EPS))
    return np.stack([e1, e2, n], axis=-1)


class JacobianOperator:
    """Per-triangle deformation Jacobians relative to a fixed rest mesh (built once)."""

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray):
        self.faces = np.asarray(faces, dtype=np.int64)
        E = _frames(rest_vertices, self.faces)
        det = np.linalg.det(E)
        self.ok = np.abs(det) > 1e-12 * max(float(np.max(np.abs(E))) ** 3, _EPS)
        Einv = np.zeros_like(E)
        Einv[self.ok] = np.linalg.inv(E[self.ok])
        self.rest_inverse = Einv

    def __call__(self, deformed: np.ndarray) -> np.ndarray:
        """deformed (V, 3) or (B, V, 3) -> Jacobians (F, 3, 3) or (B, F, 3, 3). Degenerate rest faces give identity."""
        J = _frames(deformed, self.faces) @ self.rest_inverse
        if not self.ok.all():
            J[..., ~self.ok, :, :] = np.eye(3)
        return J


def deformation_jacobians(rest: np.ndarray, faces: np.ndarray, deformed: np.ndarray) -> np.ndarray:
    """Jacobians (F, 3, 3) [or (B, F, 3, 3)] of the map rest -> deformed (same topology)."""
    return JacobianOperator(rest, faces)(deformed)


# --------------------------------------------------------------------------- Poisson

def _factorize(A: sp.csc_matrix):
    """Return solve(b) for an SPD sparse matrix: CHOLMOD when scikit-sparse is present, else SuperLU."""
    try:  # optional, 1.5-3x faster; never required
        from sksparse.cholmod import cholesky  # type: ignore

        fac = cholesky(A)
        return fac, "cholmod"
    except Exception:
        return spla.splu(A, permc_spec="COLAMD", options={"SymmetricMode": True}), "superlu"


def _factor_solve(lu, backend: str, b: np.ndarray) -> np.ndarray:
    """Solve with a factor from :func:`_factorize`."""
    return lu.solve(b) if backend == "superlu" else lu(b)


def _as_batch(J: np.ndarray) -> tuple[np.ndarray, bool]:
    """Jacobians (F,3,3) or (B,F,3,3) as float64 (B,F,3,3), and whether one was given."""
    J = np.asarray(J, dtype=np.float64)
    return (J[None], True) if J.ndim == 3 else (J, False)


class PoissonSolver:
    """Area-weighted least-squares Poisson solve on a fixed rest mesh, factorised once.

    Given per-triangle Jacobians ``J`` (F, 3, 3) or (B, F, 3, 3), :meth:`solve` returns the
    vertices X (V, 3) / (B, V, 3) minimising ``sum_f area_f * |G_f X - J_f^T|^2``, with zero
    mean over the referenced vertices (translation fixed). One vertex per connected
    component is pinned to make the system definite; unreferenced vertices keep their
    rest position relative to the rest mean.
    """

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray):
        self.rest = np.asarray(rest_vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        V = len(self.rest)
        self.n_vertices = V
        self.G = gradient_operator(self.rest, self.faces)
        self.areas = face_areas(self.rest, self.faces)
        w = np.repeat(self.areas, 3)
        self.GtW = (self.G.T @ sp.diags(w)).tocsr()
        self.laplacian = L = (self.GtW @ self.G).tocsc()  #: (V, V) G^T W G
        ncomp, labels = connected_components(self.faces, V)
        self.referenced = labels >= 0
        pinned = np.zeros(V, bool)
        pinned[~self.referenced] = True
        for k in range(ncomp):
            pinned[np.flatnonzero(labels == k)[0]] = True
        self.free = np.flatnonzero(~pinned)
        self._lu, self.backend = _factorize(L[self.free][:, self.free].tocsc())
        self._rest_offset = self.rest - self.rest[self.referenced].mean(axis=0)

    # -- numpy
    def rhs(self, J: np.ndarray) -> np.ndarray:
        """(V, 3*B) right-hand side G^T W J^T for Jacobians (B, F, 3, 3)."""
        B, F = J.shape[0], J.shape[1]
        Jt = np.swapaxes(J, -1, -2).reshape(B, 3 * F, 3)  # rows (f, axis j), columns coordinate i
        flat = np.moveaxis(Jt, 0, 1).reshape(3 * F, 3 * B)
        return self.GtW @ flat

    def _solve_free(self, b_free: np.ndarray) -> np.ndarray:
        return _factor_solve(self._lu, self.backend, b_free)

    def _center(self, X: np.ndarray) -> np.ndarray:
        X = X - X[:, self.referenced].mean(axis=1, keepdims=True)
        if not self.referenced.all():
            X[:, ~self.referenced] = self._rest_offset[~self.referenced]
        return X

    def solve(self, J: np.ndarray) -> np.ndarray:
        """Jacobians (F,3,3) or (B,F,3,3) -> vertices (V,3) or (B,V,3), zero mean."""
        J, single = _as_batch(J)
        B = J.shape[0]
        b = self.rhs(J)
        X = np.zeros((self.n_vertices, 3 * B))
        X[self.free] = self._solve_free(b[self.free])
        X = np.moveaxis(X.reshape(self.n_vertices, B, 3), 1, 0)
        X = self._center(X)
        return X[0] if single else X

    def screened(self, weights: np.ndarray) -> ScreenedPoissonSolver:
        """A :class:`ScreenedPoissonSolver` on this rest mesh with per-vertex ``weights`` (V,)."""
        return ScreenedPoissonSolver(self, weights)

    # -- torch
    def torch_solve(self, J):
        """Differentiable solve: torch tensor (B,F,3,3) or (F,3,3) -> (B,V,3) or (V,3).

        The backward pass is a solve with the same factor (the system is symmetric).
        Runs the sparse solve on the CPU; inputs on CUDA are moved and results moved back.
        """
        return _PoissonFunction.apply(J, self)


class ScreenedPoissonSolver:
    """Displacements from Jacobian changes, held still where ``weights`` say so; factorised once.

    For Jacobian changes ``dJ`` (B, F, 3, 3) (deformed minus rest Jacobians of one rest mesh),
    :meth:`solve` returns displacements D (B, V, 3) minimising
    ``sum_f area_f |G_f D - dJ_f^T|^2 + sum_v weights_v |D_v|^2``. Unlike
    :class:`PoissonSolver`'s zero-mean solve, the translation (and any slow drift the Jacobians'
    small errors integrate to) is fixed by the weighted vertices staying put. ``weights`` (V,)
    >= 0 in the rest mesh's area units (e.g. cm^2: vertex area x a rate in 1/cm^2); each connected
    part needs some weight (``floor`` x its vertex areas is added everywhere). Vertices outside
    every face do not move.
    """

    def __init__(self, poisson: PoissonSolver, weights: np.ndarray, floor: float = 1e-6):
        w = np.asarray(weights, np.float64).reshape(-1)
        if w.shape != (poisson.n_vertices,) or not np.all(np.isfinite(w)) or (w < 0).any():
            raise ValueError("screening weights must be (V,) finite and >= 0")
        self.poisson = poisson
        self.n_vertices = poisson.n_vertices
        va = vertex_areas(poisson.rest, poisson.faces)
        self.weights = w + floor * va
        ref = np.flatnonzero(poisson.referenced)
        L = poisson.laplacian[ref][:, ref]
        self._ref = ref
        self._lu, self.backend = _factorize((L + sp.diags(self.weights[ref])).tocsc())

    def solve(self, dJ: np.ndarray) -> np.ndarray:
        """Jacobian changes (F,3,3) or (B,F,3,3) -> displacements (V,3) or (B,V,3)."""
        dJ, single = _as_batch(dJ)
        B = dJ.shape[0]
        b = self.poisson.rhs(dJ)[self._ref]
        D = np.zeros((self.n_vertices, 3 * B))
        D[self._ref] = _factor_solve(self._lu, self.backend, b)
        D = np.moveaxis(D.reshape(self.n_vertices, B, 3), 1, 0)
        return D[0] if single else D


def _torch_function():
    import torch

    class PoissonFunction(torch.autograd.Function):
        @staticmethod
        def forward(ctx, J, solver: PoissonSolver):
            ctx.solver = solver
            ctx.meta = (J.dtype, J.device, J.ndim == 3, J.shape)
            out = solver.solve(J.detach().cpu().double().numpy())
            return torch.from_numpy(out).to(device=J.device, dtype=J.dtype)

        @staticmethod
        def backward(ctx, grad_out):
            solver: PoissonSolver = ctx.solver
            dtype, device, single, shape = ctx.meta
            g = grad_out.detach().cpu().double().numpy()
            if single:
                g = g[None]
            B = g.shape[0]
            # adjoint of centering (a symmetric projector on referenced vertices)
            g = g.copy()
            g[:, ~solver.referenced] = 0.0
            g[:, solver.referenced] -= g[:, solver.referenced].mean(axis=1, keepdims=True)
            flat = np.moveaxis(g, 0, 1).reshape(solver.n_vertices, 3 * B)
            y = np.zeros_like(flat)
            y[solver.free] = solver._solve_free(flat[solver.free])
            gJt = solver.GtW.T @ y  # (3F, 3B)
            F = len(solver.faces)
            gJt = np.moveaxis(gJt.reshape(3 * F, B, 3), 1, 0).reshape(B, F, 3, 3)
            gJ = np.swapaxes(gJt, -1, -2)
            if single:
                gJ = gJ[0]
            return torch.from_numpy(np.ascontiguousarray(gJ)).to(device=device, dtype=dtype), None

    return PoissonFunction


class _LazyFunction:
    _fn = None

    def apply(self, *args):
        if _LazyFunction._fn is None:
            _LazyFunction._fn = _torch_function()
        return _LazyFunction._fn.apply(*args)


_PoissonFunction = _LazyFunction()


# --------------------------------------------------------------------------- deformation transfer

def vertex_jacobians(J: np.ndarray, faces: np.ndarray, areas: np.ndarray, n_vertices: int) -> np.ndarray:
    """Area-weighted average of incident face Jacobians per vertex: (…, F, 3, 3) -> (…, V, 3, 3)."""
    S = _vertex_face_matrix(faces, n_vertices) @ sp.diags(areas)
    norm = np.asarray(S.sum(axis=1)).reshape(-1)
    S = sp.diags(1.0 / np.maximum(norm, _EPS)) @ S
    flat = J.reshape(*J.shape[:-3], J.shape[-3], 9)
    if flat.ndim == 2:
        out = S @ flat
    else:
        out = np.stack([S @ x for x in flat])
    return out.reshape(*J.shape[:-3], n_vertices, 3, 3)


def deformation_transfer(src_neutral: np.ndarray, src_faces: np.ndarray, src_posed: np.ndarray,
                         tgt_neutral: np.ndarray, tgt_faces: np.ndarray | None = None,
                         correspondence: np.ndarray | None = None,
                         solver: PoissonSolver | None = None) -> np.ndarray:
    """Classical deformation transfer (Sumner & Popovic 2004).

    src_neutral (Vs, 3), src_posed (Vs, 3) or (B, Vs, 3), tgt_neutral (Vt, 3); same units.
    Without ``correspondence`` source and target share topology (``tgt_faces`` defaults to
    ``src_faces``). With it, ``correspondence`` (Vt,) gives a source vertex per target
    vertex; each target face takes the mean of its corners' (area-averaged) source Jacobians.
    Returns posed target vertices (Vt, 3) / (B, Vt, 3); the target keeps its neutral mean
    plus the source's mean displacement (translation is fixed, no drift).
    """
    src_posed = np.asarray(src_posed, dtype=np.float64)
    single = src_posed.ndim == 2
    P = src_posed[None] if single else src_posed
    tgt_faces = src_faces if tgt_faces is None else tgt_faces
    J = JacobianOperator(src_neutral, src_faces)(P)  # (B, Fs, 3, 3)
    if correspondence is not None:
        corr = np.asarray(correspondence, dtype=np.int64)
        if corr.shape != (len(tgt_neutral),):
            raise ValueError(f"correspondence must have one source vertex per target vertex ({len(tgt_neutral)}), got {corr.shape}")
        Jv = vertex_jacobians(J, src_faces, face_areas(src_neutral, src_faces), len(src_neutral))
        J = Jv[:, corr[tgt_faces]].mean(axis=2)  # (B, Ft, 3, 3)
        shift = (P[:, corr] - np.asarray(src_neutral)[corr]).mean(axis=1)
    else:
        if len(tgt_faces) != len(src_faces):
            raise ValueError("source and target differ in topology: give a correspondence")
        shift = (P - np.asarray(src_neutral)).mean(axis=1)
    solver = solver or PoissonSolver(tgt_neutral, tgt_faces)
    X = solver.solve(J)
    ref = solver.referenced
    X = X + (np.asarray(tgt_neutral)[ref].mean(axis=0) + shift)[:, None, :]
    return X[0] if single else X


# --------------------------------------------------------------------------- alignment


def similarity_transform(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, *,
                         scale: bool = True, scale_range: tuple[float, float] | None = None
                         ) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted similarity (s, R, t) minimising sum w |s R src + t - dst|^2 (Umeyama 1991).

    src, dst: (P, 3) corresponding points; weights: (P,) >= 0 (None: uniform); ``scale=False``
    fixes s = 1 (rigid); ``scale_range`` clips s. R is a proper rotation (det +1).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / max(float(w.sum()), 1e-300)
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    C = (b * w[:, None]).T @ a
    U, S, Vt = np.linalg.svd(C)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = 1.0
    if scale:
        var = float(w @ np.einsum("ij,ij->i", a, a))
        s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
        if scale_range is not None:
            s = float(np.clip(s, *scale_range))
    return s, R, md - s * R @ ms


def rigid_fit_batched(rest: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """Rest points (P, 3) moved by the rigid motion closest to ``moved`` (…, P, 3), per frame (Kabsch)."""
    c0 = rest.mean(axis=0)
    c1 = moved.mean(axis=-2, keepdims=True)
    H = np.einsum("pi,...pj->...ij", rest - c0, moved - c1)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("...ij,...jk->...ik", U, Vt)))
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = d
    R = np.einsum("...ji,...jk,...kl->...il", Vt, D, np.swapaxes(U, -1, -2))  # (…, 3, 3)
    return np.einsum("...ij,pj->...pi", R, rest - c0) + c1
