"""Inverse-rigging evaluation in the layout of the paper's ICT-Real-AU table.

Metric: per-vertex Euclidean distance in millimetres (ICT units are cm, x10), prediction and
ground truth both centred (mean subtracted), pooled over all vertices of all frames;
reported as mean ± std, median and 90th percentile. Methods:

* **Ours (NFR)**: decoder(encoder(M_e)) on the test identity's neutral, Poisson-solved.
* **Ours (ICT rig)**: the ICT rig evaluated with the true identity and the predicted z_FACS.
* **Seol (bounded LS, true rig)**: a stand-in for Seol et al. 2011 that knows the true rig
  and identity: ``scipy.optimize.lsq_linear`` of the expression displacement on the 53
  blendshapes with bounds [0, 1] (an upper bound on what optimisation-based inverse rigging
  of this rig can reach).

AU error: mean absolute error of the recovered 53 weights against the true AUs.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .aus import N_AU
from .errors import UsageError
from .core.fs import write_json

__all__ = ["vertex_errors_mm", "error_stats", "bounded_ls_inverse_rig", "evaluate_predictions",
           "markdown_table", "evaluate", "METHODS", "write_json"]

METHODS = ("Seol (bounded LS, true rig)", "Ours (ICT rig)", "Ours (NFR)")
NEUTRAL = "Neutral (doing nothing)"  #: the reference row: the identity's neutral as the prediction
CM_TO_MM = 10.0


def vertex_errors_mm(pred: np.ndarray, gt: np.ndarray, unit_to_mm: float = CM_TO_MM, center: bool = True) -> np.ndarray:
    """(B,V) per-vertex distances in mm of (B,V,3) [or (V,3)] predictions to ground truth."""
    P = np.asarray(pred, np.float64)
    G = np.asarray(gt, np.float64)
    if P.shape != G.shape:
        raise UsageError(f"prediction {P.shape} and ground truth {G.shape} differ in shape")
    if P.ndim == 2:
        P, G = P[None], G[None]
    if center:
        P = P - P.mean(axis=1, keepdims=True)
        G = G - G.mean(axis=1, keepdims=True)
    return np.linalg.norm(P - G, axis=-1) * unit_to_mm


def error_stats(errors: np.ndarray) -> dict:
    e = np.asarray(errors, np.float64).reshape(-1)
    return {"mean": float(e.mean()), "std": float(e.std()), "median": float(np.median(e)),
            "p90": float(np.percentile(e, 90)), "n": int(e.size)}


def bounded_ls_inverse_rig(basis: np.ndarray, neutral: np.ndarray, targets: np.ndarray,
                           bounds=(0.0, 1.0)) -> np.ndarray:
    """AU weights (B,53) minimising |neutral + w·basis − target|² with w in ``bounds``.

    basis (53,V,3) expression modes; neutral (V,3) or (B,V,3) identity shape; targets (B,V,3).
    """
    from scipy.optimize import lsq_linear

    A = np.asarray(basis, np.float64).reshape(basis.shape[0], -1).T  # (3V, 53)
    T = np.asarray(targets, np.float64)
    if T.ndim == 2:
        T = T[None]
    N = np.broadcast_to(np.asarray(neutral, np.float64), T.shape)
    out = np.empty((len(T), A.shape[1]))
    for b in range(len(T)):
        r = lsq_linear(A, (T[b] - N[b]).reshape(-1), bounds=bounds, method="bvls", tol=1e-12)
        out[b] = r.x
    return out


def evaluate_predictions(gt: np.ndarray, preds: dict, aus_true: np.ndarray | None = None,
                         aus_pred: dict | None = None) -> dict:
    """{method: stats (+ au_mae)} from predicted vertices {method: (B,V,3)} and AUs {method: (B,53)}."""
    out = {}
    for name, P in preds.items():
        out[name] = error_stats(vertex_errors_mm(P, gt))
        if aus_true is not None and aus_pred and name in aus_pred:
            out[name]["au_mae"] = float(np.mean(np.abs(np.asarray(aus_pred[name]) - np.asarray(aus_true))))
    return out


def markdown_table(results: dict, title: str | None = None) -> str:
    """The paper's layout: Method | Mean (mm) | Median (mm) | 90% (mm), plus AU MAE."""
    lines = [] if title is None else [f"**{title}**", ""]
    lines += ["| Method | Mean (mm) | Median (mm) | 90% (mm) | AU MAE |", "|---|---|---|---|---|"]
    for name, r in results.items():
        au = f"{r['au_mae']:.4f}" if "au_mae" in r else "–"
        lines.append(f"| {name} | {r['mean']:.3f} ± {r['std']:.3f} | {r['median']:.3f} | {r['p90']:.3f} | {au} |")
    return "\n".join(lines)



