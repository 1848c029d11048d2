"""``standardize`` over a folder with ``--jobs 1`` and ``--jobs 2``: throughput and identical outputs.

Run by hand (not a test; needs ../shared and the ICT FaceKit ($NFRTOOL_FACEKIT)):

    python benchmarks/batch.py WORK [--meshes 40] [--jobs 2]
    OPENBLAS_NUM_THREADS=1 python benchmarks/batch.py WORK --worker-threads 1   # one BLAS thread everywhere

The folder: ``--meshes`` copies of the ARKit face mesh (../shared/data/wild), each moved, turned a few
degrees and scaled by its own seed (so no two standardizations are the same work). Both runs go through
:func:`nfrtool.jobs.files.standardize_files` (what the CLI calls), the pool one with spawn workers (their
start-up, the imports and the ICT template load, counted). Prints wall seconds, files per minute, the
speed-up and whether every output is byte-identical; the machine's load average beside it.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("NFRTOOL_SHARED", REPO.parent / "shared"))


def build(work: Path, n: int) -> list[Path]:
    from nfrtool.exchange.mesh import read_mesh, write_mesh

    m = read_mesh(SHARED / "data" / "wild" / "arkit_reference_neutral.obj")
    out = []
    for i in range(n):
        rng = np.random.default_rng(i)
        a = np.radians(rng.uniform(-8, 8))
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        v = rng.uniform(0.9, 1.1) * m.vertices @ R.T + rng.normal(0, 2.0, 3)
        out.append(write_mesh(work / "in" / f"head{i:03d}.obj", m.with_vertices(v)))
    return out


def main() -> None:
    from nfrtool.core import progress
    from nfrtool.jobs.batch import BatchOptions
    from nfrtool.jobs.files import standardize_files

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--meshes", type=int, default=40, help="the issue's figure is for 40 (issue 24)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--worker-threads", type=int, default=None,
                    help="BLAS threads per worker (run the script under OPENBLAS_NUM_THREADS=1 to match the serial run)")
    a = ap.parse_args()
    progress.VERBOSITY = 0
    paths = build(a.work, a.meshes)
    secs = {}
    for jobs in (1, a.jobs):
        t = time.perf_counter()
        res = standardize_files(paths, a.work / f"out{jobs}", batch=BatchOptions(jobs=jobs, worker_threads=a.worker_threads))
        secs[jobs] = time.perf_counter() - t
        assert not res["failed"], res["failed"]
        print(f"--jobs {jobs}: {len(paths)} meshes in {secs[jobs]:.1f} s ({60 * len(paths) / secs[jobs]:.1f} per minute)")
    same = all((a.work / "out1" / p.name).read_bytes() == (a.work / f"out{a.jobs}" / p.name).read_bytes() for p in paths)
    print(f"speed-up --jobs {a.jobs} / --jobs 1: {secs[1] / secs[a.jobs]:.2f}x; outputs identical: {same}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
