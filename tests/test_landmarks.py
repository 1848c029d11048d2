"""nfrtool.standardize.landmarks: faces found on renders by MediaPipe's detector and 468-point
landmark model, lifted onto the surface (needs OpenGL and ai-edge-litert; the ICT cases need the
FaceKit from ../shared)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from nfrtool.faces.ict import LANDMARKS_68
from nfrtool.standardize import facefind as FF
from nfrtool.standardize import landmarks as L

pytestmark = pytest.mark.gl

#: our name -> Multi-PIE point (36/45 outer eye corners, 39/42 inner, 48/54 mouth, 30 nose tip, 8 chin)
ICT_PAIRS = {"eye_outer_right": 36, "eye_inner_right": 39, "eye_inner_left": 42, "eye_outer_left": 45,
             "mouth_right": 48, "mouth_left": 54, "nose_tip": 30, "chin": 8}


@pytest.fixture(scope="module")
def ict(facekit_dir):
    """ICT generic neutral (cm, +y up, +z front) without the eyelash, eye-occlusion and tear shells,
    which sit in front of the eye corners (README geometry #0-#8 kept: face, head, sockets, mouth, teeth, eyes)."""
    from nfrtool.exchange.mesh import read_mesh

    m = read_mesh(facekit_dir / "FaceXModel" / "generic_neutral_mesh.obj", check=False)
    keep = np.zeros(len(m.vertices), bool)
    keep[:24591] = True
    return m.vertices, m.faces[keep[m.faces].all(axis=1)]


def _axes_rotation(front, up) -> np.ndarray:
    f, u = np.asarray(front, float), np.asarray(up, float)
    return np.stack([np.cross(u, f), u, f], axis=1)  # columns: where x, y, z go


def _deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.asarray(a) @ np.asarray(b), -1, 1))))


@pytest.mark.facekit
def test_ict_known_answer(ict):
    """Rendered ICT neutral: the named landmarks land within 2 mm (mean) of ICT's own landmark vertices."""
    V, F = ict
    lm = L.detect_face_landmarks(V, F, name="ict")
    named = lm.named()
    d = np.array([np.linalg.norm(named[k][0] - V[LANDMARKS_68[i]]) for k, i in ICT_PAIRS.items()])
    assert d.mean() <= 0.2, f"mean landmark error {10 * d.mean():.2f} mm: {np.round(10 * d, 1)}"
    assert lm.source == "landmarks" and lm.points.shape == (468, 3) and lm.visible.sum() > 400
    assert 0.8 <= lm.score <= 1.0
    assert _deg(lm.front, [0, 0, 1]) < 10 and _deg(lm.up, [0, 1, 0]) < 10
    assert 0.8 < FF.estimate_scale_cm(lm) < 1.25 and FF.estimate_unit(lm) == "cm"
    # the 68-point view of the same result, and the rotation it implies
    p68 = lm.as_68()
    assert np.isfinite(p68).all(axis=1).sum() == len(L.MULTIPIE_68)
    np.testing.assert_allclose(p68[36], named["eye_outer_right"][0])
    R = lm.rotation()
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert _deg(R @ lm.front, [0, 0, 1]) < 1e-6


@pytest.mark.facekit
@pytest.mark.parametrize("axes", [((0, 0, 1), (1, 0, 0)), ((0, -1, 0), (0, 0, -1)), ((-1, 0, 0), (0, -1, 0))])
def test_pose_recovered_in_other_conventions(ict, axes):
    """The head turned so that its front/up go to other axes and scaled to metres: found again."""
    V, F = ict
    R = _axes_rotation(*axes)
    lm = L.detect_face_landmarks(0.01 * V @ R.T, F)
    assert _deg(lm.front, axes[0]) < 10 and _deg(lm.up, axes[1]) < 10
    assert FF.estimate_unit(lm) == "m"


def _sphere(n: int = 40):
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    V = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    m = 2 * n
    F = [[i * m + j, (i + 1) * m + j, i * m + (j + 1) % m] for i in range(n - 1) for j in range(m)]
    F += [[i * m + (j + 1) % m, (i + 1) * m + j, (i + 1) * m + (j + 1) % m] for i in range(n - 1) for j in range(m)]
    return 10 * V, np.array(F)


def _box():
    V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * [15, 20, 18]
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


@pytest.mark.parametrize("mesh", [_sphere, _box])
def test_refuses_non_faces(mesh):
    V, F = mesh()
    with pytest.raises(L.LandmarkError, match="no face detected"):
        L.detect_face_landmarks(V, F, name=mesh.__name__)


def test_missing_model_file_names_it(tmp_path):
    shutil.copy(L.MODEL_DIR / L.DETECTOR_FILE, tmp_path / L.DETECTOR_FILE)
    V, F = _box()
    with pytest.raises(L.LandmarkModelError, match=L.LANDMARK_FILE) as e:
        L.detect_face_landmarks(V, F, L.LandmarkParams(model_dir=str(tmp_path)))
    assert e.value.path == tmp_path / L.LANDMARK_FILE and "\n" not in str(e.value)


def test_corrupt_model_file_names_it(tmp_path):
    (tmp_path / L.DETECTOR_FILE).write_bytes(b"not a flatbuffer")
    shutil.copy(L.MODEL_DIR / L.LANDMARK_FILE, tmp_path / L.LANDMARK_FILE)
    V, F = _box()
    with pytest.raises(L.LandmarkModelError, match=L.DETECTOR_FILE) as e:
        L.detect_face_landmarks(V, F, L.LandmarkParams(model_dir=str(tmp_path)))
    assert "\n" not in str(e.value)


def test_landmark_init_puts_the_landmarks_on_the_template():
    """Known answer: landmarks that are the template's own, moved by a similarity, come back exactly."""
    rng = np.random.default_rng(0)
    tpl = rng.normal(size=(68, 3)) * 5
    R = _axes_rotation((0, -1, 0), (0, 0, 1))  # a Z-up face looking -y
    pts = np.full((68, 3), np.nan)
    idx = list(L.MULTIPIE_68.values())
    pts[idx] = (0.37 * tpl[idx]) @ R.T + [3.0, -2.0, 1.0]  # template -> mesh: R, scale 0.37, shift
    lm = L.FaceLandmarks(points=np.zeros((468, 3)), visible=np.ones(468, bool), score=0.9,
                         front=R @ [0, 0, 1.0], up=R @ [0, 1.0, 0])
    s, Rm, t = FF.landmark_init(lm, pts, tpl)
    np.testing.assert_allclose(Rm, R.T, atol=1e-12)
    assert s == pytest.approx(1 / 0.37)
    np.testing.assert_allclose(s * pts[idx] @ Rm.T + t, tpl[idx], atol=1e-9)
