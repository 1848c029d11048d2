"""Large scans (issue 24, part 4): the proxy path of standardization (ambient occlusion and face landmarks
on a decimated copy, everything else on the whole mesh) finds the pose and cuts of the plain path, and
its ids map the full-resolution output back to the input. ``benchmarks/large_scan.py`` times the 1.5M case.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from nfrtool.exchange.mesh import Mesh, read_mesh
from nfrtool.geometry.align import apply_matrix
from nfrtool.geometry.mesh import unique_rows
from nfrtool.geometry.remesh import decimate_survivors
from nfrtool.standardize import pipeline
from nfrtool.standardize.pipeline import standardize_mesh
from nfrtool.standardize.template import ict_template

pytestmark = pytest.mark.facekit


def _subdivided(path, n_sub: int, noise: float = 2e-4) -> Mesh:
    import trimesh.remesh

    m = read_mesh(path)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    n0 = len(v)
    for _ in range(n_sub):
        v, f = trimesh.remesh.subdivide(v, f)
    v = np.array(v, np.float64)
    v[n0:] += np.random.default_rng(0).normal(0.0, noise * float(np.ptp(v, axis=0).max()), (len(v) - n0, 3))
    return Mesh(v, np.asarray(f, np.int64))


@pytest.fixture(scope="module")
def tpl(facekit_dir):
    return ict_template(facekit_dir)


def _angle_deg(R1, R2) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(np.asarray(R1).T @ np.asarray(R2)) - 1) / 2, -1, 1))))


def _check_ids(mesh: Mesh, out: Mesh, rep) -> None:
    """Every output vertex is its input vertex moved by the report's matrix; every output face is its
    input face (the same three input vertices)."""
    vid, fid = np.asarray(rep.kept_vertices), np.asarray(rep.kept_faces)
    assert len(vid) == out.n_vertices and len(fid) == out.n_faces
    np.testing.assert_allclose(out.vertices, apply_matrix(rep.M, mesh.vertices[vid]), atol=1e-9)
    np.testing.assert_array_equal(np.sort(vid[out.faces], axis=1), np.sort(mesh.faces[fid], axis=1))


def _compare(plain, prox, tol_deg=1.0, tol_cm=0.15, tol_scale=0.01) -> None:
    (_, a), (_, b) = plain, prox
    assert _angle_deg(a.rotation, b.rotation) < tol_deg
    assert abs(b.scale / a.scale - 1) < tol_scale
    # the same canonical frame: the input's points land within tol_cm of where the plain pose puts them
    assert np.linalg.norm(np.asarray(a.translation) - np.asarray(b.translation)) < tol_cm + 10 * abs(b.scale / a.scale - 1)
    assert a.openings == b.openings
    assert a.n_cut_loops == b.n_cut_loops
    assert abs(b.cut_faces - a.cut_faces) <= 0.1 * a.cut_faces
    assert abs(b.n_faces_out - a.n_faces_out) <= 0.02 * a.n_faces_out
    assert b.n_boundary_loops <= a.n_boundary_loops + 2  # no specks of hidden faces cut open


def test_decimate_survivors_keeps_input_ids(wild_dir):
    m = read_mesh(wild_dir / "leeperrysmith_head.obj")
    f = decimate_survivors(m.vertices, m.faces, 4000)
    assert 3500 <= len(f) <= 4500
    assert f.min() >= 0 and f.max() < m.n_vertices
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))


def test_unique_rows_is_numpys():
    rng = np.random.default_rng(3)
    for k in (2, 3):
        a = rng.integers(0, 40, (5000, k))
        u, inv, cnt = np.unique(a, axis=0, return_inverse=True, return_counts=True)
        u2, inv2, cnt2 = unique_rows(a, return_inverse=True, return_counts=True)
        np.testing.assert_array_equal(u, u2)
        np.testing.assert_array_equal(inv.reshape(-1), inv2)
        np.testing.assert_array_equal(cnt, cnt2)
    np.testing.assert_array_equal(unique_rows(rng.normal(size=(50, 2))).shape, (50, 2))  # floats: numpy's own


def test_proxy_path_quick(wild_dir, tpl):
    """A 70k-triangle head through the proxy path (forced, 20k-triangle proxy): the pose and cut of the
    plain path, exact ids, and the report says what the proxy was used for."""
    mesh = _subdivided(wild_dir / "leeperrysmith_head.obj", 1)
    assert mesh.n_faces <= pipeline.LARGE_FACES
    plain = standardize_mesh(mesh, tpl, quiet=True)  # up to LARGE_FACES: the plain path by default
    assert "proxy" not in plain[1].repair
    prox = standardize_mesh(mesh, tpl, quiet=True, proxy_faces=20_000)
    assert prox[1].repair["proxy"]["from_faces"] == mesh.n_faces
    assert prox[1].repair["proxy"]["faces"] <= 21_000
    _check_ids(mesh, *prox)
    _compare(plain, prox)


@pytest.mark.slow
def test_proxy_path_large(wild_dir, tpl, monkeypatch):
    """A 283k-triangle head: the default proxy path (LARGE_FACES lowered under it) against the plain path."""
    mesh = _subdivided(wild_dir / "leeperrysmith_head.obj", 2)
    assert 250_000 < mesh.n_faces < 300_000
    plain = standardize_mesh(mesh, tpl, quiet=True, proxy_faces=0)
    monkeypatch.setattr(pipeline, "LARGE_FACES", 200_000)
    prox = standardize_mesh(mesh, tpl, quiet=True)
    assert prox[1].repair["proxy"]["faces"] <= pipeline.PROXY_FACES * 1.05
    _check_ids(mesh, *prox)
    _compare(plain, prox)
