"""Contact sheets of auto-rigged shapes beside an artist's: look before trusting a score.

    python benchmarks/rig_sheets.py NEUTRAL GT OURS_DIR OUT.png [--front -y --up +z] [--shapes a,b,...]

NEUTRAL: the head's rest mesh; GT: the artist's targets (a .zip or folder of <name>.obj, or an .npz
{names, deltas}; ``-``: none, ours only); OURS_DIR: what ``nfrtool blendshapes NEUTRAL -o OURS_DIR --names arkit``
wrote. Each row is one shape: artist front, ours front, artist side, ours side, coloured by the
displacement length (same colour scale per row, yellow = the row's largest artist motion, or
ours without targets).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from nfrtool.exchange.mesh import read_mesh, read_target_deltas
from nfrtool.geometry.render import Renderer, contact_sheet, fit_to_box, heatmap_colors, save_png
from nfrtool.standardize.axes import axes_rotation

DEFAULT_SHAPES = "jawOpen,eyeBlinkLeft,mouthSmileLeft,mouthFunnel,eyeLookOutLeft"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("neutral")
    ap.add_argument("gt")
    ap.add_argument("ours")
    ap.add_argument("out")
    ap.add_argument("--front", default="+z")
    ap.add_argument("--up", default="+y")
    ap.add_argument("--shapes", default=DEFAULT_SHAPES)
    a = ap.parse_args(argv)
    m = read_mesh(a.neutral)
    R = axes_rotation(a.front, a.up)
    P = m.vertices @ R.T
    gt = {k.lower(): v for k, v in read_target_deltas(a.gt, m.vertices).items()} if a.gt != "-" else {}
    # the input's own vertices (a head rigged with its sealed lips split has copies after them)
    ours = {p.stem.lower(): read_mesh(p).vertices[:m.n_vertices] - m.vertices for p in Path(a.ours).glob("*.obj")}
    cells, labels = [], []
    with Renderer(size=256, flat=False) as r:
        for name in a.shapes.split(","):
            k = name.lower()
            g = gt.get(k, np.zeros_like(P))
            o = ours.get(k, np.zeros_like(P))
            vmax = float(np.linalg.norm(g, axis=1).max()) or float(np.linalg.norm(o, axis=1).max()) or 1.0
            for view in ("front", "side"):
                for lab, d in (("artist", g), ("ours", o)):
                    X = fit_to_box(P + d @ R.T, reference=P)
                    img, _ = r.render(X, m.faces, view=view, color=heatmap_colors(np.linalg.norm(d, axis=1), vmax))
                    cells.append(img)
                    labels.append(f"{name} {lab} {view}")
    save_png(a.out, contact_sheet(cells, 4, labels))
    print(a.out)


if __name__ == "__main__":
    main()
