"""Eye and mouth corners found by the landmarks, against the corners of the mesh's own openings.

    python benchmarks/landmark_corners.py [--sheet OUT.png] [--json OUT.json]

For each rigged dev head (the ARKit face mesh, the Rocketbox game avatar, the sloth) the neutral is
standardized as ``nfrtool standardize`` does it, and the six corner landmarks it reports (Multi-PIE
36, 39, 42, 45: eye corners; 48, 54: mouth corners; canonical frame) are compared with the reference
corners: the two ends (least and most canonical x) of the mesh's own eye and mouth openings (the
boundary loops nearest each landmark pair, of the surface standardization kept: not the rims of set-aside
parts such as eyeball caps), or, where the surface has no such opening (a sealed
mouth), the vertices listed in ``MANUAL`` (picked on a front render with their ids drawn). ``--sheet``
draws both on each head (blue: landmarks with the lid and inner lip lines, red: reference) to check the
references by eye. Prints the distance (mm) of each corner and the mean per head; the goal of issue 21
is <= 3 mm each.

Where the kept surface has an eye opening, standardization now places the eye corner and lid
landmarks on it (``FaceFindParams.snap_openings``), so there the distance is 0 by construction and what
is checked is that the right loop was taken (on the sheet); the landmark model's own corners' distance
from it is printed as the report's ``snapped_to_openings`` (mean of the two corners, mm).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from nfrtool.exchange.mesh import read_mesh
from nfrtool.geometry.align import apply_matrix
from nfrtool.geometry.mesh import boundary_loops
from nfrtool.standardize.frame import prepare

WILD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "wild"
HEADS = {"arkit": "arkit_reference_neutral.obj", "rocketbox": "rigged/rocketbox_f002_head_neutral.obj",
         "sloth": "rigged/unity_sloth_neutral.obj"}
#: head -> {corner: user-mesh vertex id} where the mesh has no opening there (checked on renders)
#: Rocketbox: its eyes are sealed and its mouth was split from a sealed one, so the corners are the tips of
#: its visible eye almonds and lip outline, picked on a 2048 px front render (the frontmost vertex within 7 px
#: of each tip)
MANUAL: dict[str, dict[str, int]] = {"rocketbox": {"eye_outer_right": 1177, "eye_inner_right": 1182,
                                                   "eye_inner_left": 1730, "eye_outer_left": 1713,
                                                   "mouth_right": 1157, "mouth_left": 1649}}
CORNERS = {"eye_outer_right": 36, "eye_inner_right": 39, "eye_inner_left": 42, "eye_outer_left": 45,
           "mouth_right": 48, "mouth_left": 54}
PAIRS = (("eye_outer_right", "eye_inner_right"), ("eye_inner_left", "eye_outer_left"),
         ("mouth_right", "mouth_left"))


def reference_corners(tp, lm: np.ndarray, name: str) -> dict[str, np.ndarray]:
    """{corner: canonical point} from the user mesh's openings (see module docstring)."""
    user = apply_matrix(tp.matrix, tp.user.vertices)
    kept = np.zeros(tp.user.n_vertices, bool)
    kept[tp.kept] = True  # the surface standardization kept: an eyeball cap's rim is no eye opening
    loops = [lp for lp in boundary_loops(tp.user.faces) if len(lp) >= 6 and kept[lp].all()]
    out = {}
    for a, b in PAIRS:
        mid = 0.5 * (lm[CORNERS[a]] + lm[CORNERS[b]])
        width = float(np.linalg.norm(lm[CORNERS[a]] - lm[CORNERS[b]]))
        best = None
        for lp in loops:
            P = user[lp]
            d = float(np.linalg.norm(P.mean(0) - mid))
            span = float(np.ptp(P[:, 0]))
            if d < 0.5 * width and 0.5 * width < span < 2.0 * width and (best is None or d < best[0]):
                best = (d, P)
        if best is not None:
            P = best[1]
            ends = (P[np.argmin(P[:, 0])], P[np.argmax(P[:, 0])])
            # subject's right is canonical -x
            out[a], out[b] = ends if lm[CORNERS[a]][0] < lm[CORNERS[b]][0] else ends[::-1]
    for corner, vid in MANUAL.get(name, {}).items():
        out[corner] = user[vid]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sheet", type=Path)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    rows, images = {}, []
    for name, rel in HEADS.items():
        tp = prepare(read_mesh(WILD / rel), True, "auto")
        lm = tp.landmarks()
        if lm is None:
            print(f"{name}: no landmarks ({(tp.report.get('landmarks') or {}).get('source')})")
            continue
        ref = reference_corners(tp, lm, name)
        d = {c: round(10 * float(np.linalg.norm(lm[k] - ref[c])), 2) for c, k in CORNERS.items() if c in ref}
        dxy = {c: round(10 * float(np.linalg.norm((lm[k] - ref[c])[:2])), 2) for c, k in CORNERS.items() if c in ref}
        print(f"{name:10s} in the image plane (x, y): " + "  ".join(f"{c} {v:.1f}" for c, v in dxy.items()))
        rows[name] = d
        snapped = (tp.report.get("landmarks") or {}).get("snapped_to_openings") or {}
        if snapped:
            print(f"{name:10s} snapped onto its openings; the landmark model's corners were off by: "
                  + "  ".join(f"{k} {10 * v:.1f} mm" for k, v in snapped.items()))
        vals = list(d.values())
        print(f"{name:10s} " + "  ".join(f"{c} {v:.1f}" for c, v in d.items())
              + (f"  | mean {np.mean(vals):.2f} mm, max {np.max(vals):.2f} mm" if vals else "  | no reference"))
        if a.sheet:
            from nfrtool.geometry.render import Renderer, draw_points, project_front

            ren = Renderer(768, flat=False)
            img = ren.render(tp.vertices, tp.faces)[0]
            if ref:
                img = draw_points(img, project_front(np.array(list(ref.values())), 768), color=(0.95, 0.1, 0.1),
                                  radius=3)
            lines = [k for k in list(range(36, 48)) + list(range(60, 68)) if np.all(np.isfinite(lm[k]))]
            img = draw_points(img, project_front(lm[lines], 768), color=(0.2, 0.8, 0.95), radius=1)
            img = draw_points(img, project_front(lm[list(CORNERS.values())], 768), radius=2)
            images.append((img[150:620, 150:620], name))
    if a.sheet and images:
        from nfrtool.geometry.render import contact_sheet, save_png

        save_png(a.sheet, contact_sheet([i for i, _ in images], len(images), [n for _, n in images]))
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
