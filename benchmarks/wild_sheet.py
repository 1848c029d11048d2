"""Standardization sheet of every wild mesh: the front view after standardization, boundary
(cut) loops in red, next to the whole input moved into the canonical frame; plus a table of
pose, confidence, fit, openings and time per mesh.

Usage: python benchmarks/wild_sheet.py [--wild DIR] [--facekit DIR] [-o wild_sheet.png]
Look at the sheet: every face must look at the camera, upright, with eyes and mouth open.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from nfrtool.geometry.align import apply_matrix

REPO = Path(__file__).resolve().parents[1]
MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")


def loop_colors(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(V, 3) albedo: grey, boundary-loop vertices and their neighbours red."""
    from nfrtool.geometry.mesh import boundary_loops

    col = np.full((n_vertices, 3), 0.8)
    on = np.zeros(n_vertices, bool)
    for lp in boundary_loops(faces):
        on[lp] = True
    ring = np.any(on[faces], axis=1)
    col[np.unique(faces[ring])] = [0.95, 0.45, 0.4]
    col[on] = [0.9, 0.05, 0.05]
    return col


def main() -> None:
    from nfrtool.core.errors import NfrError
    from nfrtool.core.paths import resolve_facekit
    from nfrtool.exchange.mesh import read_mesh
    from nfrtool.geometry.render import Renderer, contact_sheet, save_png
    from nfrtool.standardize.pipeline import standardize_mesh
    from nfrtool.standardize.template import ict_template

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wild", default=str(REPO.parent / "shared" / "data" / "wild"))
    ap.add_argument("--facekit", default=None)
    ap.add_argument("-o", "--out", default="wild_sheet.png")
    ap.add_argument("--size", type=int, default=320)
    a = ap.parse_args()
    fk = a.facekit or resolve_facekit(None)
    if fk is None:
        raise SystemExit("no ICT FaceKit: pass --facekit or set NFRTOOL_FACEKIT")
    tpl = ict_template(fk)
    paths = sorted(p for p in Path(a.wild).iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    renderer = Renderer(a.size, flat=False)
    images, labels = [], []
    print(f"{'mesh':36s} {'cpu s':>6s} {'front':>5s} {'up':>3s} {'conf':>5s} {'fit cm':>6s} {'relief':>6s} "
          f"{'loops':>5s}  openings / warnings")
    for p in paths:
        mesh = read_mesh(p)
        t0 = time.process_time()
        try:
            out, rep = standardize_mesh(mesh, tpl, quiet=True)
        except NfrError as exc:
            print(f"{p.name:36s} refused: {exc}")
            continue
        dt = time.process_time() - t0
        M = np.asarray(rep.matrix)
        before = apply_matrix(M, mesh.vertices)
        images.append(renderer.render(before, mesh.faces)[0])
        images.append(renderer.render(out.vertices, out.faces, color=loop_colors(len(out.vertices), out.faces))[0])
        labels += [f"{p.stem[:22]} in", f"std {rep.pose['front']}/{rep.pose['up']} c{rep.confidence:.2f}"]
        ops = ",".join(f"{k}:{v}" for k, v in rep.openings.items())
        print(f"{p.name:36s} {dt:6.1f} {rep.pose['front']:>5s} {rep.pose['up']:>3s} {rep.confidence:5.2f} "
              f"{rep.fit_error_cm:6.2f} {rep.pose['relief']:6.2f} {rep.n_cut_loops:5d}  {ops} {rep.warnings or ''}",
              flush=True)
    save_png(a.out, contact_sheet(images, 4, labels))
    print(f"wrote {a.out} ({len(images) // 2} meshes)")


if __name__ == "__main__":
    main()
