"""ICT FaceKit load times (cold parse vs cached) and dataset sample throughput.

Usage: python benchmarks/ict.py [FACEKIT_DIR] [ARKIT_CSV]
(default: the extracted test copy under $NFRTOOL_CACHE/test-data and ../shared/data/arkit).
The cold load parses into a temporary cache folder, so the user's cache is not touched.
"""
from __future__ import annotations

import glob
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _default_facekit() -> Path:
    cache = Path(os.environ.get("NFRTOOL_CACHE", Path.home() / ".cache" / "nfrtool"))
    hits = sorted(glob.glob(str(cache / "test-data" / "ict-*" / "ICT-FaceKit")))
    if not hits:
        sys.exit("no ICT-FaceKit found: pass its folder (or run the tests once to extract it)")
    return Path(hits[-1])


def main() -> None:
    from nfrtool.core import progress
    from nfrtool.faces.ict import load_rig, make_template
    from nfrtool.nn.data import ICTDataset, build_dataset

    progress.VERBOSITY = 0
    facekit = Path(sys.argv[1]) if len(sys.argv) > 1 else _default_facekit()
    csv = Path(sys.argv[2]) if len(sys.argv) > 2 else REPO.parent / "shared" / "data" / "arkit" / "alexdjulin_rom_3.csv"
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        rig = load_rig(facekit, cache_dir=tmp, progress=False)
        cold = time.perf_counter() - t
        t = time.perf_counter()
        rig = load_rig(facekit, cache_dir=tmp, progress=False)
        warm = time.perf_counter() - t
        t = time.perf_counter()
        low = make_template(rig, "low", cache_dir=tmp)
        tcold = time.perf_counter() - t
        t = time.perf_counter()
        low = make_template(rig, "low", cache_dir=tmp)
        twarm = time.perf_counter() - t
        print(f"ICT load: cold parse {cold:.2f} s, cached {warm:.3f} s")
        print(f"low template: build {tcold:.2f} s, cached {twarm:.3f} s "
              f"({low.n_vertices} vertices, {low.n_faces} faces)")
        out = Path(tmp) / "ds"
        build_dataset(facekit, out, [csv] if csv.is_file() else [], rig=rig, cache_dir=tmp,
                      n_random_aus=64, n_real_ids=4, n_real_frames=64)
        ds = ICTDataset(out, rig=rig)
        n = min(len(ds), 1000)
        ds[0]
        t = time.perf_counter()
        for i in range(n):
            ds[i]
        single = n / (time.perf_counter() - t)
        t = time.perf_counter()
        for s in range(0, n, 64):
            ds.batch(np.arange(s, min(n, s + 64)))
        batched = n / (time.perf_counter() - t)
        print(f"dataset ({low.n_vertices}-vertex template): {single:.0f} samples/s one by one, "
              f"{batched:.0f} samples/s in batches of 64")


if __name__ == "__main__":
    main()
