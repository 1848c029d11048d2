"""nfrtool.geometry.raster: the numpy z-buffer against known answers."""
from __future__ import annotations

import numpy as np

from nfrtool.geometry.raster import zbuffer


def _square(z: float, lo: float = 0.0, hi: float = 1.0):
    V = np.array([[lo, lo, z], [hi, lo, z], [hi, hi, z], [lo, hi, z]], float)
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def test_plane_covers_its_pixels_at_its_depth():
    V, F = _square(2.0)
    Z = zbuffer(V, F, origin=(-0.5, -0.5), pixel=0.1, shape=(20, 20))
    xs = -0.5 + (np.arange(20) + 0.5) * 0.1
    inside = (xs > 0) & (xs < 1)
    np.testing.assert_array_equal(np.isfinite(Z), inside[:, None] & inside[None, :])
    np.testing.assert_allclose(Z[np.isfinite(Z)], 2.0)


def test_frontmost_surface_wins_and_depth_range_leaves_out():
    V1, F1 = _square(1.0)
    V2, F2 = _square(3.0, 0.5, 1.0)
    V = np.vstack([V1, V2])
    F = np.vstack([F1, F2 + 4])
    Z = zbuffer(V, F, origin=(0.0, 0.0), pixel=0.1, shape=(10, 10))
    assert Z[8, 8] == 3.0 and Z[2, 2] == 1.0  # rows go up in y: (0.85, 0.85) sees the front square
    Z = zbuffer(V, F, origin=(0.0, 0.0), pixel=0.1, shape=(10, 10), depth_range=(0.0, 2.0))
    assert Z[8, 8] == 1.0
    Z = zbuffer(V, F, origin=(0.0, 0.0), pixel=0.1, shape=(10, 10), depth_range=(2.0, 4.0))
    assert np.isnan(Z[2, 2]) and Z[8, 8] == 3.0


def test_sloped_triangle_interpolates_depth():
    V = np.array([[0, 0, 0], [1, 0, 1], [0, 1, 2]], float)
    Z = zbuffer(V, np.array([[0, 1, 2]]), origin=(0.0, 0.0), pixel=0.25, shape=(4, 4))
    # pixel (row 0, col 0) centre (0.125, 0.125): z = x + 2 y
    assert abs(Z[0, 0] - 0.375) < 1e-12 and np.isnan(Z[3, 3])
    assert np.isnan(zbuffer(V, np.zeros((0, 3), int), (0, 0), 1.0, (2, 2))).all()


def test_small_triangles_rasterised_at_once_agree_with_the_loop():
    """A finely triangulated sloped patch (every triangle takes the vectorised path) gives the z-buffer
    its two big triangles give (the per-triangle loop), pixel for pixel."""
    n = 41
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    V = np.c_[x.ravel(), y.ravel(), 0.3 * x.ravel() + 0.5 * y.ravel()]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    fine = zbuffer(V, F, origin=(-0.1, -0.1), pixel=0.01, shape=(120, 120))
    Vb = np.array([[0, 0, 0], [1, 0, 0.3], [1, 1, 0.8], [0, 1, 0.5]], float)
    coarse = zbuffer(Vb, np.array([[0, 1, 2], [0, 2, 3]]), origin=(-0.1, -0.1), pixel=0.01, shape=(120, 120))
    np.testing.assert_array_equal(np.isfinite(fine), np.isfinite(coarse))
    np.testing.assert_allclose(fine[np.isfinite(fine)], coarse[np.isfinite(coarse)], atol=1e-9)
