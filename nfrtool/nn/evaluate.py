"""Inverse-rigging evaluation in the layout of the paper's ICT-Real-AU table.

Metric: per-vertex Euclidean distance in millimetres (ICT units are cm, x10), prediction and
ground truth both centred (mean subtracted), pooled over all vertices of all frames;
reported as mean ± std, median and 90th percentile. Methods:

* **Ours (NFR)**: decoder(encoder(M_e)) on the test identity's neutral, Poisson-solved.
* **Ours (ICT rig)**: the ICT rig evaluated with the true identity and the predicted z_FACS.
* With a basis-decoder model also **Ours (NFR, analysis-by-synthesis)** and its ICT-rig row: the
  codes fitted through the decoder (:func:`nfrtool.model.fit_codes`: bounded least squares of
  z_FACS whose decoded vertices, through the Poisson solve, and Jacobians best match the frame's,
  relative to the neutral) instead of read by DN_e.
* **Seol (bounded LS, true rig)**: a stand-in for Seol et al. 2011 that knows the true rig
  and identity: ``scipy.optimize.lsq_linear`` of the expression displacement on the 53
  blendshapes with bounds [0, 1] (an upper bound on what optimisation-based inverse rigging
  of this rig can reach).

AU error: mean absolute error of the recovered 53 weights against the true AUs.

Code motion (:func:`code_motion`): whether the predicted AU weights *move* over a sequence as
much as the true ones do (per-AU standard deviation over the frames, predicted / true, median
over the AUs that move in the truth). A model that reads the same code off every frame gives a
static face however small its mean error; ``evaluate`` reports it and warns.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfrtool.core.errors import UsageError
from nfrtool.core.fs import write_json
from nfrtool.exchange.names import AU_NAMES, N_AU
from nfrtool.geometry.mesh import vertex_areas

__all__ = ["vertex_errors_mm", "error_stats", "bounded_ls_inverse_rig", "evaluate_predictions",
           "markdown_table", "evaluate", "METHODS", "METHODS_ABS", "write_json", "MotionParams", "code_motion",
           "motion_warning", "motion_probe"]

METHODS = ("Seol (bounded LS, true rig)", "Ours (ICT rig)", "Ours (NFR)")
#: rows of a basis-decoder model whose codes come from analysis by synthesis (model.fit_codes)
METHODS_ABS = ("Ours (ICT rig, analysis-by-synthesis AUs)", "Ours (NFR, analysis-by-synthesis)")
NEUTRAL = "Neutral (doing nothing)"  #: the reference row: the identity's neutral as the prediction
CM_TO_MM = 10.0


@dataclass(frozen=True)
class MotionParams:
    """Thresholds of the code-motion check (AU weights are unitless, in [0, 1])."""

    active_std: float = 0.05  #: an AU is judged when its true weight's std over the frames is at least this
    min_ratio: float = 0.25  #: static when the median predicted/true std ratio is below this
    min_active: int = 1  #: fewer moving AUs than this: no verdict (``static`` is None)


def code_motion(aus_pred: np.ndarray, aus_true: np.ndarray, params: MotionParams = MotionParams()) -> dict:
    """Do the predicted AU weights move over a sequence as the true ones do?

    aus_pred, aus_true: (N, 53) weights of the same N frames (a talking sequence or any set of
    expressions). Per AU, std over the frames; judged over the AUs whose true std is at least
    ``params.active_std``. Returns ``ratio`` (median over judged AUs of std_pred / std_true; 1 =
    moves as much as the truth, 0 = constant), ``corr`` (median Pearson correlation, NaN-safe),
    ``n_active``, ``static`` (ratio < ``min_ratio``; None without enough moving AUs) and
    ``per_au`` {name: {std_pred, std_true, mean_pred, mean_true}} of the judged AUs.
    """
    P = np.asarray(aus_pred, np.float64)[:, :N_AU]
    T = np.asarray(aus_true, np.float64)[:, :N_AU]
    if P.shape != T.shape or P.ndim != 2:
        raise UsageError(f"predicted AUs {P.shape} and true AUs {T.shape} differ in shape")
    sp, st = P.std(axis=0), T.std(axis=0)
    active = np.flatnonzero(st >= params.active_std) if len(P) > 1 else np.zeros(0, np.int64)
    out: dict = {"n_frames": int(len(P)), "n_active": int(len(active)), "min_ratio": params.min_ratio}
    if len(active) < max(1, params.min_active):
        return {**out, "ratio": None, "corr": None, "static": None, "per_au": {}}
    ratio = float(np.median(sp[active] / st[active]))
    corrs = []
    for j in active:
        corrs.append(0.0 if sp[j] < 1e-12 else float(np.corrcoef(P[:, j], T[:, j])[0, 1]))
    per = {AU_NAMES[j]: {"std_pred": round(float(sp[j]), 5), "std_true": round(float(st[j]), 5),
                         "mean_pred": round(float(P[:, j].mean()), 5), "mean_true": round(float(T[:, j].mean()), 5)}
           for j in active}
    return {**out, "ratio": round(ratio, 5), "corr": round(float(np.median(corrs)), 5),
            "static": bool(ratio < params.min_ratio), "per_au": per}


def static_note(basis: bool) -> str:
    """What static expression codes mean for ``--method nfr`` (``basis``: a basis-decoder model,
    whose back end fits the codes through the decoder when it can)."""
    if basis:
        return ("--method nfr fits the codes through the decoder instead whenever the source's neutral is given "
                "or the ICT FaceKit can estimate it; without either it gives a nearly static face")
    return "--method nfr will give a nearly static face"


def motion_warning(motion: dict, what: str = "the model", basis: bool = False) -> str | None:
    """One line when ``motion`` (from :func:`code_motion`) says the codes barely move, else None
    (``basis``: the model has the basis decoder, whose back end fits codes through it)."""
    if not motion or not motion.get("static"):
        return None
    per = motion.get("per_au") or {}
    name = max(per, key=lambda k: per[k]["std_true"]) if per else None
    ex = ""
    if name:
        a = per[name]
        ex = (f"; e.g. {name} reads {a['mean_pred']:.3f} ± {a['std_pred']:.3f} where the truth moves "
              f"{a['mean_true']:.3f} ± {a['std_true']:.3f}")
    return (f"{what}'s expression codes barely move: predicted AU spread is {100 * motion['ratio']:.2g} % of the "
            f"true spread (median over {motion['n_active']} moving AUs, {motion['n_frames']} frames){ex}; "
            + static_note(basis))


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


def error_stats(errors: np.ndarray, vertex_weights: np.ndarray | None = None) -> dict:
    """Mean, std, median, 90th percentile and count of per-vertex errors (B, V) (any units); with
    ``vertex_weights`` (V,) (e.g. vertex areas) also ``mean_area``: the surface's mean error, which
    does not depend on where a triangulation puts its vertices (a denser mouth weighs no more)."""
    E = np.asarray(errors, np.float64)
    e = E.reshape(-1)
    out = {"mean": float(e.mean()), "std": float(e.std()), "median": float(np.median(e)),
           "p90": float(np.percentile(e, 90)), "n": int(e.size)}
    if vertex_weights is not None:
        w = np.asarray(vertex_weights, np.float64).reshape(-1)
        if E.ndim != 2 or E.shape[1] != len(w):
            raise UsageError(f"vertex weights ({len(w)}) do not match the errors {E.shape}")
        out["mean_area"] = float((E @ w).mean() / w.sum())
    return out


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
                         aus_pred: dict | None = None, vertex_weights: np.ndarray | None = None) -> dict:
    """{method: stats (+ au_mae)} from predicted vertices {method: (B,V,3)} and AUs {method: (B,53)};
    ``vertex_weights`` (V,) adds the area-weighted mean (:func:`error_stats`)."""
    out = {}
    for name, P in preds.items():
        out[name] = error_stats(vertex_errors_mm(P, gt), vertex_weights)
        if aus_true is not None and aus_pred and name in aus_pred:
            out[name]["au_mae"] = float(np.mean(np.abs(np.asarray(aus_pred[name]) - np.asarray(aus_true))))
    return out


def markdown_table(results: dict, title: str | None = None) -> str:
    """The paper's layout: Method | Mean (mm) | Median (mm) | 90% (mm), plus AU MAE."""
    lines = [] if title is None else [f"**{title}**", ""]
    area = any("mean_area" in r for r in results.values())
    lines += ["| Method | Mean (mm) | Median (mm) | 90% (mm) | AU MAE |" + (" Area-weighted mean (mm) |" if area else ""),
              "|---|---|---|---|---|" + ("---|" if area else "")]
    for name, r in results.items():
        au = f"{r['au_mae']:.4f}" if "au_mae" in r else "–"
        row = f"| {name} | {r['mean']:.3f} ± {r['std']:.3f} | {r['median']:.3f} | {r['p90']:.3f} | {au} |"
        if area:
            row += f" {r['mean_area']:.3f} |" if "mean_area" in r else " – |"
        lines.append(row)
    return "\n".join(lines)



