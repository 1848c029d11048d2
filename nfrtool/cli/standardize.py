"""CLI: standardize (make face meshes look like the training template) and augment (training copies)."""
from __future__ import annotations

import sys
from pathlib import Path

import click

from nfrtool.cli.base import cli_message, command, report_of, write_json_report
from nfrtool.cli.options import (
    InputPath,
    OutputPath,
    batch_of,
    batch_options,
    facekit_option,
    json_option,
    orientation_options,
    out_option,
    units_option,
)


@command("standardize")
@click.argument("inputs", nargs=-1, required=True)
@out_option("Output folder.", kind="dir", dest="out_dir")
@units_option
@orientation_options
@click.option("--cut-mask", type=InputPath("file"), default=None,
              help="File of vertex indices to remove instead of the automatic eye/mouth cut.")
@click.option("--no-cut", is_flag=True, help="Do not cut eyes and mouth.")
@click.option("--max-faces", type=click.IntRange(min=4), default=None, help="Decimate larger inputs first.")
@facekit_option()
@json_option
@click.option("--sheet", type=OutputPath("file"), default=None, help="Before/after contact sheet PNG.")
@batch_options
def standardize_cmd(inputs, out_dir, units, front, up, cut_mask, no_cut, max_faces, facekit, json_path, sheet,
                    jobs, scheduler, skip_existing, manifest):
    """Make face meshes look like the training template (repair, crop, align, cut eyes/mouth).

    Repairs the mesh, drops interior and floating parts, moves it into the canonical frame
    (cm, +z front, +y up, scaled to the ICT template) and cuts eye and mouth openings.
    Inputs that fail are named one per line; the others are still written (exit 1), and with
    several inputs the --json report lists what was written and what failed.

    --jobs N runs N worker processes, --scheduler a Dask cluster (same outputs); then, or with
    --skip-existing (resume), OUT gets nfrtool-manifest.json (done / failed / skipped)."""
    from nfrtool.exchange.sequence import resolve_inputs
    from nfrtool.faces.facekit import FaceKit
    from nfrtool.jobs.files import standardize_files
    from nfrtool.standardize.axes import Pose

    pose, kit = Pose(front, up), FaceKit.resolve(facekit)  # checked and found once, before any input is read
    paths = resolve_inputs(list(inputs), stdin=sys.stdin)
    res = standardize_files(paths, out_dir, units=units, pose=pose, cut=not no_cut, cut_mask=cut_mask,
                            max_faces=max_faces, facekit=kit, sheet=sheet,
                            batch=batch_of(jobs, scheduler, skip_existing, manifest))
    for f in res["failed"]:
        f["error"] = cli_message(f["error"])
        click.echo(f"error: {f['error']}", err=True)
    for line in res["summaries"]:
        click.echo(line)
    written, failed = res["written"], res["failed"]
    if written:  # nothing standardized: no report file
        head = {"command": "standardize", "inputs": [str(p) for p in paths], "outputs": [w["output"] for w in written],
                "method": None, "standardization": [_entry(r) for r in res["reports"]], "seconds": res["seconds"]}
        if len(paths) == 1:
            write_json_report(json_path, report_of("standardize", {**head, **res["reports"][0]}))
        else:
            write_json_report(json_path, report_of("standardize", {
                **head, "count": len(paths), "written": written, "skipped": res["skipped"],
                "manifest": res["manifest"],
                "failed": [{k: f[k] for k in ("input", "error")} for f in failed], "reports": res["reports"]}))
    if failed:
        if len(paths) > 1:
            click.echo(f"standardize: {len(failed)} of {len(paths)} inputs failed (above); "
                       f"{len(written)} written" + (": " + ", ".join(w["output"] for w in written) if written else ""),
                       err=True)
        raise SystemExit(2 if all(f["usage"] for f in failed) else 1)


def _entry(report: dict) -> dict:
    """The ``standardization`` entry of one standardized input's report: mesh, pose (front/up),
    confidence, units."""
    pose = report.get("pose") or {}
    return {"mesh": report.get("input"), "standardized": True, "pose": {k: pose.get(k) for k in ("front", "up")},
            "confidence": report.get("confidence"), "units": report.get("units")}


@command("augment")
@click.argument("input_mesh")
@click.argument("expressions", nargs=-1)
@out_option("Output folder.", kind="dir", dest="out_dir")
@click.option("-n", "--count", default=10, show_default=True, type=click.IntRange(1))
@click.option("--seed", default=0, show_default=True, type=int)
@batch_options
def augment_cmd(input_mesh, expressions, out_dir, count, seed, jobs, scheduler, skip_existing, manifest):
    """Random shift/scale, facial masks and holes: COUNT augmented copies of a mesh.

    Writes OUT/<name>_augNNN.obj (and the same-topology EXPRESSIONS with the same cut and
    affine) plus a params JSON."""
    from nfrtool.jobs.files import augment_files

    click.echo(augment_files([Path(input_mesh)] + [Path(e) for e in expressions], out_dir, count, seed,
                             batch=batch_of(jobs, scheduler, skip_existing, manifest))["summary"])
