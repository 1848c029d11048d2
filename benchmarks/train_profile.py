"""Where one NFR training step spends its time, for the ``tiny`` and ``small`` presets.

    python benchmarks/train_profile.py --data DATA [--presets tiny small] [--steps 5] [--threads 1]
    python benchmarks/train_profile.py --data DATA --ablate [ARM ...] --budget-cpu 240 -o OUT

DATA: a dataset folder from ``nfrtool data ict``. Each preset builds its model and the training
data pipeline (``nfrtool.train.Data``), takes ``--warmup`` steps (prepares the identities) and
then times ``--steps`` steps phase by phase, the same computation as ``train._step_losses``:

* data: the batch (frames evaluated from the rig, features, normals, target Jacobians, renders;
  ``data (seen)`` repeats a batch whose renders are cached),
* expression encoder (CNN + DN_e per frame), identity encoder (CNN + DN_i on the neutral, every step),
* decoder MLP (all triangles), Poisson solve (forward), losses,
* backward (all of it; ``of which Poisson`` is the solve's backward timed alone), optimizer step.

Times are medians per step over the timed steps (process CPU time and wall clock); the table
also prints per-sample throughput. Set ``--threads`` to what training uses (the CPU is shared:
process time is the fairer figure).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def _timer():
    import torch

    def now():
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        return time.process_time(), time.perf_counter()
    return now


def profile_preset(preset: str, data: Path, steps: int = 5, warmup: int = 2, batch_size: int | None = None,
                   use_image: bool | None = None, seed: int = 0) -> dict:
    """{phase: (cpu_s, wall_s)} medians per step, plus ``batch`` and ``faces``."""
    import torch

    from nfrtool.exchange.names import N_AU
    from nfrtool.nn.inputs import torch_vertex_normals
    from nfrtool.nn.model import NFR, PRESETS, ModelConfig
    from nfrtool.nn.train.config import TrainConfig
    from nfrtool.nn.train.setup import Data, sample

    over = {} if use_image is None else {"use_image": use_image}
    cfg = TrainConfig.from_preset(preset, data=[str(data)], model=over, **({"batch_size": batch_size} if batch_size else {}))
    mc = ModelConfig.from_dict({**PRESETS[preset].as_dict(), **over})
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    d = Data(cfg, mc, torch.device("cpu"), rng)
    model = NFR(mc)
    model.set_jacobian_stats(*d.jacobian_stats(np.random.default_rng(seed), n=16))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    now = _timer()
    rows: dict[str, list] = {}

    def add(name, a, b):
        rows.setdefault(name, []).append((b[0] - a[0], b[1] - a[1]))

    faces = 0
    for it in range(warmup + steps):
        items = sample(d.train_groups, cfg.batch_size, rng)
        t0 = now()
        batch = d.ict_batch(items)
        t1 = now()
        batch_again = d.ict_batch(items)  # renders cached, source prepared
        t2 = now()
        del batch_again
        mesh = batch["src"].mesh
        faces = len(mesh.faces)
        z_pred = model.expression_code(batch["vfeat"], mesh.ops, batch["image"])
        t3 = now()
        z_i, c_i = model.identity(mesh)
        t4 = now()
        Jn = model.decode_normalised(mesh.tri, batch["z_gt"], z_i, c_i)
        t5 = now()
        J = (Jn * model.jac_std + model.jac_mean).reshape(*Jn.shape[:-1], 3, 3)
        X = mesh.solver.torch_solve(J)
        t6 = now()
        L_v = (X - batch["v_gt"]).square().sum(-1).mean()
        L_g = (Jn - model.normalise_jacobians(batch["J_gt"])).square().mean()
        L_n = (torch_vertex_normals(X, mesh.faces_t) - batch["n_gt"]).square().sum(-1).mean()
        z_gt = batch["z_gt"]
        L_enc = (z_pred[:, :N_AU] - z_gt[:, :N_AU]).square().sum(-1).mean() + z_pred[:, N_AU:].square().sum(-1).mean()
        loss = cfg.lambda_e * L_enc + cfg.lambda_v * L_v + cfg.lambda_g * L_g + cfg.lambda_n * L_n
        t7 = now()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t8 = now()
        if cfg.clip_grad:
            torch.nn.utils.clip_grad_norm_(model.parameters(), float(cfg.clip_grad))
        opt.step()
        t9 = now()
        Jp = J.detach().requires_grad_(True)  # the solve's backward alone
        Xp = mesh.solver.torch_solve(Jp)
        g = torch.randn_like(Xp)
        t10 = now()
        torch.autograd.grad(Xp, Jp, g)
        t11 = now()
        if it < warmup:
            continue
        for name, a, b in (("data (new frames)", t0, t1), ("data (seen: renders cached)", t1, t2),
                           ("expression encoder (CNN + DN_e)", t2, t3), ("identity encoder (CNN + DN_i)", t3, t4),
                           ("decoder MLP", t4, t5), ("Poisson solve", t5, t6), ("losses", t6, t7),
                           ("backward", t7, t8), ("  of which Poisson backward", t10, t11),
                           ("optimizer (clip + Adam)", t8, t9)):
            add(name, a, b)
    med = {k: (float(np.median([c for c, _ in v])), float(np.median([w for _, w in v]))) for k, v in rows.items()}
    step_keys = [k for k in med if not k.startswith("  ") and k != "data (seen: renders cached)"]
    med["step total"] = (sum(med[k][0] for k in step_keys), sum(med[k][1] for k in step_keys))
    return {"phases": med, "batch": cfg.batch_size, "faces": faces, "use_image": mc.use_image}


def table(name: str, r: dict) -> str:
    tot_cpu = r["phases"]["step total"][0]
    lines = [f"**{name}** (batch {r['batch']}, {r['faces']} triangles, images {'on' if r['use_image'] else 'off'}):",
             "", "| phase | CPU ms/step | wall ms/step | share of step (CPU) |", "|---|---:|---:|---:|"]
    for k, (c, w) in r["phases"].items():
        share = "" if k == "data (seen: renders cached)" else f"{100 * c / tot_cpu:.0f} %"
        lines.append(f"| {k} | {1000 * c:.0f} | {1000 * w:.0f} | {share} |")
    lines.append(f"| samples/s (CPU time) | {r['batch'] / tot_cpu:.2f} | {r['batch'] / r['phases']['step total'][1]:.2f} | |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--ablate", nargs="*", default=None, metavar="ARM",
                    help=f"instead of profiling: train these arms at equal CPU budget ({', '.join(ARMS)}; none = all)")
    ap.add_argument("--budget-cpu", type=float, default=240.0, help="CPU seconds per arm (--ablate)")
    ap.add_argument("-o", "--out", type=Path, default=Path("ablation"))
    ap.add_argument("--eval-samples", type=int, default=40, help="test frames per arm (--ablate)")
    ap.add_argument("--presets", nargs="+", default=["tiny", "small"])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-image", action="store_true", help="models without the image CNN (no renders)")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    if a.ablate is not None:
        print(ablate(a.data, a.out, a.ablate or list(ARMS), a.budget_cpu, eval_samples=a.eval_samples))
        return 0
    for p in a.presets:
        r = profile_preset(p, a.data, steps=a.steps, warmup=a.warmup, use_image=False if a.no_image else None)
        print(table(f"preset {p}", r))
        print()
    return 0



# --------------------------------------------------------------------------- ablation at equal CPU budget

#: arms of the ablation: TrainConfig overrides on top of the common time-scheduled base
ARMS: dict[str, dict] = {
    "base": {},  # the paper's losses every step, all triangles, Poisson every step, lr 6e-4 (model card)
    "lr2e-3": {"lr": 2e-3},  # larger learning rate, same short schedule
    "subset": {"jac_subset": 1024, "full_every": 4},  # L_g on 1,024 random triangles; Poisson + L_v + L_n every 4th step
    "outinit": {"decoder_out_scale": 0.01},  # decoder starts near the mean Jacobian (near the neutral face)
    "noimage": {"model": {"use_image": False}},  # no renders, no CNN (not the paper's encoder input)
    "combo": {"jac_subset": 1024, "full_every": 4, "lr": 2e-3, "decoder_out_scale": 0.01},
    # the rig-structured decoder (preset basis) trained on the rig's exact bases (objective basis)
    "basis": {"_preset": "basis", "objective": "basis", "lr": 2e-3, "warmup_steps": 0, "batch_size": 4,
              "enc_every": 4, "full_every": 0, "augment": 0.25, "augment_pool": 2, "basis_pool": 64,
              "clip_grad": 10.0, "retriangulate": 0.0},
    # issue 23: DN_e alone on L_enc (objective encoder) from the packaged model, its DN_e afresh: the
    # paper's global-mean head against the pooled, normalised head (ModelConfig.expr_head)
    "enc-mean": {"_preset": "basis", "objective": "encoder", "init": "nfrtool/assets/nfr-default.pt",
                 "init_skip": ["dn_e."], "lr": 1e-3, "warmup_steps": 0, "lambda_e": 1.0, "basis_pool": 12,
                 "retriangulate": 0.2, "augment": 0.0, "clip_grad": 10.0, "model": {"expr_head": "mean"}},
    "enc-pooled": {"_preset": "basis", "objective": "encoder", "init": "nfrtool/assets/nfr-default.pt",
                   "init_skip": ["dn_e."], "lr": 1e-3, "warmup_steps": 0, "lambda_e": 1.0, "basis_pool": 12,
                   "retriangulate": 0.2, "augment": 0.0, "clip_grad": 10.0, "model": {"expr_head": "pooled"}},
}


def ablation_config(arm: str, budget_cpu_s: float, nominal: int = 100000) -> dict:
    """TOML-able training options of one arm: ``budget_cpu_s`` process-CPU seconds, schedule by time."""
    base = {"max_time_s": float(budget_cpu_s), "time_clock": "process", "time_schedule": True, "steps": nominal,
            "warmup_steps": nominal // 4, "lr": 6e-4, "lr_decay_every": nominal // 5, "ckpt_every": 25,
            "val_every": nominal, "val_samples": 32, "seed": 0, "batch_size": 8}
    return {**base, **{k: v for k, v in ARMS[arm].items() if not k.startswith("_")}}


def _toml(d: dict) -> str:
    import json as _json

    flat = [f"{k} = {_json.dumps(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            flat += [f"[{k}]"] + [f"{kk} = {_json.dumps(vv).replace('false', 'false')}" for kk, vv in v.items()]
    return "\n".join(flat).replace("True", "true").replace("False", "false") + "\n"


def ablate(data: Path, out: Path, arms: list[str], budget_cpu_s: float, preset: str = "small",
           eval_samples: int = 40) -> str:
    """Run the arms concurrently (one process each, ``nice``'d, one thread), then evaluate each
    model on the test split; returns the Markdown table (also written to ``out/ablation.md``)."""
    import json
    import os
    import subprocess
    import sys

    from nfrtool.nn.evaluate import METHODS_ABS

    out.mkdir(parents=True, exist_ok=True)
    procs = []
    for arm in arms:
        folder = out / arm
        folder.mkdir(exist_ok=True)
        (folder / "arm.toml").write_text(_toml(ablation_config(arm, budget_cpu_s)))
        cmd = ["nice", "-n", "10", sys.executable, "-m", "nfrtool.cli", "-q", "train",
               "--preset", ARMS[arm].get("_preset", preset),
               "--config", str(folder / "arm.toml"), "--data", str(data), "-o", str(folder / "run"), "--threads", "1"]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        procs.append((arm, subprocess.Popen(cmd, env=env, stdout=open(folder / "train.log", "w"),
                                            stderr=subprocess.STDOUT)))
    for _arm, p in procs:
        p.wait()
    rows = ["| arm | steps | samples | samples/CPU-s | val mm (32 frames) | test NFR mm | test ICT-rig mm | "
            "AU MAE | code motion | test NFR mm, ABS | AU MAE, ABS |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    evals = []
    for arm in arms:  # evaluations concurrently too
        run = out / arm / "run"
        cmd = [sys.executable, "-m", "nfrtool.cli", "-q", "eval", "--model", str(run / "model.pt"), "--data",
               str(data), "--max-samples", str(eval_samples), "--no-baseline", "--json", str(out / arm / "eval.json")]
        evals.append(subprocess.Popen(["nice", "-n", "10", *cmd], env={**os.environ, "OMP_NUM_THREADS": "1"},
                                      stdout=open(out / arm / "eval.log", "w"), stderr=subprocess.STDOUT))
    for p in evals:
        p.wait()
    for arm in arms:
        run = out / arm / "run"
        s = json.loads((run / "summary.json").read_text())
        e = json.loads((out / arm / "eval.json").read_text())
        r = e["results"]
        samples = s["samples_per_s"] * s["time_s"] if s.get("samples_per_s") else 0
        rows.append(f"| {arm} | {s['steps']} | {samples:.0f} | {samples / s['cpu_s']:.2f} | {s['val_mm'][-1][1]:.3f} | "
                    f"{r['Ours (NFR)']['mean']:.3f} | {r['Ours (ICT rig)']['mean']:.3f} | "
                    f"{r['Ours (NFR)']['au_mae']:.4f} | {e['code_motion']['ratio']:.3f} | "
                    + (f"{r[METHODS_ABS[1]]['mean']:.3f} | {r[METHODS_ABS[1]]['au_mae']:.4f} |"
                       if METHODS_ABS[1] in r else " | |"))
        if arm == arms[0]:
            n = r["Neutral (doing nothing)"]
            nothing = f"| doing nothing | | | | | {n['mean']:.3f} | | {n['au_mae']:.4f} | | | |"
    rows.append(nothing)
    text = "\n".join(rows) + "\n"
    (out / "ablation.md").write_text(text)
    return text


if __name__ == "__main__":
    raise SystemExit(main())
