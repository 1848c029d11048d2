"""Poisson solves from per-triangle Jacobians: the plain and screened (stillness-anchored) solvers, their torch autograd form, and deformation transfer on arrays."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from nfrtool.geometry.mesh import connected_components, face_areas, vertex_areas
from nfrtool.geometry.operators import JacobianOperator, gradient_operator, vertex_jacobians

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


_PoissonFunction = _LazyFunction()
