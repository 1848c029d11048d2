"""Augmentation: determinism and (neutral, expression) consistency."""
from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool.exchange.mesh import read_mesh
from nfrtool.faces.augment import Augmenter, augment_many
from nfrtool.geometry.operators import deformation_jacobians

pytestmark = pytest.mark.facekit


@pytest.fixture(scope="module")
def pair(facekit_dir):
    d = facekit_dir / "FaceXModel"
    n = read_mesh(d / "generic_neutral_mesh.obj")
    e = read_mesh(d / "jawOpen.obj")
    keep = np.all(n.faces < 11248, axis=1)
    f = n.faces[keep]
    c = n.vertices[:11248].mean(0)
    return n.vertices[:11248] - c, e.vertices[:11248] - c, f


def test_deterministic(pair):
    n, e, f = pair
    a = augment_many(np.stack([n, e]), f, 4, seed=3)
    b = augment_many(np.stack([n, e]), f, 4, seed=3)
    for x, y in zip(a, b):
        assert np.array_equal(x.faces, y.faces) and np.allclose(x.shapes, y.shapes) and x.params == y.params
    c = augment_many(np.stack([n, e]), f, 4, seed=4)
    assert any(len(x.kept_faces) != len(y.kept_faces) or not np.allclose(x.shapes[0].mean(0), y.shapes[0].mean(0))
               for x, y in zip(a, c))
    s1, s2 = Augmenter(7), Augmenter(7)
    assert np.allclose(s1(n, f).vertices, s2(n, f).vertices)


def test_pair_consistency(pair):
    n, e, f = pair
    aug = Augmenter(0, mask_prob=1.0, holes=(2, 3))
    for i in range(5):
        n2, e2, a = aug.pair(n, e, f, index=i)
        # the augmented faces are the kept input faces, renumbered onto the kept vertices
        assert np.array_equal(a.kept_vertices[a.faces], f[a.kept_faces])
        # both shapes got the same affine, computed independently here from the drawn parameters
        scale, shift = np.asarray(a.params["scale"]), np.asarray(a.params["shift"])
        centre = n[a.kept_vertices].mean(axis=0)
        np.testing.assert_allclose(n2, (n[a.kept_vertices] - centre) * scale + centre + shift, atol=1e-9)
        np.testing.assert_allclose(e2, (e[a.kept_vertices] - centre) * scale + centre + shift, atol=1e-9)
        assert not np.allclose(e2, n2)  # the expression survived the augmentation
        # same faces and the same affine on both: Jacobians = A J A^-1 of the originals
        A = np.diag(a.params["scale"])
        J0 = deformation_jacobians(n, f[a.kept_faces], e)
        J1 = deformation_jacobians(n2, a.faces, e2)
        M = A @ J0 @ np.linalg.inv(A)
        # in-plane parts agree; compare the action on the augmented rest edges
        edges = n2[a.faces[:, 1]] - n2[a.faces[:, 0]]
        assert np.allclose(np.einsum("fij,fj->fi", J1, edges), np.einsum("fij,fj->fi", M, edges), atol=1e-6)
        assert len(a.kept_faces) < len(f)
        assert np.array_equal(np.unique(f[a.kept_faces]), a.kept_vertices)


def test_cli(tmp_path, facekit_dir, pair):
    from nfrtool.cli.standardize import augment_cmd
    from nfrtool.exchange.mesh import write_mesh

    n, e, f = pair
    write_mesh(tmp_path / "n.obj", vertices=n, faces=f)
    r = CliRunner().invoke(augment_cmd, [str(tmp_path / "n.obj"), "-o", str(tmp_path / "o"), "-n", "3", "--seed", "0"])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "o").glob("n_aug*.obj"))) == 3
    r = CliRunner().invoke(augment_cmd, [str(tmp_path / "missing.obj"), "-o", str(tmp_path / "o2")])
    assert r.exit_code == 1 and "missing.obj" in r.output


def test_midpoint_subdivision_keeps_the_surface():
    from nfrtool.faces.augment import midpoint_subdivision
    from nfrtool.geometry.mesh import face_areas

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    W, sub = midpoint_subdivision(len(v), f)
    assert W.shape == (4 + 5, 4) and sub.shape == (8, 3)
    x = W @ v
    assert np.isclose(face_areas(x, sub).sum(), face_areas(v, f).sum())
    assert np.allclose(np.asarray(W.sum(1)).ravel(), 1.0)
    # the shared edge (1, 2) has one midpoint, used by both triangles' children
    m = np.flatnonzero(np.all(np.isclose(x, [0.5, 0.5, 0]), axis=1))
    assert len(m) == 1 and np.sum(sub == m[0]) == 6


@pytest.mark.slow  # > 10 s on 2 cores (quick tier: pytest -m 'not slow')
def test_retriangulate_carries_every_shape(pair):
    """A new triangulation of the same surface: face count near ratio x input, boundaries kept,
    each shape's new vertices the same barycentric combination of its input vertices, so the
    rig's deformation lives on exactly (jawOpen's Jacobians stay finite and follow)."""
    from nfrtool.faces.augment import retriangulate
    from nfrtool.geometry.mesh import boundary_loops, face_areas

    n, e, f = pair
    small = np.all(f < 3000, axis=1)  # a patch keeps the test quick
    used = np.unique(f[small])
    remap = np.full(len(n), -1)
    remap[used] = np.arange(len(used))
    nv, ev, fv = n[used], e[used], remap[f[small]]
    r = retriangulate(np.stack([nv, ev]), fv, ratio=1.7)
    assert abs(len(r.faces) / len(fv) - 1.7) < 0.1
    assert r.shapes.shape == (2, r.weights.shape[0], 3) and r.weights.shape[1] == len(nv)
    assert np.allclose(r.weights @ ev, r.shapes[1]) and np.allclose(r.weights @ nv, r.shapes[0])
    assert len(boundary_loops(r.faces)) == len(boundary_loops(fv))
    assert abs(face_areas(r.shapes[0], r.faces).sum() / face_areas(nv, fv).sum() - 1) < 0.01
    assert not np.array_equal(np.sort(r.faces, axis=1)[:10], np.sort(fv, axis=1)[:10])
    J = deformation_jacobians(r.shapes[0], r.faces, r.shapes[1])
    assert np.isfinite(J).all()
    r2 = retriangulate(np.stack([nv, ev]), fv, ratio=1.7)
    assert np.array_equal(r.faces, r2.faces)
    with pytest.raises(Exception, match="ratio"):
        retriangulate(nv, fv, ratio=5)
