"""File-level jobs behind the thin CLI commands ``standardize``, ``augment`` and ``render``.

Each takes paths and options, does the work through the library, writes through
:mod:`nfrtool.core.fs` (via the writers) and returns a report dict (``summary`` is the line the
CLI prints). The retarget family lives in :mod:`nfrtool.retarget`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from nfrtool.core.errors import MissingComponentError, NfrError, UsageError, error_message, one_line
from nfrtool.core.progress import info, progress_bar


def standardize_files(paths: list[Path], out_dir: str | Path, *, units: str = "auto", front: str | None = None,
                      up: str | None = None, cut: bool = True, cut_mask=None, max_faces: int | None = None,
                      facekit=None, sheet: str | Path | None = None, pose=None) -> dict:
    """Standardize each input into ``out_dir`` (same names). Inputs that fail are reported, not fatal.

    ``front``/``up`` (or one :class:`~nfrtool.standardize.axes.Pose` ``pose``): the inputs' face axes;
    ``facekit``: a :class:`~nfrtool.faces.facekit.FaceKit` or its folder (None: the defaults).

    Returns ``{"inputs", "written": [{input, output}], "failed": [{input, error, usage}],
    "reports": [StandardizeReport dict + input/output], "summaries": [line per written input], "seconds"}``;
    ``sheet``: a before/after contact sheet PNG of the written ones. The landmark model files (and the
    renderer, for ``sheet``) are checked before any input is read.
    """
    import time

    from nfrtool.exchange.mesh import check_surface, read_mesh, write_mesh
    from nfrtool.exchange.sequence import output_paths
    from nfrtool.jobs.options import check_landmark_models
    from nfrtool.standardize.axes import Pose
    from nfrtool.standardize.cut import load_cut_mask
    from nfrtool.standardize.pipeline import standardize_mesh
    from nfrtool.standardize.template import ict_template

    t0 = time.perf_counter()
    pose = Pose.of(pose, front=front, up=up)
    check_landmark_models()
    if cut_mask:
        load_cut_mask(cut_mask)  # a garbage mask fails once, before any input is read or written
    outs = output_paths(paths, Path(out_dir))
    tpl = ict_template(facekit)
    renderer = None
    if sheet:
        try:
            from nfrtool.geometry.render import Renderer
        except ImportError as exc:
            raise MissingComponentError(f"the contact sheet needs the renderer ({exc})",
                                        "pip install pyrender-maintained") from None
        renderer = Renderer(256)
    res: dict = {"inputs": len(paths), "written": [], "failed": [], "reports": [], "summaries": []}
    images, labels = [], []
    for p, o in progress_bar(list(zip(paths, outs)), desc="standardize", disable=len(paths) < 2):
        try:
            mesh = check_surface(read_mesh(p))
            out, rep = standardize_mesh(mesh, tpl, units=units, pose=pose,
                                        cut="auto" if cut else "none", cut_mask=cut_mask, max_faces=max_faces)
            write_mesh(o, out)
        except (NfrError, OSError) as exc:
            msg = one_line(error_message(exc))
            res["failed"].append({"input": str(p), "error": msg if str(p) in msg else f"{p}: {msg}",
                                  "usage": isinstance(exc, UsageError)})
            continue
        res["reports"].append({**rep.as_dict(), "input": str(p), "output": str(o)})
        res["written"].append({"input": str(p), "output": str(o)})
        res["summaries"].append(rep.summary())
        if renderer is not None:
            from nfrtool.geometry.align import apply_matrix

            # the whole input (cut parts too) in the canonical frame
            before = renderer.render(apply_matrix(rep.matrix, mesh.vertices), mesh.faces)[0]
            after = renderer.render(out.vertices, out.faces, color=_rim_colors(out))[0]
            images += [_with_landmarks(before, rep), _with_landmarks(after, rep)]
            labels += [f"{p.stem[:18]} before", "after"]
    if renderer is not None and res["written"]:  # nothing standardized: no sheet either
        from nfrtool.geometry.render import contact_sheet, save_png

        save_png(sheet, contact_sheet(images, 2, labels))
        info(f"wrote {sheet}")
    res["seconds"] = round(time.perf_counter() - t0, 3)
    return res


def _with_landmarks(image: np.ndarray, rep) -> np.ndarray:
    """The sheet image with the fitted landmarks (canonical, from the report) drawn in blue."""
    from nfrtool.geometry.render import draw_points, project_front

    pts = [p for p in rep.landmarks.get("points_68", []) if p is not None]
    if not pts:
        return image
    return draw_points(image, project_front(np.asarray(pts), image.shape[0]))


def _rim_colors(mesh) -> np.ndarray:
    """Per-vertex albedo (V, 3) for a standardized mesh's sheet: grey, its opening rims (the cut eyes
    and mouth, the outline) red, so the cut shows even where the inside of a closed head shows through."""
    from nfrtool.geometry.mesh import boundary_loops
    from nfrtool.geometry.render import ALBEDO

    col = np.full((mesh.n_vertices, 3), ALBEDO, np.float64)
    for loop in boundary_loops(mesh.faces):
        col[loop] = (0.85, 0.1, 0.1)
    return col


def augment_files(paths: list[Path], out_dir: str | Path, count: int = 10, seed: int = 0) -> dict:
    """``count`` augmented copies of a mesh (and same-topology expressions ``paths[1:]``, same cut and
    affine) as ``out/<name>_augNNN.obj`` plus ``<name>_augment.json`` with the parameters."""
    from nfrtool.core.fs import write_json
    from nfrtool.exchange.mesh import check_surface, read_mesh, write_mesh
    from nfrtool.exchange.sequence import read_sequence
    from nfrtool.faces.augment import augment_many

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
    return {"command": "augment", "count": count, "shapes": len(paths), "output": str(out),
            "summary": f"wrote {count} augmentations of {len(paths)} shape(s) to {out}"}


def _labels(paths: list[Path]) -> list[str]:
    """Sheet labels: the file names, with their folder where two names would read the same."""
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{Path(p).parent.name}/{Path(p).stem}" for p in paths]


def render_files(paths: list[Path], out: str | Path, *, view: str = "both", compare=None, vmax: float | None = None,
                 cols: int | None = None, fps: float = 24.0, size: int = 256) -> dict:
    """Previews (PNG contact sheet), a distance heatmap (``compare``) or an animation (.gif/.mp4)."""
    from nfrtool.exchange.mesh import read_mesh
    from nfrtool.exchange.sequence import read_sequence
    from nfrtool.geometry.render import contact_sheet, distance_heatmap, preview_images, save_animation, save_png

    out_p = Path(out)
    if out_p.suffix.lower() not in (".png", ".gif", ".mp4"):
        raise UsageError(f"{out}: output must be .png, .gif or .mp4")
    if compare:
        if len(paths) != 1:
            raise UsageError("the comparison takes exactly one MESH")
        a, b = read_mesh(compare), read_mesh(paths[0])
        if a.n_vertices != b.n_vertices:
            raise NfrError(f"the comparison needs the same topology ({a.n_vertices} vs {b.n_vertices} vertices)", compare)
        img, d = distance_heatmap(a.vertices, b.vertices, b.faces, size=size, vmax=vmax)
        save_png(out_p, img)
        info(f"wrote {out_p}: distance mean {d.mean():.4g}, max {d.max():.4g} (mesh units)")
        return {"command": "render", "output": str(out_p), "mean": float(d.mean()), "max": float(d.max())}
    views = ("front", "side") if view == "both" else (view,)
    try:
        first, frames = read_sequence(paths)
        groups = [(frames, first.faces, _labels(paths))]
    except NfrError:
        if out_p.suffix.lower() != ".png":
            raise
        groups = []  # unrelated meshes: one preview each
        for p, name in zip(paths, _labels(paths)):
            m = read_mesh(p)
            groups.append(([m.vertices], m.faces, [name]))
    images, labels = [], []
    for frames_, faces_, names in progress_bar(groups, desc="render"):
        images += preview_images(list(frames_), faces_, views=views, size=size)
        labels += [f"{n} {v}" if len(views) > 1 else n for n in names for v in views]
    if out_p.suffix.lower() == ".png":
        ncols = cols or (len(views) if len(images) <= 2 else min(len(images), 6 if len(views) == 1 else 2 * 3))
        save_png(out_p, contact_sheet(images, ncols=ncols, labels=labels))
    else:
        per = len(views)
        merged = [np.concatenate(images[i:i + per], axis=1) for i in range(0, len(images), per)]
        save_animation(out_p, merged, fps=fps)
    info(f"wrote {out_p} ({len(images)} images)")
    return {"command": "render", "output": str(out_p), "images": len(images)}
