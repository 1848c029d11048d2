"""CLI: demo, transfer, render, check, aus (meshes in, meshes or pictures out)."""
from __future__ import annotations

import time
from pathlib import Path

import click

from nfrtool.cli.base import command, done, report_of, write_json_report
from nfrtool.cli.options import InputPath, json_option, model_option, orientation_options, out_option
from nfrtool.core.errors import NfrError, UsageError


@command("demo")
@out_option("Folder for the demo's outputs.", kind="dir", required=False, default="nfr-demo", show_default=True,
            dest="out_dir")
@click.option("--target", type=InputPath("file"), default=None,
              help="Your own neutral face mesh (same topology as the demo source is not needed).")
@model_option()
@click.option("--no-model", is_flag=True, help="Deformation transfer only (skip NFR).")
@orientation_options
@json_option
def demo_cmd(out_dir: str, target: str | None, model: str | None, no_model: bool, front: str | None, up: str | None,
             json_path: str | None) -> None:
    """Run the whole chain on built-in procedural faces (no data needed)."""
    from nfrtool.jobs.demo import run_demo

    t0 = time.perf_counter()
    if model and not no_model:  # a bad checkpoint fails before the demo writes anything
        from nfrtool.nn.checkpoint import load_checkpoint

        load_checkpoint(model)
    report = run_demo(Path(out_dir), target=Path(target) if target else None, model=model, use_model=not no_model,
                      front=front, up=up)
    write_json_report(json_path, report_of("demo", report, inputs=[target] if target else [], outputs=[out_dir],
                                           t0=t0))
    click.echo(report["summary"])


@command("transfer")
@click.argument("meshes", nargs=-1, required=True)
@out_option("Output mesh file (one posed source) or folder (several).")
@click.option("--correspondence", type=InputPath("file"), default=None,
              help="Text/NPY file: one source vertex index per target vertex (for different topologies).")
@click.option("--skip-existing", is_flag=True, help="Leave outputs that already exist (resume a killed job).")
@json_option
def transfer_cmd(meshes: tuple[str, ...], out: str, correspondence: str | None, skip_existing: bool,
                 json_path: str | None) -> None:
    """Classical deformation transfer (Sumner & Popovic 2004).

    MESHES = SRC_NEUTRAL SRC_POSED... TGT_NEUTRAL. SRC_POSED may be files, folders, globs,
    list files or `-` (paths on stdin). Source and target share topology unless
    --correspondence is given.
    """
    from nfrtool.jobs.transfer import transfer_files

    if len(meshes) < 3:
        raise UsageError("transfer needs SRC_NEUTRAL SRC_POSED... TGT_NEUTRAL (at least 3 arguments)")
    report = transfer_files(meshes[0], list(meshes[1:-1]), meshes[-1], Path(out), correspondence=correspondence,
                            skip_existing=skip_existing)
    done(report_of("transfer", report, inputs=[*meshes, *([correspondence] if correspondence else [])],
                   method="deformation transfer"), json_path)


@command("render")
@click.argument("meshes", nargs=-1, required=True)
@out_option("Output .png (previews / contact sheet / heatmap) or .gif/.mp4 (animation).", kind="file")
@click.option("--view", type=click.Choice(["front", "side", "both"]), default="both", show_default=True)
@click.option("--compare", type=InputPath("file"), default=None,
              help="Heatmap of the per-vertex distance from this mesh (same topology) to MESH.")
@click.option("--vmax", type=float, default=None, help="Heatmap colour scale maximum (mesh units).")
@click.option("--cols", type=int, default=None, help="Columns of the contact sheet.")
@click.option("--fps", type=float, default=24.0, show_default=True, help="Animation frame rate.")
@click.option("--size", type=int, default=256, show_default=True, help="Pixels per image.")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True, help="Use every N-th mesh only.")
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes rendering the previews (the same images as with 1).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Render the previews on this Dask distributed scheduler (pip install 'nfrtool[dask]').")
def render_cmd(meshes, out, view, compare, vmax, cols, fps, size, every, jobs, scheduler) -> None:
    """Shaded previews, distance heatmaps, contact sheets and GIF/MP4 of meshes."""
    from nfrtool.exchange.sequence import resolve_inputs
    from nfrtool.jobs.batch import BatchOptions
    from nfrtool.jobs.files import render_files

    render_files(resolve_inputs(meshes)[::every], out, view=view, compare=compare, vmax=vmax, cols=cols, fps=fps,
                 size=size, batch=BatchOptions(jobs=jobs, scheduler=scheduler))


@command("check")
@click.argument("meshes", nargs=-1, required=True)
@json_option
def check_cmd(meshes: tuple[str, ...], json_path: str | None) -> None:
    """Validate meshes and report problems (NaNs, degenerate faces, non-manifold edges...).

    Every file is checked and reported; the exit code is 1 when any could not be read or used."""
    from nfrtool.exchange.sequence import check_files, resolve_inputs

    t0 = time.perf_counter()
    paths = resolve_inputs(meshes)
    rows = check_files(paths)
    if len(rows) == 1 and not rows[0]["ok"]:  # one mesh: one error line and no report, as every command
        raise NfrError(rows[0]["problem"], rows[0]["file"])
    for r in rows:
        if not r["ok"]:
            click.echo(f"error: {r['file']}: {r['problem']}", err=True)
            continue
        warn = "; ".join(r["warnings"]) or "ok"
        click.echo(f"{r['file']}: {r['vertices']} vertices, {r['faces']} triangles, {r['components']} components, "
                   f"{r['boundary_edges']} boundary edges: {warn}")
    write_json_report(json_path, report_of("check", {"meshes": rows}, inputs=paths, t0=t0))
    bad = [r["file"] for r in rows if not r["ok"]]
    if bad:
        raise NfrError(f"{len(bad)} of {len(rows)} mesh(es) failed the check")


@command("aus")
@click.option("--arkit", is_flag=True, help="Show the ARKit / Live Link Face name for each.")
def aus_cmd(arkit: bool) -> None:
    """List the 53 blendshape (AU) names of the expression code, in order."""
    from nfrtool.exchange.names import ARKIT_NAMES, AU_NAMES, arkit_to_ict_names

    back = {}
    for a in ARKIT_NAMES:
        for n in arkit_to_ict_names(a):
            back[n] = a
    for i, n in enumerate(AU_NAMES):
        click.echo(f"{i:2d} {n}" + (f"\t{back.get(n, '-')}" if arkit else ""))


__all__ = ["demo_cmd", "transfer_cmd", "render_cmd", "check_cmd", "aus_cmd"]
