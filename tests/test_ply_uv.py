"""PLY outputs keep UVs: per-vertex s/t without seams, per-face texcoord lists with seams."""
from __future__ import annotations

import numpy as np

from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh


def _quad_grid(n: int = 4):
    g = np.linspace(0.0, 1.0, n)
    X, Y = np.meshgrid(g, g)
    v = np.column_stack([X.ravel(), Y.ravel(), 0.1 * np.sin(3 * X.ravel())])
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    a = (j * n + i).ravel()
    f = np.concatenate([np.column_stack([a, a + 1, a + n + 1]), np.column_stack([a, a + n + 1, a + n])])
    return v, f.astype(np.int64)


def _read_ply_face_texcoords(path) -> np.ndarray:
    """(F, 6) per-corner UVs of a binary PLY written with ``property list uchar float texcoord``
    (parsed here, independently of nfrtool and trimesh)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    head = data[:end].decode().splitlines()
    nv = int(next(h for h in head if h.startswith("element vertex")).split()[-1])
    nf = int(next(h for h in head if h.startswith("element face")).split()[-1])
    vprops = [h for h in head[head.index(next(h for h in head if h.startswith("element vertex"))) + 1:]
              if h.startswith("property")]
    vprops = vprops[: len(vprops) - sum(1 for h in head if h.startswith("property list"))]
    assert "property list uchar float texcoord" in head
    rec = np.frombuffer(data[end + nv * 4 * len(vprops):], dtype=[("n", "u1"), ("idx", "<i4", (3,)),
                                                               ("m", "u1"), ("tc", "<f4", (6,))], count=nf)
    assert np.all(rec["n"] == 3) and np.all(rec["m"] == 6)
    return rec["tc"].astype(np.float64)


def test_ply_per_vertex_uvs_round_trip(tmp_path):
    v, f = _quad_grid()
    uv = v[:, :2] * [0.5, 0.25] + 0.1
    m = Mesh(v, f, uv, f.copy())
    write_mesh(tmp_path / "a.ply", m)
    assert b"property float s" in (tmp_path / "a.ply").read_bytes()[:400]
    back = read_mesh(tmp_path / "a.ply")
    np.testing.assert_allclose(back.vertices, v, atol=1e-6)
    assert np.array_equal(back.faces, f)
    assert back.uv is not None
    np.testing.assert_allclose(back.uv[back.face_uv], uv[f], atol=1e-6)


def test_ply_seam_uvs_written_per_corner(tmp_path):
    v, f = _quad_grid()
    # a seam: every corner gets its own UV (as an unwrapped OBJ with split texture vertices has)
    uv = np.random.default_rng(0).random((3 * len(f), 2))
    fuv = np.arange(3 * len(f)).reshape(-1, 3)
    write_mesh(tmp_path / "s.ply", Mesh(v, f, uv, fuv))
    np.testing.assert_allclose(_read_ply_face_texcoords(tmp_path / "s.ply"), uv[fuv].reshape(-1, 6), atol=1e-6)
    back = read_mesh(tmp_path / "s.ply")  # the same vertices (not split at the seams), faces and UVs
    np.testing.assert_allclose(back.vertices, v, atol=1e-6)
    assert np.array_equal(back.faces, f)


def test_ply_without_uvs_unchanged(tmp_path):
    v, f = _quad_grid()
    write_mesh(tmp_path / "n.ply", vertices=v, faces=f)
    data = (tmp_path / "n.ply").read_bytes()
    assert b"texcoord" not in data[:400] and b"property float s" not in data[:400]
    assert read_mesh(tmp_path / "n.ply").uv is None


def test_ply_seam_uvs_read_back(tmp_path):
    v, f = _quad_grid()
    uv = np.random.default_rng(1).random((3 * len(f), 2))
    fuv = np.arange(3 * len(f)).reshape(-1, 3)
    write_mesh(tmp_path / "s.ply", Mesh(v, f, uv, fuv))
    back = read_mesh(tmp_path / "s.ply")
    assert back.n_vertices == len(v) and np.array_equal(back.faces, f)
    np.testing.assert_allclose(back.uv[back.face_uv], uv[fuv], atol=1e-6)
    # and an OBJ with seams written as PLY and read back keeps every corner's UV
    write_mesh(tmp_path / "s.obj", Mesh(v, f, uv, fuv))
    obj = read_mesh(tmp_path / "s.obj")
    write_mesh(tmp_path / "s2.ply", obj)
    again = read_mesh(tmp_path / "s2.ply")
    np.testing.assert_allclose(again.uv[again.face_uv], obj.uv[obj.face_uv], atol=1e-6)
