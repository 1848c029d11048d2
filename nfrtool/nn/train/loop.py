"""Training NFR (paper Sec. "Multi-dataset training" and "Implementation Details").

Losses (per batch)::

    L_dec = 10 L_v + 1 L_g + 1 L_n
    L_v   = mean over vertices of |v_e - v_e*|^2   (cm^2, both zero-mean)
    L_g   = mean over triangles and the 9 entries of (g - g*)^2, in the *normalised* Jacobian
            units (training mean/std per entry; as the authors' release does); g* = decoder output
    L_n   = mean over vertices of |n_e - n_e*|^2   (area-weighted vertex normals)
    L_enc = |z_FACS - z*_FACS|^2 + |z*_ext|^2      (ICT samples; squared norms, batch mean)
          = sum L_r(z*_e)                          (scan samples: range penalty outside [0, 1])
    L     = 0.1 L_enc + L_dec

Stage 1 trains on the ICT datasets (every split-'train' sample of the given dataset folders);
for the first ``warmup_steps`` the decoder is fed the ground-truth z_e = [z_FACS, 0], then the
expression encoder's output. Stage 2 (``stage2_steps`` > 0 and ``scans`` given) alternates
batches of scan sequences (range penalty, no code supervision) with ICT-Real-AU batches.

Data pipeline: a batch holds frames of *one* identity (or scan subject), so the identity's
prepared mesh (DiffusionNet operators, features, rendering, Poisson factorisation, Jacobian
operator) is computed once and reused. Approximation (documented): the expression encoder
runs on the expression frame's positions/normals/rendering but with the *neutral's*
DiffusionNet operators (same topology), which avoids an eigen-decomposition per frame.

Learning rate: ``lr`` decayed x``lr_decay`` (0.75) every ``lr_decay_every`` steps (paper:
1e-4, every 100 epochs). The ``tiny`` preset uses lr 5e-3 (and warm-up for half its steps) so that it learns in minutes on a
CPU. Several processes (``torchrun``) train data-parallel: see :func:`_init_distributed`.

Budgets and speed-ups (all off by default, so ``--preset paper`` stays the paper's schedule):
``max_time_s`` stops the run at the first step past a wall-clock (``time_clock="wall"``) or
process-CPU (``"process"``: fair on a shared CPU) budget, with a checkpoint there;
``time_schedule`` makes warm-up and LR decay follow the fraction of that budget spent.
``jac_subset`` > 0 decodes only that many random triangles and supervises their Jacobians
(L_g, the rig gives exact targets) on all but every ``full_every``-th step, which is a full
step (all triangles, Poisson solve, L_v + L_g + L_n). ``decoder_out_scale`` < 1 shrinks the
decoder's initial output layer (start near the mean Jacobian, i.e. near the neutral face).
On CUDA the Poisson solve runs on the GPU (``device_solver``, :class:`DevicePoissonSolver`)
and ``amp`` turns on bfloat16 autocast (never on the CPU). Validation also stores the code
motion (:func:`nfrtool.evaluate.code_motion`) in the checkpoint's metrics.

Outputs in ``out``: ``checkpoint.pt`` (latest, atomic, every ``ckpt_every`` steps, used by
``resume``), ``model.pt`` (final), ``log.csv``, ``summary.json``, ``config.json``.
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict

import numpy as np
import torch

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.core.fs import write_json
from nfrtool.core.progress import info, progress_bar
from nfrtool.exchange.names import N_AU
from nfrtool.nn.checkpoint import save_checkpoint
from nfrtool.nn.inputs import torch_vertex_normals
from nfrtool.nn.model import NFR
from nfrtool.nn.train.basis import basis_step, encoder_step, freeze_for_encoder, recalibrate_expression
from nfrtool.nn.train.config import TrainConfig, range_penalty, resolve, use_amp, use_device_solver
from nfrtool.nn.train.distributed import allreduce_grads, open_tensorboard
from nfrtool.nn.train.setup import Data, Run, Source, resume_run, sample, setup_run

__all__ = ['train']


# --------------------------------------------------------------------------- losses

def _step_losses(model: NFR, batch: dict, cfg: TrainConfig, use_gt_code: bool, scan: bool,
                 full: bool = True) -> dict:
    """The paper's losses; ``full=False`` with ``cfg.jac_subset``: L_g on random triangles only
    (no Poisson solve, L_v = L_n = 0) — the decoder runs on ``jac_subset`` triangles."""
    src: Source = batch["src"]
    mesh = src.mesh
    z_pred = model.expression_code(batch["vfeat"], mesh.ops, batch["image"])
    z_dec = batch["z_gt"] if use_gt_code and not scan else z_pred
    if cfg.jac_subset and not full and not scan:
        idx = torch.randint(len(mesh.faces), (int(cfg.jac_subset),), device=mesh.tri.device)
        Jn = model.decode_normalised(mesh.tri[idx], z_dec, *model.identity(mesh))
        L_g = (Jn - model.normalise_jacobians(batch["J_gt"][:, idx])).square().mean()
        X, L_v, L_n = None, torch.zeros((), device=Jn.device), torch.zeros((), device=Jn.device)
    else:
        X, Jn = model.reconstruct(mesh, z_dec, return_normalised=True)
        L_v = (X - batch["v_gt"]).square().sum(-1).mean()
        L_g = (Jn - model.normalise_jacobians(batch["J_gt"])).square().mean()
        L_n = (torch_vertex_normals(X, mesh.faces_t) - batch["n_gt"]).square().sum(-1).mean()
    if scan:
        L_enc = range_penalty(z_pred).sum(-1).mean()
    else:
        z_gt = batch["z_gt"]
        L_enc = (z_pred[:, :N_AU] - z_gt[:, :N_AU]).square().sum(-1).mean() + z_pred[:, N_AU:].square().sum(-1).mean()
    L_dec = cfg.lambda_v * L_v + cfg.lambda_g * L_g + cfg.lambda_n * L_n
    return {"loss": cfg.lambda_e * L_enc + L_dec, "L_v": L_v, "L_g": L_g, "L_n": L_n, "L_enc": L_enc,
            "X": X, "z_pred": z_pred}


@torch.no_grad()
def _validate(model: NFR, data: Data, items: list, stats: dict | None = None) -> float:
    """Mean per-vertex error (mm) of decoder(encoder(M_e)) on validation frames.

    ``stats``: filled with ``code_motion`` (:func:`nfrtool.evaluate.code_motion` of the predicted
    vs true AUs of these frames), stored in checkpoints so ``nfrtool info`` can report a model
    whose codes barely move."""
    if not items:
        return float("nan")
    model.eval()
    errs, z_all, a_all = [], [], []
    by_group: dict = {}
    for it in items:
        di, g = it
        ident = int(data.datasets[di]._shared["samples"]["identity_index"][g])
        by_group.setdefault((di, ident), []).append(it)
    for group in by_group.values():
        for s in range(0, len(group), 8):
            b = data.ict_batch(group[s:s + 8])
            mesh = b["src"].mesh
            z = model.expression_code(b["vfeat"], mesh.ops, b["image"])
            X = model.reconstruct(mesh, z)
            errs.append((X - b["v_gt"]).norm(dim=-1).mean(dim=-1).cpu().numpy() * 10.0)
            z_all.append(z[:, :N_AU].cpu().numpy())
            a_all.append(b["aus"])
    model.train()
    if stats is not None:
        from nfrtool.nn.evaluate import code_motion

        stats["code_motion"] = code_motion(np.concatenate(z_all), np.concatenate(a_all))
    return float(np.concatenate(errs).mean())


_LOG_COLUMNS = ["step", "stage", "lr", "loss", "L_v", "L_g", "L_n", "L_enc", "val_mm", "elapsed_s"]


def _batch(run: Run, step: int) -> tuple[dict, bool, int]:
    """The batch of ``step``: (batch, is_scan, stage). Stage 2 alternates scans and ICT-Real-AU."""
    cfg, data, rng = run.cfg, run.data, run.rng
    stage = 1 if step < run.steps else 2
    scan = stage == 2 and step % 2 == 0
    if scan:
        si = int(rng.integers(len(data.scans)))
        nf = len(data.scans[si][3])
        return data.scan_batch(si, np.sort(rng.choice(nf, size=min(cfg.batch_size, nf), replace=False))), True, stage
    groups = data.real_groups if (stage == 2 and data.real_groups) else data.train_groups
    aug = None
    if cfg.augment > 0 and rng.random() < cfg.augment:
        aug = int(rng.integers(max(1, cfg.augment_pool)))
    return data.ict_batch(sample(groups, cfg.batch_size, rng), aug=aug), False, stage


def _paper_step(run: Run, step: int, sched: int) -> tuple[dict, int, int]:
    """One step of the paper's objective: (losses, stage, samples)."""
    batch, scan, stage = _batch(run, step)
    with torch.autocast(device_type=run.device.type, dtype=torch.bfloat16, enabled=use_amp(run.cfg, run.device)):
        res = _step_losses(run.model, batch, run.cfg, use_gt_code=sched < run.warmup, scan=scan,
                           full=not run.cfg.jac_subset or step % max(1, run.cfg.full_every) == 0)
    return res, stage, batch["v_gt"].shape[0]


