"""Per-triangle gradient and deformation-Jacobian operators."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from nfrtool.geometry.mesh import EPS, face_cross, vertex_face_matrix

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
    ok = dbl > EPS
    n = np.where(ok[:, None], c / np.maximum(dbl, EPS)[:, None], 0.0)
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
    n = c / np.sqrt(np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), EPS))
    return np.stack([e1, e2, n], axis=-1)


class JacobianOperator:
    """Per-triangle deformation Jacobians relative to a fixed rest mesh (built once)."""

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray):
        self.faces = np.asarray(faces, dtype=np.int64)
        E = _frames(rest_vertices, self.faces)
        det = np.linalg.det(E)
        self.ok = np.abs(det) > 1e-12 * max(float(np.max(np.abs(E))) ** 3, EPS)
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


# --------------------------------------------------------------------------- deformation transfer

def vertex_jacobians(J: np.ndarray, faces: np.ndarray, areas: np.ndarray, n_vertices: int) -> np.ndarray:
    """Area-weighted average of incident face Jacobians per vertex: (…, F, 3, 3) -> (…, V, 3, 3)."""
    S = vertex_face_matrix(faces, n_vertices) @ sp.diags(areas)
    norm = np.asarray(S.sum(axis=1)).reshape(-1)
    S = sp.diags(1.0 / np.maximum(norm, EPS)) @ S
    flat = J.reshape(*J.shape[:-3], J.shape[-3], 9)
    if flat.ndim == 2:
        out = S @ flat
    else:
        out = np.stack([S @ x for x in flat])
    return out.reshape(*J.shape[:-3], n_vertices, 3, 3)