def evaluate(model, data: str | Path, split: str = "test", max_samples: int | None = None,
             facekit: str | Path | None = None, dataset: str | None = None, batch_size: int = 8,
             seed: int = 0, baseline: bool = True, progress: bool = True,
             heatmaps: str | Path | None = None, n_heatmaps: int = 4) -> dict:
    """Evaluate a model (NFR instance or checkpoint path) on a dataset folder's split.

    Returns {"split", "n_frames", "results": {method: stats}, "table": markdown}.
    ``dataset``: restrict to 'random_au' or 'real_au'. ``max_samples``: evenly spaced subset.
    ``heatmaps``: PNG sheet of the per-vertex NFR error (mm) on ``n_heatmaps`` evenly spaced frames.
    """
    import torch

    from .data import ICTDataset
    from .model import NFR, load_model, prepare_mesh
    from .progress import progress_bar

    if not isinstance(model, NFR):
        model = load_model(model)
    model.eval()
    ds_all = ICTDataset(data, facekit=facekit)
    ds = ds_all.split(split)
    if dataset:
        ds = ds.subset(dataset)
    if len(ds) == 0:
        raise UsageError(f"split {split!r} of {data} is empty")
    local = np.arange(len(ds))
    if max_samples and len(ds) > max_samples:
        local = np.unique(np.linspace(0, len(ds) - 1, max_samples).round().astype(np.int64))
    ident = ds._shared["samples"]["identity_index"][ds.indices[local]]
    renderer = None
    if model.config.use_image:
        from .render import Renderer

        renderer = Renderer(model.config.image_size)
    rig = ds.rig
    basis = rig.expression
    gts, P_nfr, P_rig, P_ls, A_true, A_nfr, A_ls, P_0 = [], [], [], [], [], [], [], []
    groups = [local[ident == k] for k in np.unique(ident)]
    chunks = [g[s:s + batch_size] for g in groups for s in range(0, len(g), batch_size)]
    for idx in progress_bar(chunks, desc="eval", disable=not progress):
        b = ds.batch(idx)
        mesh = prepare_mesh(b["neutral"][0], ds.faces, renderer=renderer, k=model.config.k_eig,
                            device=model.device)
        with torch.no_grad():
            z = model.encode_expression_mesh(mesh, b["expression"], renderer)
            X = model.reconstruct(mesh, z).cpu().numpy()
        zf = z[:, :N_AU].cpu().numpy().astype(np.float64)
        gts.append(b["expression"])
        P_0.append(np.broadcast_to(b["neutral"], b["expression"].shape))
        A_true.append(b["aus"])
        P_nfr.append(X)
        A_nfr.append(zf)
        P_rig.append(rig.evaluate(b["identity"], zf))
        if baseline:
            w = bounded_ls_inverse_rig(basis, b["neutral"], b["expression"])
            A_ls.append(w)
            P_ls.append(rig.evaluate(b["identity"], w))
    gt = np.concatenate(gts)
    aus = np.concatenate(A_true)
    preds, apreds = {NEUTRAL: np.concatenate(P_0)}, {NEUTRAL: np.zeros_like(aus)}
    if baseline:
        preds[METHODS[0]], apreds[METHODS[0]] = np.concatenate(P_ls), np.concatenate(A_ls)
    preds[METHODS[1]], apreds[METHODS[1]] = np.concatenate(P_rig), np.concatenate(A_nfr)
    preds[METHODS[2]], apreds[METHODS[2]] = np.concatenate(P_nfr), np.concatenate(A_nfr)
    results = evaluate_predictions(gt, preds, aus, apreds)
    if heatmaps:
        _heatmap_sheet(heatmaps, gt, preds[METHODS[2]], ds.faces, n_heatmaps)
    title = f"Inverse rigging on {Path(data).name} ({split}{', ' + dataset if dataset else ''}, {len(gt)} frames)"
    return {"split": split, "dataset": dataset, "n_frames": int(len(gt)), "results": results,
            "table": markdown_table(results, title), "model_meta": getattr(model, "meta", {}).get("train", {})}


def _heatmap_sheet(path: str | Path, gt: np.ndarray, pred: np.ndarray, faces: np.ndarray, n: int) -> Path:
    """Ground-truth frames coloured by the per-vertex error (mm) of ``pred``; one row per frame."""
    from .render import contact_sheet, heatmap_colors, preview_images, save_png

    picks = np.unique(np.linspace(0, len(gt) - 1, max(1, n)).round().astype(int))
    err = vertex_errors_mm(pred[picks], gt[picks])
    vmax = max(float(np.percentile(err, 99)), 1e-6)
    imgs, labels = [], []
    for row, i in enumerate(picks):
        col = heatmap_colors(err[row], vmax=vmax)
        imgs += preview_images([gt[i] - gt[i].mean(0)], faces, views=("front", "side"), colors=[col])
        labels += [f"frame {i}: mean {err[row].mean():.2f} mm", f"max {err[row].max():.2f} mm (scale 0-{vmax:.1f})"]
    return save_png(path, contact_sheet(imgs, ncols=2, labels=labels))