def evaluate(model, data: str | Path, split: str = "test", max_samples: int | None = None,
             facekit: str | Path | None = None, dataset: str | None = None, batch_size: int = 8,
             seed: int = 0, baseline: bool = True, progress: bool = True,
             heatmaps: str | Path | None = None, n_heatmaps: int = 4, keep_predictions: bool = False) -> dict:
    """Evaluate a model (NFR instance or checkpoint path) on a dataset folder's split.

    Returns {"split", "n_frames", "results": {method: stats}, "table": markdown}.
    ``dataset``: restrict to 'random_au' or 'real_au'. ``max_samples``: evenly spaced subset.
    ``heatmaps``: PNG sheet of the per-vertex NFR error (mm) on ``n_heatmaps`` evenly spaced frames.
    ``keep_predictions``: also return ``ground_truth`` (N, V, 3) cm, ``predictions`` {method: (N, V, 3)}
    and ``vertex_ids`` (V,), the template's ICT vertex ids (per-vertex comparisons across templates).
    """
    from nfrtool.core.progress import progress_bar
    from nfrtool.nn.checkpoint import load_model
    from nfrtool.nn.model import NFR

    if not isinstance(model, NFR):
        model = load_model(model)
    model.eval()
    ds, local, ident = _eval_samples(data, facekit, split, dataset, max_samples)
    renderer = None
    if model.config.use_image:
        from nfrtool.geometry.render import Renderer

        renderer = Renderer(model.config.image_size)
    rig = ds.rig
    abs_on = bool(getattr(model, "is_basis", False))
    tmpl_areas = vertex_areas(rig.neutral, ds.faces)  # the template's: area-weighted means, code-fit weights
    acc: dict[str, list] = {k: [] for k in ("gts", "P_nfr", "P_rig", "P_ls", "A_true", "A_nfr", "A_ls", "P_0",
                                            "P_abs", "P_abs_rig", "A_abs")}
    groups = [local[ident == k] for k in np.unique(ident)]
    chunks = [g[s:s + batch_size] for g in groups for s in range(0, len(g), batch_size)]
    for idx in progress_bar(chunks, desc="eval", disable=not progress):
        _eval_chunk(model, ds, idx, renderer, tmpl_areas, abs_on, baseline, acc)
    gt, aus, preds, apreds = _eval_gather(acc, baseline, abs_on)
    results = evaluate_predictions(gt, preds, aus, apreds, vertex_weights=tmpl_areas)
    motion, motion_abs, warning = _eval_motion(apreds, aus, abs_on)
    if heatmaps:
        _heatmap_sheet(heatmaps, gt, preds[METHODS[2]], ds.faces, n_heatmaps)
    title = f"Inverse rigging on {Path(data).name} ({split}{', ' + dataset if dataset else ''}, {len(gt)} frames)"
    return {"split": split, "dataset": dataset, "n_frames": int(len(gt)), "results": results,
            "table": markdown_table(results, title), "code_motion": motion,
            "warnings": [warning] if warning else [], "model_meta": getattr(model, "meta", {}).get("train", {}),
            **({"code_motion_abs": motion_abs} if abs_on else {}),
            **({"ground_truth": gt, "predictions": preds, "vertex_ids": np.asarray(ds.template.vertex_ids)}
               if keep_predictions else {})}


