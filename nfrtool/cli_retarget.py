"""CLI: retarget, encode, rig, animate, blendshapes (thin wrappers over nfrtool.retarget)."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from . import progress
from .errors import NfrError, UsageError


def read_table(reader, path):
    """Weights (N, 53) and frame labels read by ``reader`` (read_weights / read_livelink), checked.

    Binary or non-finite content is an :class:`NfrError` naming the file (never a traceback),
    found before anything is written.
    """
    import csv

    try:
        w, names = reader(path)
    except (UnicodeDecodeError, csv.Error):
        raise NfrError("not a text CSV/JSON weights file (binary data?)", path) from None
    w = np.asarray(w, dtype=np.float64)
    if len(w) == 0:
        raise NfrError("no frames", path)
    bad = ~np.all(np.isfinite(w), axis=1)
    if bad.any():
        raise NfrError(f"frame {int(np.argmax(bad))} ({names[int(np.argmax(bad))]}): non-finite weight (NaN/inf)", path)
    return w, names


def _common(f):
    """Options shared by every model-driven command."""
    opts = [
        click.option("--method", type=click.Choice(["auto", "nfr", "rig"]), default="auto", show_default=True,
                     help="nfr: the neural model; rig: ICT rig fitting (needs the ICT FaceKit); auto: the best "
                          "measured that is available (rig when the FaceKit is found, else nfr; --model means nfr)."),
        click.option("--model", type=click.Path(dir_okay=False, exists=True), default=None,
                     help="NFR checkpoint (default: the model shipped with nfrtool)."),
        click.option("--facekit", type=click.Path(file_okay=False, exists=True), default=None,
                     envvar="NFRTOOL_FACEKIT", help="ICT-FaceKit folder (standardization template, --method rig)."),
        click.option("--no-standardize", "no_std", is_flag=True,
                     help="Meshes are already standardized (canonical frame, eyes/mouth cut)."),
        click.option("--units", type=click.Choice(["auto", "mm", "cm", "m"]), default="auto", show_default=True,
                     help="Units of the input meshes."),
        click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
                     help="Also write a machine-readable JSON report to this file."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _done(report: dict, json_path: str | None) -> None:
    from .cli import write_json_report

    write_json_report(json_path, report)
    progress.info(report["summary"])


@click.command("retarget")
@click.argument("src", nargs=-1, required=True)
@click.argument("tgt", nargs=1)
@click.option("-o", "--out", required=True, type=click.Path(), help="Output mesh (one frame) or folder.")
@click.option("--codes", type=click.Path(dir_okay=False), default=None, help="Write the AU weights found per frame (CSV/JSON).")
@click.option("--skip-existing", is_flag=True, help="Leave outputs that exist (resume a killed job).")
@click.option("--batch", type=int, default=16, show_default=True, help="Frames per batch.")
@click.option("--source-neutral", type=click.Path(exists=True, dir_okay=False), default=None,
              help="The source subject's neutral (same topology as SRC): more reliable for single frames.")
@_common
def retarget_cmd(src, tgt, out, codes, skip_existing, batch, source_neutral, method, model, facekit, no_std, units,
                 json_path):
    """Transfer the expression of SRC (mesh or sequence) onto the neutral TGT.

    SRC: files, folders, globs, list files or `-` (paths on stdin); any topology.
    Output is in TGT's topology, frame and units.
    """
    from .retarget import retarget

    _done(retarget(list(src), tgt, out, method=method, model=model, facekit=facekit, standardize=not no_std,
                   units=units, codes=codes, skip_existing=skip_existing, batch=batch,
                   source_neutral=source_neutral), json_path)


@click.command("encode")
@click.argument("meshes", nargs=-1, required=True)
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="Weights file (.csv or .json).")
@click.option("--extended", is_flag=True, help="Also write the 75 learned extra entries (ext_0..ext_74).")
@click.option("--format", "fmt", type=click.Choice(["csv", "livelink"]), default="csv", show_default=True,
              help="livelink: an Unreal Live Link Face CSV with ARKit names.")
@click.option("--fps", type=float, default=30.0, show_default=True, help="Frame rate for Live Link timecodes.")
@click.option("--neutral", type=click.Path(exists=True, dir_okay=False), default=None,
              help="The subject's neutral mesh (same topology): weights relative to it (best for few meshes).")
@_common
def encode_cmd(meshes, out, extended, fmt, fps, neutral, method, model, facekit, no_std, units, json_path):
    """Inverse rig: the 53 named blendshape weights of each mesh.

    Meshes of one topology are read as one subject (identity shared by all); without
    --neutral a single mesh's identity and expression can trade off, so give the neutral
    when you have it."""
    from .retarget import encode

    _done(encode(list(meshes), out, method=method, model=model, facekit=facekit, standardize=not no_std,
                 units=units, extended=extended, fmt=fmt, fps=fps, neutral=neutral), json_path)


@click.command("rig")
@click.argument("tgt")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE",
              help="A blendshape weight, e.g. --set jawOpen=0.8 (repeatable; ICT or ARKit names).")
@click.option("--weights", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Per-frame weights (CSV/JSON/Live Link CSV): writes one mesh per frame.")
@click.option("-o", "--out", required=True, type=click.Path(), help="Output mesh, or folder for --weights.")
@click.option("--skip-existing", is_flag=True, help="Leave outputs that exist (resume a killed job).")
@_common
def rig_cmd(tgt, assignments, weights, out, skip_existing, method, model, facekit, no_std, units, json_path):
    """Pose a neutral face by blendshape weights (edit or animate any mesh)."""
    from .aus import parse_assignments, read_weights
    from .retarget import rig_frames

    if weights and assignments:
        raise UsageError("give --set or --weights, not both")
    if weights:
        w, names = read_table(read_weights, weights)
        names = [n if n and "/" not in n and ":" not in n else f"frame_{i:05d}" for i, n in enumerate(names)]
    elif assignments:
        w, names = parse_assignments(assignments)[None], ["frame"]
        if (w < 0).any() or (w > 1).any():
            from .progress import warn

            warn("weights outside [0, 1] extrapolate the rig: expect exaggerated shapes")
    else:
        raise UsageError("give --set NAME=VALUE or --weights FILE")
    _done(rig_frames(tgt, w, out, names, method=method, model=model, facekit=facekit, standardize=not no_std,
                     units=units, skip_existing=skip_existing), json_path)


@click.command("animate")
@click.argument("tgt")
@click.option("--arkit", required=True, type=click.Path(dir_okay=False, exists=True),
              help="Live Link Face / ARKit CSV recording.")
@click.option("-o", "--out", required=True, type=click.Path(file_okay=False), help="Output folder of frames.")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True, help="Use every N-th frame.")
@click.option("--start", type=int, default=0, show_default=True, help="First frame.")
@click.option("--end", type=int, default=None, help="Stop before this frame.")
@click.option("--skip-existing", is_flag=True, help="Leave outputs that exist (resume a killed job).")
@_common
def animate_cmd(tgt, arkit, out, every, start, end, skip_existing, method, model, facekit, no_std, units, json_path):
    """Drive a neutral face from a Live Link Face / ARKit recording."""
    from .aus import read_livelink
    from .retarget import rig_frames

    w, _ = read_table(read_livelink, arkit)
    sel = np.arange(len(w))[start:end:max(1, every)]
    if len(sel) == 0:
        raise UsageError(f"--start/--end/--every select no frames (recording has {len(w)})")
    _done(rig_frames(tgt, w[sel], out, [f"frame_{i:05d}" for i in sel], method=method, model=model,
                     facekit=facekit, standardize=not no_std, units=units, skip_existing=skip_existing), json_path)


@click.command("blendshapes")
@click.argument("tgt")
@click.option("-o", "--out", default=None, type=click.Path(file_okay=False),
              help="Output folder (default: ./<TGT name>_blendshapes).")
@click.option("--no-glb", is_flag=True, help="Skip the .glb with named morph targets.")
@_common
def blendshapes_cmd(tgt, out, no_glb, method, model, facekit, no_std, units, json_path):
    """Export the 53 ARKit-named blendshapes of a neutral face (OBJs + .glb)."""
    from .retarget import blendshapes

    if out is None:
        out = f"{Path(tgt).stem}_blendshapes"

    _done(blendshapes(tgt, out, method=method, model=model, facekit=facekit, standardize=not no_std,
                      units=units, glb=not no_glb), json_path)


COMMANDS = [retarget_cmd, encode_cmd, rig_cmd, animate_cmd, blendshapes_cmd]
