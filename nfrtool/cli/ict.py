"""CLI: ``nfrtool ict`` -- the ICT FaceKit linear model (thin layer over :mod:`nfrtool.ict`)."""
from __future__ import annotations

import click

from nfrtool.cli.base import group
from nfrtool.cli.options import facekit_option, out_option
from nfrtool.core import progress

cache_option = click.option(
    "--cache-dir", type=click.Path(file_okay=False), default=None,
    help="Cache root for parsed rig arrays (default $NFRTOOL_CACHE or ~/.cache/nfrtool).")


@group("ict")
def ict_group() -> None:
    """The ICT FaceKit linear face model: evaluate and export shapes."""


@ict_group.command("export")
@facekit_option(required=True)
@click.option("--template", type=click.Choice(["low", "high", "full"]), default="full", show_default=True,
              help="full: whole model; high: face+head+neck (eyes/mouth open); low: ~3.7k-vertex decimation.")
@click.option("--identity", "identity", type=click.IntRange(0, 99), default=None,
              help="Set identity weight K (0..99) to 1.")
@click.option("--identity-weights", default=None,
              help="Identity weights: comma-separated numbers (zero-padded to 100) or a .npy/.txt file.")
@click.option("--random-identity", type=int, default=None, metavar="SEED",
              help="Identity weights drawn from N(0, 1) with this seed.")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE",
              help="Expression weight, e.g. --set jawOpen=0.8 (repeatable; ARKit names accepted).")
@out_option("Output .obj or .ply.", kind="file")
@cache_option
def export_cmd(facekit, template, identity, identity_weights, random_identity, assignments, out, cache_dir):
    """Evaluate the rig and write one mesh (OBJ keeps the model's UVs).

    Identity options add up: --identity 3 --random-identity 1 gives N(0,1) weights plus 1 on mode 3.
    """
    from nfrtool.faces.ict import export_shape

    path = export_shape(facekit, out, template=template, identity=identity, identity_weights=identity_weights,
                        random_identity=random_identity, expression=list(assignments), cache_dir=cache_dir)
    progress.info(f"wrote {path}")
