"""Dense correspondence between meshes of different triangulations, and deformation transfer through it."""
from __future__ import annotations

import numpy as np
import pytest

from nfrtool.backends.transfer import transfer_frames
from nfrtool.faces.procedural import IDENTITIES, _height, delaunay_face, grid_face
from nfrtool.geometry.poisson import PoissonSolver
from nfrtool.geometry.proximity import closest_points
from nfrtool.rigfit.correspond import correspond, register


def uncentred(v: np.ndarray, params=IDENTITIES["ada"]) -> np.ndarray:
    """A procedural face moved back onto its analytic surface (the generators subtract the vertex
    mean, which differs between triangulations)."""
    from scipy.optimize import least_squares

    def r(o):
        w = v + o
        return w[:, 2] - _height(params, w[:, 0], w[:, 1])

    return v + least_squares(r, np.zeros(3)).x


def grid(n=40):
    v, f = grid_face(IDENTITIES["ada"], n=n)
    return uncentred(v), f


def dela(n_points=1500, seed=3):
    v, f = delaunay_face(IDENTITIES["ada"], n_points=n_points, seed=seed)
    return uncentred(v), f


def warp(v: np.ndarray) -> np.ndarray:
    """A smooth change of proportions (cm): wider jaw, longer nose, fuller cheeks, longer face."""
    x, y = v[:, 0] / 7.5, v[:, 1] / 11.0
    out = v.copy()
    out[:, 0] += 0.6 * x * np.clip(-y, 0, 1)
    out[:, 2] += 0.8 * np.exp(-(x / 0.15) ** 2 - (y / 0.2) ** 2)
    out[:, 1] *= 1.05
    return out


