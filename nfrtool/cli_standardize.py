"""``nfrtool standardize``: make face meshes look like the training template."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from .errors import NfrError, UsageError
from .io import check_surface, output_paths, read_mesh, resolve_inputs, write_mesh
from .progress import info, progress_bar


@click.command("standardize")
@click.argument("inputs", nargs=-1, required=True)
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False), help="output folder")
@click.option("--units", default="auto", show_default=True, type=click.Choice(["auto", "mm", "cm", "m"]))
@click.option("--up", default=None, help="input up axis, e.g. +y, -z")
@click.option("--front", default=None, help="input front (face) axis, e.g. +z")
@click.option("--cut-mask", type=click.Path(dir_okay=False), default=None,
              help="file of vertex indices to remove instead of the automatic eye/mouth cut")
@click.option("--no-cut", is_flag=True, help="do not cut eyes and mouth")
@click.option("--max-faces", type=int, default=None, help="decimate larger inputs first")
@click.option("--facekit", type=click.Path(), default=None, help="ICT-FaceKit folder (template)")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="write reports as JSON")
@click.option("--sheet", type=click.Path(dir_okay=False), default=None, help="before/after contact sheet PNG")
def standardize_cmd(inputs, out_dir, units, up, front, cut_mask, no_cut, max_faces, facekit, json_path, sheet):
    """Make face meshes look like the training template (repair, crop, align, cut eyes/mouth).

    Repairs the mesh, drops interior and floating parts, moves it into the canonical frame
    (cm, +z front, +y up, scaled to the ICT template) and cuts eye and mouth openings."""
    from .standardize import ict_template, standardize_mesh

    try:
        paths = resolve_inputs(list(inputs), stdin=sys.stdin)
        outs = output_paths(paths, Path(out_dir))
        tpl = ict_template(facekit)
        renderer = None
        if sheet:
            try:
                from .render import Renderer
            except ImportError as exc:
                raise UsageError(f"--sheet needs nfrtool.render ({exc})") from None
            renderer = Renderer(256)
    except NfrError as exc:
        raise SystemExit(_fail(exc))
    reports, images, labels, failed = [], [], [], 0
    for p, o in progress_bar(list(zip(paths, outs)), desc="standardize", disable=len(paths) < 2):
        try:
            mesh = check_surface(read_mesh(p))
            out, rep = standardize_mesh(mesh, tpl, units=units, up=up, front=front,
                                        cut="none" if no_cut else "auto", cut_mask=cut_mask, max_faces=max_faces)
            write_mesh(o, out)
        except NfrError as exc:
            click.echo(f"error: {exc}" if exc.path else f"error: {p}: {exc}", err=True)
            failed += 1
            continue
        reports.append(rep.as_dict())
        click.echo(rep.summary())
        if renderer is not None:
            import numpy as np

            from .standardize import StandardizeReport  # noqa: F401
            v = mesh.vertices @ np.asarray(rep.matrix)[:3, :3].T + np.asarray(rep.matrix)[:3, 3]
            images.append(renderer.render(v, mesh.faces)[0])
            images.append(renderer.render(out.vertices, out.faces)[0])
            labels += [f"{p.stem[:18]} before", "after"]
    if json_path and reports:  # nothing standardized: no report file either
        from .aus import _atomic_text

        _atomic_text(Path(json_path), json.dumps(reports if len(reports) != 1 else reports[0], indent=1))
    if renderer is not None and images:
        from .render import contact_sheet, save_png

        save_png(sheet, contact_sheet(images, 2, labels))
        info(f"wrote {sheet}")
    if failed:
        raise SystemExit(1)


def _fail(exc: NfrError) -> int:
    click.echo(f"error: {exc}", err=True)
    return 2 if isinstance(exc, UsageError) else 1
