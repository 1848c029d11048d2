"""Rigid and similarity alignment: the one Kabsch/Umeyama fit (weighted, batched)."""
from __future__ import annotations

import numpy as np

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
