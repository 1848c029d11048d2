"""Sequences and output planning: input folders and lists, frame sequences sharing a topology, writability checks, output paths."""
from __future__ import annotations

import glob as _glob
import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MeshError, NfrError, UsageError
from nfrtool.core.fs import atomic_path, remove_stale_temps  # noqa: F401  (public re-export)
from nfrtool.core.paths import natural_key
from nfrtool.exchange.mesh import MESH_SUFFIXES, Mesh, read_mesh
from nfrtool.geometry.mesh import check_positions


def _mesh_files_in(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES
                   and not p.name.startswith(".")), key=lambda p: natural_key(p.name))


def resolve_inputs(specs: list[str] | tuple[str, ...], stdin=None) -> list[Path]:
    """Expand mesh arguments into file paths, in order.

    Each spec is a mesh file, a folder (its mesh files, natural order), a glob
    (``'scans/*.obj'``, natural order), a text file listing one path per line
    (``.txt``/``.lst``; relative paths are relative to the list), or ``-`` for
    paths on stdin.
    """
    out: list[Path] = []
    for spec in specs:
        spec = str(spec)
        if spec == "-":
            stream = stdin if stdin is not None else sys.stdin
            out.extend(Path(line.strip()) for line in stream if line.strip())
            continue
        p = Path(spec)
        if p.is_dir():
            files = _mesh_files_in(p)
            if not files:
                raise UsageError(f"{p}: folder holds no mesh files ({', '.join(MESH_SUFFIXES)})")
            out.extend(files)
        elif p.is_file() and p.suffix.lower() in (".txt", ".lst"):
            out.extend(_read_path_list(p))
        elif any(ch in spec for ch in "*?["):
            matches = sorted(_glob.glob(spec), key=natural_key)
            if not matches:
                raise UsageError(f"{spec}: pattern matches no files")
            out.extend(Path(m) for m in matches)
        else:
            out.append(p)
    if not out:
        raise UsageError("no input meshes given")
    return out


@dataclass(frozen=True)
class ObjLayout:
    """The byte layout of an OBJ frame whose ``v`` lines form one block: the bytes before it (``head``)
    and after it (``tail``: texture coordinates, faces, ...) and its vertex count. A frame of the same
    sequence with the same head and tail bytes has the same topology and UVs, so only its vertex block
    needs parsing (:meth:`read`); a frame that does not match takes the general reader."""

    head: bytes
    tail: bytes
    n_vertices: int

    @classmethod
    def of(cls, path: Path, n_vertices: int) -> ObjLayout | None:
        """The layout of the OBJ at ``path`` (its reader found ``n_vertices``), or None (not an OBJ, or its
        ``v`` lines are not one block)."""
        if path.suffix.lower() != ".obj":
            return None
        lines = path.read_bytes().splitlines(keepends=True)
        vl = [i for i, ln in enumerate(lines) if ln.startswith(b"v ")]
        if len(vl) != n_vertices or not vl or vl[-1] - vl[0] + 1 != len(vl):
            return None
        return cls(b"".join(lines[:vl[0]]), b"".join(lines[vl[-1] + 1:]), n_vertices)

    def read(self, path: Path) -> np.ndarray | None:
        """(V, 3) float64 vertices of a frame with this layout (every ``v`` line exactly 3 numbers), or None."""
        data = path.read_bytes()
        if len(data) < len(self.head) + len(self.tail) or not (data.startswith(self.head) and data.endswith(self.tail)):
            return None
        tok = data[len(self.head):len(data) - len(self.tail)].split()
        if len(tok) != 4 * self.n_vertices or tok[0::4].count(b"v") != self.n_vertices:
            return None
        del tok[0::4]
        try:
            return np.array(tok, dtype=np.float64).reshape(self.n_vertices, 3)
        except ValueError:
            return None


def read_sequence(paths: list[Path], progress: bool = False) -> tuple[Mesh, np.ndarray]:
    """Read frames sharing one topology: (first frame's Mesh, (N, V, 3) float64 positions).

    OBJ frames whose bytes outside the vertex block equal the first frame's (:class:`ObjLayout`: what
    a sequence exporter writes) parse only their vertex block, vectorised; others are read in full and
    compared. Raises :class:`MeshError` naming the first frame whose topology differs from the first.
    """
    from nfrtool.core.progress import progress_bar

    if not paths:
        raise UsageError("empty sequence")
    first = read_mesh(paths[0])
    frames = np.empty((len(paths), first.n_vertices, 3))
    frames[0] = first.vertices
    layout = ObjLayout.of(Path(paths[0]), first.n_vertices) if len(paths) > 1 else None
    for i, p in enumerate(progress_bar(paths[1:], desc="reading", disable=not progress, total=len(paths), initial=1),
                          start=1):
        v = layout.read(Path(p)) if layout is not None and Path(p).is_file() else None
        if v is not None:
            check_positions(v, first.faces, p)
            frames[i] = v
            continue
        m = read_mesh(p, check=False)  # the topology checks were done on the first frame
        if m.n_vertices != first.n_vertices or m.n_faces != first.n_faces or not np.array_equal(m.faces, first.faces):
            read_mesh(p)  # a broken frame says what is broken rather than "topology differs"
            raise MeshError(f"topology differs from the first frame {paths[0].name} "
                            f"({m.n_vertices} vs {first.n_vertices} vertices, {m.n_faces} vs {first.n_faces} faces)", p)
        check_positions(m.vertices, first.faces, p)
        frames[i] = m.vertices
    return first, frames


