"""``nfrtool demo``: the whole chain on procedural faces the package makes itself.

Source: procedural identity "ada" on a regular grid, driven by a keyframed AU performance.
Target: identity "bo" on a jittered Delaunay triangulation (or the user's ``--target``).
The expression is transferred from source to target (different triangulations, vertex
correspondence by nearest point in the canonical frame), written as OBJs with a weights
CSV, scored against the procedural ground truth, and pictured in a contact sheet.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from nfrtool.core.errors import NfrError
from nfrtool.core.fs import write_json
from nfrtool.core.progress import info, progress_bar, warn
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.exchange.weights import write_weights
from nfrtool.faces.procedural import IDENTITIES, delaunay_face, expression_offsets, grid_face, keyframed_performance
from nfrtool.geometry.align import apply_matrix, apply_matrix_inverse, similarity_matrix
from nfrtool.geometry.poisson import PoissonSolver, deformation_transfer


def nearest_correspondence(src_vertices: np.ndarray, tgt_vertices: np.ndarray) -> np.ndarray:
    """(Vt,) index of the nearest source vertex for each target vertex (same frame and units)."""
    from scipy.spatial import cKDTree

    return cKDTree(src_vertices).query(tgt_vertices)[1].astype(np.int64)


def run_demo(out_dir: Path, target: Path | None = None, n_frames: int = 36, model: str | Path | None = None,
             use_model: bool = True, front: str | None = None, up: str | None = None) -> dict:
    """Run the demo chain and write into ``out_dir``; returns a JSON-able report.

    ``front``/``up``: the axes ``target`` looks along and points up ('+z', '-y', ...), default +z/+y.

    Always: classical deformation transfer (the baseline). When an NFR model is there
    (``model`` or the packaged one) and ``use_model``: also NFR — the source frames are
    encoded (AU weights + extended code, written as ``weights_nfr.csv``) and decoded on the
    target (``retargeted_nfr/``), both scored against the procedural ground truth.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    src_v, src_f = grid_face(IDENTITIES["ada"])
    tgt_mesh, out_mesh, to_user = _demo_target(target, front, up)
    tgt_v, tgt_f = tgt_mesh.vertices, tgt_mesh.faces
    truth_available = target is None
    weights = keyframed_performance(n_frames)
    frames = np.stack([src_v + expression_offsets(src_v, w) for w in weights])

    info(f"demo: source {len(src_v)} vertices (grid), target {len(tgt_v)} vertices "
         f"({'Delaunay' if target is None else target.name}), {n_frames} frames")
    _demo_write_source(out_dir, src_v, src_f, out_mesh, frames, weights)

    corr = nearest_correspondence(src_v, tgt_v)
    solver = PoissonSolver(tgt_v, tgt_f)
    t1 = time.perf_counter()
    out = deformation_transfer(src_v, src_f, frames, tgt_v, tgt_f, correspondence=corr, solver=solver)
    t_transfer = time.perf_counter() - t1
    for i in progress_bar(range(n_frames), desc="retargeted frames"):
        write_mesh(out_dir / "retargeted" / f"frame_{i:03d}.obj", out_mesh.with_vertices(to_user(out[i])))

    report: dict = {"command": "demo", "frames": n_frames, "source_vertices": len(src_v),
                    "target_vertices": len(tgt_v), "method": "deformation transfer (Sumner & Popovic 2004)",
                    "transfer_seconds": round(t_transfer, 3), "outputs": str(out_dir)}
    rows = [(frames, src_f, "source"), (out, tgt_f, "deformation transfer")]
    out_nfr = _nfr_stage(out_dir, frames, src_f, tgt_mesh, weights, report, model, out_mesh, to_user, src_v) \
        if use_model else None
    if out_nfr is not None:
        rows.append((out_nfr, tgt_f, "NFR (neural model)"))
    if truth_available:
        _demo_score_truth(report, out, out_nfr, tgt_v, weights)
    sheet = out_dir / "contact_sheet.png"
    try:
        _contact_sheet(sheet, rows, picks=np.linspace(0, n_frames - 1, 6).round().astype(int))
        report["contact_sheet"] = str(sheet)
    except NfrError as exc:
        info(f"demo: no contact sheet ({exc})")
    write_json(out_dir / "report.json", report)
    dt = time.perf_counter() - t0
    err = _demo_error_text(report, truth_available)
    report["summary"] = f"demo: {n_frames} frames retargeted in {dt:.1f} s{err}; outputs in {out_dir}/"
    return report


def _demo_target(target: Path | None, front: str | None, up: str | None):
    """The target: (mesh in the demo's frame (cm, centred, +z front, +y up), mesh the outputs are
    written on, function from the demo's frame back to the output mesh's); the procedural "bo"
    face on a Delaunay triangulation when ``target`` is None."""
    if target is None:
        tgt_v, tgt_f = delaunay_face(IDENTITIES["bo"])
        tgt_mesh = Mesh(tgt_v, tgt_f)

        def to_user(x):
            return x
        return tgt_mesh, tgt_mesh, to_user
    from nfrtool.exchange.units import units_scale

    user_mesh = read_mesh(target)
    k, unit = units_scale("auto", user_mesh.vertices)
    centre = user_mesh.vertices.mean(axis=0)
    info(f"demo: {target.name} read as {unit} (guessed from its size)")
    from nfrtool.standardize.report import axes_rotation

    R = axes_rotation(front, up)  # the user's axes -> +z front, +y up
    M = similarity_matrix(k, R, -k * R @ centre)  # user -> demo frame: cm, centred
    tgt_mesh = user_mesh.with_vertices(apply_matrix(M, user_mesh.vertices))

    def to_user(x):
        return apply_matrix_inverse(M, x)
    return tgt_mesh, user_mesh, to_user  # outputs go back to the user's frame and units


