"""Every Poisson solve from per-triangle Jacobians, in one home: the plain and screened
(stillness-anchored) gradient-form solvers, the edge form (:class:`EdgeSolver`), the dense torch
solver on a training device (:class:`DevicePoissonSolver`), the autograd function, and deformation
transfer on arrays. torch is imported only by the torch forms."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from nfrtool.geometry.mesh import connected_components, face_areas, vertex_areas
from nfrtool.geometry.operators import JacobianOperator, gradient_operator, vertex_jacobians

if TYPE_CHECKING:
    import torch

# --------------------------------------------------------------------------- Poisson

def _factorize(A: sp.csc_matrix):
    """Return solve(b) for an SPD sparse matrix: CHOLMOD when scikit-sparse is present, else SuperLU."""
    try:  # optional, 1.5-3x faster; never required
        from sksparse.cholmod import cholesky  # type: ignore

        fac = cholesky(A)
        return fac, "cholmod"
    except Exception:
        return spla.splu(A, permc_spec="COLAMD", options={"SymmetricMode": True}), "superlu"


#: columns per back-substitution of a factored sparse system (one frame's x, y, z): measured on a 10k-triangle
#: face, SuperLU takes 2.4 ms per frame this way and 28 ms per frame given 32 frames' 96 columns at once
RHS_BLOCK = 3


def blocked_solve(solve, b: np.ndarray, block: int = RHS_BLOCK) -> np.ndarray:
    """``solve`` (a factor's back-substitution, (n, k) -> (n, k)) applied to b (n, m) ``block`` columns at a time."""
    if b.ndim == 1 or b.shape[1] <= block:
        return solve(b)
    out = np.empty(b.shape, np.result_type(b, np.float64))
    for c in range(0, b.shape[1], block):
        out[:, c:c + block] = solve(np.asfortranarray(b[:, c:c + block]))
    return out


def _factor_solve(lu, backend: str, b: np.ndarray) -> np.ndarray:
    """Solve with a factor from :func:`_factorize` (SuperLU: :data:`RHS_BLOCK` columns at a time)."""
    return blocked_solve(lu.solve, b) if backend == "superlu" else lu(b)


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
        self.rest_offset = self.rest - self.rest[self.referenced].mean(axis=0)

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
            X[:, ~self.referenced] = self.rest_offset[~self.referenced]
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


class EdgeSolver:
    """Deformation transfer's least squares in Sumner & Popovic's edge form, factorised once.

    For Jacobians ``J`` (B, F, 3, 3), :meth:`solve` returns vertices (B, V, 3) minimising
    ``sum_f w_f^2 sum_{edges ab of f} |x_b - x_a - J_f (t_b - t_a)|^2`` with ``w_f^2 = area_f /
    mean area`` (t: the rest vertices (V, 3), faces (F, 3)); each connected part keeps its rest
    centroid relative to the others, the whole has zero mean; vertices in no face keep their rest
    offset. (On the realmotion cases with the true correspondence it lands half as far from the
    reference as the area-weighted gradient form of :class:`nfrtool.geometry.PoissonSolver`.)
    """

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray, reg: float = 1e-10):
        import scipy.sparse.linalg as spla

        from nfrtool.geometry.mesh import connected_components, face_areas

        self.rest = np.asarray(rest_vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        nF, nV = len(self.faces), len(self.rest)
        area = face_areas(self.rest, self.faces)
        self.w = np.sqrt(area / max(area.mean(), 1e-300))
        rows, cols, vals, E = [], [], [], []
        for k, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
            ids = np.arange(nF) + k * nF
            rows += [ids, ids]
            cols += [self.faces[:, b], self.faces[:, a]]
            vals += [self.w, -self.w]
            E.append(self.rest[self.faces[:, b]] - self.rest[self.faces[:, a]])
        self.E = np.stack(E)  # (3, F, 3) rest edges
        A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * nF, nV))
        self.At = A.T.tocsr()
        self._lu = spla.splu((A.T @ A + sp.identity(nV) * reg).tocsc(), permc_spec="COLAMD")
        self._Ew: np.ndarray | None = None
        self.backend = "superlu-edges"
        ncomp, labels = connected_components(self.faces, nV)
        self.referenced = labels >= 0
        self._parts = [np.flatnonzero(labels == c) for c in range(ncomp)] if ncomp > 1 else []
        self.rest_offset = self.rest - self.rest[self.referenced].mean(axis=0)

    def solve(self, J: np.ndarray) -> np.ndarray:
        """Jacobians (B, F, 3, 3) -> vertices (B, V, 3), zero mean over the referenced vertices."""
        J = np.asarray(J, np.float64)
        return self.solve_faces_major(np.ascontiguousarray(J.transpose(1, 0, 2, 3)))

    def solve_faces_major(self, Jf: np.ndarray) -> np.ndarray:
        """Jacobians laid out faces first, (F, B, 3, 3) -> vertices (B, V, 3), as :meth:`solve`.

        The right-hand sides of all B frames are one batched product, back-substituted
        ``RHS_BLOCK`` columns (one frame) at a time: SuperLU's many-column solve is several times
        slower per column than its three-column one."""
        Jf = np.asarray(Jf, np.float64)
        F, B = Jf.shape[:2]
        if self._Ew is None:
            self._Ew = np.ascontiguousarray((self.E * self.w[None, :, None]).transpose(1, 2, 0))  # (F, 3 j, 3 k)
        r = np.matmul(Jf.reshape(F, 3 * B, 3), self._Ew)  # (F, 3B (b, i), 3 k): w_f J_f e_k
        b = self.At @ np.ascontiguousarray(r.transpose(2, 0, 1)).reshape(3 * F, 3 * B)
        X = blocked_solve(self._lu.solve, b).reshape(len(self.rest), B, 3).transpose(1, 0, 2)
        for part in self._parts:
            X[:, part] += (self.rest_offset[part].mean(axis=0) - X[:, part].mean(axis=1))[:, None, :]
        X -= X[:, self.referenced].mean(axis=1, keepdims=True)
        if not self.referenced.all():
            X[:, ~self.referenced] = self.rest_offset[~self.referenced]
        return X


