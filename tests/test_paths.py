"""Edge paths that follow a polyline (nfrtool.geometry.paths): known answers on a grid."""
from __future__ import annotations

import numpy as np

from nfrtool.geometry.paths import distance_to_polyline, path_along_line, straighten_path


def _grid(n=21):
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return V, np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def test_distance_to_polyline_known_answers():
    line = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    P = np.array([[0.5, 0.5, 0], [0.5, -0.2, 0], [2, 0.5, 0], [0.5, 0, 3]])
    d, side = distance_to_polyline(P, line)
    assert np.allclose(d, [0.5, 0.2, 1.0, 3.0])
    assert side[1] < 0  # below the first segment
    d2, _ = distance_to_polyline(P, line, dims=(0, 1))  # the image plane: depth ignored
    assert np.isclose(d2[3], 0.0)


def test_path_follows_the_line_between_its_ends():
    V, F = _grid()
    line = np.array([[-0.8, 0.3, 0], [0.8, 0.3, 0]])
    p = path_along_line(V, F, line, region=0.3, tolerance=0.05)
    assert np.allclose(V[p[0], :2], [-0.8, 0.3]) and np.allclose(V[p[-1], :2], [0.8, 0.3])
    assert np.allclose(V[p, 1], 0.3) and len(p) == 17  # straight along the grid row
    # a line whose depth is off still gives the front path in the image plane
    off = line + [0, 0, -0.5]
    assert np.array_equal(path_along_line(V, F, off, 0.3, 0.05, dims=(0, 1)), p)
    assert path_along_line(V, F, off, 0.3, 0.05) is None  # in 3-D nothing lies within the region


def test_straighten_removes_detours_through_one_triangle():
    F = np.array([[0, 1, 2], [1, 3, 2]])
    assert straighten_path(np.array([0, 2, 1, 3]), F).tolist() == [0, 1, 3]
    assert straighten_path(np.array([0, 1, 3]), F).tolist() == [0, 1, 3]
