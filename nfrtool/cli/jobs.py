"""CLI: retarget, encode, rig, animate, blendshapes (thin wrappers over :mod:`nfrtool.retarget`)."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from nfrtool.cli.base import cli_message, command, done, read_table
from nfrtool.cli.exchange import check_rig_output, formats_option, fps_option, names_option
from nfrtool.cli.options import InputPath, OutputPath, arkit_option, batch_of, batch_options, job_options, out_option
from nfrtool.core.errors import UsageError


def _job(method, model, facekit, no_std: bool, units, front, up, **more):
    """The :class:`~nfrtool.jobs.options.JobOptions` of a command, from the options of :func:`job_options`
    (and ``more``: batch, names, fps): the FaceKit resolved and the axes checked here, once."""
    from nfrtool.faces.facekit import FaceKit
    from nfrtool.jobs.options import JobOptions
    from nfrtool.standardize.axes import Pose

    return JobOptions(method=method, model=model, facekit=FaceKit.resolve(facekit), standardize=not no_std,
                      units=units, pose=Pose(front, up), **{k: v for k, v in more.items() if v is not None})


@command("retarget")
@click.argument("src", nargs=-1, required=True)
@click.argument("tgt", nargs=1)
@out_option("Output mesh (one frame) or folder; or one animated .glb/.usda/.usdc/.fbx.")
@click.option("--codes", type=OutputPath("file"), default=None,
              help="Write the AU weights found per frame (CSV/JSON).")
@click.option("--skip-existing", is_flag=True, help="Leave outputs that exist (resume a killed job).")
@click.option("--batch", type=click.IntRange(min=1), default=16, show_default=True, help="Frames per batch.")
@click.option("--source-neutral", type=InputPath("file"), default=None,
              help="The source subject's neutral (same topology as SRC): more reliable for single frames.")
@names_option
@fps_option(default=30.0)
@job_options
def retarget_cmd(src, tgt, out, codes, skip_existing, batch, source_neutral, names, fps, json_path, **job):
    """Transfer the expression of SRC (mesh or sequence) onto the neutral TGT.

    SRC: files, folders, globs, list files or `-` (paths on stdin); any topology.
    Output is in TGT's topology, frame and units.
    """
    from nfrtool.jobs.retarget import retarget

    check_rig_output(out)
    done(retarget(list(src), tgt, out, codes=codes, skip_existing=skip_existing, source_neutral=source_neutral,
                  options=_job(**job, batch=batch, names=names, fps=fps)), json_path)


@command("encode")
@click.argument("meshes", nargs=-1, required=True)
@out_option("Weights file (.csv or .json).", kind="file")
@click.option("--extended", is_flag=True, help="Also write the 75 learned extra entries (ext_0..ext_74).")
@click.option("--format", "fmt", type=click.Choice(["csv", "livelink"]), default="csv", show_default=True,
              help="livelink: an Unreal Live Link Face CSV with ARKit names.")
@click.option("--fps", type=float, default=30.0, show_default=True, help="Frame rate for Live Link timecodes.")
@click.option("--neutral", type=InputPath("file"), default=None,
              help="The subject's neutral mesh (same topology): weights relative to it (best for few meshes).")
@names_option
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes for meshes of different topologies (one subject each; the same weights).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Fit them on this Dask distributed scheduler instead (pip install 'nfrtool[dask]').")
@job_options
def encode_cmd(meshes, out, extended, fmt, fps, neutral, names, jobs, scheduler, json_path, **job):
    """Inverse rig: the 53 named blendshape weights of each mesh.

    Meshes of one topology are read as one subject (identity shared by all); without
    --neutral a single mesh's identity and expression can trade off, so give the neutral
    when you have it. Meshes of different topologies are fitted one by one (--jobs N: N at once)."""
    from nfrtool.jobs.batch import BatchOptions
    from nfrtool.jobs.retarget import encode

    done(encode(list(meshes), out, extended=extended, fmt=fmt, neutral=neutral,
                options=_job(**job, names=names, fps=fps), batch=BatchOptions(jobs=jobs, scheduler=scheduler)),
         json_path)


@command("rig")
@click.argument("tgt")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE",
              help="A blendshape weight, e.g. --set jawOpen=0.8 (repeatable; ICT or ARKit names).")
@click.option("--weights", type=InputPath("file"), default=None,
              help="Per-frame weights (CSV/JSON/Live Link CSV): writes one mesh per frame.")
@out_option("Output mesh, or folder for --weights; or one .glb/.usda/.usdc/.fbx (the rig posed, or animated).")
@click.option("--skip-existing", is_flag=True, help="Leave outputs that exist (resume a killed job).")
@names_option(dest="shape_names")
@fps_option(default=30.0)
@job_options
def rig_cmd(tgt, assignments, weights, out, skip_existing, shape_names, fps, json_path, **job):
    """Pose a neutral face by blendshape weights (edit or animate any mesh)."""
    from nfrtool.exchange.weights import parse_assignments, read_weights
    from nfrtool.jobs.retarget import rig_frames

    if weights and assignments:
        raise UsageError("give --set or --weights, not both")
    if weights:
        w, names = read_table(read_weights, weights)
        names = [n if n and "/" not in n and ":" not in n else f"frame_{i:05d}" for i, n in enumerate(names)]
    elif assignments:
        w, names = parse_assignments(assignments)[None], ["frame"]
        if (w < 0).any() or (w > 1).any():
            from nfrtool.core.progress import warn

            warn("weights outside [0, 1] extrapolate the rig: expect exaggerated shapes")
    else:
        raise UsageError("give --set NAME=VALUE or --weights FILE")
    check_rig_output(out)
    done(rig_frames(tgt, w, out, names, skip_existing=skip_existing,
                    options=_job(**job, names=shape_names, fps=fps)), json_path)


@command("animate")
@click.argument("tgt")
@arkit_option(required=True)
@out_option("Output folder of frames, or one animated .glb/.usda/.usdc/.fbx.")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True, help="Use every N-th frame.")
@click.option("--start", type=int, default=0, show_default=True, help="First frame.")
@click.option("--end", type=int, default=None, help="Stop before this frame.")
@click.option("--skip-existing", is_flag=True, help="Leave outputs that exist (resume a killed job).")
@names_option
@fps_option(help="Frame rate of a one-file animation (default: the recording's, from its timecodes, / --every).")
@job_options
def animate_cmd(tgt, arkit, out, every, start, end, skip_existing, names, fps, json_path, **job):
    """Drive a neutral face from a Live Link Face / ARKit recording."""
    from nfrtool.exchange.weights import read_livelink
    from nfrtool.jobs.retarget import rig_frames

    w, timecodes = read_table(read_livelink, arkit)
    sel = np.arange(len(w))[start:end:every]
    if len(sel) == 0:
        raise UsageError(f"--start/--end/--every select no frames (recording has {len(w)})")
    check_rig_output(out)
    if fps is None:
        from nfrtool.exchange.weights import recording_fps

        fps = recording_fps(timecodes) / every
    report = rig_frames(tgt, w[sel], out, [f"frame_{i:05d}" for i in sel], skip_existing=skip_existing,
                        options=_job(**job, names=names, fps=fps))
    done({**report, "command": "animate", "recording": str(arkit), "inputs": [*report["inputs"], str(arkit)]},
         json_path)


@command("blendshapes")
@click.argument("tgt", nargs=-1, required=True)
@out_option("Output folder (default: ./<TGT name>_blendshapes; with several TGT: each head's <name>_blendshapes/ "
            "inside it, default .).", kind="dir", required=False)
@click.option("--no-glb", is_flag=True, help="Only the OBJs: no .glb (or other --format) rig file.")
@names_option
@formats_option
@batch_options
@job_options
def blendshapes_cmd(tgt, out, no_glb, names, formats, jobs, scheduler, skip_existing, manifest, json_path, **job):
    """Export the blendshapes of a neutral face: OBJs (ICT names unless --names arkit) + a .glb with ARKit-named
    morph targets (--format for USD/FBX too).

    Several TGT (or --jobs/--scheduler/--skip-existing): each head into OUT/<name>_blendshapes/, --jobs N
    worker processes or a Dask --scheduler (same files); heads that fail are named one per line, the others
    are still written (exit 1)."""
    from nfrtool.exchange.sequence import check_writable, resolve_inputs

    options = _job(**job, names=names)
    if len(tgt) == 1 and not Path(tgt[0]).is_dir() and jobs == 1 and scheduler is None and not skip_existing \
            and manifest is None:  # one head: as before
        from nfrtool.jobs.retarget import blendshapes

        if out is None:
            out = f"{Path(tgt[0]).stem}_blendshapes"
            check_writable([out], kind="dir")
        done(blendshapes(tgt[0], out, glb=not no_glb, formats=formats, options=options), json_path)
        return
    from nfrtool.jobs.heads import blendshapes_heads

    out = out or "."
    check_writable([out], kind="dir")
    res = blendshapes_heads(resolve_inputs(list(tgt)), out, glb=not no_glb, formats=formats, options=options,
                            batch=batch_of(jobs, scheduler, skip_existing, manifest))
    for f in res["failed"]:
        f["error"] = cli_message(f["error"])
        click.echo(f"error: {f['error']}", err=True)
    done(res, json_path)
    if res["failed"]:
        raise SystemExit(2 if all(f["usage"] for f in res["failed"]) else 1)
