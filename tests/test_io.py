"""Mesh and sequence IO: round trips, vertex order, UVs, sequences, units."""
from __future__ import annotations

import io as _io
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nfrtool.core.errors import MeshError, NfrError, UsageError
from nfrtool.core.paths import natural_key
from nfrtool.exchange.mesh import read_mesh, write_mesh
from nfrtool.exchange.sequence import output_paths, read_sequence, resolve_inputs
from nfrtool.exchange.units import guess_units, units_scale

QUAD_OBJ = """# two quads sharing an edge, with uvs and normals
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 0
v 2 1 0
v 9 9 9
vt 0 0
vt 0.5 0
vt 0.5 1
vt 0 1
vt 1 0
vt 1 1
vn 0 0 1
f 1/1/1 2/2/1 3/3/1 4/4/1
f 2/2/1 5/5/1 6/6/1 3/3/1
"""


def test_obj_quads_fan_triangulated_order_kept(tmp_path):
    p = tmp_path / "q.obj"
    p.write_text(QUAD_OBJ)
    m = read_mesh(p)
    assert m.vertices.shape == (7, 3) and m.vertices.dtype == np.float64
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    assert m.face_uv is not None and m.face_uv.shape == (4, 3)
    assert m.meta["validation"].unreferenced_vertices == 1  # vertex 9,9,9 kept, not dropped
    np.testing.assert_array_equal(m.vertices[6], [9, 9, 9])


def test_obj_roundtrip_keeps_uvs(tmp_path):
    p = tmp_path / "q.obj"
    p.write_text(QUAD_OBJ)
    m = read_mesh(p)
    moved = m.with_vertices(m.vertices + [0.5, 0, 0])
    write_mesh(tmp_path / "out.obj", moved)
    back = read_mesh(tmp_path / "out.obj")
    np.testing.assert_allclose(back.vertices, moved.vertices)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_allclose(back.uv[back.face_uv], m.uv[m.face_uv])


def test_negative_obj_indices(tmp_path):
    p = tmp_path / "n.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n")
    np.testing.assert_array_equal(read_mesh(p).faces, [[0, 1, 2]])


@pytest.mark.parametrize("suffix", [".ply", ".off", ".stl"])
def test_other_formats_via_trimesh(tmp_path, suffix):
    tm = trimesh.creation.icosphere(1)
    p = tmp_path / f"s{suffix}"
    tm.export(p)
    m = read_mesh(p)
    if suffix == ".stl":  # triangle soup: 3 vertices per face, not merged
        assert m.n_vertices == 3 * len(tm.faces)
    else:
        np.testing.assert_allclose(m.vertices, tm.vertices, atol=1e-5)
        np.testing.assert_array_equal(m.faces, tm.faces)


def test_ascii_ply_and_binary_ply_roundtrip(tmp_path):
    tm = trimesh.creation.icosphere(1)
    (tmp_path / "a.ply").write_bytes(trimesh.exchange.ply.export_ply(tm, encoding="ascii"))
    m = read_mesh(tmp_path / "a.ply")
    np.testing.assert_allclose(m.vertices, tm.vertices, atol=1e-6)
    write_mesh(tmp_path / "b.ply", m)
    b = read_mesh(tmp_path / "b.ply")
    np.testing.assert_allclose(b.vertices, m.vertices, atol=1e-6)
    np.testing.assert_array_equal(b.faces, m.faces)


