"""Standardization time.

* ``--sizes``: per mesh at ~10k / 100k / 500k triangles (the ICT head with interiors,
  subdivided and/or decimated);
* ``--wild``: per wild mesh of ../shared/data/wild (CPU seconds of this process, which count every
  thread: wall time on a shared machine measures the neighbours), with the pose found; ``--ref REV``
  also times the standardization module of git revision REV on the same meshes in the same
  process (before/after), alternating mesh by mesh.

Usage: python benchmarks/standardize.py [FACEKIT] [--sizes 10000,100000] [--wild [DIR]] [--ref REV]
"""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def make_mesh(v, f, target):
    import fast_simplification
    import trimesh.remesh

    while len(f) < target:
        v, f = trimesh.remesh.subdivide(v, f)
    if len(f) > 1.05 * target:
        v, f = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_reduction=1 - target / len(f))
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def module_at(rev: str):
    """nfrtool.standardize as of git revision ``rev``, imported as a sibling module."""
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:nfrtool/standardize.py"], check=True,
                         capture_output=True, text=True).stdout
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "standardize_ref.py"
        path.write_text(src)
        spec = importlib.util.spec_from_file_location("nfrtool._standardize_ref", path)  # relative imports: nfrtool.*
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
    return mod


def axis_name(v) -> str:
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] >= 0 else "-") + "xyz"[k]


def timed(fn, *args, **kw):
    t0 = time.process_time()
    try:
        out = fn(*args, **kw)
    except Exception as exc:  # a refusal is a result too
        return time.process_time() - t0, exc
    return time.process_time() - t0, out


def main():
    from nfrtool.core.paths import resolve_facekit
    from nfrtool.exchange.mesh import Mesh, read_mesh
    from nfrtool.standardize.pipeline import standardize_mesh
    from nfrtool.standardize.template import ict_template

    ap = argparse.ArgumentParser()
    ap.add_argument("facekit", nargs="?", default=None)
    ap.add_argument("--sizes", default=None, help="triangle counts of the ICT head, e.g. 10000,100000,500000")
    ap.add_argument("--wild", nargs="?", const=str(REPO.parent / "shared" / "data" / "wild"), default=None)
    ap.add_argument("--ref", default=None, help="git revision to time against (with --wild)")
    a = ap.parse_args()
    fk = resolve_facekit(a.facekit)
    if fk is None:
        raise SystemExit("no ICT FaceKit: pass FACEKIT or set NFRTOOL_FACEKIT")
    tpl = ict_template(fk)
    if a.sizes is None and a.wild is None:
        a.sizes = "10000,100000,500000"
    if a.sizes:
        base = read_mesh(Path(fk) / "generic_neutral_mesh.obj")
        print(f"{'triangles':>10} {'vertices':>9} {'out faces':>9} {'loops':>5} {'cpu s':>8}")
        for n in [int(s) for s in a.sizes.split(",")]:
            v, f = make_mesh(base.vertices, base.faces, n)
            dt, (out, rep) = timed(standardize_mesh, Mesh(v, f), tpl)
            print(f"{len(f):>10} {len(v):>9} {rep.n_faces_out:>9} {rep.n_boundary_loops:>5} {dt:>8.2f}")
    if a.wild:
        ref = module_at(a.ref) if a.ref else None
        paths = sorted(p for p in Path(a.wild).iterdir() if p.suffix.lower() in (".obj", ".ply", ".off", ".stl"))
        print(f"{'mesh':36s} {'cpu s':>7s} {'ref cpu s':>9s}  pose (front/up, confidence) | ref pose")
        tot = [0.0, 0.0]
        for p in paths:
            m = read_mesh(p)
            dt, res = timed(standardize_mesh, m, tpl, quiet=True)
            pose = (f"refused: {res}" if isinstance(res, Exception) else
                    f"{res[1].pose['front']}/{res[1].pose['up']} c{res[1].confidence:.2f} fit {res[1].fit_error_cm:.2f}")
            tot[0] += dt
            line = f"{p.name:36s} {dt:7.2f}"
            if ref is not None:
                dr, rr = timed(ref.standardize_mesh, m, tpl)
                tot[1] += dr
                R = None if isinstance(rr, Exception) else np.asarray(rr[1].rotation)
                rp = (f"refused: {rr}" if R is None else
                      f"{axis_name(R.T @ [0, 0, 1])}/{axis_name(R.T @ [0, 1, 0])} fit {rr[1].fit_error_cm:.2f}")
                line += f" {dr:9.2f}"
                pose += f" | {rp}"
            print(f"{line}  {pose}", flush=True)
        print(f"{'total':36s} {tot[0]:7.2f}" + (f" {tot[1]:9.2f}" if ref is not None else ""))


if __name__ == "__main__":
    main()
