"""File-level jobs behind the thin CLI commands ``standardize``, ``augment`` and ``render``.

Each takes paths and options, does the work through the library, writes through
:mod:`nfrtool.core.fs` (via the writers) and returns a report dict (``summary`` is the line the
CLI prints). The retarget family lives in :mod:`nfrtool.retarget`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MissingComponentError, NfrError, UsageError, error_message, one_line
from nfrtool.core.progress import info, progress_bar
from nfrtool.jobs.batch import BatchOptions, check_scheduler, run_batch, sort_rows, with_manifest


def standardize_files(paths: list[Path], out_dir: str | Path, *, units: str = "auto", front: str | None = None,
                      up: str | None = None, cut: bool = True, cut_mask=None, max_faces: int | None = None,
                      facekit=None, sheet: str | Path | None = None, pose=None, batch: BatchOptions | None = None
                      ) -> dict:
    """Standardize each input into ``out_dir`` (same names). Inputs that fail are reported, not fatal.

    ``front``/``up`` (or one :class:`~nfrtool.standardize.axes.Pose` ``pose``): the inputs' face axes;
    ``facekit``: a :class:`~nfrtool.faces.facekit.FaceKit` or its folder (None: the defaults);
    ``batch``: :class:`~nfrtool.jobs.batch.BatchOptions` (worker processes or a Dask scheduler,
    ``skip_existing``, the manifest: ``out_dir/nfrtool-manifest.json`` when several inputs run with
    jobs > 1, a scheduler or ``skip_existing``); every output is written atomically, whatever runs it.

    Returns ``{"inputs", "written": [{input, output}], "failed": [{input, error, usage}],
    "skipped": [{input, output}], "reports": [StandardizeReport dict + input/output], "summaries": [line per
    written input], "seconds", "manifest"}``; ``sheet``: a before/after contact sheet PNG of the written ones.
    The landmark model files (and the renderer, for ``sheet``) are checked before any input is read.
    """
    import time

    from nfrtool.exchange.sequence import output_paths
    from nfrtool.jobs.options import check_landmark_models
    from nfrtool.standardize.axes import Pose
    from nfrtool.standardize.cut import load_cut_mask
    from nfrtool.standardize.template import ict_template

    t0 = time.perf_counter()
    batch = batch or BatchOptions()
    check_scheduler(batch)  # Dask, before any work
    pose = Pose.of(pose, front=front, up=up)
    check_landmark_models()
    if cut_mask:
        load_cut_mask(cut_mask)  # a garbage mask fails once, before any input is read or written
    outs = output_paths(paths, Path(out_dir))
    ict_template(facekit)  # a missing FaceKit fails once, before any input
    from nfrtool.faces.facekit import FaceKit

    if sheet:
        try:
            from nfrtool.geometry.render import Renderer  # noqa: F401
        except ImportError as exc:
            raise MissingComponentError(f"the contact sheet needs the renderer ({exc})",
                                        "pip install pyrender-maintained") from None
    task = partial(standardize_one, StandardizeTask(units, pose, cut, None if cut_mask is None else str(cut_mask),
                                                    max_faces, str(FaceKit.of(facekit).model_dir), bool(sheet)))
    batch = with_manifest(batch, out_dir, len(paths))
    rows = run_batch(task, list(zip(paths, outs)), batch, desc="standardize", command="standardize",
                     skip=[batch.skip_existing and o.exists() for o in outs])
    res: dict = {"inputs": len(paths), "written": [], "failed": [], "skipped": [], "reports": [], "summaries": [],
                 "manifest": None if batch.manifest is None else str(batch.manifest)}
    images, labels = [], []
    for p, _o, row in sort_rows(list(zip(paths, outs)), rows, res):
        res["reports"].append(row["report"])
        res["summaries"].append(row["summary"])
        if row.get("images"):
            images += row["images"]
            labels += [f"{p.stem[:18]} before", "after"]
    if sheet and images:  # nothing standardized: no sheet either
        from nfrtool.geometry.render import contact_sheet, save_png

        save_png(sheet, contact_sheet(images, 2, labels))
        info(f"wrote {sheet}")
    res["seconds"] = round(time.perf_counter() - t0, 3)
    return res


@dataclass(frozen=True)
class StandardizeTask:
    """The settings of one input's standardization in a batch (picklable: a worker process gets them):
    units, pose (:class:`~nfrtool.standardize.axes.Pose`), cut, cut_mask (a path), max_faces, the FaceKit's
    model folder, and whether to render the contact sheet's before/after images."""

    units: str
    pose: object
    cut: bool
    cut_mask: str | None
    max_faces: int | None
    facekit: str
    sheet: bool


