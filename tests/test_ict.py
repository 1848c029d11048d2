"""ICT FaceKit rig, templates and export (needs ../shared ICT data)."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.exchange.mesh import read_mesh, read_vertices
from nfrtool.exchange.names import AU_NAMES
from nfrtool.faces.ict import (
    LANDMARKS_68,
    REGIONS,
    ICTRig,
    export_shape,
    find_facekit,
    load_rig,
    make_template,
    template_landmarks,
)
from nfrtool.geometry.mesh import boundary_loops, validate_mesh


@pytest.fixture(scope="module")
def rig(facekit_dir) -> ICTRig:
    return load_rig(facekit_dir, progress=False)


@pytest.fixture(scope="module")
def low(rig):
    return make_template(rig, "low")


def test_find_facekit(facekit_dir, tmp_path):
    assert find_facekit(facekit_dir) == facekit_dir / "FaceXModel"
    assert find_facekit(facekit_dir / "FaceXModel") == facekit_dir / "FaceXModel"
    with pytest.raises(NfrError, match="not an ICT-FaceKit folder"):
        find_facekit(tmp_path)
    with pytest.raises(NfrError, match="no such folder"):
        find_facekit(tmp_path / "missing")


def test_regions_and_landmarks(facekit_dir):
    spans = sorted(REGIONS.values())
    assert spans[0][0] == 0 and spans[-1][1] == 26719
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))  # contiguous, no overlap
    assert REGIONS["face"] == (0, 9409) and REGIONS["head_and_neck"] == (9409, 11248)
    doc = json.loads((facekit_dir / "FaceXModel" / "vertex_indices.json").read_text())
    assert list(LANDMARKS_68) == doc["idx_to_landmark_verts"]
    assert all(REGIONS["face"][0] <= i < REGIONS["face"][1] for i in LANDMARKS_68)


def test_rig_shapes(rig):
    assert rig.neutral.shape == (26719, 3) and rig.neutral.dtype == np.float64
    assert rig.identity.shape == (100, 26719, 3) and rig.expression.shape == (53, 26719, 3)
    assert rig.faces.shape == (52220, 3) and rig.faces.dtype == np.int64
    assert rig.names == AU_NAMES
    assert rig.uv is not None and rig.face_uv.shape == rig.faces.shape


def test_identity017_reproduced(rig, facekit_dir):
    w = np.zeros(100)
    w[17] = 1
    ref = read_vertices(facekit_dir / "FaceXModel" / "identity017.obj")
    assert np.abs(rig.evaluate(w) - ref).max() < 1e-5


def test_expression_reproduced(rig, facekit_dir):
    j = AU_NAMES.index("jawOpen")
    w = np.zeros(53)
    w[j] = 1
    ref = read_vertices(facekit_dir / "FaceXModel" / "jawOpen.obj")
    assert np.abs(rig.evaluate(None, w) - ref).max() < 1e-5
    assert np.array_equal(rig.evaluate(), rig.neutral)


def test_faces_match_read_mesh(rig, facekit_dir):
    m = read_mesh(facekit_dir / "FaceXModel" / "generic_neutral_mesh.obj", check=False)
    assert np.array_equal(m.faces, rig.faces)


def test_evaluate_batched(rig):
    rng = np.random.default_rng(0)
    wi = rng.standard_normal((3, 100))
    we = rng.uniform(0, 1, (3, 53))
    out = rig.evaluate(wi, we)
    assert out.shape == (3, 26719, 3)
    for b in range(3):
        assert np.allclose(out[b], rig.evaluate(wi[b], we[b]), atol=1e-10)
    assert rig.evaluate(wi[0], we).shape == (3, 26719, 3)  # single identity broadcast
    with pytest.raises(UsageError):
        rig.evaluate(np.zeros(99))


def test_cached_load_fast(facekit_dir, rig):
    t = time.perf_counter()
    again = load_rig(facekit_dir, progress=False)
    dt = time.perf_counter() - t
    assert dt < 2.0, f"cached load took {dt:.2f} s"
    assert np.array_equal(again.identity, rig.identity)


def test_high_template(rig):
    h = make_template(rig, "high")
    assert h.vertex_ids.max() < REGIONS["head_and_neck"][1]
    assert h.n_vertices == 11248
    assert h.n_faces == int(np.all(rig.faces < 11248, axis=1).sum())
    loops = boundary_loops(h.faces)
    assert len(loops) >= 4  # neck + 2 eyes + mouth
    rep = validate_mesh(rig.neutral[h.vertex_ids], h.faces)
    assert rep.degenerate_faces == 0 and rep.zero_area_faces == 0 and rep.components == 1


def test_low_template(rig, low):
    assert 3400 <= low.n_vertices <= 4000, low.n_vertices
    assert 6600 <= low.n_faces <= 7500, low.n_faces
    assert np.all(np.diff(low.vertex_ids) > 0) and low.vertex_ids.max() < 11248  # vertex subset of the rig
    v = rig.neutral[low.vertex_ids]
    rep = validate_mesh(v, low.faces)
    assert rep.degenerate_faces == 0 and rep.zero_area_faces == 0 and rep.duplicate_faces == 0
    assert rep.non_manifold_edges == 0 and rep.unreferenced_vertices == 0 and rep.components == 1
    loops = boundary_loops(low.faces)
    assert len(loops) == len(boundary_loops(make_template(rig, "high").faces)) >= 3
    # orientation agrees with the high template: no folded faces
    assert low.meta.get("flipped_faces", 0) == 0
    assert len(template_landmarks(rig, low)) == 68


def test_low_template_deterministic(rig, low, tmp_path):
    again = make_template(rig, "low", cache_dir=False)
    assert np.array_equal(again.vertex_ids, low.vertex_ids) and np.array_equal(again.faces, low.faces)


def test_restricted_rig_is_sliced_full_rig(rig, low):
    small = rig.restrict(low)
    rng = np.random.default_rng(1)
    wi, we = rng.standard_normal(100), rng.uniform(0, 1, 53)
    # the same linear model: equal up to BLAS summation order
    assert np.abs(small.evaluate(wi, we) - rig.evaluate(wi, we)[low.vertex_ids]).max() < 1e-12
    assert small.faces.shape == low.faces.shape and small.n_vertices == low.n_vertices
    with pytest.raises(UsageError):
        small.restrict(low)


def test_export_cli(facekit_dir, tmp_path, rig, low):
    from nfrtool.cli.ict import ict_group

    out = tmp_path / "a.obj"
    res = CliRunner().invoke(ict_group, ["export", "--facekit", str(facekit_dir), "--template", "low",
                                         "--identity", "17", "--set", "jawOpen=0.8", "-o", str(out)])
    assert res.exit_code == 0, res.output
    m = read_mesh(out)
    assert m.n_vertices == low.n_vertices and m.n_faces == low.n_faces
    w = np.zeros(53)
    w[AU_NAMES.index("jawOpen")] = 0.8
    idw = np.zeros(100)
    idw[17] = 1
    assert np.abs(m.vertices - rig.restrict(low).evaluate(idw, w)).max() < 1e-5
    assert m.uv is not None
    bad = CliRunner().invoke(ict_group, ["export", "--facekit", str(facekit_dir), "--set", "jawOpn=1",
                                         "-o", str(tmp_path / "b.obj")])
    assert bad.exit_code == 2 and "jawOpn" in bad.output


def test_export_shape_random_identity(facekit_dir, tmp_path):
    a = export_shape(facekit_dir, tmp_path / "r1.ply", template="high", random_identity=3, progress=False)
    b = export_shape(facekit_dir, tmp_path / "r2.ply", template="high", random_identity=3, progress=False)
    assert np.array_equal(read_mesh(a).vertices, read_mesh(b).vertices)
