"""Per-frame cost of ``retarget`` end to end (OBJ in, OBJ out), on the transfer path and the rig path.

Run by hand (not a test; needs ../shared, the ICT FaceKit ($NFRTOOL_FACEKIT) and pymeshlab):

    python benchmarks/perframe.py WORK build [--frames 120]   # both cases, WORK/{real,ict}/src + target.obj
    python benchmarks/perframe.py WORK run [--only real|ict] [--counts 24,120]
    python benchmarks/perframe.py WORK stages [--frames 120]   # the transfer path step by step

Cases (the kinds of issue 24's table):

* ``real``: real speech-like motion not made by ICT: the ARKit face mesh (../shared/data/wild) driven by
  Live Link frames (alexdjulin_rom_3.csv) through its artist's own targets, onto a re-proportioned copy
  remeshed to ~10k triangles, ``--source-neutral`` given: the ``transfer`` path (deformation transfer);
* ``ict``: ICT-made motion: ICT identity 92 posed by the same frames on a 7k-triangle remesh, onto
  identity 96 remeshed to ~10k triangles, no neutral: the rig path (``motion: rig weights``; the same fit
  ``encode`` runs). The AU error of the weights found (``--codes``) against the known ones is printed.

``run`` calls :func:`nfrtool.jobs.retarget.retarget` in this process for the first 24 and the first 120
frames (``--counts``), after one warm-up run that fills the content-keyed fit cache (targets, registration)
as a user's second run would (``--no-warmup`` when an earlier run filled it); the marginal cost per frame is the difference of the two runs divided by the
difference of the frame counts. It prints the report's own timings (preparation vs per frame) and the
machine's load average.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("NFRTOOL_SHARED", REPO.parent / "shared"))
WILD = SHARED / "data" / "wild"
CSV = SHARED / "data" / "arkit" / "alexdjulin_rom_3.csv"


def _livelink(path: Path, names: list[str]) -> np.ndarray:
    """Live Link CSV -> (N, len(names)) weights by (case-folded, ``_L`` = Left) name, clipped to [0, 1]."""
    rows = list(csv.reader(open(path, newline="")))
    col = {h.strip().lower().replace("_", ""): i for i, h in enumerate(rows[0])}

    def key(n: str) -> list[str]:
        base, side = (n[:-2], n[-1]) if n[-2:] in ("_L", "_R") else (n, "")
        b = base.lower().replace("_", "")
        return [b + {"L": "left", "R": "right", "": ""}[side], b]

    idx = [next((col[c] for c in key(n) if c in col), None) for n in names]
    W = np.zeros((len(rows) - 1, len(names)))
    for r, row in enumerate(rows[1:]):
        for j, i in enumerate(idx):
            if i is not None and i < len(row) and row[i]:
                W[r, j] = float(row[i])
    return np.clip(W, 0, 1)


def _resample(v: np.ndarray, f: np.ndarray, n_faces: int, subdivide: int = 0):
    """(Loop-subdivided ``subdivide`` times, then) quadric decimation of (v, f) to ``n_faces``: (faces, tri,
    bary) of the new vertices on (v, f)."""
    import pymeshlab

    from nfrtool.geometry.proximity import closest_points

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f))
    if subdivide:
        ms.meshing_surface_subdivision_loop(iterations=subdivide)
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(n_faces), preserveboundary=True,
                                                preservenormal=True, planarquadric=True)
    m = ms.current_mesh()
    c = closest_points(v, f, m.vertex_matrix().astype(np.float64))
    return m.face_matrix().astype(np.int64), c.triangle, c.bary


def _carry(posed: np.ndarray, f: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    return np.einsum("nk,...nkd->...nd", bary, posed[..., f[tri], :])


def _frames(W: np.ndarray, n: int) -> np.ndarray:
    """``n`` consecutive frames of the recording from its most active stretch (speech-like motion)."""
    act = np.convolve(W.sum(1), np.ones(n), "valid")
    s = int(np.argmax(act))
    return W[s:s + n]


def build(work: Path, n: int) -> None:
    from nfrtool.exchange.mesh import read_mesh, write_mesh
    from nfrtool.faces.facekit import FaceKit
    from nfrtool.faces.ict import make_template

    sys.path.insert(0, str(SHARED / "tools"))
    import realmotion as rm  # the shared tool's identity change

    m = read_mesh(WILD / "arkit_reference_neutral.obj")
    names, D = rm.arkit_targets(m.vertices)
    W = _frames(_livelink(CSV, names), n)
    t0 = rm.change_identity(m.vertices, 1.0, 1)
    nf, tri, bary = _resample(t0, m.faces, 10000, subdivide=3)
    d = work / "real"
    write_mesh(d / "target.obj", vertices=_carry(t0, m.faces, tri, bary), faces=nf)
    write_mesh(d / "source_neutral.obj", vertices=m.vertices, faces=m.faces)
    for j in range(n):
        write_mesh(d / "src" / f"f{j:04d}.obj", vertices=m.vertices + np.tensordot(W[j], D, 1), faces=m.faces)
    full = FaceKit.resolve(None).rig(progress=False)
    high = full.restrict(make_template(full, "high"))
    Wi = _frames(_livelink(CSV, list(full.names)), n)
    ida, idb = np.zeros(100), np.zeros(100)
    ida[92], idb[96] = 1.0, 1.0
    f1, t1, b1 = _resample(high.evaluate(ida), high.faces, 7000)
    f2, t2, b2 = _resample(high.evaluate(idb), high.faces, 10000)
    src = _carry(high.evaluate(np.tile(ida, (n, 1)), Wi), high.faces, t1, b1)
    d = work / "ict"
    write_mesh(d / "target.obj", vertices=_carry(high.evaluate(idb), high.faces, t2, b2), faces=f2)
    for j in range(n):
        write_mesh(d / "src" / f"f{j:04d}.obj", vertices=src[j], faces=f1)
    np.savetxt(d / "weights.csv", Wi, delimiter=",")
    print(f"built {n} frames: real ({len(nf)} target triangles), ict ({len(f2)} target triangles) in {work}")


def _one(case: Path, k: int, codes: bool) -> tuple[float, dict]:
    """retarget of the first ``k`` frames of ``case``: (wall seconds, report)."""
    from nfrtool.jobs.retarget import retarget

    src = sorted((case / "src").glob("*.obj"))[:k]
    tmp = Path(tempfile.mkdtemp(prefix="perframe-"))
    try:
        t = time.perf_counter()
        neutral = case / "source_neutral.obj" if (case / "source_neutral.obj").exists() else None
        rep = retarget([str(p) for p in src], case / "target.obj", tmp / "out", method="transfer",
                       source_neutral=neutral, codes=tmp / "codes.csv" if codes else None)
        dt = time.perf_counter() - t
        if codes:
            w = np.loadtxt(tmp / "codes.csv", delimiter=",", skiprows=1, usecols=range(1, 54), ndmin=2)
            rep["au_mae"] = float(np.abs(w - np.loadtxt(case / "weights.csv", delimiter=",")[:k]).mean())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dt, rep


def run(work: Path, only: str | None, counts: tuple[int, int], warmup: bool = True) -> dict:
    from nfrtool.core import progress

    progress.VERBOSITY = 0
    res = {}
    for name in ("real", "ict"):
        if only and name != only:
            continue
        case = work / name
        codes = (case / "weights.csv").exists()
        if warmup:
            _one(case, counts[0], codes)  # warm-up: fills the fit cache (target fit, registration)
        a, ra = _one(case, counts[0], codes)
        b, rb = _one(case, counts[1], codes)
        per = 1000 * (b - a) / (counts[1] - counts[0])
        res[name] = {"seconds": {counts[0]: a, counts[1]: b}, "per_frame_ms": per, "motion": rb.get("motion"),
                     "timings": rb.get("timings"), "au_mae": rb.get("au_mae")}
        print(f"{name}: {counts[0]} frames {a:.2f} s, {counts[1]} frames {b:.2f} s -> {per:.1f} ms per extra frame "
              f"(motion: {rb.get('motion')}; preparation ~{a - counts[0] * per / 1000:.1f} s)"
              + (f"; AU MAE {rb['au_mae']:.5f}" if rb.get("au_mae") is not None else ""))
        if rb.get("timings"):
            print("   report timings (120 frames): " + ", ".join(f"{k} {v:.3f}" for k, v in rb["timings"].items()
                                                             if isinstance(v, float)))
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return res


def stages(work: Path, n: int = 120) -> dict:
    """The transfer path of ``real`` step by step over ``n`` frames, in ms per frame: read (OBJ, the
    sequence reader), stabilise (the source's fixed standardization applied to every frame), gradients
    (Jacobians, mixed onto the target), solve (batched right-hand sides + back-substitution), map back
    (to the user frame), write (OBJ)."""
    from nfrtool.backends.transfer import TransferBackend, transfer_frames
    from nfrtool.core import progress
    from nfrtool.exchange.mesh import read_mesh, write_mesh
    from nfrtool.exchange.sequence import read_sequence
    from nfrtool.standardize.frame import prepare, prepare_sequence

    progress.VERBOSITY = 0
    case = work / "real"
    paths = sorted((case / "src").glob("*.obj"))[:n]
    nm, tg = read_mesh(case / "source_neutral.obj"), read_mesh(case / "target.obj")
    tp = prepare(tg, True, "auto", None)
    be = TransferBackend()
    tt = be.target(tp.vertices, tp.faces)
    ms: dict[str, float] = {}

    def clock(name, fn):
        t = time.perf_counter()
        out = fn()
        ms[name] = 1000 * (time.perf_counter() - t) / len(paths)
        return out

    first, frames = clock("read", lambda: read_sequence(paths))
    sp, _ = prepare_sequence(nm, frames[:1], True, "auto", None)  # the fixed transform (preparation)
    canon = clock("stabilise", lambda: sp.to_canonical(frames))
    neutral = sp.to_canonical(nm.vertices)
    corr = tt.correspondence(neutral, sp.faces)  # preparation (cached registration)
    tim: dict = {}
    X = clock("gradients+solve", lambda: transfer_frames(neutral, canon, sp.faces, corr, tt.solver, tt.vertices,
                                                           batch=be.params.batch, progress=False, timings=tim,
                                                           params=be.params))
    ms["solve"] = 1000 * tim["poisson_s"] / len(paths)
    ms["gradients"] = ms.pop("gradients+solve") - ms["solve"]
    user = clock("map back", lambda: tp.to_user(X))
    tmp = Path(tempfile.mkdtemp(prefix="perframe-"))
    clock("write", lambda: [write_mesh(tmp / f"f{i:04d}.obj", tg.with_vertices(user[i])) for i in range(len(paths))])
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"transfer path, {len(paths)} frames ({first.n_vertices} source vertices -> {len(tg.vertices)} target "
          f"vertices, {len(tg.faces)} triangles), ms per frame: " + ", ".join(f"{k} {v:.2f}" for k, v in ms.items())
          + f"; total {sum(ms.values()):.1f} (write runs on its own thread in retarget)")
    return ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("what", choices=["build", "run", "stages"])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--only", choices=["real", "ict"], default=None)
    ap.add_argument("--counts", default="24,120")
    ap.add_argument("--no-warmup", action="store_true", help="the fit cache is already warm (an earlier run)")
    a = ap.parse_args()
    if a.what == "build":
        build(a.work, a.frames)
    elif a.what == "stages":
        stages(a.work, a.frames)
    else:
        c = tuple(int(x) for x in a.counts.split(","))
        (a.work / "perframe.json").write_text(json.dumps(run(a.work, a.only, c, not a.no_warmup), indent=1, default=str))


if __name__ == "__main__":
    main()
