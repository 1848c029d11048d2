"""An orthographic z-buffer of a triangle mesh over a small window, in numpy (no OpenGL).

Used where a few thousand triangles are looked at straight along -z, e.g. what an eye opening shows
from the front (:func:`nfrtool.standardize.facefind.snap_to_openings`).
"""
from __future__ import annotations

import numpy as np

__all__ = ["zbuffer"]


#: triangles whose pixel bounding box is narrower than this are rasterised all at once (a dense scan's)
SMALL = 4
#: triangles per block of that (bounds the memory: CHUNK x SMALL^2 pixel tests)
CHUNK = 32768


def _inside(T: np.ndarray, X: np.ndarray, Y: np.ndarray, depth_range) -> tuple[np.ndarray, np.ndarray]:
    """(inside, z) of the points (X, Y) (..., k) against the triangles T (..., 3, 3) broadcast to them."""
    ax, ay, az = T[..., 0, 0, None], T[..., 0, 1, None], T[..., 0, 2, None]
    bx, by, bz = T[..., 1, 0, None], T[..., 1, 1, None], T[..., 1, 2, None]
    cx, cy, cz = T[..., 2, 0, None], T[..., 2, 1, None], T[..., 2, 2, None]
    det = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    ok = np.abs(det) >= 1e-18
    det = np.where(ok, det, 1.0)
    l1 = ((by - cy) * (X - cx) + (cx - bx) * (Y - cy)) / det
    l2 = ((cy - ay) * (X - cx) + (ax - cx) * (Y - cy)) / det
    l3 = 1.0 - l1 - l2
    z = l1 * az + l2 * bz + l3 * cz
    inside = ok & (l1 >= -1e-9) & (l2 >= -1e-9) & (l3 >= -1e-9) & (z >= depth_range[0]) & (z <= depth_range[1])
    return inside, z


def _small_triangles(out: np.ndarray, T: np.ndarray, lo: np.ndarray, origin, pixel: float, depth_range) -> None:
    """Rasterise triangles T (n, 3, 3) with pixel boxes from ``lo`` (n, 2) narrower than :data:`SMALL` into
    ``out`` (max z), all at once over a SMALL x SMALL block of pixels each."""
    ny, nx = out.shape
    dj, di = np.meshgrid(np.arange(SMALL), np.arange(SMALL))
    for s in range(0, len(T), CHUNK):
        J = lo[s:s + CHUNK, 0, None] + dj.reshape(-1)[None]  # (n, k)
        Iy = lo[s:s + CHUNK, 1, None] + di.reshape(-1)[None]
        inside, z = _inside(T[s:s + CHUNK], origin[0] + (J + 0.5) * pixel, origin[1] + (Iy + 0.5) * pixel,
                            depth_range)
        inside &= (J >= 0) & (J < nx) & (Iy >= 0) & (Iy < ny)
        np.maximum.at(out, (Iy[inside], J[inside]), z[inside])


def zbuffer(vertices: np.ndarray, faces: np.ndarray, origin: tuple[float, float], pixel: float,
            shape: tuple[int, int], depth_range: tuple[float, float] = (-np.inf, np.inf)) -> np.ndarray:
    """(ny, nx) float: the largest z (the frontmost surface seen along -z) of the triangles covering each
    pixel centre, NaN where none does.

    vertices (V, 3), faces (F, 3); pixel (i, j) has its centre at x = origin[0] + (j + 0.5) pixel,
    y = origin[1] + (i + 0.5) pixel (rows go up in y); ``depth_range`` (z_min, z_max): only surface
    points with z inside it count (e.g. to leave out the back of a head seen through an opening).
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    ny, nx = int(shape[0]), int(shape[1])
    out = np.full((ny, nx), -np.inf)
    if not len(F):
        return np.full((ny, nx), np.nan)
    T = V[F]  # (F, 3, 3)
    x0, y0 = float(origin[0]), float(origin[1])
    lo = np.floor((T[:, :, :2].min(axis=1) - (x0, y0)) / pixel - 0.5).astype(int)
    hi = np.ceil((T[:, :, :2].max(axis=1) - (x0, y0)) / pixel - 0.5).astype(int)
    keep = (hi[:, 0] >= 0) & (lo[:, 0] < nx) & (hi[:, 1] >= 0) & (lo[:, 1] < ny)
    small = keep & np.all(hi - lo < SMALL, axis=1)
    _small_triangles(out, T[small], lo[small], (x0, y0), pixel, depth_range)
    big = keep & ~small
    for t, (jx0, iy0), (jx1, iy1) in zip(T[big], lo[big], hi[big]):
        jx0, iy0 = max(jx0, 0), max(iy0, 0)
        jx1, iy1 = min(jx1, nx - 1), min(iy1, ny - 1)
        if jx1 < jx0 or iy1 < iy0:
            continue
        xs = x0 + (np.arange(jx0, jx1 + 1) + 0.5) * pixel
        ys = y0 + (np.arange(iy0, iy1 + 1) + 0.5) * pixel
        X, Y = np.meshgrid(xs, ys)
        inside, z = _inside(t, X.reshape(-1), Y.reshape(-1), depth_range)
        inside, z = inside.reshape(X.shape), z.reshape(X.shape)
        sub = out[iy0:iy1 + 1, jx0:jx1 + 1]
        np.copyto(sub, np.maximum(sub, np.where(inside, z, -np.inf)))
    return np.where(np.isfinite(out), out, np.nan)
