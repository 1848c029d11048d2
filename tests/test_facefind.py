"""nfrtool.standardize.facefind: standardization finds the face by its landmarks, says how sure it
is, and writes nothing when it is not (needs OpenGL, ai-edge-litert and the ICT FaceKit)."""
from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool.core.errors import MeshError
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.standardize import landmarks as L
from nfrtool.standardize.pipeline import standardize_mesh

pytestmark = [pytest.mark.gl, pytest.mark.facekit]


@pytest.fixture(scope="module")
def tpl(facekit_dir):
    from nfrtool.standardize.template import ict_template

    return ict_template(facekit_dir)


@pytest.fixture(scope="module")
def head(tpl):
    """The ICT face + head template in its own frame (cm, +z front, +y up)."""
    return Mesh(tpl.vertices + tpl.offset, tpl.faces)


def _turn(front, up) -> np.ndarray:
    """The rotation taking +z to ``front`` and +y to ``up``."""
    f, u = np.asarray(front, float), np.asarray(up, float)
    return np.stack([np.cross(u, f), u, f], axis=1)


def _deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.asarray(a) @ np.asarray(b), -1, 1))))


@pytest.mark.parametrize("front, up, k", [
    ((0, 0, 1), (0, 1, 0), 1.0),
    pytest.param((0, -1, 0), (0, 0, 1), 10.0, marks=pytest.mark.slow),   # a Z-up game avatar, in mm
    pytest.param((-1, 0, 0), (0, -1, 0), 0.01, marks=pytest.mark.slow),  # on its side, upside down, in m
])
def test_pose_and_units_from_the_landmarks(head, tpl, front, up, k):
    """Known answer: the template itself turned and scaled comes back to +z/+y at scale 1, found by
    its landmarks (the report says so), with a small landmark residual and full confidence."""
    R = _turn(front, up)
    m = Mesh(k * head.vertices @ R.T, head.faces)
    out, rep = standardize_mesh(m, tpl, quiet=True)
    assert rep.landmarks["source"] == "landmarks"  # fails if the landmark step is skipped
    Rf = np.asarray(rep.rotation) @ R
    assert _deg(Rf @ [0, 0, 1], [0, 0, 1]) < 5 and _deg(Rf @ [0, 1, 0], [0, 1, 0]) < 5
    assert abs(rep.scale * rep.units_factor * k - 1) < 0.05
    assert rep.landmarks["residual_cm"] < 0.5 and rep.confidence >= 0.9
    pts = np.array([p for p in rep.landmarks["points_68"] if p is not None])
    assert len(pts) == len(L.MULTIPIE_LINES_68)  # the 11 that find the pose, and the lid and lip lines


@pytest.mark.slow  # > 5 s on 2 cores
def test_landmarks_off_falls_back_to_the_search_and_says_so(head, tpl, monkeypatch):
    monkeypatch.setenv("NFRTOOL_LANDMARKS", "off")
    _, rep = standardize_mesh(head, tpl, quiet=True)
    assert rep.landmarks["source"] == "heuristic"
    assert "points_68" not in rep.landmarks


@pytest.mark.slow  # > 5 s on 2 cores
def test_given_axes_are_used_and_a_disagreeing_landmark_pose_is_said(head, tpl):
    """--front/--up upside down on an upright face: used as given, and the landmarks' disagreement
    is reported (not ignored)."""
    out, rep = standardize_mesh(head, tpl, front="+z", up="-y", quiet=True)
    assert rep.landmarks["source"] == "given axes" and rep.landmarks["agrees"] is False
    assert rep.landmarks["score"] > 0.8
    assert any("not as given" in w for w in rep.warnings)
    np.testing.assert_allclose(rep.landmarks["landmark_up"], [0, 1, 0], atol=0.2)
    assert _deg(np.asarray(rep.rotation) @ [0, -1, 0], [0, 1, 0]) < 20  # the given up is what it used


def test_uncertain_pose_is_refused_not_written(head, tpl, monkeypatch):
    """Below FaceFindParams.refuse_below nothing is written: the library raises asking for the axes (the
    CLI exits 1 with one line naming --front/--up)."""
    import nfrtool.standardize.facefind as FF
    from nfrtool.cli.base import cli_message
    from nfrtool.standardize.params import FaceFindParams

    monkeypatch.setattr(FF, "FACE_FIND", FaceFindParams(residual_full=0.0, residual_zero=0.01))  # no residual passes
    monkeypatch.setattr("nfrtool.standardize.pipeline.FACE_FIND", FF.FACE_FIND)
    with pytest.raises(MeshError, match="uncertain pose.*give its front/up axes") as exc:
        standardize_mesh(head, tpl, quiet=True)
    assert "--" not in str(exc.value) and cli_message(str(exc.value)).endswith("pass its --front/--up")


