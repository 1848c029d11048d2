"""`nfrtool encode` of single expression meshes with no neutral: AU error on held-out ICT identities
rendered onto new triangulations (issue 23's "single-mesh encode" figure).

    python benchmarks/encode_single.py [--facekit DIR] [--n 24] [--method auto|rig|nfr] [--csv REC.csv]
                                       [--json OUT.json]

Each case is one mesh on its own: a test identity (N(0, 1) on all 100 ICT identity modes, so non-zero
on the modes 90-99 no training identity uses, :func:`nfrtool.nn.data.test_identities`) with one
expression (half random AU vectors as ICT-Random-AU draws them, half frames of a Live Link recording
no packaged training used: ``alexdjulin_rom_3.csv`` by default), on ICT's face template, retriangulated
(:func:`nfrtool.faces.augment.retriangulate`, ratio 0.6-1.4), written as OBJ and encoded exactly as a
user runs ``nfrtool encode MESH -o OUT`` (no ``--neutral``; each mesh is its own subject). Printed: AU
mean absolute error over the 53 ICT weights against the truth, and doing nothing's (all zeros), per
kind and overall.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from nfrtool.exchange.mesh import Mesh, write_mesh
from nfrtool.exchange.names import AU_NAMES
from nfrtool.exchange.weights import read_livelink, read_weights
from nfrtool.faces.augment import retriangulate
from nfrtool.faces.facekit import FaceKit
from nfrtool.jobs.retarget import encode
from nfrtool.nn.data import random_aus, test_identities

ARKIT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "arkit"


def cases(fk: FaceKit, n: int, csv: Path, seed: int = 7) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """[(kind, vertices (V, 3) cm, faces, true AU weights (53,))] of ``n`` single meshes."""
    rig = fk.rig("low", progress=False)
    rng = np.random.default_rng(seed)
    ids = test_identities(rng, n)
    half = n // 2
    rec = np.asarray(read_livelink(csv)[0], np.float64) if csv.exists() else np.zeros((0, len(AU_NAMES)))
    aus = random_aus(rng, half)
    if len(rec):
        real = rec[np.linspace(0, len(rec) - 1, n - half).round().astype(int)]
    else:
        real = random_aus(rng, n - half)
    out = []
    for i in range(n):
        kind, w = ("random", aus[i]) if i < half else ("real", real[i - half])
        V = rig.evaluate(ids[i], w)
        rt = retriangulate(V, rig.faces, ratio=float(rng.uniform(0.6, 1.4)))
        out.append((kind, rt.shapes[0], rt.faces, np.asarray(w, np.float64)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--facekit", default=None)
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--method", default="auto")
    ap.add_argument("--csv", type=Path, default=ARKIT / "alexdjulin_rom_3.csv")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    fk = FaceKit.of(a.facekit)
    cs = cases(fk, a.n, a.csv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for i, (kind, V, F, w) in enumerate(cs):
            p = Path(tmp) / f"case{i:03d}.obj"
            write_mesh(p, Mesh(V, F))
            res = encode([str(p)], Path(tmp) / f"out{i:03d}.csv", method=a.method, facekit=fk)
            z = np.asarray(read_weights(res["output"])[0], np.float64)[0, :len(AU_NAMES)]
            rows.append({"kind": kind, "au_mae": float(np.abs(z - w).mean()), "zeros": float(np.abs(w).mean()),
                         "vertices": int(len(V))})
            print(f"case {i:2d} {kind:6s} {len(V):5d} vertices: AU MAE {rows[-1]['au_mae']:.4f} "
                  f"(zeros {rows[-1]['zeros']:.4f})", flush=True)
        secs = time.perf_counter() - t0
    summary = {}
    for kind in ("random", "real", "all"):
        sel = [r for r in rows if kind == "all" or r["kind"] == kind]
        if sel:
            summary[kind] = {"au_mae": float(np.mean([r["au_mae"] for r in sel])),
                             "zeros": float(np.mean([r["zeros"] for r in sel])), "n": len(sel)}
            print(f"{kind:6s}: AU MAE {summary[kind]['au_mae']:.4f}, doing nothing {summary[kind]['zeros']:.4f} "
                  f"({len(sel)} meshes)")
    print(f"method {res.get('method')}, {secs:.0f} s for {len(rows)} meshes (one at a time, standardization "
          f"included)")
    if a.json:
        a.json.write_text(json.dumps({"method": res.get("method"), "summary": summary, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
