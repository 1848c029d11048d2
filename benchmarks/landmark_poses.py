"""Standardization pose over every dev mesh x the 24 axis conventions x 3 unit scales.

For each mesh of ../shared/data/wild (and rigged/, and the ICT neutral when the FaceKit is found)
with its known front/up, the mesh is rotated into each axis convention and scaled by 10, 1 and
0.01 (mm, cm, m when the file is in cm), then standardized with ``units='auto'``. A case is
*right* when it exits 0 with the face looking +z and up +y within 10 degrees, *refused* when it
raises (exit 1, nothing written), and *wrong* otherwise (a wrong pose written with exit 0: the one
outcome that must never happen). Prints a table per mesh and the totals.

    python benchmarks/landmark_poses.py [--quick] [--meshes NAME ...] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
#: file -> (front, up) in the file's own axes (checked on renders)
TRUTH = {
    "wild/arkit_reference_neutral.obj": ("+z", "+y"),
    "wild/biwi_template_faceformer.ply": ("+z", "+y"),
    "wild/coma_template.obj": ("+z", "+y"),
    "wild/flamefitting_scan.obj": ("+z", "+y"),
    "wild/leeperrysmith_head.obj": ("+z", "+y"),
    "wild/mediapipe_canonical_face_model.obj": ("+z", "+y"),
    "wild/meshtalk_face_template.obj": ("+z", "+y"),
    "wild/walt_head.obj": ("+z", "+y"),
    "wild/rigged/rocketbox_f002_head_neutral.obj": ("-y", "+z"),
    "wild/rigged/unity_sloth_neutral.obj": ("+z", "+y"),
}
SCALES = {"x10": 10.0, "x1": 1.0, "x0.01": 0.01}


def axis(name: str) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(name[1])] = 1.0 if name[0] == "+" else -1.0
    return v


def angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 conventions, one scale")
    ap.add_argument("--meshes", nargs="*", help="only these file names")
    ap.add_argument("--json", type=Path, help="write every case here")
    a = ap.parse_args(argv)
    from nfrtool.core.errors import NfrError
    from nfrtool.core.paths import resolve_facekit
    from nfrtool.exchange.mesh import Mesh, read_mesh
    from nfrtool.standardize.pipeline import standardize_mesh
    from nfrtool.standardize.pose import CUBE_ROTATIONS

    cases = dict(TRUTH)
    kit = resolve_facekit(None)
    meshes = {k: SHARED / k for k in cases}
    if kit is not None:
        meshes["ict/generic_neutral_mesh.obj"] = kit / "generic_neutral_mesh.obj"
        cases["ict/generic_neutral_mesh.obj"] = ("+z", "+y")
    if a.meshes:
        meshes = {k: p for k, p in meshes.items() if Path(k).name in a.meshes}
    rots = CUBE_ROTATIONS[::4] if a.quick else CUBE_ROTATIONS
    scales = {"x1": 1.0} if a.quick else SCALES
    rows, total = [], {"right": 0, "refused": 0, "wrong": 0}
    print(f"{'mesh':40s} {'right':>6s} {'refused':>7s} {'wrong':>5s} {'med err':>7s} {'max err':>7s} {'conf':>5s} {'s/mesh':>6s}")
    for key, path in meshes.items():
        m = read_mesh(path)
        front, up = (axis(x) for x in cases[key])
        res = {"right": 0, "refused": 0, "wrong": 0}
        errs, confs, t0 = [], [], time.perf_counter()
        for R in rots:
            for sname, k in scales.items():
                try:
                    _, rep = standardize_mesh(Mesh(k * m.vertices @ R.T, m.faces, path=path), quiet=True)
                except NfrError as exc:
                    res["refused"] += 1
                    rows.append({"mesh": key, "scale": sname, "R": R.tolist(), "outcome": "refused", "error": str(exc)})
                    continue
                Rf = np.asarray(rep.rotation) @ R
                e = max(angle(Rf @ front, np.array([0, 0, 1.0])), angle(Rf @ up, np.array([0, 1.0, 0])))
                outcome = "right" if e <= 10 else "wrong"
                res[outcome] += 1
                errs.append(e)
                confs.append(rep.confidence)
                rows.append({"mesh": key, "scale": sname, "R": R.tolist(), "outcome": outcome, "err_deg": e,
                             "confidence": rep.confidence, "landmarks": {k2: v for k2, v in rep.landmarks.items()
                                                                         if k2 != "points_68"}})
        n = len(rots) * len(scales)
        dt = (time.perf_counter() - t0) / n
        for k2 in total:
            total[k2] += res[k2]
        med = f"{np.median(errs):7.1f}" if errs else "      -"
        mx = f"{np.max(errs):7.1f}" if errs else "      -"
        cf = f"{np.mean(confs):5.2f}" if confs else "    -"
        print(f"{key:40s} {res['right']:3d}/{n:<2d} {res['refused']:7d} {res['wrong']:5d} {med} {mx} {cf} {dt:6.2f}",
              flush=True)
    n = sum(total.values())
    print(f"TOTAL right {total['right']}/{n} = {100 * total['right'] / max(n, 1):.1f} %, refused {total['refused']}, "
          f"wrong (written with exit 0) {total['wrong']}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 1 if total["wrong"] else 0


if __name__ == "__main__":
    sys.exit(main())
