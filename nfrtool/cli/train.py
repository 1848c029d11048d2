"""CLI: train, eval, info (thin layers over :mod:`nfrtool.train`, :mod:`nfrtool.evaluate`, :mod:`nfrtool.model`)."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from pathlib import Path

import click

from nfrtool.cli.base import command, read_table, report_of, write_json_report
from nfrtool.cli.options import (
    InputPath,
    OutputPath,
    arkit_option,
    facekit_option,
    json_option,
    model_option,
    out_option,
)
from nfrtool.core import progress
from nfrtool.core.errors import NfrError, UsageError


@contextlib.contextmanager
def _no_leftovers_on_error(folder: str | Path):
    """On bad data (an :class:`NfrError` or ``OSError``) remove what this run added to ``folder``
    (the folder too if it is new).

    Nothing is removed once a checkpoint (``*.pt``) was written: a failure late in a long run
    keeps what ``--resume`` needs.
    """
    folder = Path(folder)
    top = folder  # the highest folder this run creates (None when ``folder`` exists)
    while not top.parent.exists():
        top = top.parent
    if folder.exists():
        top = None
    before = set(os.listdir(folder)) if folder.is_dir() else set()
    try:
        yield
    except (NfrError, OSError):
        if folder.is_dir():
            new = [folder / n for n in set(os.listdir(folder)) - before]
            if not any(p.suffix == ".pt" or (p.is_dir() and any(p.rglob("*.pt"))) for p in new):
                for p in new:
                    shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                if top is not None:
                    shutil.rmtree(top, ignore_errors=True)
        raise


@command("train")
@click.option("--preset", type=click.Choice(["tiny", "small", "paper", "basis"]), default="tiny", show_default=True,
              help="tiny/small/paper: the paper's decoder and losses at three sizes; basis: the rig-structured "
                   "decoder trained on the ICT rig's exact Jacobian bases (learns on a CPU in about an hour).")
@facekit_option()
@arkit_option(multiple=True, help="Live Link Face CSV for ICT-Real-AU (one file per flag; repeat the flag for more).")
@click.option("--data", "data", multiple=True, type=InputPath("dir"),
              help="Existing dataset folder from `nfrtool data ict` (repeatable).")
@click.option("--scans", multiple=True, type=InputPath("dir"), help="Scan sequence folder for stage 2 (repeatable).")
@out_option("Run folder (checkpoints, config, logs).", kind="dir")
@click.option("--config", "config_file", type=InputPath("file"), default=None,
              help="TOML file with training options ([model] table for network sizes).")
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoint.pt.")
@click.option("--init", "init", type=InputPath("file"), default=None,
              help="Start from this checkpoint's weights and model config (fine-tuning; a fresh schedule).")
@click.option("--rig", "rigs", nargs=2, multiple=True, type=InputPath("any"), metavar="NEUTRAL TARGETS",
              help="Stage 2 of --preset basis: an artist rig (neutral mesh, folder or zip of ARKit-named target "
                   "meshes) whose shapes beyond ICT's train the extra code entries (repeatable).")
@click.option("--steps", type=click.IntRange(min=0), default=None, help="Stage-1 steps (overrides the preset).")
@click.option("--stage2-steps", type=click.IntRange(min=0), default=None, help="Stage-2 steps (needs --scans).")
@click.option("--batch-size", type=click.IntRange(min=1), default=None)
@click.option("--lr", type=float, default=None)
@click.option("--seed", type=int, default=None)
@click.option("--device", default=None, help="cpu, cuda, cuda:1 (default: CUDA if available).")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="torch CPU threads.")
@click.option("--augment", type=click.FloatRange(0, 1), default=None,
              help="Probability that a batch is augmented (shift, scale, masks, holes); e.g. 0.5.")
@click.option("--ddp", is_flag=True, default=None,
              help="Data-parallel: implied under `torchrun --nproc_per_node N -m nfrtool.cli train ...`.")
@json_option
def train_cmd(preset, facekit, arkit, data, scans, out, config_file, resume, init, rigs, steps, stage2_steps, batch_size,
              lr, seed, device, threads, augment, ddp, json_path):
    """Train NFR (stage 1 on ICT data, optional stage 2 with scan sequences)."""
    from nfrtool.exchange.weights import read_livelink
    from nfrtool.nn.train.config import TrainConfig, load_config_file
    from nfrtool.nn.train.loop import train

    t0 = time.perf_counter()
    for a in arkit:  # a bad recording fails before anything is built
        read_table(read_livelink, a)
    opts = load_config_file(config_file) if config_file else {}
    p = opts.pop("preset", preset)
    given = dict(facekit=facekit, arkit=list(arkit) or None, data=list(data) or None, scans=list(scans) or None,
                 out=out, resume=resume or None, init=init,
                 rigs=[{"neutral": str(n), "targets": str(t)} for n, t in rigs] or None, steps=steps, stage2_steps=stage2_steps, batch_size=batch_size,
                 lr=lr, seed=seed, device=device, threads=threads, augment=augment, ddp=ddp or None,
                 progress=progress.VERBOSITY > 0)
    opts.update({k: v for k, v in given.items() if v is not None})
    with _no_leftovers_on_error(opts.get("out", out)):
        s = train(TrainConfig.from_preset(p, **opts))
    progress.info(f"trained {s['steps']} steps in {s['time_s']:.0f} s; loss {s['first_loss']:.4g} -> "
                  f"{s['last_loss']:.4g}; model {s['model']}")
    ins = [*arkit, *data, *scans, *([config_file] if config_file else []), *([init] if init else []),
           *(p for pair in rigs for p in pair)]
    write_json_report(json_path, report_of("train", s, inputs=ins, outputs=[s.get("model") or out], method="nfr",
                                           t0=t0))


@command("eval")
@model_option("Checkpoint (default: the model shipped with nfrtool).", dest="model_path")
@click.option("--data", required=True, type=InputPath("dir"), help="Dataset folder.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="test", show_default=True)
@click.option("--dataset", type=click.Choice(["random_au", "real_au"]), default=None)
@click.option("--max-samples", type=click.IntRange(min=1), default=None)
@facekit_option()
@click.option("--no-baseline", is_flag=True, help="Skip the bounded least-squares baseline.")
@click.option("--heatmaps", type=OutputPath("file"), default=None,
              help="PNG sheet of per-vertex NFR error on a few test frames.")
@json_option
def eval_cmd(model_path, data, split, dataset, max_samples, facekit, no_baseline, heatmaps, json_path):
    """Inverse-rigging errors (mm) of a trained model: NFR, ICT rig, bounded-LS baseline."""
    from nfrtool.core.paths import PACKAGE_MODEL
    from nfrtool.nn.evaluate import evaluate

    t0 = time.perf_counter()
    path = model_path or PACKAGE_MODEL
    if not Path(path).exists():
        raise UsageError(f"{path}: no model shipped in this install; pass --model")
    r = evaluate(path, data, split=split, dataset=dataset, max_samples=max_samples, facekit=facekit,
                 baseline=not no_baseline, progress=progress.VERBOSITY > 0, heatmaps=heatmaps)
    if heatmaps:
        progress.info(f"wrote {heatmaps}")
    click.echo(r["table"])
    m = r["code_motion"]
    if m.get("ratio") is not None:
        click.echo(f"code motion (NFR AUs, predicted/true spread over {m['n_frames']} frames): {m['ratio']:.3f}, "
                   f"correlation {m['corr']:.2f}" + (" — STATIC" if m["static"] else ""))
    ma = r.get("code_motion_abs") or {}
    if ma.get("ratio") is not None:
        click.echo(f"code motion (analysis-by-synthesis AUs): {ma['ratio']:.3f}, correlation {ma['corr']:.2f}"
                   + (" — STATIC" if ma["static"] else ""))
    for w in r["warnings"]:
        progress.warn(w)
    write_json_report(json_path, report_of("eval", r, inputs=[path, data], outputs=[heatmaps] if heatmaps else [],
                                           method="nfr", t0=t0))


@command("info")
@click.argument("model_path", type=InputPath("file"))
@click.option("--faces", "n_faces", type=click.IntRange(min=1), default=7007, show_default=True,
              help="Triangle count for the FLOPs estimate.")
@click.option("--probe/--no-probe", default=None,
              help="Check whether the expression codes move on a built-in probe (ICT rig frames with the "
                   "FaceKit, else procedural faces). Default: when training stored no such check.")
@facekit_option()
@json_option
def info_cmd(model_path, n_faces, probe, facekit, json_path):
    """Parameter counts, FLOPs per frame, training metadata and code motion of a checkpoint."""
    from nfrtool.nn.checkpoint import count_parameters, flops_per_frame, load_checkpoint, load_model

    t0 = time.perf_counter()
    doc = load_checkpoint(model_path)
    model = load_model(model_path, device="cpu")
    params = count_parameters(model)
    flops = flops_per_frame(model, n_faces)
    report = {"config": doc["config"].as_dict(), "step": doc["step"], "parameters": params,
              "flops_per_frame": flops, "faces": n_faces, "meta": doc["meta"]}
    click.echo(f"model {model_path} (step {doc['step']})")
    click.echo("parameters: " + ", ".join(f"{k} {v:,}" for k, v in params.items()))
    click.echo(f"FLOPs per frame at {n_faces} triangles: " + ", ".join(f"{k} {v / 1e9:.3f} G"
                                                                       for k, v in flops.items()))
    click.echo("config: " + json.dumps(doc["config"].as_dict()))
    t = doc["meta"].get("train", {})
    if t:
        click.echo(f"trained: preset {t.get('preset')}, lr {t.get('lr')}, batch {t.get('batch_size')}, "
                   f"seed {t.get('seed')}, data {doc['meta'].get('data')}, created {doc['meta'].get('created')}")
        extra = []
        if t.get("init"):
            extra.append(f"fine-tuned from {t['init']}")
        if t.get("retriangulate"):
            extra.append(f"{t['retriangulate']:.0%} of identities on new triangulations")
        if t.get("basis_vertex_every"):
            extra.append(f"L_bv (bases through the Poisson solve) every {t['basis_vertex_every']} steps, "
                         f"{t.get('basis_vertex_k')} bases, weight {t.get('lambda_bv')}")
        if t.get("rigs"):
            extra.append(f"stage 2 on {len(t['rigs'])} artist rig(s): {t.get('rig_extras', 0)} extra code entries "
                         f"({', '.join(Path(r['neutral']).name for r in t['rigs'])})")
        if extra:
            click.echo("training: " + "; ".join(extra))
    m = doc["meta"].get("metrics")
    click.echo("metrics: " + (", ".join(f"{k} {v}" for k, v in m.items()) if m else
                              "none stored (checkpoint written before nfrtool stored validation metrics)"))
    report["code_motion"] = _code_motion_report(model, m or {}, probe, facekit)
    write_json_report(json_path, report_of("info", report, inputs=[model_path], method="nfr", t0=t0))


def _code_motion_report(model, metrics: dict, probe: bool | None, facekit) -> dict:
    """Print (and return) whether the model's codes move: training's stored check, or the probe."""
    from nfrtool.core.paths import resolve_facekit
    from nfrtool.nn.evaluate import motion_probe, motion_warning, static_note

    stored = metrics.get("code_motion_ratio")
    if stored is not None and not probe:
        static = bool(metrics.get("codes_static"))
        click.echo(f"code motion (stored by validation at step {metrics.get('val_step')}, "
                   f"{metrics.get('code_motion_frames')} frames): predicted/true AU spread {stored:.3f}"
                   + (" — STATIC" if static else ""))
        if static:
            progress.warn(f"the model's expression codes barely move: predicted AU spread is "
                          f"{100 * stored:.2g} % of the true spread on validation frames; "
                          + static_note(bool(getattr(model, "is_basis", False))))
        return {"source": "checkpoint", "ratio": stored, "static": static}
    if probe is False:
        return {"source": None}
    try:
        r = motion_probe(model, facekit=resolve_facekit(facekit))
    except NfrError as exc:
        click.echo(f"code motion: probe failed ({exc})")
        return {"source": "probe", "error": str(exc)}
    click.echo(f"code motion (probe: {r['probe']}): predicted/true AU spread {r['ratio']:.3f}, "
               f"correlation {r['corr']:.2f}" + (" — STATIC" if r["static"] else ""))
    w = motion_warning(r, basis=bool(getattr(model, "is_basis", False)))
    if w:
        progress.warn(w)
    return {"source": "probe", **r}
