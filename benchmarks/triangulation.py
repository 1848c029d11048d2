"""Triangulation invariance of an NFR model: the same ICT test frames on two templates.

    python benchmarks/triangulation.py LOW_DATA HIGH_DATA [--model CKPT] [--max-samples 60]

LOW_DATA / HIGH_DATA: `nfrtool data ict` folders built with the same sizes and seed on the ``low``
and ``high`` templates (so the same identities and frames). Prints, per template, the mean error of
the NFR rows (per vertex, area-weighted) and, on the vertices both templates share (every low
template vertex is one of the high template's), the mean error there: the same surface points, two
triangulations. Each template's errors are centred on its own vertices (as ``nfrtool eval``).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def compare(low: dict, high: dict, method: str) -> dict:
    """Mean errors (mm) of ``method`` in two :func:`nfrtool.evaluate.evaluate` results (made with
    ``keep_predictions``) on the vertex ids both templates share."""
    from nfrtool.nn.evaluate import NEUTRAL, vertex_errors_mm

    common, a, b = np.intersect1d(low["vertex_ids"], high["vertex_ids"], return_indices=True)
    out = {"common_vertices": int(len(common))}
    for name, r, idx in (("low", low, a), ("high", high, b)):
        e = vertex_errors_mm(r["predictions"][method], r["ground_truth"])[:, idx]
        n = vertex_errors_mm(r["predictions"][NEUTRAL], r["ground_truth"])[:, idx]
        out[name] = {"mean_mm": float(r["results"][method]["mean"]), "area_mm": float(r["results"][method]["mean_area"]),
                     "common_mm": float(e.mean()), "common_nothing_mm": float(n.mean())}
    out["common_ratio"] = out["high"]["common_mm"] / out["low"]["common_mm"]
    out["area_ratio"] = out["high"]["area_mm"] / out["low"]["area_mm"]
    return out


def main(argv=None) -> int:
    from nfrtool.core.paths import PACKAGE_MODEL
    from nfrtool.nn.evaluate import METHODS, METHODS_ABS, evaluate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("low")
    ap.add_argument("high")
    ap.add_argument("--model", default=str(PACKAGE_MODEL))
    ap.add_argument("--max-samples", type=int, default=60)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    runs = [evaluate(a.model, d, max_samples=a.max_samples, baseline=False, keep_predictions=True) for d in (a.low, a.high)]
    method = METHODS_ABS[1] if METHODS_ABS[1] in runs[0]["predictions"] else METHODS[2]
    r = compare(*runs, method)
    print(f"{method}, {runs[0]['n_frames']} frames; {r['common_vertices']} shared vertices")
    for name in ("low", "high"):
        x = r[name]
        print(f"  {name:4s}: mean {x['mean_mm']:.3f} mm, area-weighted {x['area_mm']:.3f}, "
              f"on the shared vertices {x['common_mm']:.3f} (doing nothing {x['common_nothing_mm']:.3f})")
    print(f"high / low: shared vertices {r['common_ratio']:.3f}, area-weighted {r['area_ratio']:.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