#: per process: the renderer of the contact sheet's images (one per worker)
_RENDERERS: dict[int, object] = {}


def standardize_one(task: StandardizeTask, item: tuple[Path, Path]) -> dict:
    """Standardize the input ``item[0]`` into ``item[1]`` (atomically): a batch row ``{"input", "output", "ok",
    "report", "summary", "images"}``, or ``{"input", "ok": False, "error", "usage"}`` naming the input when its
    data is bad. The ICT template is loaded once per process (:func:`ict_template` keeps it)."""
    from nfrtool.core.progress import Steps
    from nfrtool.exchange.mesh import check_surface, read_mesh, write_mesh
    from nfrtool.standardize.pipeline import STEP_BAR_FACES, standardize_mesh
    from nfrtool.standardize.template import ict_template

    p, o = item
    big = p.is_file() and p.stat().st_size > 40 * STEP_BAR_FACES  # an OBJ takes ~40 bytes a triangle
    try:
        with Steps(f"standardize {p.name}", ["read"], disable=not big) as steps:
            steps.next("read")
            mesh = check_surface(read_mesh(p))
            out, rep = standardize_mesh(mesh, ict_template(task.facekit), units=task.units, pose=task.pose,
                                        cut="auto" if task.cut else "none", cut_mask=task.cut_mask,
                                        max_faces=task.max_faces, steps=steps)
            steps.next("write")
            write_mesh(o, out)
    except (NfrError, OSError) as exc:
        msg = one_line(error_message(exc))
        return {"input": str(p), "ok": False, "error": msg if str(p) in msg else f"{p}: {msg}",
                "usage": isinstance(exc, UsageError)}
    row = {"input": str(p), "output": str(o), "ok": True, "report": {**rep.as_dict(), "input": str(p), "output": str(o)},
           "summary": rep.summary()}
    if task.sheet:
        from nfrtool.geometry.align import apply_matrix
        from nfrtool.geometry.render import Renderer

        if 256 not in _RENDERERS:
            _RENDERERS[256] = Renderer(256)
        renderer = _RENDERERS[256]
        # the whole input (cut parts too) in the canonical frame
        before = renderer.render(apply_matrix(rep.matrix, mesh.vertices), mesh.faces)[0]
        after = renderer.render(out.vertices, out.faces, color=_rim_colors(out))[0]
        row["images"] = [_with_landmarks(before, rep), _with_landmarks(after, rep)]
    return row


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


def augment_files(paths: list[Path], out_dir: str | Path, count: int = 10, seed: int = 0,
                  batch: BatchOptions | None = None) -> dict:
    """``count`` augmented copies of a mesh (and same-topology expressions ``paths[1:]``, same cut and
    affine) as ``out/<name>_augNNN.obj`` plus ``<name>_augment.json`` with the parameters.

    Draw i depends only on ``seed`` and i, so ``batch`` (:class:`~nfrtool.jobs.batch.BatchOptions`: worker
    processes or a Dask scheduler; ``skip_existing``: draws whose files all exist are not redone) writes
    the same files as a serial run."""
    from nfrtool.core.fs import write_json
    from nfrtool.exchange.mesh import check_surface, read_mesh
    from nfrtool.exchange.sequence import read_sequence

    batch = batch or BatchOptions()
    check_scheduler(batch)
    first, frames = read_sequence(paths) if len(paths) > 1 else (read_mesh(paths[0]), None)
    check_surface(first)  # a bad input fails here, once, before any worker starts
    out = Path(out_dir)
    settings = AugmentTask(tuple(str(p) for p in paths), str(out), int(seed))
    task = partial(augment_one, settings)
    names = [[out / f"{p.stem}_aug{i:03d}.obj" for p in paths] for i in range(count)]
    rows = run_batch(task, list(range(count)), with_manifest(batch, out, count), desc="augment", command="augment",
                     skip=[batch.skip_existing and all(n.exists() for n in ns) for ns in names])
    if any(r.get("skipped") for r in rows):  # a resumed run: the skipped draws' parameters, drawn again
        rows = [augment_one(dataclasses.replace(settings, write=False), i) if r.get("skipped") else r
                for i, r in enumerate(rows)]
    write_json(out / f"{paths[0].stem}_augment.json", [r["params"] for r in rows], indent=1)
    return {"command": "augment", "count": count, "shapes": len(paths), "output": str(out),
            "summary": f"wrote {count} augmentations of {len(paths)} shape(s) to {out}"}