def _loop(run: Run, step_fn=None) -> tuple[list[float], list[tuple[int, float]], int, float]:
    """The optimisation loop: returns (losses, validation history, samples seen, seconds).
    ``step_fn(run, step, sched) -> (losses, stage, samples)``: the objective (default the paper's)."""
    step_fn = step_fn or _paper_step
    cfg, model = run.cfg, run.model
    log_f, writer, tb = _open_log(run)
    losses: list[float] = []
    val_hist: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    samples = 0
    model.train()
    bar = progress_bar(range(run.start, run.total), desc="train", total=run.total - run.start,
                       disable=not (cfg.progress and run.main_proc))
    last_val = float("nan")
    vstats: dict = {}
    done = run.start
    if cfg.time_clock not in ("wall", "process"):
        raise UsageError(f"time_clock must be wall or process, not {cfg.time_clock!r}")
    clock = time.process_time if cfg.time_clock == "process" else time.perf_counter
    c0, cpu0 = clock(), time.process_time()
    try:
        for step in bar:
            elapsed = clock() - c0
            if cfg.max_time_s is not None and step > run.start and elapsed >= cfg.max_time_s:
                run.stopped_at = done  # out of time: the last finished step gets the checkpoint below
                break
            sched, lr = _set_lr(run, step, elapsed)
            res, stage, n_samples = step_fn(run, step, sched)
            loss = _optimiser_step(run, res, step)
            losses.append(loss)
            samples += n_samples
            val_mm = ""
            done = step + 1
            if run.main_proc and (done % run.val_every == 0 or done == run.total):
                last_val = _validate_into(run, vstats, val_hist, done)
                val_mm = f"{last_val:.4f}"
            if done % cfg.log_every == 0 or val_mm:
                _log_row(writer, (done, stage, lr, loss, res), val_mm, t0)
                log_f.flush()
                if tb is not None:
                    _log_tensorboard(tb, res, done, val_mm, last_val)
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{loss:.4f}", val_mm=f"{last_val:.3f}", stage=stage)
            if run.main_proc and (done % cfg.ckpt_every == 0 or done == run.total):
                _save_progress(run, done, val_hist)
        if run.stopped_at is not None and run.main_proc:
            _stop_for_time(run, writer, vstats, val_hist, (done, stage, lr, loss, res), t0)
    finally:
        log_f.close()
        if tb is not None:
            tb.close()
    run.cpu_s = time.process_time() - cpu0
    return losses, val_hist, samples, time.perf_counter() - t0


