"""Evaluation: known answers for the metrics and the bounded least-squares baseline."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nfrtool.core.errors import UsageError
from nfrtool.nn.evaluate import (
    METHODS,
    NEUTRAL,
    bounded_ls_inverse_rig,
    error_stats,
    evaluate,
    evaluate_predictions,
    markdown_table,
    vertex_errors_mm,
)

torch.set_num_threads(1)


def test_ground_truth_as_prediction_is_zero():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(3, 50, 3))
    r = evaluate_predictions(gt, {"Ours (NFR)": gt + np.array([1.0, -2.0, 3.0])},  # translation is removed
                             rng.uniform(size=(3, 53)), None)
    assert r["Ours (NFR)"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert r["Ours (NFR)"]["p90"] == pytest.approx(0.0, abs=1e-12)


def test_error_units_and_stats():
    gt = np.zeros((1, 4, 3))
    pred = gt.copy()
    pred[0, :, 0] = [0.1, -0.1, 0.1, -0.1]  # 1 mm each, zero mean
    e = vertex_errors_mm(pred, gt)
    assert np.allclose(e, 1.0)
    s = error_stats(np.arange(1, 11))
    assert s["mean"] == 5.5 and s["median"] == 5.5 and s["p90"] == pytest.approx(9.1)
    table = markdown_table({"X": {**s, "au_mae": 0.5}})
    assert "| Method | Mean (mm) | Median (mm) | 90% (mm) | AU MAE |" in table and "| X | 5.500 ±" in table


def test_area_weighted_mean_does_not_depend_on_vertex_density():
    """Two samplings of one error field over a unit strip: 3 vertices crowd the left end, which
    doubles the plain mean; weighted by each vertex's share of the length, both agree."""
    def field(x):
        return 1.0 + (x < 0.2)  # 2 mm on the left fifth, 1 mm elsewhere
    even = np.linspace(0.05, 0.95, 10)
    crowded = np.r_[np.linspace(0.01, 0.15, 30), np.linspace(0.25, 0.95, 8)]  # cells split at 0.2
    share = lambda x: np.diff(np.r_[0.0, (x[1:] + x[:-1]) / 2, 1.0])  # noqa: E731  (length per vertex)
    a, b = (error_stats(field(x)[None], share(x)) for x in (even, crowded))
    assert b["mean"] > 1.4 * a["mean"]
    assert a["mean_area"] == pytest.approx(1.2) and b["mean_area"] == pytest.approx(1.2)
    table = markdown_table({"X": a})
    assert "Area-weighted mean (mm) |" in table and "| 1.200 |" in table
    with pytest.raises(UsageError):
        error_stats(np.ones((1, 4)), np.ones(3))


def test_bounded_ls_recovers_aus_on_rig_output(facekit_dir):
    from nfrtool.faces.ict import load_template_rig

    rig = load_template_rig(facekit_dir, "low", progress=False)
    rng = np.random.default_rng(1)
    ident = rng.normal(size=(2, 100))
    aus = np.zeros((2, 53))
    aus[:, rng.choice(53, 10, replace=False)] = rng.uniform(0, 1, size=(2, 10))
    aus[0, 3] = 1.0  # on the bound
    target = rig.evaluate(ident, aus)
    w = bounded_ls_inverse_rig(rig.expression, rig.evaluate(ident), target)
    assert np.abs(w - aus).max() < 1e-6
    assert vertex_errors_mm(rig.evaluate(ident, w), target).max() < 1e-5


