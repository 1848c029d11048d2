"""Rigid and similarity alignment: the one Kabsch/Umeyama fit (weighted, batched), and the one
user <-> canonical map by a 4x4 matrix (:func:`similarity_matrix`, :func:`apply_matrix`,
:func:`apply_matrix_inverse`)."""
from __future__ import annotations

import numpy as np

# --------------------------------------------------------------------------- 4x4 maps


def similarity_matrix(scale: float, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The 4x4 matrix of x -> scale * rotation @ x + translation."""
    M = np.eye(4)
    M[:3, :3] = scale * np.asarray(rotation, np.float64)
    M[:3, 3] = translation
    return M


def apply_matrix(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (…, 3) moved by the 4x4 affine matrix M (its linear part, then its translation): the
    user -> canonical map of a standardization (:class:`nfrtool.standardize.frame.CanonicalFrame`)."""
    M = np.asarray(M, np.float64)
    return np.asarray(points, np.float64) @ M[:3, :3].T + M[:3, 3]


def apply_matrix_inverse(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (…, 3) moved by the inverse of the 4x4 affine matrix M: canonical -> user, the way back
    of :func:`apply_matrix` (M's linear part must be invertible)."""
    M = np.asarray(M, np.float64)
    A = M[:3, :3]
    return (np.asarray(points, np.float64) - M[:3, 3]) @ np.linalg.inv(A).T


# --------------------------------------------------------------------------- alignment


def kabsch_rotation(C: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The proper rotation R (…, 3, 3) with R (src - c_src) ≈ dst - c_dst for the covariance C (…, 3, 3)
    = sum w (dst - c_dst)(src - c_src)^T (Umeyama's form). Also returns the singular values S (…, 3) and
    the reflection guard's diagonal (…, 3) (+1, +1, ±1) for Umeyama's scale. The one Kabsch solve of
    the package (its arithmetic is the one the ICP fits were tuned with: they amplify round-off)."""
    U, S, Vt = np.linalg.svd(C)
    D = np.broadcast_to(np.eye(3), C.shape).copy()
    D[..., 2, 2] = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    return U @ D @ Vt, S, np.diagonal(D, axis1=-2, axis2=-1)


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
    R, S, d = kabsch_rotation((b * w[:, None]).T @ a)
    s = 1.0
    if scale:
        var = float(w @ np.einsum("ij,ij->i", a, a))
        s = float(np.trace(np.diag(S) @ np.diag(d)) / var) if var > 0 else 1.0
        if scale_range is not None:
            s = float(np.clip(s, *scale_range))
    return s, R, md - s * R @ ms


def weighted_rigid(rest: np.ndarray, moved: np.ndarray, w: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted Kabsch per frame: rest (P, 3), moved (…, P, 3), w (…, P) >= 0 (None: uniform) ->
    (R, c0, c1) with moved ≈ R (rest - c0) + c1; R (…, 3, 3), c0 and c1 (…, 3)."""
    if w is None:
        w = np.ones(moved.shape[:-1])
    ws = w / np.maximum(w.sum(axis=-1, keepdims=True), 1e-300)
    c0 = np.einsum("...p,pi->...i", ws, rest)
    c1 = np.einsum("...p,...pi->...i", ws, moved)
    C = np.einsum("...p,...pi,...pj->...ij", ws, moved - c1[..., None, :], rest - c0[..., None, :])
    return kabsch_rotation(C)[0], c0, c1


def apply_rigid(motion: tuple[np.ndarray, np.ndarray, np.ndarray], points: np.ndarray) -> np.ndarray:
    """Points (P, 3) moved by (R, c0, c1) of :func:`weighted_rigid`: (…, P, 3)."""
    R, c0, c1 = motion
    return np.einsum("...ij,...pj->...pi", R, points - c0[..., None, :]) + c1[..., None, :]


def rigid_fit_batched(rest: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """Rest points (P, 3) moved by the rigid motion closest to ``moved`` (…, P, 3), per frame (Kabsch)."""
    return apply_rigid(weighted_rigid(rest, moved), rest)


def icp(pairs, s: float = 1.0, R: np.ndarray | None = None, t: np.ndarray | None = None, *,
                   iters: int = 20, scale=True, scale_range=None, incremental: bool = False,
                   min_pairs: int = 0, tol: tuple[float, float, float] | None = None
                   ) -> tuple[float, np.ndarray, np.ndarray]:
    """The one iterative-closest-point loop: each iteration asks ``pairs(it, s, R, t)`` for
    corresponding points (src (P, 3), dst (P, 3), weights (P,) or None), or None to stop, and fits
    the weighted similarity (:func:`similarity_transform`) to them.

    The pairing is the caller's (kd-tree, closest point on a surface with normals and sides, two-way,
    trimmed): it is what differs between the uses. ``incremental``: ``src`` is already posed by the
    current (s, R, t) and the fit is composed onto it; otherwise the fit replaces it. ``scale``: a
    bool or ``scale(it) -> bool``; ``scale_range``: None or ``scale_range(s) -> (lo, hi)``;
    ``min_pairs``: stop when fewer pairs come back; ``tol`` (scale, rotation, translation): stop once
    one step changes each by less. Returns (s, R, t) with the points moved as s R p + t.
    """
    R = np.eye(3) if R is None else R
    t = np.zeros(3) if t is None else t
    for it in range(iters):
        got = pairs(it, s, R, t)
        if got is None:
            break
        src, dst, w = got
        if len(src) < min_pairs:
            break
        use_scale = scale(it) if callable(scale) else scale
        rng = scale_range(s) if callable(scale_range) else scale_range
        ds, dR, dt = similarity_transform(src, dst, w, scale=use_scale, scale_range=rng)
        new = (ds * s, dR @ R, ds * dR @ t + dt) if incremental else (ds, dR, dt)
        done = tol is not None and (abs(new[0] / s - 1) < tol[0] and np.abs(new[1] - R).max() < tol[1]
                                    and np.abs(new[2] - t).max() < tol[2])
        s, R, t = new
        if done:
            break
    return s, R, t