def _open_log(run: Run):
    """Write ``config.json`` and open ``log.csv`` (appended to on a resume; the header on a new one)
    and TensorBoard, on the main process (elsewhere an in-memory log): (file, csv writer, tb or None)."""
    cfg = run.cfg
    log_path = run.out / "log.csv"
    new_log = not (cfg.resume and log_path.is_file() and run.start > 0)
    if run.main_proc:
        write_json(run.out / "config.json", {"train": asdict(cfg), "model": run.model_cfg.as_dict(),
                                             "world_size": run.world})
        log_f = open(log_path, "w" if new_log else "a", newline="")
    else:
        import io as _io

        log_f = _io.StringIO()
    writer = csv.writer(log_f)
    if new_log:
        writer.writerow(_LOG_COLUMNS)
    tb = open_tensorboard(run.out) if run.main_proc else None
    return log_f, writer, tb


def _set_lr(run: Run, step: int, elapsed: float) -> tuple[int, float]:
    """The schedule position (the step, or the share of the time budget spent with ``time_schedule``)
    and its step-decayed learning rate, set on the optimizer's groups: (sched, lr)."""
    cfg = run.cfg
    sched = step
    if cfg.time_schedule and cfg.max_time_s:
        sched = int(run.steps * min(1.0, elapsed / float(cfg.max_time_s)))
    lr = cfg.lr * cfg.lr_decay ** (sched // max(1, run.decay_every))
    for g in run.optimizer.param_groups:
        g["lr"] = lr * g.get("lr_mult", 1.0)
    return sched, lr


def _optimiser_step(run: Run, res: dict, step: int) -> float:
    """Back-propagate ``res["loss"]`` (gradients all-reduced across processes, clipped) and step the
    optimizer; returns the loss, NfrError when it is not finite."""
    model, optimizer = run.model, run.optimizer
    optimizer.zero_grad(set_to_none=True)
    res["loss"].backward()
    if run.dist_on:
        allreduce_grads(model, run.world)
    if run.cfg.clip_grad:
        torch.nn.utils.clip_grad_norm_(model.parameters(), float(run.cfg.clip_grad))
    optimizer.step()
    loss = float(res["loss"].detach())
    if not math.isfinite(loss):
        raise NfrError(f"training diverged at step {step} (loss {loss})")
    return loss


def _validate_into(run: Run, vstats: dict, val_hist: list[tuple[int, float]], done: int) -> float:
    """Validate after ``done`` steps: appended to ``val_hist``, the code motion kept on ``run``;
    returns the validation error (mm)."""
    last_val = _validate(run.model, run.data, run.val_items, vstats)
    val_hist.append((done, last_val))
    run.val_motion = vstats.get("code_motion")
    return last_val


def _log_row(writer, state: tuple, val_text: str, t0: float) -> None:
    """One ``log.csv`` row; ``state`` = (steps done, stage, lr, loss, the step's losses)."""
    done, stage, lr, loss, res = state
    writer.writerow([done, stage, f"{lr:.3g}", f"{loss:.6g}"]
                    + [f"{float(res[k].detach()):.6g}" for k in ("L_v", "L_g", "L_n", "L_enc")]
                    + [val_text, f"{time.perf_counter() - t0:.2f}"])


def _log_tensorboard(tb, res: dict, done: int, val_mm: str, last_val: float) -> None:
    """The step's losses (and the validation error when ``val_mm``) as TensorBoard scalars."""
    for k in ("loss", "L_v", "L_g", "L_n", "L_enc"):
        tb.add_scalar(f"train/{k}", float(res[k].detach()), done)
    if val_mm:
        tb.add_scalar("val/mean_mm", last_val, done)


def _save_progress(run: Run, done: int, val_hist: list[tuple[int, float]]) -> None:
    """The resumable checkpoint after ``done`` steps (metrics, torch RNG state)."""
    save_checkpoint(run.ckpt_path, run.model, run.optimizer, done,
                    run.meta(done, _metrics(val_hist, run.val_prior, run.val_motion)),
                    extra_tensors={"torch_rng": torch.get_rng_state()})


def _stop_for_time(run: Run, writer, vstats: dict, val_hist: list[tuple[int, float]], state: tuple,
                   t0: float) -> None:
    """Out of time: validate the last finished step (and log it) unless just done, say so, checkpoint."""
    done = state[0]
    if not val_hist or val_hist[-1][0] != done:
        last_val = _validate_into(run, vstats, val_hist, done)
        _log_row(writer, state, f"{last_val:.4f}", t0)
    info(f"time budget {run.cfg.max_time_s:.0f} s reached after step {done} of {run.total} "
         f"(--resume continues)")
    _save_progress(run, done, val_hist)


def _metrics(val_hist: list[tuple[int, float]], prior: dict | None = None, motion: dict | None = None) -> dict:
    """Validation metrics stored in checkpoints (what ``nfrtool info`` shows); ``prior``: those of
    the checkpoint a resumed run started from (the best is over the whole run, and a resumed run
    that has not validated yet keeps them); ``motion``: the last validation's code motion
    (``code_motion_ratio``: predicted/true AU spread, ``codes_static``: below the threshold)."""
    prior = dict(prior or {})
    if not val_hist:
        return prior
    step, mm = val_hist[-1]
    best = min(v for _, v in val_hist)
    if "val_best_mm" in prior:
        best = min(best, float(prior["val_best_mm"]))
    out = {"val_mean_mm": round(float(mm), 4), "val_step": int(step), "val_best_mm": round(float(best), 4)}
    if motion and motion.get("ratio") is not None:
        out.update(code_motion_ratio=motion["ratio"], code_motion_corr=motion["corr"],
                   codes_static=motion["static"], code_motion_frames=motion["n_frames"])
    return out


def _finish(run: Run, losses: list[float], val_hist: list, samples: int, elapsed: float) -> dict:
    """Final model, summary.json, process group torn down; returns the summary."""
    if run.dist_on:
        samples *= run.world
        torch.distributed.barrier()
        if not run.main_proc:
            torch.distributed.destroy_process_group()
            return {"rank": run.rank, "world_size": run.world, "steps": run.total}
    final = save_checkpoint(run.out / "model.pt", run.model, None, run.end_step,
                            run.meta(run.end_step, _metrics(val_hist, run.val_prior, run.val_motion)))
    k = max(1, len(losses) // 5)
    summary = {"steps": run.end_step, "steps_planned": run.total, "start_step": run.start, "stage1_steps": run.steps, "warmup_steps": run.warmup,
               "stage2_steps": run.total - run.steps, "time_s": round(elapsed, 2),
               "samples_per_s": round(samples / elapsed, 3) if elapsed > 0 else None,
               # initial = mean of the first 3 steps; final = mean of the last 20 % of the steps
               "first_loss": float(np.mean(losses[:3])) if losses else None,
               "last_loss": float(np.mean(losses[-k:])) if losses else None,
               "val_mm": val_hist, "model": str(final), "checkpoint": str(run.ckpt_path),
               "log": str(run.out / "log.csv"), "n_train": run.n_train, "device": str(run.device),
               "world_size": run.world, "amp": use_amp(run.cfg, run.device),
               "device_solver": use_device_solver(run.cfg, run.device), "time_budget_s": run.cfg.max_time_s,
               "stopped_by_time": run.stopped_at is not None,
               "cpu_s": round(run.cpu_s, 2) if run.cpu_s is not None else None}
    if losses:
        summary["loss_ratio"] = summary["first_loss"] / max(summary["last_loss"], 1e-30)
    write_json(run.out / "summary.json", summary)
    if run.dist_on:
        torch.distributed.destroy_process_group()
    return summary


def train(config: TrainConfig | dict) -> dict:
    """Train (or resume) a model; returns a summary dict (also written to ``out/summary.json``).

    Four steps: :func:`setup_run` (device, ranks, data, schedule, model), :func:`resume_run`
    (checkpoint or Jacobian statistics), :func:`_loop`, :func:`_finish` (model.pt, summary).
    """
    run = setup_run(resolve(config))
    resume_run(run)
    if run.cfg.objective == "basis":
        return _finish(run, *_loop(run, basis_step))
    if run.cfg.objective == "encoder":
        freeze_for_encoder(run.model)
        res = _loop(run, encoder_step)
        recalibrate_expression(run)
        return _finish(run, *res)
    if run.cfg.objective != "paper":
        raise UsageError(f"objective must be paper, basis or encoder, not {run.cfg.objective!r}")
    return _finish(run, *_loop(run))
