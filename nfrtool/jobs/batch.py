"""Per-file batches on one core, a process pool (``--jobs N``) or a Dask cluster (``--scheduler``).

A batch is a list of items (one input file each) and a task: a picklable callable (a module-level
function or a ``functools.partial`` of one) taking one item and returning a JSON-able row with at least
``input``, ``ok`` and, when it failed, ``error`` (the one-line message naming the file); tasks catch the
bad data of their own file (:class:`~nfrtool.core.errors.NfrError`, ``OSError``), so a bad input fails
alone, named as in a serial run. :func:`run_batch` runs the items serially, in a process pool (spawn:
each worker imports nfrtool afresh and loads what it needs, e.g. the ICT template, once) or on Dask
distributed, shows one progress bar over all files, returns the rows in the items' order, and keeps a
manifest (JSON, written atomically after every finished file): what was done, failed and skipped.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from nfrtool.core.errors import MissingComponentError, UsageError
from nfrtool.core.fs import write_json
from nfrtool.core.progress import progress_bar

__all__ = ["BatchOptions", "MANIFEST_NAME", "check_scheduler", "run_batch", "timed_task", "with_manifest"]

#: the manifest's file name inside a batch's output folder
MANIFEST_NAME = "nfrtool-manifest.json"
DASK_INSTALL = "pip install 'nfrtool[dask]'"


@dataclass(frozen=True)
class BatchOptions:
    """How a per-file batch runs: ``jobs`` worker processes (1: in this process), or ``scheduler`` (a Dask
    distributed address ``tcp://HOST:PORT``, or a ``distributed.Client``); ``skip_existing``: inputs whose
    output exists are skipped (resume); ``manifest``: the manifest's path (None: none written);
    ``start_method``: ``spawn`` or ``forkserver`` for the pool (never fork: the parent may hold threads and
    GL contexts); ``max_tasks_per_worker``: a pool worker is replaced after this many files (bounds the
    memory a long batch can leave behind; 0: never); ``worker_threads``: BLAS / OpenMP threads per pool
    worker (None: as this process, so the outputs are those of a serial run here; 1 avoids N workers x N
    threads on N cores, but the rig fit's weights then differ from a serial run's by up to ~1e-3: it
    amplifies the summation order of a different thread count, measured on two ARKit-mesh encodes)."""

    jobs: int = 1
    scheduler: object | None = None
    skip_existing: bool = False
    manifest: Path | None = None
    start_method: str = "spawn"
    max_tasks_per_worker: int = 0
    worker_threads: int | None = None

    def __post_init__(self):
        if int(self.jobs) < 1:
            raise UsageError(f"worker processes {self.jobs}: give at least 1")
        if self.scheduler is not None and int(self.jobs) > 1:
            raise UsageError("worker processes and a scheduler: give one (the cluster decides how many run at once)")


def with_manifest(options: BatchOptions, folder: str | Path, n_items: int) -> BatchOptions:
    """``options`` with the manifest at ``folder/nfrtool-manifest.json`` when none is set and several
    items run as a batch (``jobs`` > 1, a scheduler or ``skip_existing``; a plain serial run writes none)."""
    import dataclasses

    batched = int(options.jobs) > 1 or options.scheduler is not None or options.skip_existing
    if options.manifest is not None or n_items < 2 or not batched:
        return options
    return dataclasses.replace(options, manifest=Path(folder) / MANIFEST_NAME)


def check_scheduler(options: BatchOptions) -> None:
    """With a scheduler, Dask distributed must be installed: else :class:`MissingComponentError` (exit 3)
    with the install command, before any work."""
    if options.scheduler is None:
        return
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise MissingComponentError("a Dask scheduler needs Dask distributed", DASK_INSTALL) from None


def sort_rows(pairs: Sequence, rows: Sequence[dict], res: dict) -> list[tuple]:
    """Each (input, output) pair's batch row into ``res``'s ``skipped`` / ``failed`` / ``written`` lists
    ({input, output}; failed: {input, error, usage}); returns the (input, output, row) of those written."""
    done = []
    for (p, o), row in zip(pairs, rows):
        if row.get("skipped"):
            res["skipped"].append({"input": str(p), "output": str(o)})
        elif not row["ok"]:
            res["failed"].append({k: row[k] for k in ("input", "error", "usage")})
        else:
            res["written"].append({"input": str(p), "output": str(o)})
            done.append((p, o, row))
    return done


def run_batch(task: Callable[[object], dict], items: Sequence, options: BatchOptions = BatchOptions(), *,
              desc: str = "batch", command: str = "batch", skip: Sequence[bool] | None = None) -> list[dict]:
    """Run ``task`` on every item (see the module docstring); returns one row per item, in order.

    ``skip``: per item, True when it is to be skipped (its output exists and ``options.skip_existing``):
    its row is ``{"input", "ok": True, "skipped": True}``. Rows gain ``seconds`` (wall, in the worker).
    """
    check_scheduler(options)
    rows: list[dict | None] = [None] * len(items)
    todo = []
    for i, item in enumerate(items):
        if skip is not None and skip[i]:
            rows[i] = {"input": str(_input_of(item)), "ok": True, "skipped": True}
        else:
            todo.append(i)
    manifest = _Manifest(options.manifest, command, len(items))
    for i in range(len(items)):
        if rows[i] is not None:
            manifest.add(rows[i])
    bar = progress_bar(range(len(todo)), desc=desc, disable=len(items) < 2)
    tick = iter(bar)
    for i, row in _results(task, items, todo, options):
        rows[i] = row
        manifest.add(row)
        next(tick, None)
    for _ in tick:  # close the bar
        pass
    return [r for r in rows if r is not None]


def _input_of(item) -> object:
    """The input path an item names (an item is a path or a tuple starting with one)."""
    return item[0] if isinstance(item, tuple) else item


def timed_task(task: Callable[[object], dict], item) -> dict:
    """``task(item)`` with its wall seconds added as ``seconds`` (runs in the worker)."""
    t = time.perf_counter()
    row = task(item)
    row.setdefault("seconds", round(time.perf_counter() - t, 3))
    return row


def _results(task, items, todo: list[int], options: BatchOptions):
    """(index, row) per item of ``todo`` as they finish: serially, in a process pool or on Dask."""
    from functools import partial

    run = partial(timed_task, task)
    if options.scheduler is not None:
        yield from _dask_results(run, items, todo, options.scheduler)
    elif int(options.jobs) <= 1 or len(todo) <= 1:
        for i in todo:
            yield i, run(items[i])
    else:
        yield from _pool_results(run, items, todo, options)


def _pool_results(run, items, todo: list[int], options: BatchOptions):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from nfrtool.core import progress

    ctx = mp.get_context(options.start_method)
    kw = {"max_tasks_per_child": options.max_tasks_per_worker} if options.max_tasks_per_worker else {}
    with _blas_threads(options.worker_threads), ProcessPoolExecutor(max_workers=min(int(options.jobs), len(todo)), mp_context=ctx,
                                                 initializer=_worker_init, initargs=(progress.VERBOSITY,), **kw) as pool:
        futs = {pool.submit(run, items[i]): i for i in todo}
        try:
            for f in as_completed(futs):
                yield futs[f], f.result()
        except BaseException:
            for f in futs:
                f.cancel()
            raise


#: environment variables that size the BLAS / OpenMP thread pools of a worker process
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class _blas_threads:
    """While the pool starts its workers, they inherit ``n`` BLAS / OpenMP threads each (None: leave the
    environment alone); the parent's environment is restored after."""

    def __init__(self, n: int | None):
        self.n = n

    def __enter__(self):
        import os

        self.saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        if self.n is not None:
            for k in _THREAD_VARS:
                os.environ[k] = str(int(self.n))
        return self

    def __exit__(self, *exc) -> None:
        import os

        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _worker_init(verbosity: int) -> None:
    """A pool worker: quiet unless the parent is verbose (the parent shows the one progress bar; warnings
    still show)."""
    from nfrtool.core import progress

    progress.VERBOSITY = verbosity if verbosity >= 2 else 0


def _dask_results(run, items, todo: list[int], scheduler):
    """The same tasks on a Dask distributed cluster: ``scheduler`` an address or a ``distributed.Client``."""
    import distributed

    client = scheduler if isinstance(scheduler, distributed.Client) else distributed.Client(str(scheduler))
    try:
        futs = client.map(run, [items[i] for i in todo], pure=False)
        where = {f.key: i for f, i in zip(futs, todo)}
        for f in distributed.as_completed(futs):
            yield where[f.key], f.result()
    finally:
        if client is not scheduler:
            client.close()


#: what the manifest keeps of a task's row
_MANIFEST_KEYS = ("input", "output", "ok", "error", "seconds")


class _Manifest:
    """The batch's manifest: ``{"command", "inputs", "done": [...], "failed": [...], "skipped": [...]}``
    (rows as the tasks return them), rewritten atomically after every finished file; None path: none."""

    def __init__(self, path: Path | None, command: str, n_inputs: int):
        self.path = None if path is None else Path(path)
        self.doc = {"command": command, "inputs": n_inputs, "done": [], "failed": [], "skipped": []}

    def add(self, row: dict) -> None:
        key = "skipped" if row.get("skipped") else ("done" if row.get("ok") else "failed")
        self.doc[key].append({k: row[k] for k in _MANIFEST_KEYS if k in row})
        if self.path is not None:
            write_json(self.path, self.doc, indent=1)
