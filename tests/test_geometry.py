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