def _eval_samples(data, facekit, split: str, dataset: str | None, max_samples: int | None):
    """The evaluated split (of ``dataset`` when given) of the dataset folder: (the split's view,
    the evaluated positions in it (evenly spaced when ``max_samples``), their identity indices)."""
    from nfrtool.nn.data import ICTDataset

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
    return ds, local, ident


def _eval_chunk(model, ds, idx: np.ndarray, renderer, tmpl_areas: np.ndarray, abs_on: bool, baseline: bool,
                acc: dict[str, list]) -> None:
    """Predict one chunk of samples (one identity): NFR, the rig driven by its AU codes, the
    analysis-by-synthesis codes (``abs_on``), the least-squares baseline; appended to ``acc``."""
    import torch

    from nfrtool.nn.codefit import code_fit_weights, fit_codes
    from nfrtool.nn.inputs import prepare_mesh

    rig = ds.rig
    b = ds.batch(idx)
    mesh = prepare_mesh(b["neutral"][0], ds.faces, renderer=renderer, k=model.config.k_eig,
                        device=model.device)
    mesh.template_points = rig.neutral  # the basis decoder's place on the mean face (same template)
    with torch.no_grad():
        z = model.encode_expression_mesh(mesh, b["expression"], renderer)
        bases = model.bases(mesh) if abs_on else None
        X = model.reconstruct(mesh, z, bases=bases).cpu().numpy()
        if abs_on:
            za = fit_codes(model, mesh, b["expression"] - b["neutral"][0].mean(axis=0), bases=bases,
                           vertex_weights=code_fit_weights(vertex_areas(b["neutral"][0], ds.faces), tmpl_areas))
            acc["P_abs"].append(model.reconstruct(mesh, torch.as_tensor(za, dtype=torch.float32), bases=bases).cpu().numpy())
            acc["A_abs"].append(za[:, :N_AU])
            acc["P_abs_rig"].append(rig.evaluate(b["identity"], za[:, :N_AU]))
    zf = z[:, :N_AU].cpu().numpy().astype(np.float64)
    acc["gts"].append(b["expression"])
    acc["P_0"].append(np.broadcast_to(b["neutral"], b["expression"].shape))
    acc["A_true"].append(b["aus"])
    acc["P_nfr"].append(X)
    acc["A_nfr"].append(zf)
    acc["P_rig"].append(rig.evaluate(b["identity"], zf))
    if baseline:
        w = bounded_ls_inverse_rig(rig.expression, b["neutral"], b["expression"])
        acc["A_ls"].append(w)
        acc["P_ls"].append(rig.evaluate(b["identity"], w))