def _demo_write_source(out_dir: Path, src_v: np.ndarray, src_f: np.ndarray, out_mesh: Mesh,
                       frames: np.ndarray, weights: np.ndarray) -> None:
    """Write the two neutrals, the source frames and the performance's weights CSV."""
    n_frames = len(frames)
    write_mesh(out_dir / "source_neutral.obj", vertices=src_v, faces=src_f)
    write_mesh(out_dir / "target_neutral.obj", out_mesh)
    for i in progress_bar(range(n_frames), desc="source frames"):
        write_mesh(out_dir / "source" / f"frame_{i:03d}.obj", vertices=frames[i], faces=src_f)
    write_weights(out_dir / "weights.csv", weights, frames=[f"frame_{i:03d}" for i in range(n_frames)])


def _demo_score_truth(report: dict, out: np.ndarray, out_nfr: np.ndarray | None, tgt_v: np.ndarray,
                      weights: np.ndarray) -> None:
    """Score the transfer (and NFR's output) against the procedural ground truth, into ``report``."""
    truth = np.stack([tgt_v + expression_offsets(tgt_v, w) for w in weights])
    err_mm = _err_mm(out, truth)
    still_mm = 10.0 * np.linalg.norm((truth - truth.mean(1, keepdims=True)) - (tgt_v - tgt_v.mean(0)), axis=-1)
    report["error_mm"] = _stats(err_mm)
    report["doing_nothing_mm"] = {"mean": float(still_mm.mean())}
    if out_nfr is not None:
        report["nfr"]["error_mm"] = _stats(_err_mm(out_nfr, truth))


def _demo_error_text(report: dict, truth_available: bool) -> str:
    """The summary's error part (empty without ground truth); warns when NFR's codes barely move."""
    err = (f", deformation transfer error {report['error_mm']['mean']:.2f} mm "
           f"(doing nothing {report['doing_nothing_mm']['mean']:.2f} mm)") if truth_available else ""
    if "nfr" in report and "error_mm" in report["nfr"]:
        err += (f"; NFR (neural model) {report['nfr']['error_mm']['mean']:.2f} mm, "
                f"AU error {report['nfr']['au_mae']:.3f}")
    if "nfr" in report and report["nfr"].get("code_motion", {}).get("static"):
        from nfrtool.nn.evaluate import motion_warning

        warn("demo: " + motion_warning(report["nfr"]["code_motion"], "the NFR model"))
    return err


def _err_mm(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, V) per-vertex distances (mm) of centred predictions to centred truth (cm)."""
    return 10.0 * np.linalg.norm((pred - pred.mean(1, keepdims=True)) - (truth - truth.mean(1, keepdims=True)), axis=-1)


def _stats(e: np.ndarray) -> dict:
    return {"mean": float(e.mean()), "median": float(np.median(e)), "p90": float(np.percentile(e, 90))}


def _nfr_stage(out_dir: Path, frames: np.ndarray, src_f: np.ndarray, tgt_mesh: Mesh, weights: np.ndarray,
               report: dict, model, out_mesh: Mesh, to_user, src_neutral: np.ndarray | None = None) -> np.ndarray | None:
    """Encode the source frames and decode them on the target with the NFR model, if any (a
    basis-decoder model reads the codes by analysis by synthesis against ``src_neutral``)."""
    from nfrtool.backends.nfr import NFRBackend
    from nfrtool.core.paths import PACKAGE_MODEL
    from nfrtool.nn.evaluate import code_motion

    if model is None and not PACKAGE_MODEL.exists():
        info("demo: no NFR model packaged; deformation transfer only")
        return None
    t1 = time.perf_counter()
    backend = NFRBackend(model)
    codes = backend.encode(frames, src_f, neutral=src_neutral)
    tgt = backend.target(tgt_mesh.vertices, tgt_mesh.faces)
    out = tgt.deform(codes)
    dt = time.perf_counter() - t1
    for i in progress_bar(range(len(out)), desc="NFR frames"):
        write_mesh(out_dir / "retargeted_nfr" / f"frame_{i:03d}.obj", out_mesh.with_vertices(to_user(out[i])))
    write_weights(out_dir / "weights_nfr.csv", np.clip(codes[:, :weights.shape[1]], 0, None),
                  frames=[f"frame_{i:03d}" for i in range(len(out))])
    report["nfr"] = {"model": str(backend.path), "seconds": round(dt, 3),
                     "au_mae": float(np.abs(codes[:, :weights.shape[1]] - weights).mean()),
                     "code_motion": code_motion(codes[:, :weights.shape[1]], weights)}
    return out


def _contact_sheet(path: Path, rows: list, picks: np.ndarray) -> None:
    """Rows of (frames (N, V, 3), faces, label) rendered at the picked frames."""
    from nfrtool.geometry.render import Renderer, contact_sheet, save_png

    r = Renderer(size=256)
    imgs, labels = [], []
    for frames, faces, name in rows:
        for i in picks:
            rgb, _ = r.render(frames[i] - frames[i].mean(0), faces)
            imgs.append(rgb)
            labels.append(f"{name} {i}")
    save_png(path, contact_sheet(imgs, ncols=len(picks), labels=labels))
