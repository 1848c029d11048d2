"""CLI: ``nfrtool data`` -- build and inspect training datasets (thin layer over :mod:`nfrtool.data`)."""
from __future__ import annotations

import json

import click

from nfrtool.cli.base import group, read_table
from nfrtool.cli.ict import cache_option
from nfrtool.cli.options import InputPath, arkit_option, facekit_option, out_option
from nfrtool.core import progress


@group("data")
def data_group() -> None:
    """Training data: the synthetic ICT-Random-AU / ICT-Real-AU datasets."""


@data_group.command("ict")
@facekit_option(required=True)
@arkit_option(multiple=True, help="Live Link Face CSV for ICT-Real-AU (one file per flag; repeat the flag for more).")
@out_option("Dataset folder to write.", kind="dir")
@click.option("--template", type=click.Choice(["low", "high", "full"]), default="low", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--paper-sizes", is_flag=True,
              help="The paper's sizes: Random-AU 8 ids x 5,819 AUs, Real-AU 22 ids x 1,630 frames.")
@click.option("--random-ids", type=click.IntRange(min=0), default=None, help="ICT-Random-AU identities (default 8).")
@click.option("--random-aus", type=click.IntRange(min=0), default=None,
              help="Random AU vectors per identity (default 64).")
@click.option("--real-ids", type=click.IntRange(min=0), default=None, help="ICT-Real-AU identities (default 22).")
@click.option("--real-frames", type=click.IntRange(min=0), default=None, help="ARKit frames used (default 40).")
@cache_option
def ict_cmd(facekit, arkit, out, template, seed, paper_sizes, random_ids, random_aus, real_ids, real_frames,
            cache_dir):
    """Build ICT-Random-AU and ICT-Real-AU (coefficients only; shapes are evaluated on the fly)."""
    from nfrtool.exchange.weights import read_livelink
    from nfrtool.nn.data import DEFAULT_SIZES, PAPER_SIZES, build_dataset

    sizes = dict(PAPER_SIZES if paper_sizes else DEFAULT_SIZES)
    for k, v in (("n_random_ids", random_ids), ("n_random_aus", random_aus), ("n_real_ids", real_ids),
                 ("n_real_frames", real_frames)):
        if v is not None:
            sizes[k] = v
    if not arkit:
        progress.info("no --arkit CSV given: ICT-Real-AU is skipped")
    for a in arkit:  # a bad recording fails here, before the dataset folder is started
        read_table(read_livelink, a)
    m = build_dataset(facekit, out, list(arkit), template=template, seed=seed, cache_dir=cache_dir, **sizes)
    progress.info(f"wrote {out}: {m['counts']['total']} samples " + json.dumps(m["counts"]["by_split"]))


@data_group.command("export")
@click.argument("dataset", type=InputPath("dir"))
@click.argument("index", type=int)
@out_option("Output .obj or .ply.", kind="file")
@click.option("--neutral", is_flag=True, help="Write the sample's identity-only (neutral) shape instead.")
@facekit_option()
@cache_option
def export_cmd(dataset, index, out, neutral, facekit, cache_dir):
    """Write sample INDEX of a dataset folder as a mesh (--facekit default: $NFRTOOL_FACEKIT, then the
    folder recorded in the dataset's manifest)."""
    from nfrtool.nn.data import ICTDataset

    ds = ICTDataset(dataset, facekit=facekit, cache_dir=cache_dir)
    if not -len(ds) <= index < len(ds):
        raise click.UsageError(f"INDEX {index} out of range (dataset has {len(ds)} samples)")
    path = ds.export_obj(index, out, which="neutral" if neutral else "expression")
    progress.info(f"wrote {path}")
