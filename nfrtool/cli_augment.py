"""``nfrtool augment``: random shift/scale, facial masks and holes on a standardized mesh."""
from __future__ import annotations

import json
from pathlib import Path

import click

from .errors import NfrError


@click.command("augment")
@click.argument("input_mesh")
@click.argument("expressions", nargs=-1)
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False))
@click.option("-n", "--count", default=10, show_default=True, type=click.IntRange(1))
@click.option("--seed", default=0, show_default=True, type=int)
def augment_cmd(input_mesh, expressions, out_dir, count, seed):
    """Random shift/scale, facial masks and holes: COUNT augmented copies of a mesh.

    Writes OUTDIR/<name>_augNNN.obj (and the same-topology EXPRESSIONS with the same cut and
    affine) plus a params JSON."""
    from .augment import augment_many
    from .aus import _atomic_text
    from .io import check_surface, read_mesh, read_sequence, write_mesh

    try:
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
        _atomic_text(out / f"{paths[0].stem}_augment.json", json.dumps(meta, indent=1))
    except NfrError as exc:
        click.echo(f"error: {exc}", err=True)
        raise SystemExit(1)
    click.echo(f"wrote {count} augmentations of {len(paths)} shape(s) to {out}")
