"""CLI: standardize (make face meshes look like the training template) and augment (training copies)."""
from __future__ import annotations

import sys
from pathlib import Path

import click

from ..errors import NfrError, UsageError, click_error
from ..progress import info, progress_bar
from .base import command, write_json_report
from .options import InputPath, OutputPath, facekit_option, json_option, orientation_options, out_option, units_option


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
def standardize_cmd(inputs, out_dir, units, front, up, cut_mask, no_cut, max_faces, facekit, json_path, sheet):
    """Make face meshes look like the training template (repair, crop, align, cut eyes/mouth).

    Repairs the mesh, drops interior and floating parts, moves it into the canonical frame
    (cm, +z front, +y up, scaled to the ICT template) and cuts eye and mouth openings.
    Inputs that fail are named one per line; the others are still written (exit 1), and with
    several inputs the --json report lists what was written and what failed."""
    from ..io import check_surface, output_paths, read_mesh, resolve_inputs, write_mesh
    from ..standardize import _load_cut_mask, ict_template, standardize_mesh

    if cut_mask:
        _load_cut_mask(cut_mask)  # a garbage mask fails once, before any input is read or written
    paths = resolve_inputs(list(inputs), stdin=sys.stdin)
    outs = output_paths(paths, Path(out_dir))
    tpl = ict_template(facekit)
    renderer = None
    if sheet:
        try:
            from ..render import Renderer
        except ImportError as exc:
            raise UsageError(f"--sheet needs nfrtool.render ({exc})") from None
        renderer = Renderer(256)
    reports, written, failed, images, labels = [], [], [], [], []
    for p, o in progress_bar(list(zip(paths, outs)), desc="standardize", disable=len(paths) < 2):
        try:
            mesh = check_surface(read_mesh(p))
            out, rep = standardize_mesh(mesh, tpl, units=units, up=up, front=front,
                                        cut="none" if no_cut else "auto", cut_mask=cut_mask, max_faces=max_faces)
            write_mesh(o, out)
        except (NfrError, OSError) as exc:
            msg = click_error(exc).message
            msg = msg if str(p) in msg else f"{p}: {msg}"
            click.echo(f"error: {msg}", err=True)
            failed.append({"input": str(p), "error": msg, "usage": isinstance(exc, UsageError)})
            continue
        reports.append({**rep.as_dict(), "input": str(p), "output": str(o)})
        written.append({"input": str(p), "output": str(o)})
        click.echo(rep.summary())
        if renderer is not None:
            import numpy as np

            m = np.asarray(rep.matrix)  # the whole input (cut parts too) in the canonical frame
            images.append(renderer.render(mesh.vertices @ m[:3, :3].T + m[:3, 3], mesh.faces)[0])
            images.append(renderer.render(out.vertices, out.faces)[0])
            labels += [f"{p.stem[:18]} before", "after"]
    if written:  # nothing standardized: no report file, no sheet either
        if len(paths) == 1:
            write_json_report(json_path, reports[0])
        else:
            write_json_report(json_path, {"inputs": len(paths), "written": written,
                                          "failed": [{k: f[k] for k in ("input", "error")} for f in failed],
                                          "reports": reports})
        if renderer is not None:
            from ..render import contact_sheet, save_png

            save_png(sheet, contact_sheet(images, 2, labels))
            info(f"wrote {sheet}")
    if failed:
        if len(paths) > 1:
            click.echo(f"standardize: {len(failed)} of {len(paths)} inputs failed (above); "
                       f"{len(written)} written" + (": " + ", ".join(w["output"] for w in written) if written else ""),
                       err=True)
        raise SystemExit(2 if all(f["usage"] for f in failed) else 1)


@command("augment")
@click.argument("input_mesh")
@click.argument("expressions", nargs=-1)
@out_option("Output folder.", kind="dir", dest="out_dir")
@click.option("-n", "--count", default=10, show_default=True, type=click.IntRange(1))
@click.option("--seed", default=0, show_default=True, type=int)
def augment_cmd(input_mesh, expressions, out_dir, count, seed):
    """Random shift/scale, facial masks and holes: COUNT augmented copies of a mesh.

    Writes OUT/<name>_augNNN.obj (and the same-topology EXPRESSIONS with the same cut and
    affine) plus a params JSON."""
    from ..augment import augment_many
    from ..core.fs import write_json
    from ..io import check_surface, read_mesh, read_sequence, write_mesh

    paths = [Path(input_mesh)] + [Path(e) for e in expressions]
    first, frames = read_sequence(paths) if len(paths) > 1 else (read_mesh(paths[0]), None)
    check_surface(first)
    shapes = frames if frames is not None else first.vertices[None]
    augs = augment_many(shapes, first.faces, count, seed=seed)
    out = Path(out_dir)
    meta = []
    for i, a in enumerate(augs):
        for p, v in zip(paths, a.shapes):
            write_mesh(out / f"{p.stem}_aug{i:03d}.obj", vertices=v, faces=a.faces)
        meta.append(a.params | {"n_vertices": int(len(a.kept_vertices)), "n_faces": int(len(a.kept_faces))})
    write_json(out / f"{paths[0].stem}_augment.json", meta, indent=1)
    click.echo(f"wrote {count} augmentations of {len(paths)} shape(s) to {out}")