def test_write_is_atomic_no_temp_left(tmp_path):
    write_mesh(tmp_path / "x.obj", vertices=np.eye(3), faces=np.array([[0, 1, 2]]))
    assert [p.name for p in tmp_path.iterdir()] == ["x.obj"]
    with pytest.raises(NfrError, match="non-finite"):
        write_mesh(tmp_path / "y.obj", vertices=np.full((3, 3), np.nan), faces=np.array([[0, 1, 2]]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.obj"]


def _tri(tmp_path, name, shift=0.0, extra_face=False):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float) + shift
    f = np.array([[0, 1, 2], [1, 3, 2]]) if not extra_face else np.array([[0, 1, 2], [1, 3, 2], [0, 3, 2]])
    write_mesh(tmp_path / name, vertices=v, faces=f)
    return tmp_path / name


def test_natural_sort_and_sequence_sources(tmp_path):
    for i in (10, 2, 1):
        _tri(tmp_path / "seq", f"f{i}.obj", shift=i)
    paths = resolve_inputs([str(tmp_path / "seq")])
    assert [p.name for p in paths] == ["f1.obj", "f2.obj", "f10.obj"]
    assert [p.name for p in resolve_inputs([str(tmp_path / "seq" / "f*.obj")])] == ["f1.obj", "f2.obj", "f10.obj"]
    lst = tmp_path / "list.txt"
    lst.write_text("seq/f10.obj\nseq/f1.obj\n")
    assert [p.name for p in resolve_inputs([str(lst)])] == ["f10.obj", "f1.obj"]
    stdin = _io.StringIO(f"{tmp_path}/seq/f2.obj\n\n")
    assert [p.name for p in resolve_inputs(["-"], stdin=stdin)] == ["f2.obj"]
    first, frames = read_sequence(paths)
    assert frames.shape == (3, 4, 3)
    np.testing.assert_allclose(frames[:, 0, 0], [1, 2, 10])
    assert sorted(natural_key(s) for s in ["a10", "a2"]) == [natural_key("a2"), natural_key("a10")]


def test_sequence_topology_mismatch_names_frame(tmp_path):
    _tri(tmp_path, "f1.obj")
    _tri(tmp_path, "f2.obj")
    _tri(tmp_path, "f3.obj", extra_face=True)
    with pytest.raises(MeshError, match="f3.obj.*topology differs"):
        read_sequence(resolve_inputs([str(tmp_path)]))


def test_resolve_errors(tmp_path):
    with pytest.raises(UsageError):
        resolve_inputs([str(tmp_path / "*.obj")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(UsageError):
        resolve_inputs([str(tmp_path / "empty")])


def test_output_paths_mirror_names(tmp_path):
    outs = output_paths([tmp_path / "a" / "x.ply", tmp_path / "a" / "y.obj"], tmp_path / "o", suffix=".obj")
    assert [p.name for p in outs] == ["x.obj", "y.obj"]
    clash = output_paths([tmp_path / "a" / "x.obj", tmp_path / "b" / "x.obj"], tmp_path / "o")
    assert [p.name for p in clash] == ["a_x.obj", "b_x.obj"]


@pytest.mark.parametrize("height,unit", [(0.22, "m"), (22.0, "cm"), (220.0, "mm"), (0.3, "m"), (310.0, "mm")])
def test_guess_units(height, unit):
    v = np.array([[0, 0, 0], [0.7 * height, height, 0.5 * height]])
    assert guess_units(v) == unit
    assert units_scale("auto", v)[1] == unit
    assert units_scale("mm", v) == (0.1, "mm")


def test_check_files_reports_every_bad_file(tmp_path):
    from nfrtool.exchange.sequence import check_files

    (tmp_path / "good.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "bin.obj").write_bytes(b"garbage\x00\x01")
    (tmp_path / "range.obj").write_text("v 0 0 0\nf 1 2 3\n")
    rows = check_files([tmp_path / "bin.obj", tmp_path / "good.obj", tmp_path / "range.obj"])
    assert [r["ok"] for r in rows] == [False, True, False]
    assert "binary" in rows[0]["problem"] and "out of range" in rows[2]["problem"]
    assert rows[1]["vertices"] == 3 and rows[1]["faces"] == 1


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs Linux /proc")
def test_check_writable_probes_folders_permission_bits_do_not_tell():
    """As root /proc looks writable to os.access, yet no file can be created there."""
    from nfrtool.exchange.sequence import check_writable

    with pytest.raises(NfrError, match="cannot write here"):
        check_writable([Path("/proc/x.obj")], kind="file")


def test_read_sequence_fast_path_matches_full_reader(tmp_path):
    """OBJ frames sharing the first frame's bytes outside the vertex block parse only that block: the same
    positions as the full reader; a frame with other faces, a NaN or a short vertex line still fails naming it."""
    import pytest

    from nfrtool.core.errors import MeshError
    from nfrtool.exchange.mesh import read_mesh, write_mesh
    from nfrtool.exchange.sequence import ObjLayout, read_sequence
    from nfrtool.faces.procedural import IDENTITIES, grid_face

    v, f = grid_face(IDENTITIES["ada"], n=12)
    rng = np.random.default_rng(0)
    paths = []
    for i in range(5):
        paths.append(write_mesh(tmp_path / f"f{i}.obj", vertices=v + 0.1 * rng.standard_normal(v.shape), faces=f))
    assert ObjLayout.of(paths[0], len(v)) is not None
    first, frames = read_sequence(paths)
    assert np.array_equal(frames, np.stack([read_mesh(p).vertices for p in paths]))
    text = paths[2].read_text().splitlines()
    k = next(i for i, ln in enumerate(text) if ln.startswith("v "))
    (tmp_path / "nan.obj").write_text("\n".join(text[:k] + ["v nan 0 0"] + text[k + 1:]) + "\n")
    (tmp_path / "short.obj").write_text("\n".join(text[:k] + ["v 1 2"] + text[k + 1:]) + "\n")
    write_mesh(tmp_path / "other.obj", vertices=v, faces=f[::-1])
    for bad, word in (("nan.obj", "NaN"), ("short.obj", "vertex"), ("other.obj", "topology")):
        with pytest.raises(MeshError, match=word) as e:
            read_sequence([paths[0], tmp_path / bad])
        assert bad in str(e.value.path)
