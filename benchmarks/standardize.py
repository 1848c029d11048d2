"""Standardize time per mesh at ~10k / 100k / 500k triangles (the ICT head with interiors,
subdivided and/or decimated). Usage: python benchmarks/standardize.py [FACEKIT] [--sizes 10000,100000]"""
from __future__ import annotations

import argparse
import glob
import os
import time

import numpy as np


def make_mesh(v, f, target):
    import fast_simplification
    import trimesh.remesh

    while len(f) < target:
        v, f = trimesh.remesh.subdivide(v, f)
    if len(f) > 1.05 * target:
        v, f = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_reduction=1 - target / len(f))
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def main():
    from nfrtool.io import Mesh, read_mesh
    from nfrtool.standardize import ict_template, standardize_mesh

    ap = argparse.ArgumentParser()
    ap.add_argument("facekit", nargs="?", default=None)
    ap.add_argument("--sizes", default="10000,100000,500000")
    a = ap.parse_args()
    fk = a.facekit or os.environ.get("NFRTOOL_FACEKIT") or glob.glob(os.path.expanduser("~/.cache/nfrtool/*/ict-*/ICT-FaceKit"))[0]
    tpl = ict_template(fk)
    base = read_mesh(os.path.join(tpl and fk, "FaceXModel", "generic_neutral_mesh.obj") if os.path.isdir(os.path.join(fk, "FaceXModel")) else os.path.join(fk, "generic_neutral_mesh.obj"))
    print(f"{'triangles':>10} {'vertices':>9} {'out faces':>9} {'loops':>5} {'seconds':>8}")
    for n in [int(s) for s in a.sizes.split(",")]:
        v, f = make_mesh(base.vertices, base.faces, n)
        t = time.perf_counter()
        out, rep = standardize_mesh(Mesh(v, f), tpl)
        dt = time.perf_counter() - t
        print(f"{len(f):>10} {len(v):>9} {rep.n_faces_out:>9} {rep.n_boundary_loops:>5} {dt:>8.2f}")


if __name__ == "__main__":
    main()