def test_missing_model_file_exits_3_naming_it(head, tmp_path, facekit_dir, monkeypatch):
    """A missing landmark model is a missing optional component (issue 25's contract: exit 3, checked
    before any work), named in one line; nothing written."""
    from nfrtool.cli.standardize import standardize_cmd
    from nfrtool.core.errors import EXIT_MISSING

    monkeypatch.setattr(L, "DETECTOR_FILE", "no_such_detector.tflite")
    p = tmp_path / "head.obj"
    write_mesh(p, head)
    r = CliRunner().invoke(standardize_cmd, [str(p), "-o", str(tmp_path / "out"), "--facekit", str(facekit_dir)])
    assert r.exit_code == EXIT_MISSING == 3
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert any("no_such_detector.tflite" in ln for ln in lines) and len(lines) == 1, r.output
    assert not (tmp_path / "out" / "head.obj").exists()


@pytest.mark.slow  # > 5 s on 2 cores
def test_report_carries_the_landmarks_and_the_sheet_draws_them(head, tpl, tmp_path, facekit_dir):
    from nfrtool.jobs.files import standardize_files

    p = tmp_path / "head.obj"
    write_mesh(p, head)
    res = standardize_files([p], tmp_path / "out", facekit=facekit_dir, sheet=tmp_path / "sheet.png")
    rep = res["reports"][0]
    assert rep["landmarks"]["source"] == "landmarks" and "residual_cm" in rep["landmarks"]
    # ICT's eye openings show between its lids: the eye landmarks are placed on them (a few mm)
    snapped = rep["landmarks"].get("snapped_to_openings") or {}
    assert set(snapped) == {"eye_right", "eye_left"} and all(0 < v < 0.6 for v in snapped.values()), snapped
    assert read_mesh(tmp_path / "out" / "head.obj").n_vertices > 0
    from PIL import Image

    img = np.asarray(Image.open(tmp_path / "sheet.png").convert("RGB")).astype(int)
    blue = (img[..., 2] > 200) & (img[..., 0] < 60) & (img[..., 1] < 110)
    assert blue.sum() > 50  # the landmarks drawn on the before/after views


def test_trusted_landmarks_need_a_sure_landmark_model():
    """Landmarks place geometry only when the landmark model's face flag reaches trust_flag."""
    from nfrtool.standardize.facefind import trusted_landmarks
    from nfrtool.standardize.params import FACE_FIND

    pts = [None] * 68
    pts[48], pts[54] = [-2.0, -4.0, 5.0], [2.0, -4.0, 5.0]
    sure = trusted_landmarks({"points_68": pts, "face_flag": 1.0})
    assert sure.shape == (68, 3) and np.allclose(sure[48], [-2, -4, 5]) and np.isnan(sure[0]).all()
    assert trusted_landmarks({"points_68": pts, "face_flag": FACE_FIND.trust_flag - 0.01}) is None
    assert trusted_landmarks({"points_68": pts}) is None and trusted_landmarks(None) is None


@pytest.mark.slow
def test_stylised_head_found_by_the_second_look(wild_dir, tpl):
    """The sloth dev head, which no axis view shows to the landmark model, is found by the second look
    (its eyeballs back in, other shadings) and its pose comes out right, turned onto its side in mm;
    its landmarks are not trusted to place geometry (face flag below trust_flag). Fails if the second
    look is skipped (refused: no face in any view)."""
    from nfrtool.standardize.facefind import trusted_landmarks

    m = read_mesh(wild_dir / "rigged" / "unity_sloth_neutral.obj")
    R = _turn((1, 0, 0), (0, 0, 1))  # face +x, up +z
    out, rep = standardize_mesh(Mesh(10 * m.vertices @ R.T, m.faces), tpl, quiet=True)
    assert rep.landmarks["source"] == "landmarks" and "retry" in rep.landmarks["timings_ms"]
    Rf = np.asarray(rep.rotation) @ R
    assert _deg(Rf @ [0, 0, 1], [0, 0, 1]) < 10 and _deg(Rf @ [0, 1, 0], [0, 1, 0]) < 10
    assert rep.confidence >= 0.5 and trusted_landmarks(rep.landmarks) is None