@pytest.mark.slow  # > 10 s on 2 cores (quick tier: pytest -m 'not slow')
def test_evaluate_end_to_end(tmp_path, facekit_dir, arkit_csv):
    from nfrtool.nn.checkpoint import save_checkpoint
    from nfrtool.nn.data import build_dataset
    from nfrtool.nn.model import NFR, preset

    build_dataset(facekit_dir, tmp_path / "d", [arkit_csv], n_random_ids=3, n_random_aus=2, n_real_ids=1,
                  n_real_frames=10, seed=0)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "m.pt", NFR(preset("tiny", use_image=False, k_eig=16)))
    r = evaluate(tmp_path / "m.pt", tmp_path / "d", split="test", max_samples=3, progress=False)
    assert r["n_frames"] == 3 and list(r["results"]) == [NEUTRAL, *METHODS]
    assert r["results"][METHODS[0]]["mean"] < 1e-4 and r["results"][METHODS[0]]["au_mae"] < 1e-6
    for m in METHODS[1:]:
        assert np.isfinite(r["results"][m]["mean"]) and r["results"][m]["mean"] > 0
    json.dumps(r)
    assert "Ours (NFR)" in r["table"]
    k = evaluate(tmp_path / "m.pt", tmp_path / "d", split="test", max_samples=3, progress=False, keep_predictions=True)
    assert k["ground_truth"].shape == k["predictions"][NEUTRAL].shape == (3, len(k["vertex_ids"]), 3)
    err = vertex_errors_mm(k["predictions"][METHODS[2]], k["ground_truth"])
    assert np.isclose(err.mean(), k["results"][METHODS[2]]["mean"])  # the table's figure, from what is kept


def test_heatmap_sheet(tmp_path):
    """The error sheet: one row (front + side) per picked frame, a real PNG."""
    from PIL import Image

    from nfrtool.faces.procedural import IDENTITIES, delaunay_face
    from nfrtool.nn.evaluate import _heatmap_sheet

    v, f = delaunay_face(IDENTITIES["bo"])
    gt = np.stack([v, v + 0.1])
    pred = gt + np.array([0.05, 0, 0])
    p = _heatmap_sheet(tmp_path / "hm.png", gt, pred, f, 2)
    im = np.asarray(Image.open(p))
    assert im.ndim == 3 and im.shape[0] > 2 * 200 and im.shape[1] >= 2 * 200


# --------------------------------------------------------------------------- code motion (honest output)

def _performance():
    from nfrtool.faces.procedural import keyframed_performance

    return keyframed_performance(36)  # 7 AUs move (blink, smile, jaw, brows)


def test_constant_codes_are_flagged_and_moving_codes_are_not():
    from nfrtool.exchange.names import AU_INDEX
    from nfrtool.nn.evaluate import code_motion, motion_warning

    true = _performance()
    rng = np.random.default_rng(0)
    static = np.full_like(true, 0.035) + rng.normal(scale=0.001, size=true.shape)  # today's packaged model
    m = code_motion(static, true)
    assert m["n_active"] == 7 and m["n_frames"] == 36
    assert m["static"] is True and m["ratio"] < 0.01
    w = motion_warning(m)
    assert w is not None and "barely move" in w and "7 moving AUs" in w and "\n" not in w
    assert w.endswith("nearly static face") and "through the decoder" not in w
    wb = motion_warning(m, basis=True)  # a basis-decoder model's back end fits codes through its decoder
    assert "through the decoder" in wb and "without either" in wb and "\n" not in wb
    moving = 0.8 * true + rng.normal(scale=0.02, size=true.shape)
    m = code_motion(moving, true)
    assert m["static"] is False and 0.7 < m["ratio"] < 0.95 and m["corr"] > 0.95
    assert motion_warning(m) is None
    assert m["per_au"]["jawOpen"]["std_true"] == pytest.approx(true[:, AU_INDEX["jawOpen"]].std(), abs=1e-5)
    # a quarter of the truth's spread is the line
    assert code_motion(0.2 * true, true)["static"] is True and code_motion(0.3 * true, true)["static"] is False
    # nothing moves in the truth: no verdict
    flat = code_motion(static, np.zeros_like(true))
    assert flat["static"] is None and flat["ratio"] is None and motion_warning(flat) is None


def _constant_code_model(tmp_path, value=0.035):
    """A tiny NFR whose expression encoder outputs ``value`` whatever the mesh (last layer zeroed)."""
    from nfrtool.nn.checkpoint import save_checkpoint
    from nfrtool.nn.model import NFR, preset

    torch.manual_seed(0)
    model = NFR(preset("tiny", use_image=False, k_eig=16))
    with torch.no_grad():
        model.dn_e.last.weight.zero_()
        model.dn_e.last.bias.fill_(value)
    return model, save_checkpoint(tmp_path / "static.pt", model)


