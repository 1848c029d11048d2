"""Training throughput of NFR: samples/s, FLOPs per sample and fraction of measured matmul GFLOP/s.

    python benchmarks/train.py [--preset tiny|small|paper] [--steps 10] [--batch 4] [--threads 1]

Uses the procedural grid face (no data needed; ``--n`` sets its resolution) and random
target frames. FLOPs per sample = 3 x the analytical forward matmul FLOPs of one frame
(expression encoder + decoder; the identity encoder once per batch), the usual fwd+bwd rule.
The Poisson solve, sparse products and rendering are not counted (they are measured time).
"""
from __future__ import annotations

import argparse
import json
import time

import torch


def matmul_gflops(n: int = 1024, reps: int = 5, device="cpu") -> float:
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    if device != "cpu":
        torch.cuda.synchronize()
    return 2 * n ** 3 * reps / (time.perf_counter() - t) / 1e9


def main() -> None:
    from nfrtool.faces.procedural import grid_face
    from nfrtool.nn.checkpoint import flops_per_frame
    from nfrtool.nn.inputs import default_device, prepare_mesh, torch_vertex_normals
    from nfrtool.nn.model import NFR, preset

    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--n", type=int, default=60, help="grid resolution of the procedural face")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    device = default_device()
    cfg = preset(a.preset, use_image=True)
    torch.manual_seed(0)
    model = NFR(cfg).to(device)
    V, F = grid_face(n=a.n)
    mesh = prepare_mesh(V, F, k=cfg.k_eig, device=device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    B = a.batch
    vfe = mesh["vfeat"][None].repeat(B, 1, 1)
    img_i = torch.rand(3, cfg.image_size, cfg.image_size, device=device)
    img_e = torch.rand(B, 3, cfg.image_size, cfg.image_size, device=device)
    v_gt = torch.as_tensor(mesh["vertices"], dtype=torch.float32, device=device)[None].repeat(B, 1, 1)

    def step():
        z_i, c_i = model.identity_code(mesh["vfeat"], mesh["ops"], img_i)
        z = model.expression_code(vfe, mesh["ops"], img_e)
        X = mesh["solver"].torch_solve(model.decode(mesh["tri"], z, z_i, c_i))
        loss = (X - v_gt).square().mean() + torch_vertex_normals(X, mesh["faces_t"]).square().mean() + z.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t = time.perf_counter()
    for _ in range(a.steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t) / a.steps
    fl = flops_per_frame(model, len(F), len(V))
    flops_sample = 3 * (fl["per_frame"] + fl["identity_encoder_per_mesh"] / B)
    peak = matmul_gflops(device=str(device) if device.type == "cuda" else "cpu")
    achieved = flops_sample * B / dt / 1e9
    rep = {"preset": a.preset, "device": str(device), "threads": a.threads, "vertices": len(V), "faces": len(F),
           "batch": B, "step_s": dt, "samples_per_s": B / dt, "gflop_per_sample": flops_sample / 1e9,
           "achieved_gflops": achieved, "matmul_gflops": peak, "fraction_of_matmul": achieved / peak}
    print(json.dumps(rep, indent=2))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rep, f, indent=2)


if __name__ == "__main__":
    main()
