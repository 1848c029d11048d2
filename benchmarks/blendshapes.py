"""Auto-rig quality on a mesh with an artist's own ARKit targets: per-shape error and edge stretch.

Run by hand (not a test):

    python benchmarks/blendshapes.py [NEUTRAL] [TARGETS.zip] [--facekit DIR] [--method rig] [--json out.json]

Defaults: the ARKit face mesh and its artist's targets in ``../shared/data/wild/``. The neutral is
standardized and rigged in memory through the same calls as ``nfrtool blendshapes`` (back end
``target(...).blendshapes()``, then back to the user's frame). Reported per ARKit shape (ICT's split
pairs such as ``browInnerUp_L`` + ``_R`` summed):

* relative error sum_v |ours - artist| / sum_v |artist| (1.0 = doing nothing; the measure of
  ``../shared/tools/check_blendshapes.py``);
* edges stretched beyond 3x their rest length (:func:`nfrtool.geometry.edge_stretch`, every edge
  once) and the worst ratio, ours and the artist's; the gate of ``tests/test_stretch.py`` is
  ours <= 1.5 x the artist's + 2 for jawOpen, mouthFunnel, mouthPucker, eyeBlinkLeft/Right.

Prints a table, the median / mean error, how many shapes beat doing nothing, and the gate.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from nfrtool.aus import AU_NAMES, arkit_to_ict_names
from nfrtool.backends import make_backend
from nfrtool.frame import prepare
from nfrtool.geometry import edge_stretch
from nfrtool.io import read_mesh

WILD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "wild"
GATED = ("jawOpen", "mouthFunnel", "mouthPucker", "eyeBlinkLeft", "eyeBlinkRight")


def read_targets(path: Path, n_vertices: int) -> dict[str, np.ndarray]:
    """ARKit-named target meshes (name -> (V, 3)) from a zip of ``<dir>/<name>.obj``."""
    out = {}
    with zipfile.ZipFile(path) as z:
        for n in z.namelist():
            name = Path(n).stem
            if not n.endswith(".obj") or name.lower() == "neutral":
                continue
            txt = z.read(n).decode()
            v = np.array([[float(x) for x in ln.split()[1:4]] for ln in txt.splitlines() if ln.startswith("v ")])
            if v.shape == (n_vertices, 3):
                out[name] = v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("neutral", nargs="?", default=str(WILD / "arkit_reference_neutral.obj"))
    ap.add_argument("targets", nargs="?", default=str(WILD / "arkit_reference_blendshapes.zip"))
    ap.add_argument("--facekit", default=None)
    ap.add_argument("--method", default="rig")
    ap.add_argument("--threshold", type=float, default=3.0)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    mesh = read_mesh(a.neutral)
    t0 = time.perf_counter()
    tp = prepare(mesh, True, "auto", a.facekit)
    backend = make_backend(a.method, facekit=a.facekit, command="blendshapes")
    deltas = backend.target(tp.vertices, tp.faces).blendshapes()
    shapes = tp.to_user(tp.vertices[None] + deltas)
    dt = time.perf_counter() - t0
    col = {n: i for i, n in enumerate(AU_NAMES)}
    nv = mesh.vertices
    rows = []
    for name, art in sorted(read_targets(Path(a.targets), len(nv)).items()):
        ict = arkit_to_ict_names(name)
        if not ict:
            continue
        ours = nv + sum(shapes[col[n]] - nv for n in ict)
        g = art - nv
        den = float(np.linalg.norm(g, axis=1).sum())
        if den == 0:
            continue
        so, sa = edge_stretch(nv, ours, mesh.faces, a.threshold), edge_stretch(nv, art, mesh.faces, a.threshold)
        rows.append({"shape": name, "error": float(np.linalg.norm(ours - art, axis=1).sum() / den),
                     "stretched": int(so.count), "worst": float(so.worst),
                     "artist_stretched": int(sa.count), "artist_worst": float(sa.worst)})
    print(f"{'shape':22s} {'error':>6s} {'>3x ours':>8s} {'worst':>6s} {'artist':>7s} {'worst':>6s}")
    for r in sorted(rows, key=lambda r: -r["error"]):
        print(f"{r['shape']:22s} {r['error']:6.3f} {r['stretched']:8d} {r['worst']:6.1f} "
              f"{r['artist_stretched']:7d} {r['artist_worst']:6.1f}")
    err = np.array([r["error"] for r in rows])
    gate = {r["shape"]: r["stretched"] <= 1.5 * r["artist_stretched"] + 2 for r in rows if r["shape"] in GATED}
    summary = {"median": float(np.median(err)), "mean": float(err.mean()), "better": int((err < 1).sum()),
               "shapes": len(err), "stretch_gate": gate, "seconds": dt, "method": backend.name}
    print(f"median {summary['median']:.3f}, mean {summary['mean']:.3f}, {summary['better']}/{len(err)} better "
          f"than doing nothing; stretch gate {'pass' if all(gate.values()) else 'FAIL'} "
          f"({', '.join(k for k, v in gate.items() if not v) or 'all of ' + ', '.join(gate)}); {dt:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, **summary}, indent=1))
    return 0 if all(gate.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
