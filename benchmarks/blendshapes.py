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

``--ceiling`` also prints what *no* carrying of ICT's shapes one-to-one can beat, measured against the
artist's targets (oracles, for judging a goal; never used by nfrtool): each of our shapes at its best
amplitude (one scale per shape), and the best non-negative mixture of all 53 of our shapes per artist
shape (L1, iteratively reweighted). ARKit face mesh: 0.556 and 0.477 (ours 0.607): the remaining
error is where ICT's shapes differ from this artist's, not how they are carried.

``--no-targets`` (any mesh, e.g. another wild head): only the edges stretched beyond 3x per shape.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from nfrtool.backends import make_backend
from nfrtool.exchange.mesh import read_mesh
from nfrtool.exchange.names import AU_NAMES, arkit_to_ict_names
from nfrtool.geometry.mesh import edge_stretch
from nfrtool.standardize.frame import prepare

WILD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "wild"
GATED = ("jawOpen", "mouthFunnel", "mouthPucker", "eyeBlinkLeft", "eyeBlinkRight")


def read_targets(path: Path, neutral: np.ndarray) -> dict[str, np.ndarray]:
    """ARKit-named target meshes (name -> (V, 3)) from a zip or folder of ``<name>.obj`` or an ``.npz``
    of deltas (:func:`nfrtool.exchange.mesh.read_target_deltas`); the neutral and visemes left out."""
    from nfrtool.exchange.mesh import read_target_deltas

    return {k: neutral + d for k, d in read_target_deltas(path, neutral).items()
            if k.lower() != "neutral" and not k.lower().startswith("viseme")}


def ceiling(nv: np.ndarray, shapes: np.ndarray, targets: dict, col: dict, n_iter: int = 15) -> dict:
    """Oracle medians of the relative error: (``scale``) each of our shapes (or split pair) at its best
    amplitude in [0, 3]; (``mix``) the best non-negative combination of all our shapes (K, V, 3), L1
    in the per-vertex distance by iteratively reweighted least squares."""
    from scipy.optimize import nnls

    B = (shapes - nv).reshape(len(shapes), -1).T  # (3V, K)
    e_scale, e_mix = [], []
    for name, art in targets.items():
        ict = arkit_to_ict_names(name)
        g = art - nv
        den = float(np.linalg.norm(g, axis=1).sum())
        if not ict or den == 0:
            continue
        ours = sum(shapes[col[n]] - nv for n in ict)
        e_scale.append(min(np.linalg.norm(s * ours - g, axis=1).sum() / den for s in np.linspace(0, 3, 121)))
        wv = np.ones(len(g))
        for _ in range(n_iter):
            sw = np.repeat(np.sqrt(wv), 3)
            w, _ = nnls(B * sw[:, None], g.reshape(-1) * sw)
            r = np.linalg.norm((B @ w).reshape(-1, 3) - g, axis=1)
            wv = 1.0 / np.maximum(r, 1e-4 * r.max())
        e_mix.append(r.sum() / den)
    return {"scale": float(np.median(e_scale)), "mix": float(np.median(e_mix))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("neutral", nargs="?", default=str(WILD / "arkit_reference_neutral.obj"))
    ap.add_argument("targets", nargs="?", default=str(WILD / "arkit_reference_blendshapes.zip"))
    ap.add_argument("--facekit", default=None)
    ap.add_argument("--method", default="rig")
    ap.add_argument("--threshold", type=float, default=3.0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--ceiling", action="store_true", help="oracle bounds against the artist's targets")
    ap.add_argument("--no-targets", action="store_true", help="stretch counts only (a mesh without targets)")
    a = ap.parse_args(argv)
    mesh = read_mesh(a.neutral)
    t0 = time.perf_counter()
    tp = prepare(mesh, True, "auto", a.facekit, split_lips=True)  # as the CLI prepares a head to rig
    backend = make_backend(a.method, facekit=a.facekit, command="blendshapes")
    deltas = backend.target(tp.vertices, tp.faces, landmarks=tp.landmarks()).blendshapes()
    split = tp.user.vertices  # the head as rigged: the input, or its sealed lips split (copies appended)
    shapes_split = split + tp.shape_deltas(deltas)  # as the CLI exports them (eyeLook* turn the eyeballs)
    shapes = shapes_split[:, :mesh.n_vertices]  # the input's own vertices, compared with the artist's
    if len(split) > mesh.n_vertices:
        print(f"sealed lips split: {len(split) - mesh.n_vertices} vertices added (stretch counted on the split mesh)")
    dt = time.perf_counter() - t0
    col = {n: i for i, n in enumerate(AU_NAMES)}
    nv = mesh.vertices
    if a.no_targets:
        st = edge_stretch(split, shapes_split, tp.user.faces, a.threshold)
        for k in np.argsort(-st.count):
            if st.count[k]:
                print(f"{AU_NAMES[k]:22s} {int(st.count[k]):5d} edges > {a.threshold:g}x (worst {st.worst[k]:.1f})")
        print(f"{int(st.count.sum())} edges > {a.threshold:g}x over {len(shapes)} shapes; {dt:.0f} s")
        return 0
    rows = []
    for name, art in sorted(read_targets(Path(a.targets), nv).items()):
        ict = arkit_to_ict_names(name)
        if not ict:
            continue
        ours = nv + sum(shapes[col[n]] - nv for n in ict)
        ours_split = split + sum(shapes_split[col[n]] - split for n in ict)
        g = art - nv
        den = float(np.linalg.norm(g, axis=1).sum())
        if den == 0:
            continue
        so = edge_stretch(split, ours_split, tp.user.faces, a.threshold)
        sa = edge_stretch(nv, art, mesh.faces, a.threshold)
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
    if a.ceiling:
        summary["ceiling"] = ceiling(nv, shapes, read_targets(Path(a.targets), nv), col)
        print("ceiling (oracles against the artist's targets): best amplitude per shape median {scale:.3f}, "
              "best non-negative mixture of all {n} shapes median {mix:.3f}".format(n=len(shapes), **summary["ceiling"]))
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, **summary}, indent=1))
    return 0 if all(gate.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
