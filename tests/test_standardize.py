"""Standardization: ICT head with interiors, wild meshes, sequences, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from nfrtool.core.errors import MeshError, UsageError
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.geometry.mesh import boundary_loops, face_centroids
from nfrtool.standardize.pipeline import standardize_mesh, standardize_sequence
from nfrtool.standardize.report import parse_axis
from nfrtool.standardize.template import ict_template

WILD = ["flamefitting_scan.obj", "coma_template.obj", "meshtalk_face_template.obj", "biwi_template_faceformer.ply",
        "mediapipe_canonical_face_model.obj", "walt_head.obj", "leeperrysmith_head.obj", "arkit_reference_neutral.obj"]
HIGH_STOP = 11248


@pytest.fixture(scope="module")
def tpl(facekit_dir):
    return ict_template(facekit_dir)


@pytest.fixture(scope="module")
def ict_mesh(facekit_dir):
    return read_mesh(facekit_dir / "FaceXModel" / "generic_neutral_mesh.obj")


@pytest.fixture(scope="module")
def ict_result(ict_mesh, tpl):
    return standardize_mesh(ict_mesh, tpl)


def _dist_to_outer(points, ict_vertices, ict_faces):
    outer = ict_faces[np.all(ict_faces < HIGH_STOP, axis=1)]
    samples = np.concatenate([ict_vertices[:HIGH_STOP], face_centroids(ict_vertices, outer)])
    return cKDTree(samples).query(points)[0]


def test_parse_axis():
    assert parse_axis("-z").tolist() == [0, 0, -1]
    assert parse_axis(None) is None
    with pytest.raises(UsageError, match="must be one of"):
        parse_axis("w")


def test_ict_head_to_outer_surface(ict_mesh, ict_result):
    out, rep = ict_result
    assert rep.units == "cm" and abs(rep.scale - 1) < 0.05
    assert len(boundary_loops(out.faces)) >= 3 and rep.n_cut_loops == 3
    assert np.all(rep.kept_vertices < HIGH_STOP)  # eyeballs, teeth, sockets, lashes gone
    d = _dist_to_outer(rep.to_user(out.vertices), ict_mesh.vertices, ict_mesh.faces)
    assert d.mean() < 0.2
    # the mapping is exact: output = transform(input[kept])
    assert np.allclose(rep.apply(ict_mesh.vertices), out.vertices)
    assert np.allclose(rep.to_user(out.vertices), ict_mesh.vertices[rep.kept_vertices], atol=1e-8)
    json.dumps(rep.as_dict())
    # centred template frame: nose tip towards +z, up +y
    tip = out.vertices[np.argmax(out.vertices[:, 2])]
    assert abs(tip[0]) < 1.0 and tip[2] > 5


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_ict_rotated_mm(ict_mesh, tpl, ict_result):
    R = Rotation.from_euler("xyz", [70, -130, 25], degrees=True).as_matrix()
    v = (ict_mesh.vertices @ R.T) * 10.0 + np.array([300.0, -120.0, 55.0])
    m = Mesh(v, ict_mesh.faces)
    out, rep = standardize_mesh(m, tpl)
    assert rep.units == "mm"
    assert len(boundary_loops(out.faces)) >= 3
    d = _dist_to_outer(rep.to_user(out.vertices) / 10.0, ict_mesh.vertices @ R.T + np.array([30.0, -12.0, 5.5]),
                       ict_mesh.faces)
    assert d.mean() < 0.2
    # the same place as the unrotated standardization
    ref = ict_result[0]
    assert cKDTree(ref.vertices).query(out.vertices)[0].mean() < 0.3


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
@pytest.mark.parametrize("name", WILD)
def test_wild(name, wild_dir, tpl):
    m = read_mesh(wild_dir / name)
    out, rep = standardize_mesh(m, tpl)
    size = float(np.max(np.ptp(out.vertices, axis=0)))
    bust = name == "leeperrysmith_head.obj"  # head + shoulders: found by the top-crop search
    assert 13 < size < (60 if bust else 40), rep.summary()
    assert rep.fit_error_cm < 1.0
    tip = out.vertices[np.argmax(out.vertices[:, 2])]  # nose tip in front, near the midline
    assert abs(tip[0]) < 1.5 and -6 < tip[1] < 6, tip
    # up +y: the template's eye openings are above its mouth; the output's too
    loops = boundary_loops(out.faces)
    assert rep.n_cut_loops == 3 and len(loops) >= 3, rep.summary()
    assert np.allclose(rep.apply(m.vertices), out.vertices)


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_sequence_shared_topology(ict_mesh, facekit_dir, tpl):
    expr = read_mesh(facekit_dir / "FaceXModel" / "jawOpen.obj")
    frames = np.stack([ict_mesh.vertices, expr.vertices, 0.5 * (ict_mesh.vertices + expr.vertices)])
    outs, rep = standardize_sequence(frames, faces=ict_mesh.faces, template=tpl)
    assert len(outs) == 3 and all(np.array_equal(o.faces, outs[0].faces) for o in outs)
    assert not np.allclose(outs[0].vertices, outs[1].vertices)
    assert np.allclose(outs[2].vertices, 0.5 * (outs[0].vertices + outs[1].vertices))


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_cut_mask_and_no_cut(wild_dir, tpl, tmp_path):
    m = read_mesh(wild_dir / "mediapipe_canonical_face_model.obj")
    out, rep = standardize_mesh(m, tpl, cut="none")
    assert rep.cut_faces == 0 and rep.n_vertices_out == m.n_vertices
    mask = tmp_path / "mask.txt"
    mask.write_text("0 1 2\n3\n")
    out2, rep2 = standardize_mesh(m, tpl, cut_mask=mask)
    assert rep2.cut_mask_vertices == 4 and not np.isin(rep2.kept_vertices, [0, 1, 2, 3]).any()


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_max_faces_keeps_mapping(wild_dir, tpl):
    m = read_mesh(wild_dir / "biwi_template_faceformer.ply")
    out, rep = standardize_mesh(m, tpl, max_faces=8000)
    assert rep.n_faces_out <= 8500 and rep.decimated_from == m.n_faces
    assert np.allclose(rep.apply(m.vertices), out.vertices)


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_cli(wild_dir, tmp_path, facekit_dir):
    from nfrtool.cli.standardize import standardize_cmd

    bad = tmp_path / "in" / "broken.obj"
    bad.parent.mkdir()
    bad.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    good = tmp_path / "in" / "arkit.obj"
    write_mesh(good, read_mesh(wild_dir / "arkit_reference_neutral.obj"))
    out = tmp_path / "out"
    r = CliRunner().invoke(standardize_cmd, [str(good), str(bad), "-o", str(out), "--facekit", str(facekit_dir),
                                             "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 1, r.output
    assert (out / "arkit.obj").exists() and not (out / "broken.obj").exists()
    err = [ln for ln in r.output.splitlines() if "broken.obj" in ln]
    assert len(err) == 1 and "error:" in err[0] and "out of range" in err[0]
    rep = json.loads((tmp_path / "r.json").read_text())  # several inputs: what was written, what failed
    assert [w["input"] for w in rep["written"]] == [str(good)] and [f["input"] for f in rep["failed"]] == [str(bad)]
    assert rep["reports"][0]["n_cut_loops"] == 3
    assert not list(out.glob(".*tmp*"))


def test_uvs_are_carried(ict_mesh, ict_result, tmp_path):
    """Standardized faces keep their input texture coordinates, corner by corner."""
    out, rep = ict_result
    assert ict_mesh.uv is not None and out.uv is not None and out.face_uv.shape == out.faces.shape
    fid = rep.kept_faces
    src_v, src_t = ict_mesh.faces[fid], ict_mesh.face_uv[fid]
    want = rep.kept_vertices[out.faces]
    for k in range(3):
        col = np.argmax(src_v == want[:, k:k + 1], axis=1)
        np.testing.assert_array_equal(out.face_uv[:, k], src_t[np.arange(len(fid)), col])
    write_mesh(tmp_path / "std.obj", out)
    back = read_mesh(tmp_path / "std.obj")
    np.testing.assert_allclose(back.uv[back.face_uv], out.uv[out.face_uv], atol=1e-6)


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_explicit_units_are_never_overridden_silently(facekit_dir):
    """Explicit --units are used as given: a cm head declared as mm (10x too small) is not silently
    rescaled but refused naming --units; a plausible one fitted far from scale 1 is warned about."""
    from nfrtool.standardize.pipeline import standardize_mesh
    from nfrtool.standardize.template import ict_template

    tpl = ict_template(facekit_dir)
    m = Mesh(tpl.vertices + tpl.offset, tpl.faces)
    _, ok = standardize_mesh(m, tpl, units="cm", quiet=True)
    assert abs(ok.scale - 1) < 0.05 and not any("--units" in w for w in ok.warnings)
    with pytest.raises(MeshError, match="in units mm") as exc:  # (the CLI says --units, cli_message)
        standardize_mesh(m, tpl, units="mm", quiet=True)
    from nfrtool.cli.base import cli_message

    assert "check --units (or --units auto)" in cli_message(str(exc.value))
    big = Mesh((tpl.vertices + tpl.offset) * 2.5, tpl.faces)  # a 2.5x head in cm: fitted, but said
    _, warned = standardize_mesh(big, tpl, units="cm", quiet=True)
    assert warned.scale < 0.5 and any("units are probably wrong" in w for w in warned.warnings)


def test_pose_confidence_margin_uses_the_best_rival():
    """Known answer with constructed candidates: the margin is over the best *other* orientation
    (the rival scoring closest), not over a worse one, nor over a near copy of the best pose."""
    from nfrtool.standardize.params import AlignParams
    from nfrtool.standardize.pose import _Pose, pose_confidence

    P = AlignParams()
    lo, hi = P.confidence_relief

    def rot(deg):
        return Rotation.from_euler("y", deg, degrees=True).as_matrix()

    best = _Pose(1.0, rot(0), np.zeros(3), relief=hi + 0.1, score=1.0)
    near_copy = _Pose(1.0, rot(10), np.zeros(3), relief=hi, score=1.01)  # the same orientation: no rival
    rival = _Pose(1.0, rot(180), np.zeros(3), relief=0.2, score=1.0 + 0.3 * P.confidence_margin)  # ambiguous
    third = _Pose(1.0, rot(90), np.zeros(3), relief=0.1, score=1.0 + 0.9 * P.confidence_margin)
    conf, other = pose_confidence(best, [third, best, near_copy, rival], P)
    assert other is rival and conf == pytest.approx(0.3, abs=1e-9)
    # the relief bounds it too: a weak relief halfway up its range gives 0.5 whatever the margin
    weak = _Pose(1.0, rot(0), np.zeros(3), relief=(lo + hi) / 2, score=1.0)
    assert pose_confidence(weak, [weak, third], P) == (pytest.approx(0.5), third)
    # no other orientation: the relief alone; a clear margin: 1
    assert pose_confidence(best, [best, near_copy], P) == (1.0, None)
    assert pose_confidence(best, [best, _Pose(1.0, rot(180), np.zeros(3), score=3.0)], P)[0] == 1.0


def test_cut_loop_placed_by_the_landmarks_only_where_the_template_misses():
    """An opening's template loop is moved onto the landmark corners when the two disagree by more than
    the opening's override share of its width, and left alone otherwise."""
    from nfrtool.standardize.cut import _landmark_loop
    from nfrtool.standardize.params import CUT
    from nfrtool.standardize.template import StdTemplate

    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    V = np.stack([2.0 * np.cos(t), -4.0 + 0.5 * np.sin(t), np.full_like(t, 5.0)], 1)  # a mouth loop, 4 cm wide
    lmk = np.full(68, -1)
    lmk[48], lmk[54] = 12, 0  # the loop's own corners (x = -2, +2)
    tpl = StdTemplate("t", V, np.zeros((0, 3), np.int64), np.ones(len(V), bool), {"mouth": np.arange(24)},
                      np.zeros(3), landmarks=lmk)
    L = np.full((68, 3), np.nan)
    L[48], L[54] = [-2.0, -3.9, 5.0], [2.0, -3.9, 5.0]  # 1 mm off: the template's placement stands
    assert _landmark_loop(tpl, "mouth", np.arange(24), V, L, CUT) is None
    L[48], L[54] = [-1.5, -5.0, 5.2], [2.5, -5.0, 5.2]  # 1.1 cm off (0.28 of the width): placed by them
    lp = _landmark_loop(tpl, "mouth", np.arange(24), V, L, CUT)
    ends = lp[[np.argmin(lp[:, 0]), np.argmax(lp[:, 0])]]
    assert np.allclose(ends, L[[48, 54]], atol=1e-9)
    assert _landmark_loop(tpl, "mouth", np.arange(24), V, None, CUT) is None
