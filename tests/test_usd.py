"""USD export: UsdSkel BlendShapes read back and evaluated by pxr match the shapes; UVs, animation."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pxr", reason="usd-core not installed (pip install 'nfrtool[usd]')")

from nfrtool.exchange.mesh import Mesh  # noqa: E402
from nfrtool.exchange.names import ARKIT_SHAPE_NAMES, AU_INDEX, AU_NAMES, N_AU, shapes_for_names  # noqa: E402
from nfrtool.exchange.rigfile import write_rig_file
from nfrtool.exchange.usd import read_usd, write_usd  # noqa: E402
from nfrtool.faces.procedural import IDENTITIES, expression_offsets, grid_face  # noqa: E402


def _face():
    v, f = grid_face(IDENTITIES["bo"], n=22)
    uv = (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0)
    fu = f.copy()
    fu[v[f].mean(axis=1)[:, 0] > 0] += len(uv)  # a seam: USD keeps face-varying UVs as they are
    d = np.stack([expression_offsets(v, np.eye(N_AU)[i]) for i in range(N_AU)])
    return Mesh(v, f, np.concatenate([uv, uv * 0.5]), fu), d


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_usd_blendshapes_evaluate_like_the_shapes(tmp_path, suffix):
    m, d = _face()
    p = write_usd(tmp_path / f"face{suffix}", m, d, list(AU_NAMES), unit_m=0.01)
    c = read_usd(p)
    assert c.names == list(AU_NAMES) and c.up_axis == "Y" and c.meters_per_unit == pytest.approx(0.01)
    np.testing.assert_allclose(c.points, m.vertices, atol=1e-5)
    np.testing.assert_array_equal(c.faces, m.faces)
    # each shape, evaluated by UsdSkel at weight 1, is the shape (float32 in the file)
    np.testing.assert_allclose(c.points + c.deltas, m.vertices + d, atol=1e-5)
    np.testing.assert_allclose(c.uv, m.uv, atol=1e-7)
    np.testing.assert_array_equal(c.face_uv, m.face_uv)
    assert c.animation is None and not c.weights.any()


def test_usd_arkit_animation_at_recording_rate(tmp_path, capsys):
    m, d = _face()
    anim = np.random.default_rng(0).uniform(0, 1, (20, N_AU))
    p = write_rig_file(tmp_path / "take.usda", m, d, names="arkit", animation=anim, fps=60.0)
    assert "tongue" in capsys.readouterr().err
    c = read_usd(p)
    shapes, names = shapes_for_names(d, "arkit", warn_tongue=False)
    assert c.names == list(ARKIT_SHAPE_NAMES) and c.fps == 60.0
    np.testing.assert_allclose(c.points + c.deltas, m.vertices + shapes, atol=1e-5)
    assert not c.deltas[names.index("tongueOut")].any()
    assert c.animation.shape == (20, 52)
    jaw = AU_INDEX["jawOpen"]
    np.testing.assert_allclose(c.animation[:, names.index("jawOpen")], anim[:, jaw], atol=1e-6)
    brow = (anim[:, AU_INDEX["browInnerUp_L"]] + anim[:, AU_INDEX["browInnerUp_R"]]) / 2
    np.testing.assert_allclose(c.animation[:, names.index("browInnerUp")], brow, atol=1e-6)
    text = p.read_text()
    assert "def SkelAnimation" in text and "def BlendShape \"jawOpen\"" in text and "timeCodesPerSecond = 60" in text


def _pxr_read(path):
    """Read a written stage with pxr directly (not nfrtool's reader): stage metadata, the mesh's
    points, the animation's blend shape names and its weights per authored time code."""
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(path))
    mesh = next(UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    anim = next((UsdSkel.Animation(p) for p in stage.Traverse() if p.IsA(UsdSkel.Animation)), None)
    out = {"up": UsdGeom.GetStageUpAxis(stage), "mpu": UsdGeom.GetStageMetersPerUnit(stage),
           "tcps": stage.GetTimeCodesPerSecond(), "start": stage.GetStartTimeCode(), "end": stage.GetEndTimeCode(),
           "points": np.array(mesh.GetPointsAttr().Get(), np.float64), "times": [], "samples": None, "names": None}
    if anim is not None:
        attr = anim.GetBlendShapeWeightsAttr()
        out["names"] = list(anim.GetBlendShapesAttr().Get())
        out["times"] = list(attr.GetTimeSamples())
        out["samples"] = np.array([np.array(attr.Get(Usd.TimeCode(t)), np.float64) for t in out["times"]])
    return out


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_usd_time_codes_and_units_read_by_pxr(tmp_path, suffix):
    """Known answers read through pxr: frame i is authored at time code i (not i+1), at fps time
    codes per second; Y up; metersPerUnit = the unit given; the points are the mesh's."""
    m, d = _face()
    anim = np.zeros((6, N_AU))
    anim[:, AU_INDEX["jawOpen"]] = [0.0, 0.1, 0.3, 0.6, 0.8, 1.0]
    anim[2, AU_INDEX["eyeBlink_L"]] = 0.5
    p = write_usd(tmp_path / f"take{suffix}", m, d, list(AU_NAMES), animation=anim, fps=24.0, unit_m=0.001)
    r = _pxr_read(p)
    assert r["up"] == "Y" and r["mpu"] == pytest.approx(0.001) and r["tcps"] == 24.0
    assert r["times"] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0] and (r["start"], r["end"]) == (0.0, 5.0)
    assert r["names"] == list(AU_NAMES)
    np.testing.assert_allclose(r["samples"], anim, atol=1e-7)
    assert r["samples"][2, AU_INDEX["eyeBlink_L"]] == pytest.approx(0.5)
    np.testing.assert_allclose(r["points"], m.vertices, atol=1e-5)
    # no unit given: centimetres (0.01), no animation
    r = _pxr_read(write_usd(tmp_path / f"rig{suffix}", m, d, list(AU_NAMES)))
    assert r["mpu"] == pytest.approx(0.01) and r["times"] == []