def test_probe_flags_constant_code_model_and_passes_an_oracle(tmp_path, monkeypatch):
    """The built-in probe (procedural faces): constant codes -> static; an encoder that reads the
    true weights off the geometry (least squares on the procedural expressions) -> not static."""
    from nfrtool.faces.procedural import expression_offsets, grid_face
    from nfrtool.nn.evaluate import motion_probe

    model, _ = _constant_code_model(tmp_path)
    m = motion_probe(model)
    assert "procedural" in m["probe"] and m["n_active"] == 7
    assert m["static"] is True and m["ratio"] == pytest.approx(0.0, abs=1e-6)

    v, _ = grid_face()
    basis = np.stack([expression_offsets(v, np.eye(53)[j]).reshape(-1) for j in range(53)], axis=1)

    def oracle(mesh, vertices, renderer=None):
        V = np.asarray(vertices) - np.asarray(vertices).mean(axis=1, keepdims=True)
        d = (V - (v - v.mean(0))).reshape(len(V), -1)
        w = np.linalg.lstsq(basis, d.T, rcond=None)[0].T
        return torch.as_tensor(np.concatenate([w, np.zeros((len(w), 75))], axis=1), dtype=torch.float32)

    monkeypatch.setattr(model, "encode_expression_mesh", oracle)
    m = motion_probe(model)
    assert m["static"] is False and m["ratio"] > 0.7 and m["corr"] > 0.9


def test_eval_and_info_report_static_codes(tmp_path, facekit_dir, arkit_csv):
    """`nfrtool eval` and `nfrtool info`: a constant-code model gets the one-line warning and the
    JSON field; `info` reads what training stored when there is one."""
    from click.testing import CliRunner

    from nfrtool.cli import cli
    from nfrtool.nn.checkpoint import load_checkpoint, save_checkpoint
    from nfrtool.nn.data import build_dataset

    build_dataset(facekit_dir, tmp_path / "d", [arkit_csv], n_random_ids=3, n_random_aus=4, n_real_ids=1,
                  n_real_frames=10, seed=0)
    model, path = _constant_code_model(tmp_path)
    r = CliRunner().invoke(cli, ["--quiet", "eval", "--model", str(path), "--data", str(tmp_path / "d"),
                                 "--max-samples", "6", "--no-baseline", "--json", str(tmp_path / "e.json")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "e.json").read_text())
    assert rep["code_motion"]["static"] is True and rep["code_motion"]["ratio"] < 1e-5
    assert len(rep["warnings"]) == 1 and "barely move" in rep["warnings"][0]
    assert "warning:" in r.output and "STATIC" in r.output

    r = CliRunner().invoke(cli, ["info", str(path), "--json", str(tmp_path / "i.json")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "i.json").read_text())
    assert rep["code_motion"]["source"] == "probe" and rep["code_motion"]["static"] is True
    assert "warning:" in r.output and "barely move" in r.output

    # what training's validation stored is reported without running the probe
    save_checkpoint(tmp_path / "moving.pt", model, meta={"metrics": {"val_mean_mm": 0.5, "val_step": 10,
                                                                       "code_motion_ratio": 0.93,
                                                                       "codes_static": False,
                                                                       "code_motion_frames": 32}})
    r = CliRunner().invoke(cli, ["info", str(tmp_path / "moving.pt"), "--json", str(tmp_path / "j.json")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "j.json").read_text())
    assert rep["code_motion"] == {"source": "checkpoint", "ratio": 0.93, "static": False}
    assert "warning" not in r.output and "0.930" in r.output
    r = CliRunner().invoke(cli, ["info", str(tmp_path / "moving.pt"), "--no-probe"])
    assert r.exit_code == 0 and "warning" not in r.output
    assert load_checkpoint(tmp_path / "moving.pt")["meta"]["metrics"]["codes_static"] is False