def _read_path_list(p: Path) -> list[Path]:
    """The mesh paths a ``.txt``/``.lst`` list names (one per line, ``#`` comments; relative to the list).

    Binary content, NUL bytes or a list naming nothing is a :class:`MeshError` naming the list.
    """
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise MeshError("not a text list of mesh paths (binary data?)", p) from None
    if "\0" in text:
        raise MeshError("not a text list of mesh paths (binary data?)", p)
    lines = [ln.strip() for ln in text.splitlines()]
    paths = [Path(ln) for ln in lines if ln and not ln.startswith("#")]
    if not paths:
        raise MeshError("empty list: names no mesh files", p)
    return [q if q.is_absolute() else p.parent / q for q in paths]


def check_writable(paths, kind: str = "any") -> None:
    """Fail before any work when an output cannot be written: :class:`NfrError` naming the path.

    ``kind``: "file", "dir" or "any" (what each path must be if it exists). The nearest existing
    ancestor of each path must be a writable folder (folders below it are created on writing).
    """
    for path in paths:
        if path is None:
            continue
        p = Path(path)
        if p.exists():
            if kind == "file" and p.is_dir():
                raise NfrError("is a folder; expected an output file", p)
            if kind == "dir" and not p.is_dir():
                raise NfrError("is a file; expected an output folder", p)
            if not os.access(p if p.is_dir() else p.parent, os.W_OK | os.X_OK):
                raise NfrError("cannot write here (permission denied)", p)
            _probe_write(p if p.is_dir() else p.parent, p)
            continue
        up = p.parent
        while not up.exists() and up != up.parent:
            up = up.parent
        if not up.is_dir():
            raise NfrError(f"cannot write here: {up} is a file, not a folder", p)
        if not os.access(up, os.W_OK | os.X_OK):
            raise NfrError(f"cannot write here: {up} is not writable (permission denied)", p)
        _probe_write(up, p)


def _probe_write(folder: Path, dest: Path) -> None:
    """Create and delete a temp file in ``folder`` (permission bits do not tell on every file
    system, e.g. /proc or a read-only mount as root): NfrError naming ``dest`` when it fails."""
    import tempfile

    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".nfrtool-probe.")
    except OSError as exc:
        raise NfrError(f"cannot write here ({exc.strerror or exc})", dest) from None
    os.close(fd)
    os.unlink(tmp)


def output_paths(inputs: list[Path], out_dir: Path, suffix: str | None = None) -> list[Path]:
    """Output file names mirroring the inputs' names inside ``out_dir`` (optionally new suffix).

    Inputs with the same name from different folders get their parent folder's name prefixed.
    """
    names = [p.name if suffix is None else p.with_suffix(suffix).name for p in inputs]
    if len(set(names)) != len(names):
        names = [f"{p.parent.name}_{n}" for p, n in zip(inputs, names)]
    return [Path(out_dir) / n for n in names]


def check_files(paths: list[str | Path]) -> list[dict]:
    """Validate every mesh file (never stops at the first bad one).

    Returns one row per file: ``{"file", "ok": True, "vertices", "faces", **validation}`` or
    ``{"file", "ok": False, "problem"}`` for a file that cannot be read or used.
    """
    rows = []
    for p in paths:
        try:
            m = read_mesh(p)
        except NfrError as exc:
            rows.append({"file": str(p), "ok": False, "problem": exc.problem})
            continue
        except OSError as exc:
            rows.append({"file": str(p), "ok": False, "problem": exc.strerror or str(exc)})
            continue
        rep = m.meta["validation"]
        rows.append({"file": str(p), "ok": True, "vertices": m.n_vertices, "faces": m.n_faces, **rep.as_dict()})
    return rows


class BackgroundWriter:
    """Runs write jobs (callables) in order on one thread while the caller computes the next batch.

    At most ``max_pending`` jobs wait (the caller blocks beyond that: memory stays bounded). Use as a
    context manager: leaving it waits for every job and raises the first job's error; leaving it by an
    error drops the jobs not yet started. numpy and the sparse solves release the GIL, so a frame's
    formatting overlaps the next batch's solve.
    """

    def __init__(self, max_pending: int = 2):
        import queue

        self._jobs: queue.Queue = queue.Queue(maxsize=max(int(max_pending), 1))
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="nfrtool-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            if self._error is None:
                try:
                    job()
                except BaseException as exc:  # re-raised in the caller's thread
                    self._error = exc

    def submit(self, job) -> None:
        """Queue ``job()`` (raises a failed earlier job's error at once: no more work after a failed write)."""
        if self._error is not None:
            raise self._error
        self._jobs.put(job)

    def close(self) -> None:
        """Wait for every queued job; raise the first error."""
        self._jobs.put(None)
        self._thread.join()
        if self._error is not None:
            raise self._error

    def __enter__(self) -> BackgroundWriter:
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is not None:
            self._error = self._error or value  # skip what is queued
            self._jobs.put(None)
            self._thread.join()
            return
        self.close()
