"""One GPU run: train the best configuration within a wall-clock budget, evaluate, keep everything.

On a machine with an NVIDIA GPU (budget: ~8 minutes of training inside a 10-minute call)::

    python benchmarks/gpu_train.py --facekit DIR --arkit-dir ../shared/data/arkit -o OUT

writes under ``OUT/``: ``env.json`` (torch, CUDA, card), ``data/`` (the ICT datasets, built here in
seconds), ``run/`` (``model.pt``, ``checkpoint.pt``, ``log.csv``, ``summary.json``, ``config.json``),
``eval.json`` + ``eval.md`` (``nfrtool eval`` on the test split: low template, plus the code-motion
check) and ``gpu_train.log`` (everything printed). Without CUDA it stops at once with one line
and exit status 2 (``--device cpu`` runs the same code path on the CPU: the CI test does that
for a few steps).

The schedule follows the budget (``TrainConfig.time_schedule``): warm-up and LR decay are fractions
of ``--minutes``, whatever the card's speed; on CUDA the Poisson solve runs on the GPU
(``DevicePoissonSolver``) and ``--amp`` turns on bfloat16 autocast (off on the CPU, always).

On this project's device tool: extract the FaceKit into an ignored folder of the checkout
(``tar -xJf ../shared/data/ict-facekit.tar.xz -C .gpu`` with ``.gpu/`` in ``.git/info/exclude``),
copy the ARKit CSVs beside it, carry ``.gpu`` and run
``pip install -q --no-deps -e . && python benchmarks/gpu_train.py --facekit .gpu/ICT-FaceKit
--arkit-dir .gpu/arkit -o $OUT/gpu``. torch, scipy and numpy come with the machine's Python; the
other dependencies (robust-laplacian, trimesh, pymeshlab, fast-simplification, pyrender-maintained
with PyOpenGL, imageio, pygltflib, tqdm) travel as wheels in a carried ``.whl/`` (the device
README's recipe, Python 3.12). ``--no-image`` trains without the image CNN where no OpenGL works.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

#: the recordings of ICT-Real-AU (the model card's); alexdjulin_rom_3.csv is held out (crosstopo benchmark)
ARKIT_FILES = ("neurosync_angry_164.csv", "neurosync_fearful_161.csv", "neurosync_happy.csv")


@dataclass(frozen=True)
class GpuRun:
    """The configuration the GPU run trains (sizes: the model card's ``small`` data set).

    The best arm of the CPU ablation at equal budget (MODEL_CARD.md): the paper's losses on every
    step (no triangle subsets), lr 6e-4, the default output init, images on."""

    preset: str = "small"
    minutes: float = 8.0  #: training budget (wall clock); data, eval and start-up come on top
    nominal_steps: int = 20000  #: schedule length in steps (a ceiling: the budget ends the run first)
    warmup_frac: float = 0.25  #: share of the budget decoding from the true z_FACS
    batch_size: int = 8
    lr: float = 6e-4
    lr_decays: int = 4  #: lr x0.75 this many times over the budget
    eval_samples: int = 240
    random_ids: int = 8
    random_aus: int = 1000
    real_ids: int = 22
    real_frames: int = 400
    use_image: bool = True  #: the image CNN (needs OpenGL renders)
    retriangulate: float = 0.0  #: basis objective: share of pool identities on a new triangulation
    basis_vertex_every: int = 0  #: basis objective: L_bv (bases through the Poisson solve) every N-th step (0: off)
    objective: str = ""  #: the preset's objective unless given (``encoder``: DN_e alone, issue 23)
    init: str = ""  #: checkpoint the run starts from ("" = none)
    init_skip: tuple = ()  #: weight-name prefixes not taken from ``init``
    expr_head: str = ""  #: DN_e's head (ModelConfig.expr_head; "" = the preset's)


#: the run per --preset: ``basis`` (default) is the configuration the packaged model was trained
#: with (MODEL_CARD.md); ``small`` the best paper-decoder arm of the CPU ablation
RUNS = {"basis": GpuRun(preset="basis", lr=2e-3, warmup_frac=0.0, batch_size=4, lr_decays=3, use_image=True,
                        retriangulate=0.5, basis_vertex_every=2),
        "small": GpuRun(),
        # --encoder: DN_e alone (objective encoder) with the pooled head, from the packaged model (issue 23;
        # MODEL_CARD.md, "DN_e on its own")
        "encoder": GpuRun(preset="basis", objective="encoder", lr=1e-3, warmup_frac=0.0, batch_size=16, lr_decays=3,
                          retriangulate=0.2, expr_head="pooled", init_skip=("dn_e.",),
                          init=str(Path(__file__).resolve().parents[1] / "nfrtool" / "assets" / "nfr-default.pt"))}


def cuda_problem(device: str) -> str | None:
    """Why ``device`` cannot be used (one line), or None when it can."""
    import torch

    if not device.startswith("cuda"):
        return None
    if not torch.cuda.is_available():
        build = torch.version.cuda or "none (a CPU-only torch build)"
        return (f"no CUDA device: torch {torch.__version__}, CUDA build {build}; this script is for a machine "
                f"with an NVIDIA GPU (--device cpu runs the same code on the CPU)")
    idx = torch.device(device).index or 0
    if idx >= torch.cuda.device_count():
        return f"no {device}: {torch.cuda.device_count()} CUDA device(s)"
    return None


def environment(device: str) -> dict:
    import platform

    import torch

    env = {"torch": torch.__version__, "cuda_build": torch.version.cuda, "python": platform.python_version(),
           "device": device, "cpu_count": os.cpu_count(), "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    if device.startswith("cuda"):
        d = torch.device(device)
        p = torch.cuda.get_device_properties(d)
        env.update(card=p.name, memory_gib=round(p.total_memory / 2**30, 1), capability=f"{p.major}.{p.minor}")
    return env


def train_config(run: GpuRun, out: Path, data: Path, device: str, amp: bool, threads: int | None,
                 minutes: float | None = None, steps: int | None = None):
    """The :class:`~nfrtool.train.TrainConfig` of the run (time-scheduled, budget ``minutes``)."""
    from nfrtool.nn.train.config import TrainConfig

    minutes = run.minutes if minutes is None else minutes
    n = steps or run.nominal_steps
    return TrainConfig.from_preset(
        run.preset, out=str(out), data=[str(data)], device=device, amp=amp, threads=threads,
        steps=n, warmup_steps=int(run.warmup_frac * n), lr=run.lr, lr_decay_every=max(1, n // (run.lr_decays + 1)),
        batch_size=run.batch_size, max_time_s=60.0 * minutes, time_schedule=True,
        ckpt_every=max(1, n // 20), val_every=max(1, n // 10), progress=True,
        retriangulate=run.retriangulate, basis_vertex_every=run.basis_vertex_every,
        model=({} if run.use_image else {"use_image": False}) | ({"expr_head": run.expr_head} if run.expr_head else {}),
        **({"objective": run.objective, "lambda_e": 1.0, "basis_pool": 64, "augment": 0.0} if run.objective else {}),
        **({"init": run.init, "init_skip": list(run.init_skip)} if run.init else {}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", required=True, type=Path)
    ap.add_argument("--facekit", default=os.environ.get("NFRTOOL_FACEKIT"), help="ICT FaceKit folder")
    ap.add_argument("--arkit-dir", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/arkit")
    ap.add_argument("--device", default="cuda", help="cuda (default), cuda:N, or cpu (tests)")
    ap.add_argument("--minutes", type=float, default=GpuRun.minutes, help="training budget (wall clock)")
    ap.add_argument("--steps", type=int, default=None, help=f"nominal schedule length (default {GpuRun.nominal_steps})")
    ap.add_argument("--amp", action="store_true", help="bfloat16 autocast on CUDA (never on the CPU)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--small-data", action="store_true", help="a tiny data set (tests)")
    ap.add_argument("--eval-samples", type=int, default=GpuRun.eval_samples)
    ap.add_argument("--preset", default="basis", choices=("tiny", "small", "paper", "basis"))
    ap.add_argument("--batch-size", type=int, default=None, help="default: the preset's run (RUNS)")
    ap.add_argument("--no-image", action="store_true", help="no image CNN (no OpenGL renders)")
    ap.add_argument("--encoder", action="store_true",
                    help="train DN_e alone (objective encoder, pooled head) from the packaged model")
    ap.add_argument("--lr", type=float, default=None, help="default: the preset's run (RUNS)")
    a = ap.parse_args(argv)

    problem = cuda_problem(a.device)  # fail fast: before any data is built
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    if not a.facekit:
        print("error: give --facekit DIR (or set $NFRTOOL_FACEKIT)", file=sys.stderr)
        return 2
    csvs = [a.arkit_dir / n for n in ARKIT_FILES]
    missing = [str(p) for p in csvs if not p.is_file()]
    if missing:
        print(f"error: {missing[0]}: no such ARKit recording (--arkit-dir)", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    log = open(a.out / "gpu_train.log", "a")

    def say(msg: str) -> None:
        print(msg, flush=True)
        log.write(msg + "\n")
        log.flush()

    from nfrtool.core.fs import write_json
    from nfrtool.nn.data import build_dataset
    from nfrtool.nn.evaluate import evaluate
    from nfrtool.nn.train.loop import train

    t0 = time.perf_counter()
    from dataclasses import replace

    base = RUNS["encoder"] if a.encoder else RUNS.get(a.preset, GpuRun())
    run = replace(base, preset="basis" if a.encoder else a.preset, batch_size=a.batch_size or base.batch_size, lr=a.lr or base.lr,
                  use_image=base.use_image and not a.no_image)
    env = environment(a.device)
    write_json(a.out / "env.json", env)
    say(f"gpu_train: {json.dumps(env)}")
    data = a.out / "data"
    if not (data / "manifest.json").is_file():
        sizes = dict(n_random_ids=run.random_ids, n_random_aus=run.random_aus, n_real_ids=run.real_ids,
                     n_real_frames=run.real_frames)
        if a.small_data:
            sizes = dict(n_random_ids=3, n_random_aus=6, n_real_ids=1, n_real_frames=10)
        build_dataset(a.facekit, data, [str(p) for p in csvs], seed=0, **sizes)
    say(f"gpu_train: data ready in {time.perf_counter() - t0:.1f} s")
    cfg = train_config(run, a.out / "run", data, a.device, a.amp, a.threads, a.minutes, a.steps)
    s = train(cfg)
    say(f"gpu_train: trained {s['steps']} steps in {s['time_s']:.0f} s ({s['samples_per_s']} samples/s), "
        f"val {s['val_mm'][-1][1] if s['val_mm'] else float('nan'):.3f} mm, amp {s['amp']}, "
        f"device solver {s['device_solver']}")
    r = evaluate(Path(s["model"]), data, split="test", max_samples=a.eval_samples, facekit=a.facekit,
                 progress=False)
    r["train_summary"], r["env"] = s, env
    write_json(a.out / "eval.json", r)
    (a.out / "eval.md").write_text(r["table"] + "\n")
    say(r["table"])
    for w in r["warnings"]:
        say(f"warning: {w}")
    say(f"gpu_train: done in {time.perf_counter() - t0:.0f} s; outputs in {a.out}")
    log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
