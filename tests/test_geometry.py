"""Geometry core against known answers: normals, Jacobians, Poisson round trip, gradcheck, transfer."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from nfrtool.core.errors import MeshError
from nfrtool.geometry.mesh import (
    boundary_loops,
    face_areas,
    face_centroids,
    face_normals,
    validate_mesh,
    vertex_areas,
    vertex_normals,
)
from nfrtool.geometry.operators import JacobianOperator, deformation_jacobians, gradient_operator
from nfrtool.geometry.poisson import PoissonSolver, ScreenedPoissonSolver, deformation_transfer


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(3)
    return np.asarray(m.vertices) * 10.0, np.asarray(m.faces, dtype=np.int64)


def _wobble(v, seed=0):
    rng = np.random.default_rng(seed)
    return v * [1.2, 0.9, 1.0] + 0.8 * np.sin(v / 3.0) + rng.normal(0, 0.05, v.shape)


def test_triangle_quantities():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0]], float)
    f = np.array([[0, 1, 2]])
    assert face_areas(v, f)[0] == pytest.approx(2.0)
    np.testing.assert_allclose(face_normals(v, f)[0], [0, 0, 1])
    np.testing.assert_allclose(face_centroids(v, f)[0], [2 / 3, 2 / 3, 0])
    np.testing.assert_allclose(vertex_normals(v, f), [[0, 0, 1]] * 3)


def test_sphere_normals_point_outwards(sphere):
    v, f = sphere
    n = vertex_normals(v, f)
    cos = np.sum(n * v / np.linalg.norm(v, axis=1, keepdims=True), axis=1)
    assert cos.min() > 0.99
    assert face_areas(v, f).sum() == pytest.approx(4 * np.pi * 100, rel=0.01)


def test_gradient_of_linear_function_is_exact(sphere):
    v, f = sphere
    G = gradient_operator(v, f)
    a = np.array([0.3, -1.2, 2.0])
    g = (G @ (v @ a)).reshape(-1, 3)
    n = face_normals(v, f)
    tangential = a - (n @ a)[:, None] * n  # in-plane projection of the true gradient
    np.testing.assert_allclose(g, tangential, atol=1e-10)


def test_jacobians_identity_and_rotation(sphere):
    v, f = sphere
    np.testing.assert_allclose(deformation_jacobians(v, f, v), np.broadcast_to(np.eye(3), (len(f), 3, 3)), atol=1e-12)
    R = Rotation.from_euler("xyz", [30, -50, 10], degrees=True).as_matrix()
    J = deformation_jacobians(v, f, v @ R.T + [1, 2, 3])
    np.testing.assert_allclose(J, np.broadcast_to(R, J.shape), atol=1e-10)
    J2 = deformation_jacobians(v, f, 2.5 * v)
    np.testing.assert_allclose(J2, np.broadcast_to(2.5 * np.eye(3), J2.shape), atol=1e-10)


def test_jacobians_batched_match_single(sphere):
    v, f = sphere
    d = np.stack([_wobble(v, 0), _wobble(v, 1)])
    op = JacobianOperator(v, f)
    np.testing.assert_allclose(op(d)[1], op(d[1]))


def test_poisson_roundtrip(sphere):
    v, f = sphere
    d = np.stack([_wobble(v, s) for s in range(4)])
    solver = PoissonSolver(v, f)
    X = solver.solve(deformation_jacobians(v, f, d))
    ref = d - d.mean(axis=1, keepdims=True)
    assert np.linalg.norm(X - ref) / np.linalg.norm(ref) < 1e-6
    np.testing.assert_allclose(X.mean(axis=1), 0, atol=1e-9)
    # in-plane (3x2) Jacobians give the same answer as the full 3x3
    J = deformation_jacobians(v, f, d[0])
    n = face_normals(v, f)
    P = np.eye(3) - n[:, :, None] * n[:, None, :]
    np.testing.assert_allclose(solver.solve(J @ P), X[0], atol=1e-8)


def test_poisson_open_mesh_and_two_components():
    a = trimesh.creation.icosphere(2)
    grid = trimesh.creation.box().subdivide().subdivide()
    v = np.concatenate([a.vertices, grid.vertices + [5, 0, 0]])
    f = np.concatenate([a.faces, grid.faces + len(a.vertices)])
    d = v * [1.1, 1.0, 0.9] + 0.05 * np.sin(3 * v)
    X = PoissonSolver(v, f).solve(deformation_jacobians(v, f, d))
    # each component's shape is recovered (relative positions within a component)
    for sl in (slice(0, len(a.vertices)), slice(len(a.vertices), None)):
        ref = d[sl] - d[sl].mean(0)
        np.testing.assert_allclose(X[sl] - X[sl].mean(0), ref, atol=1e-8)


def test_vertex_areas_sum_to_surface(sphere):
    v, f = sphere
    va = vertex_areas(v, f)
    assert va.shape == (len(v),) and (va > 0).all()
    np.testing.assert_allclose(va.sum(), face_areas(v, f).sum(), rtol=1e-12)


def test_screened_poisson_holds_still_what_is_weighted(sphere):
    """A deformation that leaves the weighted (lower) cap still is recovered exactly from its
    Jacobian changes, translation included (the zero-mean solve loses it); no change -> no motion."""
    v, f = sphere
    cap = v[:, 2] < -5.0
    bump = np.where(cap[:, None], 0.0, 1.0) * (v[:, 2:3] + 5.0).clip(0) ** 2 * [0.01, 0.02, 0.03]
    d = v + bump
    J0 = deformation_jacobians(v, f, v)
    dJ = deformation_jacobians(v, f, d) - J0
    poisson = PoissonSolver(v, f)
    screen = poisson.screened(np.where(cap, 1.0, 0.0) * vertex_areas(v, f))
    assert isinstance(screen, ScreenedPoissonSolver)
    D = screen.solve(dJ)
    np.testing.assert_allclose(D, bump, atol=1e-3 * np.abs(bump).max())  # the tiny floor
    np.testing.assert_allclose(screen.solve(np.stack([dJ, 0 * dJ]))[1], 0.0, atol=1e-12)
    zero_mean = poisson.solve(J0 + dJ) - poisson.solve(J0)
    assert np.abs(zero_mean[cap]).max() > 0.1 * np.abs(bump).max()  # the paper's solve moves the cap


def test_screened_poisson_rejects_bad_weights(sphere):
    v, f = sphere
    poisson = PoissonSolver(v, f)
    for w in (np.ones(3), -np.ones(len(v)), np.full(len(v), np.nan)):
        with pytest.raises(ValueError):
            poisson.screened(w)


def test_torch_gradcheck():
    m = trimesh.creation.icosphere(1)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    solver = PoissonSolver(v, f)
    J = torch.tensor(deformation_jacobians(v, f, _wobble(v)), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(solver.torch_solve, (J,), eps=1e-6, atol=1e-6)
    Jb = J.detach()[None].repeat(2, 1, 1, 1).requires_grad_()
    assert torch.autograd.gradcheck(solver.torch_solve, (Jb,), eps=1e-6, atol=1e-6)
    out = solver.torch_solve(J.float())
    assert out.dtype == torch.float32 and out.shape == (len(v), 3)


def test_deformation_transfer_same_mesh_reproduces(sphere):
    v, f = sphere
    d = _wobble(v)
    np.testing.assert_allclose(deformation_transfer(v, f, d, v), d, atol=1e-8)


def test_deformation_transfer_with_correspondence(sphere):
    v, f = sphere
    # target = same surface, vertex order permuted: the transfer must follow the permutation
    perm = np.random.default_rng(3).permutation(len(v))
    inv = np.argsort(perm)
    tv, tf = v[perm], inv[f]
    d = v + 0.3 * np.sin(v / 4.0)
    out = deformation_transfer(v, f, d, tv, tf, correspondence=perm)
    np.testing.assert_allclose(out, d[perm], atol=0.05)
    # translation is not drifting: mean displacement kept
    np.testing.assert_allclose(out.mean(0), d.mean(0), atol=1e-8)


def test_validate_mesh_counts_and_errors():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [5, 5, 5]], float)
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4], [2, 2, 3]])
    rep = validate_mesh(v, f)
    assert rep.non_manifold_edges == 1 and rep.degenerate_faces == 1 and rep.unreferenced_vertices == 1
    assert rep.warnings
    with pytest.raises(MeshError, match="NaN"):
        validate_mesh(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(MeshError, match="out of range"):
        validate_mesh(v, np.array([[0, 1, 9]]))
    with pytest.raises(MeshError, match="no faces"):
        validate_mesh(v, np.zeros((0, 3), int))
    with pytest.raises(MeshError, match="zero area"):
        validate_mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]))


def test_boundary_loops_of_open_cylinder():
    m = trimesh.creation.cylinder(radius=1, height=2, sections=16)
    keep = np.abs(m.face_normals[:, 2]) < 0.5  # drop the caps
    loops = boundary_loops(np.asarray(m.faces)[keep])
    assert sorted(len(lp) for lp in loops) == [16, 16]


def test_similarity_transform_recovers_known_motion():
    from scipy.spatial.transform import Rotation

    from nfrtool.geometry.align import rigid_fit_batched, similarity_transform

    rng = np.random.default_rng(3)
    P = rng.normal(size=(50, 3))
    R = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    Q = 1.7 * P @ R.T + np.array([1.0, -2.0, 0.5])
    s, R2, t = similarity_transform(P, Q)
    assert abs(s - 1.7) < 1e-9 and np.allclose(R2, R) and np.allclose(t, [1.0, -2.0, 0.5])
    s1, _, _ = similarity_transform(P, Q, scale=False)
    assert s1 == 1.0
    assert similarity_transform(P, Q, scale_range=(0.5, 1.2))[0] == 1.2
    moved = np.stack([P @ R.T + 3.0, P])
    assert np.allclose(rigid_fit_batched(P, moved), moved, atol=1e-9)


def test_matrix_map_round_trip_is_identity():
    """The one user <-> canonical map: user -> canonical -> user is the identity (1e-12), through the
    functions and through StandardizeReport and CanonicalFrame, which use them."""
    from nfrtool.exchange.mesh import Mesh
    from nfrtool.geometry.align import apply_matrix, apply_matrix_inverse, similarity_matrix
    from nfrtool.standardize.frame import CanonicalFrame
    from nfrtool.standardize.report import StandardizeReport

    rng = np.random.default_rng(5)
    R = Rotation.from_euler("xyz", [30, -70, 115], degrees=True).as_matrix()
    M = similarity_matrix(2.54 * 0.8, R, [3.0, -1.5, 0.25])
    P = rng.normal(size=(3, 40, 3)) * 10
    np.testing.assert_allclose(apply_matrix(M, P), 2.032 * P @ R.T + [3.0, -1.5, 0.25], atol=1e-12)
    np.testing.assert_allclose(apply_matrix_inverse(M, apply_matrix(M, P)), P, atol=1e-12)
    np.testing.assert_allclose(apply_matrix(M, apply_matrix_inverse(M, P)), P, atol=1e-12)
    rep = StandardizeReport(matrix=M.tolist(), n_vertices_in=40, kept_vertices=np.arange(40))
    np.testing.assert_allclose(rep.to_user(rep.apply(P)), P, atol=1e-12)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    frame = CanonicalFrame(Mesh(P[0], f), apply_matrix(M, P[0]), f, np.arange(40), M)
    np.testing.assert_allclose(frame.to_user(frame.to_canonical(P)), P, atol=1e-12)


def _moving_grid(n=8, frames=4, seed=0):
    """A regular grid template (n x n vertices, 1 cm apart) posed in ``frames`` frames by a smooth motion."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    q = np.arange(n * n).reshape(n, n)
    a, b, c, d = q[:-1, :-1].ravel(), q[:-1, 1:].ravel(), q[1:, :-1].ravel(), q[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    rng = np.random.default_rng(seed)
    posed = np.stack([v + 0.3 * np.sin(v[:, [1, 2, 0]] * rng.uniform(0.2, 0.6) + rng.uniform(0, 3, 3))
                      for _ in range(frames)])
    return posed, f


@pytest.mark.parametrize("method", ["exact", "fast"])
def test_embed_trajectories_recovers_known_barycentric_coordinates(method):
    """Points riding on known template triangles at known barycentric coordinates (one corner
    dominant, so the fast method's nearest vertex is a corner) are recovered exactly, at distance 0."""
    from nfrtool.geometry.proximity import boundary_edge_mask, embed_trajectories

    posed, f = _moving_grid()
    rng = np.random.default_rng(1)
    tri = rng.integers(len(f), size=60)
    bary = rng.dirichlet([1.0, 1.0, 1.0], size=60) * 0.3
    bary[np.arange(60), rng.integers(3, size=60)] += 0.7
    frames = np.einsum("vk,nvkd->nvd", bary, posed[:, f[tri]])
    c = embed_trajectories(frames, posed, f, boundary_edge_mask(f), method=method)
    np.testing.assert_array_equal(c.triangle, tri)
    np.testing.assert_allclose(c.bary, bary, atol=1e-9)
    assert c.distance.max() < 1e-9


def test_embed_trajectories_methods_agree_inside_and_reject_unknown():
    """Exact and fast agree where a trajectory projects inside a triangle; one frame is plain closest
    points; an unknown method is refused."""
    from nfrtool.geometry.proximity import closest_points, embed_trajectories

    posed, f = _moving_grid(frames=1, seed=2)
    flat = posed[0].copy()
    flat[:, 2] = 0.0
    rng = np.random.default_rng(3)
    tri = rng.integers(len(f), size=40)
    bary = rng.dirichlet([1.0, 1.0, 1.0], size=40) * 0.3
    bary[np.arange(40), rng.integers(3, size=40)] += 0.7
    pts = np.einsum("vk,vkd->vd", bary, flat[f[tri]]) + [0.0, 0.0, 0.2]  # 2 mm above a flat grid
    ex = embed_trajectories(pts[None], flat[None], f, method="exact")
    fa = embed_trajectories(pts[None], flat[None], f, method="fast")
    cp = closest_points(flat, f, pts)
    np.testing.assert_array_equal(ex.triangle, tri)
    np.testing.assert_array_equal(fa.triangle, tri)
    np.testing.assert_allclose(fa.bary, ex.bary, atol=1e-12)
    np.testing.assert_allclose(ex.distance, 0.2, atol=1e-12)
    np.testing.assert_allclose(fa.distance, 0.2, atol=1e-12)
    np.testing.assert_array_equal(cp.triangle, ex.triangle)
    with pytest.raises(ValueError, match="method"):
        embed_trajectories(pts[None], flat[None], f, method="closest")