@dataclass(frozen=True)
class AugmentTask:
    """One augmentation draw's settings (picklable): the input meshes (a first mesh and same-topology
    expressions), the output folder, the seed; ``write`` False: only the parameters."""

    paths: tuple[str, ...]
    out: str
    seed: int
    write: bool = True


#: per process: the inputs an augmentation worker read (paths -> (faces, shapes)), read once
_AUGMENT_INPUTS: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray]] = {}


def augment_one(task: AugmentTask, index: int) -> dict:
    """Augmentation draw ``index`` of ``task``'s inputs written as ``<name>_augNNN.obj`` (atomically): the
    batch row ``{"input", "output", "ok", "params"}``."""
    from nfrtool.exchange.mesh import read_mesh, write_mesh
    from nfrtool.exchange.sequence import read_sequence
    from nfrtool.faces.augment import Augmenter

    if task.paths not in _AUGMENT_INPUTS:
        paths = [Path(p) for p in task.paths]
        first, frames = read_sequence(paths) if len(paths) > 1 else (read_mesh(paths[0]), None)
        _AUGMENT_INPUTS.clear()
        _AUGMENT_INPUTS[task.paths] = (first.faces, frames if frames is not None else first.vertices[None])
    faces, shapes = _AUGMENT_INPUTS[task.paths]
    a = Augmenter(task.seed)(shapes, faces, index=index)
    outs = [Path(task.out) / f"{Path(p).stem}_aug{index:03d}.obj" for p in task.paths]
    if task.write:
        for o, v in zip(outs, a.shapes):
            write_mesh(o, vertices=v, faces=a.faces)
    params = a.params | {"n_vertices": int(len(a.kept_vertices)), "n_faces": int(len(a.kept_faces))}
    return {"input": task.paths[0], "output": str(outs[0]), "ok": True, "params": params}


def _labels(paths: list[Path]) -> list[str]:
    """Sheet labels: the file names, with their folder where two names would read the same."""
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{Path(p).parent.name}/{Path(p).stem}" for p in paths]


def render_files(paths: list[Path], out: str | Path, *, view: str = "both", compare=None, vmax: float | None = None,
                 cols: int | None = None, fps: float = 24.0, size: int = 256, batch: BatchOptions | None = None) -> dict:
    """Previews (PNG contact sheet), a distance heatmap (``compare``) or an animation (.gif/.mp4).

    ``batch`` (:class:`~nfrtool.jobs.batch.BatchOptions`): the previews rendered by worker processes or a
    Dask cluster, in runs of frames (each worker its own renderer); the same images as a serial run."""
    from nfrtool.exchange.mesh import read_mesh
    from nfrtool.exchange.sequence import read_sequence
    from nfrtool.geometry.render import contact_sheet, distance_heatmap, save_animation, save_png

    check_scheduler(batch or BatchOptions())  # Dask, before any work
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
    images, labels = _render_groups(groups, views, size, batch or BatchOptions()), []
    for _, _, names in groups:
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


#: frames per rendering job of a parallel ``render`` (a worker's renderer renders a run at a time)
RENDER_RUN = 16


def _render_groups(groups: list, views: tuple[str, ...], size: int, batch: BatchOptions) -> list[np.ndarray]:
    """The previews of every group (frames (n, V, 3), faces, names), frame-major: in this process, or in
    runs of :data:`RENDER_RUN` frames by ``batch``'s workers (each run framed by its group's first frame)."""
    from nfrtool.geometry.render import preview_images

    if batch.scheduler is None and int(batch.jobs) <= 1:
        images = []
        for frames_, faces_, _ in progress_bar(groups, desc="render"):
            images += preview_images(list(frames_), faces_, views=views, size=size)
        return images
    items = [(f"run {k}", np.asarray(frames_[a:a + RENDER_RUN]), np.asarray(frames_[0]), faces_)
             for k, (frames_, faces_, _) in enumerate(groups) for a in range(0, len(frames_), RENDER_RUN)]
    rows = run_batch(partial(render_run, tuple(views), int(size)), items, batch, desc="render", command="render")
    return [img for r in rows for img in r["images"]]


def render_run(views: tuple[str, ...], size: int, item: tuple) -> dict:
    """One run of a parallel render: ``item`` = (label, frames (n, V, 3), the group's first frame (V, 3),
    faces); the batch row ``{"input", "ok", "images"}`` with the previews framed by the first frame."""
    from nfrtool.geometry.render import fit_to_box, preview_images

    label, frames_, ref, faces_ = item
    images = preview_images([fit_to_box(v, ref) for v in frames_], faces_, views=views, size=size, fit=False)
    return {"input": label, "ok": True, "images": images}
