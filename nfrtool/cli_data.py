"""``nfrtool data``: build and inspect training datasets (thin layer over :mod:`nfrtool.data`)."""
from __future__ import annotations

import json

import click

from .cli_ict import _ErrorGroup


@click.group("data", cls=_ErrorGroup)
def data_group() -> None:
    """Training data: the synthetic ICT-Random-AU / ICT-Real-AU datasets."""


@data_group.command("ict")
@click.option("--facekit", required=True, type=click.Path(exists=True, file_okay=False),
              help="ICT-FaceKit repository root (or its FaceXModel/ folder).")
@click.option("--arkit", "arkit", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="Live Link Face CSV for ICT-Real-AU (repeatable).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Dataset folder to write.")
@click.option("--template", type=click.Choice(["low", "high", "full"]), default="low", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--paper-sizes", is_flag=True,
              help="The paper's sizes: Random-AU 8 ids x 5,819 AUs, Real-AU 22 ids x 1,630 frames.")
@click.option("--random-ids", type=int, default=None, help="ICT-Random-AU identities (default 8).")
@click.option("--random-aus", type=int, default=None, help="Random AU vectors per identity (default 64).")
@click.option("--real-ids", type=int, default=None, help="ICT-Real-AU identities (default 22).")
@click.option("--real-frames", type=int, default=None, help="ARKit frames used (default 40).")
@click.option("--cache-dir", type=click.Path(file_okay=False), default=None, help="Cache root for the rig.")
def ict_cmd(facekit, arkit, out, template, seed, paper_sizes, random_ids, random_aus, real_ids, real_frames,
            cache_dir):
    """Build ICT-Random-AU and ICT-Real-AU (coefficients only; shapes are evaluated on the fly)."""
    from . import progress
    from .data import DEFAULT_SIZES, PAPER_SIZES, build_dataset

    sizes = dict(PAPER_SIZES if paper_sizes else DEFAULT_SIZES)
    for k, v in (("n_random_ids", random_ids), ("n_random_aus", random_aus), ("n_real_ids", real_ids),
                 ("n_real_frames", real_frames)):
        if v is not None:
            sizes[k] = v
    if not arkit:
        progress.info("no --arkit CSV given: ICT-Real-AU is skipped")
    from .aus import read_livelink
    from .cli_retarget import read_table

    for a in arkit:  # a bad recording fails here, before the dataset folder is started
        read_table(read_livelink, a)
    m = build_dataset(facekit, out, list(arkit), template=template, seed=seed, cache_dir=cache_dir, **sizes)
    progress.info(f"wrote {out}: {m['counts']['total']} samples "
                  + json.dumps(m["counts"]["by_split"]))


@data_group.command("export")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.argument("index", type=int)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output .obj or .ply.")
@click.option("--neutral", is_flag=True, help="Write the sample's identity-only (neutral) shape instead.")
@click.option("--facekit", type=click.Path(exists=True, file_okay=False), default=None,
              help="ICT-FaceKit folder (default: the one recorded in the dataset's manifest).")
@click.option("--cache-dir", type=click.Path(file_okay=False), default=None, help="Cache root for the rig.")
def export_cmd(dataset, index, output, neutral, facekit, cache_dir):
    """Write sample INDEX of a dataset folder as a mesh."""
    from . import progress
    from .data import ICTDataset

    ds = ICTDataset(dataset, facekit=facekit, cache_dir=cache_dir)
    if not -len(ds) <= index < len(ds):
        raise click.UsageError(f"INDEX {index} out of range (dataset has {len(ds)} samples)")
    path = ds.export_obj(index, output, which="neutral" if neutral else "expression")
    progress.info(f"wrote {path}")