def _eval_gather(acc: dict[str, list], baseline: bool, abs_on: bool):
    """The chunks joined: (ground truth, true AUs, {method: positions}, {method: AU weights})."""
    gt = np.concatenate(acc["gts"])
    aus = np.concatenate(acc["A_true"])
    preds, apreds = {NEUTRAL: np.concatenate(acc["P_0"])}, {NEUTRAL: np.zeros_like(aus)}
    if baseline:
        preds[METHODS[0]], apreds[METHODS[0]] = np.concatenate(acc["P_ls"]), np.concatenate(acc["A_ls"])
    preds[METHODS[1]], apreds[METHODS[1]] = np.concatenate(acc["P_rig"]), np.concatenate(acc["A_nfr"])
    preds[METHODS[2]], apreds[METHODS[2]] = np.concatenate(acc["P_nfr"]), np.concatenate(acc["A_nfr"])
    if abs_on:
        preds[METHODS_ABS[0]], apreds[METHODS_ABS[0]] = np.concatenate(acc["P_abs_rig"]), np.concatenate(acc["A_abs"])
        preds[METHODS_ABS[1]], apreds[METHODS_ABS[1]] = np.concatenate(acc["P_abs"]), np.concatenate(acc["A_abs"])
    return gt, aus, preds, apreds


