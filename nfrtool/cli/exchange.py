"""CLI: files for animators — ``view`` and the ``--names`` / ``--format`` / ``--fps`` options the job
commands share (ARKit or ICT shape names; one-file rigs: .glb, .usda/.usdc, .fbx through Blender)."""
from __future__ import annotations

from pathlib import Path

import click

from nfrtool.cli.base import command
from nfrtool.cli.options import InputPath, out_option
from nfrtool.core.errors import UsageError

#: one-file rig formats ``blendshapes --format`` writes
RIG_FORMATS = ("glb", "usda", "usdc", "fbx")

NAMES_HELP = ("Blendshape names: arkit (the 52 ARKit names: eyeBlinkLeft, one browInnerUp and cheekPuff, an "
              "empty tongueOut) or ict (ICT's 53: eyeBlink_L ...). Default: arkit in .glb/.usd/.fbx files, "
              "ict in OBJ names and weight files.")


def names_option(f=None, *, dest: str = "names"):
    """``--names arkit|ict`` (None: each output's default); ``@names_option`` or ``@names_option(dest=...)``."""
    deco = click.option("--names", dest, type=click.Choice(["arkit", "ict"]), default=None, help=NAMES_HELP)
    return deco(f) if f is not None else deco


def fps_option(help: str = "Frame rate of a one-file animation (.glb/.usda/.usdc/.fbx).", default=None):
    """``--fps`` for a one-file animation."""
    return click.option("--fps", type=click.FloatRange(min=0.001), default=default, help=help)


def _split_formats(ctx, param, value) -> tuple[str, ...]:
    out: list[str] = []
    for v in value or ():
        for f in str(v).split(","):
            f = f.strip().lower().lstrip(".")
            if not f:
                continue
            if f not in RIG_FORMATS:
                raise click.BadParameter(f"{f!r}: use {', '.join(RIG_FORMATS)} (comma-separated or repeated)")
            out.append(f)
    out = list(dict.fromkeys(out)) or ["glb"]
    from nfrtool.exchange.rigfile import check_rig_outputs

    check_rig_outputs([f".{f}" for f in out], name_files=False)  # every format's component, before any work (exit 3)
    return tuple(out)


def formats_option(f):
    """``--format glb,usda,usdc,fbx`` for ``blendshapes`` (rig files beside the OBJs)."""
    return click.option("--format", "formats", multiple=True, callback=_split_formats, metavar="FMT[,FMT]",
                        help="Rig files to write beside the OBJs: glb (default), usda, usdc (USD, needs "
                             "usd-core), fbx (through Blender, when installed); comma-separated or repeated.")(f)


def check_rig_output(out) -> None:
    """A one-file output whose optional component (usd-core, Blender) is missing fails before any work:
    :class:`~nfrtool.core.errors.MissingComponentError`, exit 3, the install command."""
    from nfrtool.exchange.rigfile import check_rig_outputs

    check_rig_outputs([str(out)])


@command("view")
@click.argument("glb", type=InputPath("file"))
@out_option("HTML page to write (default: GLB with .html).", kind="file", required=False)
@click.option("--title", default=None, help="Page title (default: the file name).")
def view_cmd(glb, out, title):
    """Write a self-contained HTML viewer for a .glb: the mesh, a slider per blendshape, play/pause for an
    animated file. Opens from disk in any browser with WebGL (three.js is inlined; no network).

    The URL fragment sets weights or time: page.html#jawOpen=1, page.html#t=1.5, page.html#play."""
    from nfrtool.core import progress
    from nfrtool.exchange.viewer import write_viewer

    if Path(glb).suffix.lower() != ".glb":
        raise UsageError(f"{glb}: the viewer reads .glb files (write one with blendshapes, rig, animate or retarget)")
    out = out or str(Path(glb).with_suffix(".html"))
    p = write_viewer(glb, out, title=title)
    progress.info(f"wrote {p} ({p.stat().st_size / 1e6:.1f} MB); open it in a browser")


COMMANDS = [view_cmd]
