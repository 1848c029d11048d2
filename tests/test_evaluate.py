"""Evaluation: known answers for the metrics and the bounded least-squares baseline."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nfrtool.evaluate import (METHODS, NEUTRAL, bounded_ls_inverse_rig, error_stats, evaluate, evaluate_predictions,
                              markdown_table, vertex_errors_mm)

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


def test_bounded_ls_recovers_aus_on_rig_output(facekit_dir):
    from nfrtool.ict import load_template_rig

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


def test_evaluate_end_to_end(tmp_path, facekit_dir, arkit_csv):
    from nfrtool.data import build_dataset
    from nfrtool.model import NFR, preset, save_checkpoint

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


def test_heatmap_sheet(tmp_path):
    """The error sheet: one row (front + side) per picked frame, a real PNG."""
    from PIL import Image

    from nfrtool.evaluate import _heatmap_sheet
    from nfrtool.procedural import IDENTITIES, delaunay_face

    v, f = delaunay_face(IDENTITIES["bo"])
    gt = np.stack([v, v + 0.1])
    pred = gt + np.array([0.05, 0, 0])
    p = _heatmap_sheet(tmp_path / "hm.png", gt, pred, f, 2)
    im = np.asarray(Image.open(p))
    assert im.ndim == 3 and im.shape[0] > 2 * 200 and im.shape[1] >= 2 * 200
