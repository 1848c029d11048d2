"""Sealed lips split along the landmarks' lip line (nfrtool.standardize.lips)."""
from __future__ import annotations

import numpy as np
import pytest

from nfrtool.exchange.mesh import Mesh
from nfrtool.geometry.mesh import boundary_loops, edge_stretch
from nfrtool.standardize.lips import lip_line, split_along_path, split_sealed_lips


def _grid(nx: int = 21, ny: int = 11, step: float = 0.25):
    """A flat (nx x ny) grid facing +z, centred on the origin (cm): a sealed 'mouth' on its middle row."""
    x, y = np.meshgrid((np.arange(nx) - nx // 2) * step, (np.arange(ny) - ny // 2) * step)
    V = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return V, F, idx


def _landmarks_on_row(V, idx, row: int, lo: int, hi: int) -> np.ndarray:
    """(68, 3) landmarks: mouth corners at columns lo/hi of ``row``, inner lip points between, NaN else."""
    L = np.full((68, 3), np.nan)
    L[48], L[54] = V[idx[row, lo]], V[idx[row, hi]]
    for k, (a, b) in enumerate(((61, 67), (62, 66), (63, 65))):
        col = lo + (k + 1) * (hi - lo) // 4
        L[a] = L[b] = V[idx[row, col]] + [0, 0.02, 0]  # a little off the edges: the path follows the line
    return L


def test_lip_line_needs_the_corners():
    L = np.full((68, 3), np.nan)
    assert lip_line(L) is None
    L[48], L[54] = [-2, 0, 0], [2, 0, 0]
    assert np.allclose(lip_line(L), [[-2, 0, 0], [2, 0, 0]])


def test_split_along_path_duplicates_the_inside_only():
    V, F, idx = _grid(5, 3)
    path = idx[1, :]
    below = V[F].mean(axis=1)[:, 1] < 0
    F2, dup = split_along_path(F, len(V), path, below)
    assert dup.tolist() == path[1:-1].tolist()
    assert F2.max() == len(V) + len(dup) - 1
    assert np.array_equal(F2[~below], F[~below])  # the upper side keeps the originals


def test_split_opens_a_slit_on_the_line():
    """Known answer: the grid's middle row between the corners becomes a slit, the corners stay shared."""
    V, F, idx = _grid()
    row, lo, hi = 5, 4, 16
    out, rep = split_sealed_lips(Mesh(V, F), np.eye(4), _landmarks_on_row(V, idx, row, lo, hi))
    assert rep["split"] and rep["path_edges"] == hi - lo and rep["added_vertices"] == hi - lo - 1
    n = len(V)
    assert len(out.vertices) == n + hi - lo - 1
    assert np.allclose(out.vertices[:n], V)  # the input's vertices keep their ids and positions
    assert np.allclose(out.vertices[n:], V[idx[row, lo + 1:hi]], atol=1e-3)  # the copies, a hair below
    slit = [lp for lp in boundary_loops(out.faces) if len(lp) < 2 * (hi - lo) + 1]
    assert len(slit) == 1 and len(slit[0]) == 2 * (hi - lo)
    # the copies belong to the triangles below the line, the originals to those above
    cen_y = out.vertices[out.faces].mean(axis=1)[:, 1]
    uses_copy = (out.faces >= n).any(axis=1)
    uses_inner = np.isin(out.faces, idx[row, lo + 1:hi]).any(axis=1)
    y_row = V[idx[row, 0], 1]
    assert uses_copy.any() and np.all(cen_y[uses_copy] < y_row) and np.all(cen_y[uses_inner] > y_row)


def test_no_split_without_surface_near_the_line():
    V, F, idx = _grid()
    L = _landmarks_on_row(V, idx, 5, 4, 16) + [0, 0, 5.0]  # the line floats 5 cm in front of the grid
    out, rep = split_sealed_lips(Mesh(V, F), np.eye(4), L)
    assert out is None and not rep["split"] and rep["reason"]


def _weld_mouth(V: np.ndarray, F: np.ndarray, centre: np.ndarray):
    """The ARKit face mesh with its mouth slit welded shut (each lower-rim vertex onto the upper-rim
    vertex at the nearest arc length): a game avatar's sealed mouth. Returns (vertices, faces)."""
    lp = np.asarray(min(boundary_loops(F), key=lambda lp: np.linalg.norm(V[lp].mean(0) - centre)))
    i0, i1 = int(np.argmin(V[lp, 0])), int(np.argmax(V[lp, 0]))
    a = np.roll(lp, -i0)
    k = (i1 - i0) % len(lp)
    c1, c2 = a[:k + 1], np.concatenate([a[k:], a[:1]])[::-1]
    if V[c1, 1].mean() < V[c2, 1].mean():
        c1, c2 = c2, c1

    def arc(c):
        d = np.r_[0, np.cumsum(np.linalg.norm(np.diff(V[c], axis=0), axis=1))]
        return d / d[-1]

    s1, s2 = arc(c1), arc(c2)
    to = np.arange(len(V))
    for j in range(1, len(c2) - 1):
        to[c2[j]] = c1[int(np.argmin(np.abs(s1 - s2[j])))]
    F2 = to[F]
    F2 = F2[(F2[:, 0] != F2[:, 1]) & (F2[:, 1] != F2[:, 2]) & (F2[:, 0] != F2[:, 2])]
    used = np.unique(F2)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    return V[used], remap[F2]


@pytest.mark.slow
@pytest.mark.facekit
def test_sealed_arkit_mouth_is_split_and_jaw_open_parts_the_lips(facekit_dir, wild_dir):
    """The ARKit face mesh with its lips welded shut: the rig's preparation splits them along the
    landmarks' lip line, and jawOpen then stretches no edge over 3x (measured: 0, worst 2.4x; without the
    split 30, worst 8.1x). Fails if the landmark step is skipped (no lip line, no split)."""
    from nfrtool.backends.rig import RigBackend
    from nfrtool.exchange.mesh import read_mesh
    from nfrtool.exchange.names import AU_NAMES
    from nfrtool.standardize.frame import prepare

    m = read_mesh(wild_dir / "arkit_reference_neutral.obj")
    V, F = _weld_mouth(m.vertices, m.faces, np.array([0.0, -0.04, 0.051]))
    sealed = Mesh(V, F)
    tp = prepare(sealed, True, "auto", facekit_dir, split_lips=True)
    split = tp.report["lips_split"]
    assert split["split"] and tp.summary()["lips_split"]
    assert tp.report["openings"]["mouth"] == "existing"  # the split mesh has a mouth of its own
    n_added = len(tp.user.vertices) - len(V)
    assert n_added == split["added_vertices"] >= 10
    assert np.allclose(tp.user.vertices[:len(V)], V)
    deltas = RigBackend(facekit_dir).target(tp.vertices, tp.faces).blendshapes()
    jaw = tp.to_user(tp.vertices + deltas[AU_NAMES.index("jawOpen")])
    assert edge_stretch(tp.user.vertices, jaw, tp.user.faces).count <= 2
    # a head with a mouth of its own is left as it is
    tp0 = prepare(m, True, "auto", facekit_dir, split_lips=True)
    assert "lips_split" not in tp0.report and len(tp0.user.vertices) == len(m.vertices)
