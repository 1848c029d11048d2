"""File-level classical deformation transfer (the baseline NFR is compared with)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.core.progress import progress_bar
from nfrtool.exchange.mesh import MESH_SUFFIXES, WRITE_SUFFIXES, read_mesh, write_mesh
from nfrtool.exchange.sequence import BackgroundWriter, output_paths, read_sequence, resolve_inputs
from nfrtool.geometry.poisson import PoissonSolver, deformation_transfer


def read_correspondence(path: str | Path, n_target: int, n_source: int) -> np.ndarray:
    """(n_target,) int64 source vertex per target vertex, from .npy or a text file (one index per line)."""
    import warnings

    path = Path(path)
    if path.is_file() and path.stat().st_size == 0:
        raise NfrError("empty correspondence file", path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # loadtxt's "input contained no data": reported below
            if path.suffix == ".npy":
                corr = np.load(path, allow_pickle=False)  # never unpickle objects from a data file
            else:
                corr = np.loadtxt(path, dtype=np.int64, ndmin=1)
        corr = np.asarray(corr).reshape(-1)
        whole = np.issubdtype(corr.dtype, np.floating) and np.all(np.isfinite(corr)) and np.all(corr == np.rint(corr))
        if not (np.issubdtype(corr.dtype, np.integer) or whole):
            raise ValueError(f"entries are {corr.dtype}, not integer vertex indices")
    except (ValueError, OSError, EOFError, UnicodeDecodeError) as exc:
        why = "binary data" if isinstance(exc, UnicodeDecodeError) else str(exc).split(". ")[0]
        if "pickle" in why.lower():
            with open(path, "rb") as fh:
                npy = fh.read(6) == b"\x93NUMPY"
            why = ("holds pickled objects; nfrtool refuses to load arbitrary objects" if npy
                   else "not a .npy array (garbage or another format)")
        raise NfrError(f"not a vertex correspondence file ({why})", path) from None
    corr = corr.astype(np.int64)
    if len(corr) != n_target:
        raise NfrError(f"{len(corr)} entries, the target has {n_target} vertices", path)
    if corr.min() < 0 or corr.max() >= n_source:
        raise NfrError(f"source index out of range (source has {n_source} vertices)", path)
    return corr


def transfer_files(src_neutral: str | Path, posed_specs: list[str], tgt_neutral: str | Path, out: Path,
                   correspondence: str | Path | None = None, skip_existing: bool = False,
                   batch: int = 64) -> dict:
    """Transfer each posed source mesh onto the target neutral and write the results.

    ``out`` is a mesh file when there is one posed mesh and it ends in .obj/.ply, else a
    folder whose files mirror the posed meshes' names. Outputs keep the target's UVs.
    Returns a JSON-able report.
    """
    t0 = time.perf_counter()
    src = read_mesh(src_neutral)
    tgt = read_mesh(tgt_neutral)
    posed_paths = resolve_inputs(posed_specs)
    first, frames = read_sequence(posed_paths, progress=True)
    if first.n_vertices != src.n_vertices or not np.array_equal(first.faces, src.faces):
        raise NfrError(f"posed source topology differs from the source neutral {Path(src_neutral).name}", posed_paths[0])
    corr = None
    if correspondence is not None:
        corr = read_correspondence(correspondence, tgt.n_vertices, src.n_vertices)
    elif tgt.n_vertices != src.n_vertices or not np.array_equal(tgt.faces, src.faces):
        raise UsageError(f"{tgt_neutral}: target topology differs from the source; give the correspondence file")
    if len(posed_paths) == 1 and out.suffix.lower() in MESH_SUFFIXES:
        if out.suffix.lower() not in WRITE_SUFFIXES:
            raise UsageError(f"{out}: can only write .obj or .ply")
        outs = [out]
    else:
        if out.suffix.lower() in MESH_SUFFIXES:
            raise UsageError(f"{out}: several posed meshes need an output folder, not a file")
        suffix = tgt.path.suffix if tgt.path is not None and tgt.path.suffix.lower() in WRITE_SUFFIXES else ".obj"
        outs = output_paths(posed_paths, out, suffix=suffix)
    todo = [i for i, p in enumerate(outs) if not (skip_existing and p.exists())]
    solver = PoissonSolver(tgt.vertices, tgt.faces)

    def write_run(idx: list[int], X: np.ndarray) -> None:
        for k, i in enumerate(idx):
            write_mesh(outs[i], tgt.with_vertices(X[k]))

    with BackgroundWriter() as writer:  # a batch is written while the next one is solved
        for s in progress_bar(range(0, len(todo), batch), desc="transfer", total=(len(todo) + batch - 1) // batch):
            idx = todo[s:s + batch]
            X = deformation_transfer(src.vertices, src.faces, frames[idx], tgt.vertices, tgt.faces,
                                     correspondence=corr, solver=solver)
            writer.submit(lambda idx=idx, X=X: write_run(idx, X))
    dt = time.perf_counter() - t0
    return {
        "command": "transfer", "source_neutral": str(src_neutral), "target_neutral": str(tgt_neutral),
        "frames": len(outs), "written": len(todo), "skipped": len(outs) - len(todo),
        "outputs": [str(p) for p in outs], "seconds": round(dt, 3), "solver": solver.backend,
        "summary": f"transferred {len(todo)} frame(s) onto {Path(tgt_neutral).name} in {dt:.2f} s"
                   + (f" ({len(outs) - len(todo)} skipped)" if len(outs) != len(todo) else ""),
    }