def _eval_motion(apreds: dict, aus: np.ndarray, abs_on: bool) -> tuple[dict, dict | None, str | None]:
    """How much the NFR codes (and the analysis-by-synthesis ones) move against the truth:
    (motion, motion of the a-b-s codes or None, the warning or None)."""
    motion = code_motion(apreds[METHODS[2]], aus)
    motion_abs = code_motion(apreds[METHODS_ABS[1]], aus) if abs_on else None
    warning = motion_warning(motion)
    if abs_on and warning and not motion_abs.get("static", True):
        warning = (f"the expression encoder DN_e's codes barely move (spread ratio {motion['ratio']:.3f}); the "
                   f"analysis-by-synthesis codes do ({motion_abs['ratio']:.3f}): the nfr back end uses those "
                   "whenever the source neutral is given or can be estimated (ICT FaceKit)")
    return motion, motion_abs, warning


#: probe performance: frames and seed of the random sparse AU vectors on the ICT rig
PROBE_FRAMES = 32
PROBE_SEED = 0


def motion_probe(model, facekit: str | Path | None = None, n_frames: int = PROBE_FRAMES,
                 params: MotionParams = MotionParams()) -> dict:
    """:func:`code_motion` of a model (NFR instance or checkpoint path) on a built-in probe.

    With the ICT FaceKit (``facekit``; its ``low`` template, the training triangulation): the mean
    identity driven by ``n_frames`` random sparse AU vectors (as ICT-Random-AU, seed
    :data:`PROBE_SEED`). Without it: the procedural grid face (:mod:`nfrtool.procedural`, out of
    the training distribution) driven by its keyframed performance (7 moving AUs). The result
    has ``probe`` naming which one ran.
    """
    import torch

    from nfrtool.nn.checkpoint import load_model
    from nfrtool.nn.inputs import prepare_mesh
    from nfrtool.nn.model import NFR

    if not isinstance(model, NFR):
        model = load_model(model)
    model.eval()
    if facekit is not None:
        from nfrtool.faces.ict import load_template_rig
        from nfrtool.nn.data import random_aus

        rig = load_template_rig(facekit, "low", progress=False)
        aus = random_aus(np.random.default_rng(PROBE_SEED), n_frames)
        zero_id = np.zeros((len(aus), rig.identity.shape[0]))
        neutral, frames = rig.evaluate(zero_id[:1])[0], rig.evaluate(zero_id, aus)
        faces, probe = rig.faces, f"ICT low template, mean identity, {n_frames} random AU vectors"
    else:
        from nfrtool.faces.procedural import expression_offsets, grid_face, keyframed_performance

        v, faces = grid_face()
        aus = keyframed_performance(max(n_frames, 8))
        neutral, frames = v, np.stack([v + expression_offsets(v, w) for w in aus])
        probe = f"procedural grid face (out of distribution), {len(aus)}-frame keyframed performance"
    renderer = None
    if model.config.use_image:
        from nfrtool.geometry.render import Renderer

        renderer = Renderer(model.config.image_size)
    mesh = prepare_mesh(neutral, faces, renderer=None, k=model.config.k_eig, device=model.device, solver=False)
    with torch.no_grad():
        z = np.concatenate([model.encode_expression_mesh(mesh, frames[s:s + 16], renderer)[:, :N_AU].cpu().numpy()
                            for s in range(0, len(frames), 16)])
    return {**code_motion(z, aus, params), "probe": probe}


def _heatmap_sheet(path: str | Path, gt: np.ndarray, pred: np.ndarray, faces: np.ndarray, n: int) -> Path:
    """Ground-truth frames coloured by the per-vertex error (mm) of ``pred``; one row per frame."""
    from nfrtool.geometry.render import contact_sheet, heatmap_colors, preview_images, save_png

    picks = np.unique(np.linspace(0, len(gt) - 1, max(1, n)).round().astype(int))
    err = vertex_errors_mm(pred[picks], gt[picks])
    vmax = max(float(np.percentile(err, 99)), 1e-6)
    imgs, labels = [], []
    for row, i in enumerate(picks):
        col = heatmap_colors(err[row], vmax=vmax)
        imgs += preview_images([gt[i] - gt[i].mean(0)], faces, views=("front", "side"), colors=[col])
        labels += [f"frame {i}: mean {err[row].mean():.2f} mm", f"max {err[row].max():.2f} mm (scale 0-{vmax:.1f})"]
    return save_png(path, contact_sheet(imgs, ncols=2, labels=labels))
