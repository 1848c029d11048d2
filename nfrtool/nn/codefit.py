"""Analysis-by-synthesis codes: z fitted through the decoder and the Poisson solve (CodeFitter)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.exchange.names import N_AU
from nfrtool.geometry.poisson import PoissonSolver
from nfrtool.nn.inputs import PreparedMesh
from nfrtool.nn.model import NFR, Z_E

__all__ = ['fit_codes', 'CodeFitter', 'CodeFitParams', 'code_fit_weights']


@dataclass(frozen=True)
class CodeFitParams:
    """Analysis-by-synthesis encoder (:func:`fit_codes`): ``n_fit`` code entries fitted (the FACS
    part), bounded to [lower, upper], then ``n_extra`` extra entries (the ARKit residual bases a
    stage-2 rig step trained; same bounds); ``ridge``: Tikhonov weight relative to the Gram matrix's
    mean diagonal (keeps rarely-moving shapes from absorbing noise).

    ``jacobian_share``: what the decoded codes must match, a blend of two least squares, each
    scaled by its Gram matrix's mean diagonal: the frames' *vertices* through the same zero-mean
    Poisson solve the decoder's output goes through, weighted per vertex (0: only these), and the
    frames' per-triangle *Jacobians*, area-weighted (1: only these; the earlier encoder). Small
    Jacobian errors of the decoder that agree over a region integrate to drift the per-triangle
    fit does not see; the vertex term sees it and the codes make up for it, a little of the Jacobian
    term keeps them close to the named weights. Measured with the shipped model (ICT eval, low
    template, 60 frames; crosstopo: ``tools/crosstopo.py`` frames, 3 cases):

    ==============  =============  ========  =============
    jacobian_share  NFR mean (mm)  AU error  crosstopo (mm)
    ==============  =============  ========  =============
    0               0.218          0.0218    0.375
    0.1             0.219          0.0162    0.388
    0.25            0.223          0.0146    0.415
    0.5             0.231          0.0153    0.46
    1               0.271          0.0194    0.64
    ==============  =============  ========  =============
    """

    n_fit: int = 53
    lower: float = 0.0
    upper: float = 1.0
    ridge: float = 1e-4
    n_extra: int | None = None  #: extra entries fitted after the FACS part, same bounds (None: the model's stage-2 rig extras)
    ridge_extra: float = 1e-4  #: their Tikhonov weight (same scale as ``ridge``): larger keeps the motion in z_FACS
    jacobian_share: float = 0.1  #: 0: vertices through the solve only, 1: per-triangle Jacobians only


def code_fit_weights(areas: np.ndarray, template_areas: np.ndarray | None = None) -> np.ndarray:
    """Per-vertex weights (V,) of the vertex-space code fit (:func:`fit_codes`): vertex ``areas`` (V,)
    times the square root of the ICT template's vertex density at each vertex's place
    (``template_areas`` (V,): the template vertex area there, transferred through the dense fit).
    ICT's topology is dense where expressions are told apart (eyelids, lips, nose), so the codes
    read those regions more than the skull, whatever the mesh's own triangulation (cross-topology
    retarget AU error 0.069 -> 0.045 against plain areas, vertices unchanged). None: plain areas."""
    a = np.asarray(areas, np.float64)
    if template_areas is None:
        return a
    t = np.asarray(template_areas, np.float64)
    return a / np.sqrt(np.maximum(t, 1e-12 * max(float(t.max()), 1e-30)))


class CodeFitter:
    """The analysis-by-synthesis encoder prepared once per neutral (see :func:`fit_codes`): the
    bases solved as displacements, the Gram matrix and its factor. Calling it with frames
    (N, V, 3) returns their codes (N, 128); a sequence's batches share all of it."""

    def __init__(self, model: NFR, mesh: PreparedMesh, identity=None, bases=None,
                 params: CodeFitParams = CodeFitParams(), vertex_weights: np.ndarray | None = None):
        from scipy.linalg import cholesky

        from nfrtool.geometry.mesh import face_areas, vertex_areas
        from nfrtool.geometry.operators import JacobianOperator

        if not model.is_basis:
            raise UsageError("analysis-by-synthesis encoding needs a model with the basis decoder")
        share = float(params.jacobian_share)
        if not 0.0 <= share <= 1.0:
            raise UsageError(f"jacobian_share must be in [0, 1], got {share}")
        with torch.no_grad():
            Bk, _ = bases if bases is not None else model.bases(mesh, identity)
        B = Bk.detach().cpu().double().numpy()  # (F, 1+K, 9)
        self.mesh, self.params = mesh, params
        self.mean = model.jac_mean.cpu().double().numpy()
        self.std = model.jac_std.cpu().double().numpy()
        n_x = params.n_extra if params.n_extra is not None else int((getattr(model, "meta", None) or {})
                                                                    .get("train", {}).get("rig_extras", 0) or 0)
        n_x = max(0, min(int(n_x), Z_E - N_AU))
        self.cols = cols = np.r_[np.arange(int(params.n_fit)), N_AU + np.arange(n_x)]
        n, F = len(cols), len(mesh.faces)
        G = np.zeros((n, n))
        self.P = self.s_v = self.jop = None
        if share < 1.0:  # vertices: each basis solved as a displacement (b_0, the rest Jacobian, solves to the neutral)
            solver = mesh.solver if mesh.solver is not None else PoissonSolver(mesh.vertices, mesh.faces)
            self.P = solver.solve((B[:, 1 + cols] * self.std).transpose(1, 0, 2).reshape(n, F, 3, 3))  # (n, V, 3)
            w = vertex_areas(mesh.vertices, mesh.faces) if vertex_weights is None else np.asarray(vertex_weights, np.float64)
            if w.shape != (len(mesh.vertices),) or not np.all(np.isfinite(w)) or w.min() < 0 or w.max() <= 0:
                raise UsageError(f"vertex weights must be ({len(mesh.vertices)},) finite, >= 0, not all zero")
            self.w = w / float(w.mean())
            Gv = np.einsum("kvd,lvd,v->kl", self.P, self.P, self.w)
            self.s_v = (1.0 - share) / max(float(np.trace(Gv)) / n, 1e-30)
            G += self.s_v * Gv
        if share > 0.0:  # per-triangle Jacobians relative to the neutral
            self.jop = JacobianOperator(mesh.vertices, mesh.faces)
            self.b0 = B[:, 0]
            self.A = B[:, 1 + cols]  # (F, n, 9)
            a = face_areas(mesh.vertices, mesh.faces)
            self.a = a / max(float(a.mean()), 1e-30)
            Gj = np.einsum("fki,fli,f->kl", self.A, self.A, self.a)
            self.s_j = share / max(float(np.trace(Gj)) / n, 1e-30)
            G += self.s_j * Gj
        lam = np.r_[np.full(int(params.n_fit), params.ridge), np.full(n_x, params.ridge_extra)]
        self.G = G + max(float(np.trace(G)) / n, 1e-12) * np.diag(lam)
        self.L = cholesky(self.G, lower=True)

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        """Codes (N, 128) of frames (N, V, 3) or (V, 3), cm, in the neutral's topology and frame."""
        from scipy.linalg import solve_triangular
        from scipy.optimize import lsq_linear

        mesh, params, cols = self.mesh, self.params, self.cols
        X = np.asarray(frames, np.float64)
        if X.ndim == 2:
            X = X[None]
        if X.shape[1:] != mesh.vertices.shape:
            raise NfrError(f"frames {X.shape[1:]} do not match the neutral's {mesh.vertices.shape}")
        Xc = X - X.mean(axis=1, keepdims=True)
        h = np.zeros((len(X), len(cols)))
        if self.P is not None:
            D = Xc - (mesh.vertices - mesh.vertices.mean(axis=0))[None]
            h += self.s_v * np.einsum("kvd,nvd,v->nk", self.P, D, self.w)
        if self.jop is not None:
            R = (self.jop(Xc).reshape(len(X), len(mesh.faces), 9) - self.mean) / self.std - self.b0[None]  # (N, F, 9)
            h += self.s_j * np.einsum("fki,nfi,f->nk", self.A, R, self.a)
        z = np.zeros((len(X), Z_E))
        if np.isinf(params.lower) and np.isinf(params.upper):
            z[:, cols] = np.linalg.solve(self.G, h.T).T
            return z
        for i in range(len(X)):
            rhs = solve_triangular(self.L, h[i], lower=True)
            z[i, cols] = np.clip(lsq_linear(self.L.T, rhs, bounds=(params.lower, params.upper), method="bvls").x,
                               params.lower, params.upper)
        return z


def fit_codes(model: NFR, mesh: PreparedMesh, frames: np.ndarray, identity=None, bases=None,
              params: CodeFitParams = CodeFitParams(), vertex_weights: np.ndarray | None = None) -> np.ndarray:
    """Codes (N, 128) of expression frames (N, V, 3) (cm, same topology and frame as ``mesh``, the
    frames' prepared *neutral*) by analysis by synthesis through the basis decoder: the bounded
    least squares z_FACS whose decoded shape (b_0 + sum_k z_k b_k) best matches the frames (the
    residual head is left out; the other code entries are zero; translation has no effect).
    ``params.jacobian_share`` blends the two measures of the match (:class:`CodeFitParams`): the
    vertices through the zero-mean Poisson solve, weighted by ``vertex_weights`` (V,) (None: vertex
    areas), and the per-triangle Jacobians relative to the neutral, area-weighted. Needs
    ``model.is_basis``. For many batches of one neutral, build a :class:`CodeFitter` once."""
    return CodeFitter(model, mesh, identity, bases, params, vertex_weights)(frames)