def _plate(hole=None, z: float = 0.0, xs=(-3.0, 3.0), ys=(-2.0, 2.0), step: float = 0.05):
    """A flat grid (cm) facing +z, with the triangles whose centroid ``hole(x, y)`` holds taken out."""
    gx = np.arange(xs[0], xs[1] + 1e-9, step)
    gy = np.arange(ys[0], ys[1] + 1e-9, step)
    X, Y = np.meshgrid(gx, gy)
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    n = len(gx)
    q = np.array([[i * n + j, i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j]
                  for i in range(len(gy) - 1) for j in range(n - 1)])
    F = np.vstack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    if hole is not None:
        c = V[F].mean(1)
        F = F[~hole(c[:, 0], c[:, 1])]
    return V, F


def _eye_points():
    """Multi-PIE 68 points (NaN but the eyes): a landmark model's left eye, corners 2 mm inside the
    opening and its lid line low (as on untextured renders); a right eye where the plate is closed."""
    P = np.full((68, 3), np.nan)
    P[42], P[45] = [0.5, -0.1, 0.0], [2.5, -0.1, 0.0]
    P[43], P[44], P[46], P[47] = [1.2, -0.1, 0], [1.8, -0.1, 0], [1.8, -0.3, 0], [1.2, -0.3, 0]
    P[36], P[39] = [-2.5, 0.0, 0.0], [-0.6, 0.0, 0.0]
    P[37:39] = [[-1.9, 0.2, 0], [-1.2, 0.2, 0]]
    P[40:42] = [[-1.2, -0.2, 0], [-1.9, -0.2, 0]]
    return P


def _ellipse(x, y):
    return ((x - 1.5) / 1.2) ** 2 + (y / 0.45) ** 2 < 1.0


def test_eye_landmarks_snap_onto_the_opening_the_surface_shows():
    """Eye corners go to the ends of the region seen through the opening, lid points to its upper and
    lower edges; an eye with no opening keeps the landmark model's points."""
    from nfrtool.standardize.facefind import snap_to_openings

    V, F = _plate(_ellipse)
    P0 = _eye_points()
    P, done = snap_to_openings(P0, V, F)
    assert set(done) == {"eye_left"} and abs(done["eye_left"] - 0.2) < 0.06
    np.testing.assert_allclose(P[42][:2], [0.3, 0.0], atol=0.08)
    np.testing.assert_allclose(P[45][:2], [2.7, 0.0], atol=0.08)
    rim = lambda x: 0.45 * np.sqrt(1 - ((x - 1.5) / 1.2) ** 2)  # noqa: E731
    for k, sign in ((43, 1), (44, 1), (46, -1), (47, -1)):
        assert abs(P[k][1] - sign * rim(P[k][0])) < 0.1, (k, P[k])
        assert abs(P[k][0] - P0[k][0]) < 0.05  # at its own place along the eye
    np.testing.assert_array_equal(P[36:42], P0[36:42])
    assert np.isnan(P[0]).all()


def test_overhanging_lid_is_the_margin_not_the_hole_rim():
    """A hole larger than what the lids leave open (ICT's template): the upper lid points go to the
    overhanging lid's edge, on the lid, not to the hole's rim behind it."""
    from nfrtool.standardize.facefind import snap_to_openings

    V1, F1 = _plate(_ellipse)
    V2, F2 = _plate(None, z=0.3, xs=(0.0, 3.0), ys=(0.2, 1.0))  # the upper lid in front of the hole
    V, F = np.vstack([V1, V2]), np.vstack([F1, F2 + len(V1)])
    P, done = snap_to_openings(_eye_points(), V, F)
    assert "eye_left" in done
    for k in (43, 44):
        assert abs(P[k][1] - 0.2) < 0.06 and abs(P[k][2] - 0.3) < 1e-6, P[k]
    for k in (46, 47):
        assert P[k][1] < -0.3 and abs(P[k][2]) < 1e-6


def test_closed_eyes_and_openings_off_the_eye_are_left_alone():
    from nfrtool.standardize.facefind import snap_to_openings

    P0 = _eye_points()
    V, F = _plate(None)
    P, done = snap_to_openings(P0, V, F)
    assert done == {} and np.array_equal(np.isnan(P), np.isnan(P0)) and np.allclose(P[36:48], P0[36:48])
    V, F = _plate(lambda x, y: (x - 1.5) ** 2 + (y + 1.5) ** 2 < 0.16)  # a hole below the eye
    assert snap_to_openings(P0, V, F)[1] == {}