class DevicePoissonSolver:
    """The :class:`PoissonSolver` system solved with torch on the model's device (dense Cholesky).

    Same minimiser as ``solver`` (same pinned vertices, same centring): the reduced Laplacian
    L_ff is factorised densely once (float64, |free|^2 x 8 bytes: 107 MB at the ICT low
    template's 3,653 vertices), the right-hand side G^T W J^T is a sparse product, and autograd
    differentiates through ``torch.cholesky_solve``. On CUDA this keeps the solve, and its
    backward pass, on the GPU instead of a CPU round trip per step; on the CPU it is a
    reference the tests compare with the sparse solver.
    """

    def __init__(self, solver: PoissonSolver, device: str | torch.device):
        import torch

        self.base = solver
        dev = torch.device(device)
        free = solver.free
        L = solver.laplacian.tocsr()[free][:, free].toarray()
        self.chol = torch.linalg.cholesky(torch.as_tensor(L, dtype=torch.float64, device=dev))
        gtw = sp.coo_matrix(solver.GtW[free])
        self.gtw = torch.sparse_coo_tensor(np.vstack([gtw.row, gtw.col]), gtw.data, gtw.shape,
                                           dtype=torch.float64, device=dev, check_invariants=True).coalesce()
        self.free = torch.as_tensor(free, device=dev)
        self.referenced = torch.as_tensor(solver.referenced, device=dev)
        self.rest_offset = torch.as_tensor(solver.rest_offset, dtype=torch.float64, device=dev)
        self.n_vertices, self.device = solver.n_vertices, dev

    def solve(self, J: np.ndarray) -> np.ndarray:
        """numpy in and out, as :meth:`PoissonSolver.solve` (the sparse solver's float64 path)."""
        return self.base.solve(J)

    def torch_solve(self, J: torch.Tensor) -> torch.Tensor:
        """(B,F,3,3) or (F,3,3) Jacobians -> (B,V,3) or (V,3) vertices, differentiable, on ``J``'s device."""
        import torch

        with torch.autocast(device_type=self.device.type, enabled=False):  # float64 whatever the caller's AMP
            return self._solve(J)

    def _solve(self, J: torch.Tensor) -> torch.Tensor:
        import torch

        single = J.dim() == 3
        Jd = (J[None] if single else J).to(device=self.device, dtype=torch.float64)
        B, F = Jd.shape[:2]
        flat = Jd.transpose(-1, -2).reshape(B, 3 * F, 3).permute(1, 0, 2).reshape(3 * F, 3 * B)
        x_free = torch.cholesky_solve(torch.sparse.mm(self.gtw, flat), self.chol)  # (|free|, 3B)
        X = torch.zeros(self.n_vertices, 3 * B, dtype=torch.float64, device=self.device)
        X = X.index_copy(0, self.free, x_free).reshape(self.n_vertices, B, 3).permute(1, 0, 2)
        X = X - X[:, self.referenced].mean(dim=1, keepdim=True)
        if not bool(self.referenced.all()):
            X = torch.where(self.referenced[None, :, None], X, self.rest_offset[None])
        X = X.to(J.dtype)
        return X[0] if single else X
