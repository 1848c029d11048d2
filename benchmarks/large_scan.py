"""A 1.5M-triangle scan through ``nfrtool standardize``: wall seconds and peak RSS (issue 24, part 4).

Run by hand (not a test; needs ../shared and the ICT FaceKit ($NFRTOOL_FACEKIT)):

    python benchmarks/large_scan.py [WORK] [--faces 1500000] [--mesh flamefitting_scan] [--keep]

The input: a wild scan of ../shared/data/wild (default ``flamefitting_scan.obj``, 94k triangles)
subdivided (midpoint, 4 triangles per triangle) until it has at least ``--faces`` triangles, with a
little normal noise on the new vertices (0.02 % of the head's size), written to WORK/big.obj (WORK
default: a temporary folder). Then ``nfrtool standardize WORK/big.obj -o WORK/out`` runs as a child
process; prints its wall seconds, its peak RSS (``resource.getrusage(RUSAGE_CHILDREN)``, the largest
child: here the one CLI run), the counts in and out, and the machine's load average beside it.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("NFRTOOL_SHARED", REPO.parent / "shared"))


def subdivided(v: np.ndarray, f: np.ndarray, faces: int, noise: float = 2e-4, seed: int = 0):
    """(v, f) midpoint-subdivided until it has >= ``faces`` triangles; the new vertices get normal noise
    of ``noise`` x the bounding box's largest side (the original vertices keep their place and ids)."""
    import trimesh.remesh

    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    n0 = len(v)
    while len(f) < faces:
        v, f = trimesh.remesh.subdivide(v, f)
    rng = np.random.default_rng(seed)
    v = np.array(v, np.float64)
    v[n0:] += rng.normal(0.0, noise * float(np.ptp(v, axis=0).max()), (len(v) - n0, 3))
    return v, np.asarray(f, np.int64)


def build(work: Path, faces: int, mesh: str = "flamefitting_scan") -> Path:
    """Write WORK/big.obj (see the module docstring) unless it is there with enough faces."""
    from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh

    out = work / "big.obj"
    meta = work / "big.json"
    want = {"mesh": mesh, "faces": faces}
    if out.exists() and meta.exists() and json.loads(meta.read_text()) == want:
        return out
    m = read_mesh(SHARED / "data" / "wild" / f"{mesh}.obj")
    v, f = subdivided(m.vertices, m.faces, faces)
    write_mesh(out, Mesh(v, f))
    meta.write_text(json.dumps(want))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("work", type=Path, nargs="?", default=None)
    ap.add_argument("--faces", type=int, default=1_500_000)
    ap.add_argument("--mesh", default="flamefitting_scan")
    ap.add_argument("--keep", action="store_true", help="keep a temporary WORK folder")
    ap.add_argument("--quiet", action="store_true", help="no progress bars from the CLI run")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="nfrtool-large-"))
    work.mkdir(parents=True, exist_ok=True)
    big = build(work, a.faces, a.mesh)
    out = work / "out"
    cmd = [sys.executable, "-c", "from nfrtool.cli import main; main()", "standardize", str(big), "-o", str(out), "--json", str(work / "report.json")]
    if a.quiet:
        cmd.insert(3, "--quiet")  # a global option, before the command
    t = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=REPO)
    secs = time.perf_counter() - t
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB on Linux
    rep = json.loads((work / "report.json").read_text())
    print(f"standardize {big.name}: {rep.get('n_faces_in')} triangles in, {rep.get('n_faces_out')} out, "
          f"{rep.get('n_vertices_out')} vertices; {secs:.1f} s wall, peak RSS {peak_mb:.0f} MB; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if a.work is None and not a.keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
