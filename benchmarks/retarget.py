"""Retargeting throughput: NFR (encode, decode + Poisson) vs classical deformation transfer.

Run by hand (not a test):

    python benchmarks/retarget.py [--model PATH] [--frames 1000] [--json out.json]

A ``--frames``-long source sequence (a small procedural grid face playing a keyframed
performance, repeated) is retargeted in memory onto procedural targets of ~3.7k, ~10k and ~40k
vertices (jittered Delaunay triangulations), through the same calls as ``nfrtool retarget``
(``NFRBackend.encode``, ``NFRBackend.target``, ``NFRTarget.deform``, ``Prepared.to_user``).
Reported per target:

* one-time target preparation: DiffusionNet operators (cold, no on-disk cache), rendering for the
  image code, identity code, Poisson factorisation;
* per frame: encode (source side, the same for every target), decode (the Jacobian MLP),
  Poisson solve; NFR frames per second (decode + solve, and end to end with the encode);
* the decoder's FLOP-bound limit: this machine's fp32 matmul GFLOP/s (a 2048 x 2048 matmul with
  torch) divided by the decoder's FLOPs per frame at that triangle count;
* classical deformation transfer (Sumner & Popovic) on the same target: factorisation and per frame;
* writing one OBJ frame (not included in the fps figures).

Model: ``--model`` or the packaged ``nfrtool/assets/nfr-default.pt`` when present, else a freshly
initialised ``small`` preset (speed does not depend on training). Runs on CUDA when present
(Poisson solves stay on the CPU), else on the CPU with torch's thread count (set
``OMP_NUM_THREADS=1`` for a one-core figure).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import nfrtool.nn.checkpoint as nckpt
import nfrtool.nn.inputs as ninputs
import nfrtool.nn.model as nmodel
from nfrtool.core import progress
from nfrtool.exchange.mesh import Mesh, write_mesh
from nfrtool.faces.procedural import IDENTITIES, delaunay_face, expression_offsets, grid_face, keyframed_performance
from nfrtool.geometry.operators import JacobianOperator
from nfrtool.geometry.poisson import PoissonSolver, deformation_transfer
from nfrtool.jobs.retarget import PACKAGE_MODEL, NFRBackend, prepare_sequence

SIZES = (3700, 10000, 40000)


def matmul_gflops(device: torch.device, n: int = 2048, repeat: int = 5) -> float:
    """Best-of-``repeat`` fp32 GFLOP/s of an n x n matmul (2 n^3 FLOPs)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    best = float("inf")
    for _ in range(repeat + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        (a @ b).sum().item()
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e9


def target_face(n_vertices: int, seed: int = 0):
    """Procedural face ('bo') with about ``n_vertices`` vertices: (V,3) cm, (F,3)."""
    return delaunay_face(IDENTITIES["bo"], n_points=int(n_vertices / 0.965), seed=seed)


def make_model(path: str | None, workdir: Path) -> tuple[Path, str]:
    if path:
        return Path(path), f"--model {path}"
    if PACKAGE_MODEL.exists():
        return PACKAGE_MODEL, f"packaged {PACKAGE_MODEL.name}"
    torch.manual_seed(0)
    m = nmodel.NFR(nmodel.preset("small"))
    p = workdir / "small-untrained.pt"
    nckpt.save_checkpoint(p, m, meta={"note": "freshly initialised, benchmark only"})
    return p, "fresh 'small' preset (untrained)"


class Timer:
    """Accumulates the wall time of wrapped calls."""

    def __init__(self):
        self.t = 0.0
        self.n = 0

    def wrap(self, fn, sync=None):
        def inner(*a, **k):
            t = time.perf_counter()
            out = fn(*a, **k)
            if sync is not None:
                sync()
            self.t += time.perf_counter() - t
            self.n += 1
            return out
        return inner


def run(frames: int, model_path: str | None, sizes=SIZES, source_n: int = 48, batch: int = 16,
        dt_frames: int | None = None) -> dict:
    progress.VERBOSITY = 0
    torch.set_grad_enabled(False)
    work = Path(tempfile.mkdtemp(prefix="nfr-bench-"))
    mpath, model_desc = make_model(model_path, work)
    backend = NFRBackend(mpath)
    dev = backend.model.device
    sync = torch.cuda.synchronize if dev.type == "cuda" else None
    gflops = matmul_gflops(dev)

    # source: a small grid face playing a keyframed performance, repeated to ``frames``
    sv, sf = grid_face(IDENTITIES["ada"], n=source_n)
    w = keyframed_performance(48)
    keys = np.stack([sv + expression_offsets(sv, wi) for wi in w])
    seq = keys[np.arange(frames) % len(keys)]
    sp, src_canon = prepare_sequence(Mesh(sv, sf), seq, standardize=False, units="cm", facekit=None)

    # time the one-time parts inside prepare_mesh (operators cold: no on-disk cache)
    t_ops, t_poisson, t_render, t_id = Timer(), Timer(), Timer(), Timer()
    real_ops, real_poisson = ninputs.compute_operators, ninputs.PoissonSolver
    ninputs.compute_operators = t_ops.wrap(lambda V, F, k=128, cache_dir=None: real_ops(V, F, k=k, use_cache=False))
    ninputs.PoissonSolver = t_poisson.wrap(real_poisson)
    if backend.renderer is not None:
        backend.renderer.render_features = t_render.wrap(backend.renderer.render_features)
    real_identity = backend.model.identity_code
    backend.model.identity_code = t_id.wrap(real_identity, sync)

    backend.encode(src_canon[:batch], sp.faces, batch=batch)  # warm-up
    t_ops.t = t_render.t = 0.0
    t = time.perf_counter()
    z = backend.encode(src_canon, sp.faces, batch=batch)
    t_src_once = t_ops.t + t_render.t  # the source's operators and neutral rendering, once per sequence
    t_encode = (time.perf_counter() - t - t_src_once) / frames

    rows = []
    try:
        for n_target in sizes:
            tv, tf = target_face(n_target)
            tp, _ = prepare_sequence(Mesh(tv, tf), tv[None], standardize=False, units="cm", facekit=None)
            for tm in (t_ops, t_poisson, t_render, t_id):
                tm.t = 0.0
            t = time.perf_counter()
            rig = backend.target(tp.vertices, tp.faces, landmarks=tp.landmarks())
            t_prep = time.perf_counter() - t
            solve = Timer()
            rig.mesh["solver"].solve = solve.wrap(rig.mesh["solver"].solve)
            rig.deform(z[:1])  # the neutral decode (once per target) and warm-up
            solve.t = 0.0
            t = time.perf_counter()
            user = None
            for s in range(0, frames, batch):
                user = tp.to_user(rig.deform(z[s:s + batch]))
            t_deform = (time.perf_counter() - t) / frames
            t_solve = solve.t / frames
            t_decode = t_deform - t_solve
            write_mesh(work / "frame.obj", Mesh(tv, tf).with_vertices(user[0]))  # formats the face block once
            t = time.perf_counter()
            write_mesh(work / "frame.obj", Mesh(tv, tf).with_vertices(user[-1]))  # a later frame of the sequence
            t_write = time.perf_counter() - t

            fl = nckpt.flops_per_frame(backend.model, len(tf), len(tv))
            # classical deformation transfer on the same mesh (source: another identity, same triangulation)
            src_n = tv * [1.08, 0.95, 0.9]
            nd = min(frames, dt_frames or frames)
            posed = np.stack([src_n + expression_offsets(src_n, wi) for wi in w])[np.arange(nd) % len(w)]
            t = time.perf_counter()
            dt_solver = PoissonSolver(tv, tf)
            JacobianOperator(src_n, tf)
            t_dt_fac = time.perf_counter() - t
            t = time.perf_counter()
            for s in range(0, nd, batch):
                deformation_transfer(src_n, tf, posed[s:s + batch], tv, tf, solver=dt_solver)
            t_dt = (time.perf_counter() - t) / nd

            rows.append({
                "vertices": len(tv), "triangles": len(tf),
                "prep_s": t_prep, "prep_operators_s": t_ops.t, "prep_render_s": t_render.t,
                "prep_identity_s": t_id.t, "prep_poisson_s": t_poisson.t,
                "encode_ms": 1e3 * t_encode, "decode_ms": 1e3 * t_decode, "solve_ms": 1e3 * t_solve,
                "decode_solve_ms": 1e3 * t_deform, "fps_decode_solve": 1 / t_deform,
                "fps_end_to_end": 1 / (t_deform + t_encode),
                "decoder_gflop_per_frame": fl["decoder"] / 1e9, "fps_decoder_flop_bound": gflops * 1e9 / fl["decoder"],
                "dt_factorise_s": t_dt_fac, "dt_ms": 1e3 * t_dt, "dt_fps": 1 / t_dt, "dt_frames": nd,
                "write_obj_ms": 1e3 * t_write,
            })
            print(f"  done {len(tv)} vertices", file=sys.stderr, flush=True)
    finally:
        ninputs.compute_operators, ninputs.PoissonSolver = real_ops, real_poisson
        backend.model.identity_code = real_identity

    return {
        "frames": frames, "batch": batch, "model": model_desc, "model_config": backend.model.config.as_dict(),
        "device": str(dev) + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else ""),
        "torch_threads": torch.get_num_threads(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "matmul_gflops_fp32": gflops, "poisson_backend": rig.mesh["solver"].backend,
        "source": {"vertices": len(sv), "triangles": len(sf), "operators_s": t_src_once},
        "rows": rows,
    }


def table(rep: dict) -> str:
    out = [
        f"device {rep['device']}, torch threads {rep['torch_threads']} (OMP_NUM_THREADS={rep['omp_num_threads']}), "
        f"{rep['machine']}; fp32 matmul {rep['matmul_gflops_fp32']:.1f} GFLOP/s (2048^2)",
        f"model {rep['model']}: decoder {rep['model_config']['dec_depth']} x {rep['model_config']['dec_width']}, "
        f"image {rep['model_config']['image_size'] if rep['model_config']['use_image'] else 'off'}, "
        f"k_eig {rep['model_config']['k_eig']}; Poisson {rep['poisson_backend']}",
        f"{rep['frames']} frames, batch {rep['batch']}; source {rep['source']['vertices']} vertices / "
        f"{rep['source']['triangles']} triangles (its operators + rendering {rep['source']['operators_s']:.2f} s, once)",
        "",
        "| target V | F | prep s (ops / render / id / Poisson) | encode ms/f | decode ms/f | solve ms/f | "
        "NFR fps dec+solve (end to end) | decoder GFLOP/f | FLOP-bound fps | DT factorise s | DT ms/f (fps) | "
        "write OBJ ms/f |",
        "|---:|---:|---|---:|---:|---:|---|---:|---:|---:|---|---:|",
    ]
    for r in rep["rows"]:
        out.append(
            f"| {r['vertices']:,} | {r['triangles']:,} | {r['prep_s']:.2f} ({r['prep_operators_s']:.2f} / "
            f"{r['prep_render_s']:.2f} / {r['prep_identity_s']:.2f} / {r['prep_poisson_s']:.2f}) | "
            f"{r['encode_ms']:.1f} | {r['decode_ms']:.1f} | {r['solve_ms']:.1f} | "
            f"{r['fps_decode_solve']:.2f} ({r['fps_end_to_end']:.2f}) | {r['decoder_gflop_per_frame']:.2f} | "
            f"{r['fps_decoder_flop_bound']:.2f} | {r['dt_factorise_s']:.2f} | {r['dt_ms']:.1f} ({r['dt_fps']:.1f}) | "
            f"{r['write_obj_ms']:.1f} |")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="NFR checkpoint (default: packaged model, else a fresh 'small').")
    ap.add_argument("--frames", type=int, default=1000, help="sequence length (smaller for a quick run)")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)), help="target vertex counts, comma-separated")
    ap.add_argument("--batch", type=int, default=16, help="frames per batch (the CLI's default)")
    ap.add_argument("--json", default=None, help="also write the numbers here")
    a = ap.parse_args(argv)
    rep = run(a.frames, a.model, sizes=[int(s) for s in a.sizes.split(",")], batch=a.batch)
    print(table(rep))
    if a.json:
        Path(a.json).write_text(json.dumps(rep, indent=2))


if __name__ == "__main__":
    main()
