"""The Poisson solve on the training device (torch sparse, autograd)."""
from __future__ import annotations

import numpy as np
import torch

from nfrtool.geometry.poisson import PoissonSolver

__all__ = ['DevicePoissonSolver']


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
        import scipy.sparse as sp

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
        self.rest_offset = torch.as_tensor(solver._rest_offset, dtype=torch.float64, device=dev)
        self.n_vertices, self.device = solver.n_vertices, dev

    def solve(self, J: np.ndarray) -> np.ndarray:
        """numpy in and out, as :meth:`PoissonSolver.solve` (the sparse solver's float64 path)."""
        return self.base.solve(J)

    def torch_solve(self, J: torch.Tensor) -> torch.Tensor:
        """(B,F,3,3) or (F,3,3) Jacobians -> (B,V,3) or (V,3) vertices, differentiable, on ``J``'s device."""
        with torch.autocast(device_type=self.device.type, enabled=False):  # float64 whatever the caller's AMP
            return self._solve(J)

    def _solve(self, J: torch.Tensor) -> torch.Tensor:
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
