"""``blendshapes`` over many heads: one :func:`~nfrtool.jobs.retarget.blendshapes` per neutral head, as a
per-file batch (:mod:`nfrtool.jobs.batch`: serial, ``--jobs N`` worker processes or a Dask scheduler; one
progress bar over all heads; ``--skip-existing`` and the manifest), the way ``standardize`` runs its files.

Head ``TGT`` is written into ``OUT/<TGT stem>_blendshapes/`` (what ``blendshapes TGT`` writes by default,
under OUT). A head whose data is bad fails alone, named as in a serial run; the others are written.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

from nfrtool.core.errors import NfrError, UsageError, error_message, one_line
from nfrtool.jobs.batch import BatchOptions, check_scheduler, run_batch, sort_rows, with_manifest

__all__ = ["BlendshapesTask", "blendshapes_heads", "blendshapes_one", "head_folders"]


@dataclass(frozen=True)
class BlendshapesTask:
    """The settings of one head's blendshapes in a batch (picklable): the job options
    (:class:`~nfrtool.jobs.options.JobOptions`), whether to write rig files and their formats."""

    options: object
    glb: bool = True
    formats: tuple = ("glb",)


def head_folders(targets: list[Path], out: str | Path) -> list[Path]:
    """``OUT/<stem>_blendshapes`` per head; two heads of one stem are a :class:`UsageError` (one would
    overwrite the other)."""
    outs = [Path(out) / f"{Path(t).stem}_blendshapes" for t in targets]
    seen: dict[Path, Path] = {}
    for t, o in zip(targets, outs):
        if o in seen:
            raise UsageError(f"{seen[o]} and {t} would both be written into {o}: give heads of distinct names")
        seen[o] = Path(t)
    return outs


def blendshapes_one(task: BlendshapesTask, item: tuple[Path, Path]) -> dict:
    """One head ``item[0]``'s blendshapes into the folder ``item[1]``: a batch row ``{"input", "output",
    "ok", "report", "summary"}``, or ``{"input", "ok": False, "error", "usage"}`` naming the head when
    its data is bad (the back end is made once per process by the job itself)."""
    from nfrtool.jobs.retarget import blendshapes

    p, o = item
    try:
        rep = blendshapes(p, o, glb=task.glb, formats=task.formats, options=task.options)
    except (NfrError, OSError) as exc:
        msg = one_line(error_message(exc))
        return {"input": str(p), "ok": False, "error": msg if str(p) in msg else f"{p}: {msg}",
                "usage": isinstance(exc, UsageError)}
    return {"input": str(p), "output": str(o), "ok": True, "report": rep, "summary": rep["summary"]}


def _done(folder: Path) -> bool:
    """A head's folder counts as written (``skip_existing``) when its neutral mesh is there (the
    blendshapes job writes all its files or none)."""
    return folder.is_dir() and any(folder.glob("neutral.*"))


def blendshapes_heads(targets: list[str | Path], out: str | Path, *, glb: bool = True,
                      formats: tuple[str, ...] | list[str] = ("glb",), options=None,
                      batch: BatchOptions | None = None) -> dict:
    """The blendshapes of each head of ``targets`` into ``out/<stem>_blendshapes/`` (see the module
    docstring). ``options``: :class:`~nfrtool.jobs.options.JobOptions` (None: the defaults);
    ``batch``: :class:`~nfrtool.jobs.batch.BatchOptions` (``out/nfrtool-manifest.json`` with jobs > 1,
    a scheduler or ``skip_existing``).

    Returns ``{"command": "blendshapes", "inputs", "outputs", "method", "standardization", "written":
    [{input, output}], "failed": [{input, error, usage}], "skipped": [{input, output}], "reports" (each
    head's :func:`~nfrtool.jobs.retarget.blendshapes` report), "manifest", "seconds", "summary"}``."""
    import time

    from nfrtool.jobs.options import JobOptions

    t0 = time.perf_counter()
    batch = batch or BatchOptions()
    check_scheduler(batch)
    targets = [Path(t) for t in targets]
    opts = options if options is not None else JobOptions()
    outs = head_folders(targets, out)
    formats = tuple(formats) if glb else ()
    task = partial(blendshapes_one, BlendshapesTask(opts, glb, formats))
    batch = with_manifest(batch, out, len(targets))
    if batch.manifest is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
    rows = run_batch(task, list(zip(targets, outs)), batch, desc="blendshapes", command="blendshapes",
                     skip=[batch.skip_existing and _done(o) for o in outs])
    res: dict = {"command": "blendshapes", "inputs": [str(t) for t in targets], "written": [], "failed": [],
                 "skipped": [], "reports": [], "manifest": None if batch.manifest is None else str(batch.manifest)}
    for _p, _o, row in sort_rows(list(zip(targets, outs)), rows, res):
        res["reports"].append(row["report"])
    res["outputs"] = [w["output"] for w in res["written"]]
    res["method"] = res["reports"][0]["method"] if res["reports"] else None
    res["standardization"] = [e for r in res["reports"] for e in r.get("standardization", [])]
    res["seconds"] = round(time.perf_counter() - t0, 3)
    res["summary"] = (f"wrote the blendshapes of {len(res['written'])} of {len(targets)} heads into {out}/"
                      + (f" ({len(res['skipped'])} skipped)" if res["skipped"] else "")
                      + f" in {res['seconds']:.1f} s")
    return res