def unwarp(p: np.ndarray, rest: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Points of warp(rest surface) -> their pre-images on the rest surface (through barycentrics)."""
    c = closest_points(warp(rest), faces, p)
    return np.einsum("qk,qkd->qd", c.bary, rest[faces[c.triangle]])


@pytest.fixture(scope="module")
def pair():
    sv, sf = grid()  # 1832 vertices
    dv, df = dela()  # same surface, other triangles
    return sv, sf, warp(dv), df


@pytest.fixture(scope="module")
def pair_dc(pair):
    """``correspond`` of the pair, computed once for the tests that use it (deterministic: same inputs,
    same map; the map itself is checked in test_correspondence_through_a_change_of_proportions)."""
    sv, sf, tv, tf = pair
    return correspond(sv, sf, tv, tf)


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_retriangulated_self_correspondence():
    """A mesh against itself retriangulated: every target vertex maps onto itself (measured 0.28 mm
    median, 1.1 mm p95: the grid's staircase rims are pulled onto the other mesh's rims)."""
    sv, sf = grid()
    tv, tf = dela(seed=1)
    dc = correspond(sv, sf, tv, tf)
    err = np.linalg.norm(dc.vertex_map @ sv - tv, axis=1)
    assert np.median(err) < 0.06 and np.percentile(err, 95) < 0.22  # cm
    assert np.allclose(dc.rotation, np.eye(3), atol=2e-3)
    assert np.allclose(np.asarray(dc.face_map.sum(axis=1)).ravel(), 1.0)


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_correspondence_through_a_change_of_proportions(pair, pair_dc):
    """Warped and retriangulated target: the map lands on the true pre-images (measured median
    0.86 mm, p95 2.4 mm; closest points would be off by 2.1 mm median)."""
    sv, sf, tv, tf = pair
    dc = pair_dc
    truth = unwarp(tv, sv, sf)
    err = np.linalg.norm(dc.vertex_map @ sv - truth, axis=1)
    naive = np.linalg.norm(closest_points(sv, sf, tv).point - truth, axis=1)
    assert np.median(err) < 0.17 and np.percentile(err, 95) < 0.45
    assert np.median(err) < 0.6 * np.median(naive)
    Y, info = register(sv, sf, tv, tf)
    assert info["residual"] < 0.01  # the registered source lies on the target (cm)


def test_deformation_transfer_reproduces_a_known_deformation(pair, pair_dc):
    """An affine deformation of the source (stretch + shear) is reproduced on the target, which has
    other proportions and triangles (measured relative error 0.014)."""
    sv, sf, tv, tf = pair
    A = np.array([[1.08, 0.05, 0.0], [0.0, 0.95, 0.04], [0.02, 0.0, 1.03]])
    frames = np.stack([sv @ A.T, sv @ np.linalg.matrix_power(A, 2).T])
    dc = pair_dc
    out = transfer_frames(sv, frames, sf, dc, PoissonSolver(tv, tf), tv, progress=False)
    for k, M in enumerate((A, A @ A)):
        want = tv @ M.T
        want += out[k].mean(0) - want.mean(0)  # translation is the source's mean displacement
        rel = np.linalg.norm(out[k] - want, axis=1).sum() / np.linalg.norm(want - tv, axis=1).sum()
        assert rel < 0.03, rel


def test_edge_solver_reproduces_affine_maps():
    """The edge-form least squares: identity Jacobians give the rest mesh, a constant affine J its image."""
    from nfrtool.geometry.poisson import EdgeSolver

    tv, tf = dela(n_points=600, seed=2)
    es = EdgeSolver(tv, tf)
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.2]])
    X = es.solve(np.stack([np.broadcast_to(np.eye(3), (len(tf), 3, 3)), np.broadcast_to(A, (len(tf), 3, 3))]))
    assert np.abs(X[0] - (tv - tv.mean(0))).max() < 1e-6
    want = tv @ A.T
    assert np.abs(X[1] - (want - want.mean(0))).max() < 1e-6


def test_subspace_solve_matches_solving_every_frame(pair, pair_dc):
    """A long sequence solved in its own subspace gives the per-frame solve's result (measured 7e-5
    of the displacement at most, 10 solves instead of 120)."""
    from nfrtool.backends.transfer import TransferParams
    from nfrtool.geometry.poisson import EdgeSolver

    sv, sf, tv, tf = pair
    rng = np.random.default_rng(0)
    x, y = sv[:, 0], sv[:, 1]
    modes = [np.stack([0 * x, -0.4 * np.exp(-((y + 5) / 2) ** 2), 0 * x], 1),
             np.stack([0.3 * np.exp(-((x - 3) / 2) ** 2), 0 * x, 0 * x], 1),
             np.stack([0 * x, 0 * x, 0.3 * np.exp(-(x / 2) ** 2 - ((y - 4) / 2) ** 2)], 1)]
    frames = sv + np.einsum("nk,kvd->nvd", rng.random((120, 3)), np.stack(modes))
    dc = pair_dc
    es = EdgeSolver(tv, tf)
    t_all, t_sub = {}, {}
    X0 = transfer_frames(sv, frames, sf, dc, es, tv, progress=False, timings=t_all,
                         params=TransferParams(subspace_min_frames=10 ** 9))
    X1 = transfer_frames(sv, frames, sf, dc, es, tv, progress=False, timings=t_sub, params=TransferParams(subspace=True))
    rel = np.linalg.norm(X1 - X0, axis=2).sum(1) / np.linalg.norm(X0 - tv, axis=2).sum(1)
    assert rel.max() < 2e-4, rel.max()
    assert t_all["solves"] == 120 and t_sub["solves"] <= 20


def test_batched_solve_matches_per_frame(pair, pair_dc):
    """Frames solved in batches (right-hand sides built at once, back-substituted per frame) give each
    frame's own solve to rounding (measured 1e-14 cm; bound 1e-6 cm), in both solver forms."""
    from nfrtool.backends.transfer import TransferParams
    from nfrtool.geometry.poisson import EdgeSolver, PoissonSolver

    sv, sf, tv, tf = pair
    rng = np.random.default_rng(1)
    frames = sv + 0.2 * rng.standard_normal((40, 1, 3)) * np.exp(-(sv[None, :, :1] / 3) ** 2)
    for solver in (EdgeSolver(tv, tf), PoissonSolver(tv, tf)):
        one = transfer_frames(sv, frames, sf, pair_dc, solver, tv, batch=1, progress=False,
                              params=TransferParams(batch=1))
        many = transfer_frames(sv, frames, sf, pair_dc, solver, tv, batch=32, progress=False)
        assert np.abs(one - many).max() < 1e-6, np.abs(one - many).max()
