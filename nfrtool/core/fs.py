"""Every file nfrtool writes goes through here: atomic, normal permissions, clean-up after a kill.

* :func:`atomic_path` — a temp path beside the destination, renamed onto it only on success;
  created with the permissions ``touch`` would give (``0o666 & ~umask``), not ``mkstemp``'s 0600.
* :func:`atomic_dir` — the same for a folder (cache entries written as several files).
* :func:`write_text`, :func:`write_bytes`, :func:`write_json` (numpy-aware), :func:`save_npz`.
* :func:`remove_stale_temps` — delete the temp files a killed run (SIGKILL) left beside outputs.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()
#: mode of a new output file (what ``touch`` gives under the process umask)
FILE_MODE = 0o666 & ~_UMASK
#: mode of a new output folder
DIR_MODE = 0o777 & ~_UMASK

#: ``.<stem>.XXXXXXXX.tmp<suffix>``: the temp names :func:`atomic_path` makes
_TEMP_NAME = re.compile(r"^\.(?P<stem>.+)\.[a-z0-9_]{8}\.tmp(?P<suffix>\.[^.]*)?$")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path beside ``path`` (same suffix); rename onto ``path`` only on success."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    except OSError as exc:  # name the output the user asked for, not our temp file
        raise OSError(exc.errno, f"cannot write here ({exc.strerror or exc})", str(path)) from None
    os.close(fd)
    os.chmod(tmp, FILE_MODE)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | Path, keep_existing: bool = True) -> Iterator[Path]:
    """Yield a temp folder beside ``path``; rename it onto ``path`` on success.

    ``keep_existing``: when another process finished ``path`` first, keep theirs (caches).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    os.chmod(tmp, DIR_MODE)
    try:
        yield tmp
        try:
            os.replace(tmp, path)
        except OSError:
            if not (keep_existing and path.exists()):
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            fh.write(text)
    return Path(path)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)
    return Path(path)


def json_default(o: Any):
    """``json.dumps(default=...)`` for numpy arrays/scalars, paths and objects with ``as_dict()``."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "as_dict"):
        return o.as_dict()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def to_json(doc: Any, indent: int | None = 2) -> str:
    """``doc`` as JSON text (numpy-aware, see :func:`json_default`)."""
    return json.dumps(doc, indent=indent, default=json_default)


def write_json(path: str | Path, doc: Any, indent: int | None = 2) -> Path:
    """Write ``doc`` as JSON (numpy-aware) to ``path`` atomically."""
    return write_text(path, to_json(doc, indent) + "\n")


def save_npz(path: str | Path, compressed: bool = False, **arrays) -> Path:
    """``np.savez[_compressed]`` to ``path`` (must end in ``.npz``) atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compressed else np.savez)(fh, **arrays)
    return Path(path)


def remove_stale_temps(paths: list[Path]) -> int:
    """Delete the temp files :func:`atomic_path` left beside these outputs when a run was killed.

    Only a SIGKILL (or a power cut) leaves them: hidden ``.<stem>.XXXXXXXX.tmp<suffix>`` files,
    never read as inputs. Call it for outputs about to be (re)written; returns how many went.
    """
    wanted: dict[Path, set[str]] = {}
    for p in paths:
        wanted.setdefault(Path(p).parent, set()).add(Path(p).name)
    n = 0
    for folder, names in wanted.items():
        if not folder.is_dir():
            continue
        for q in folder.iterdir():
            m = _TEMP_NAME.match(q.name)
            if m and f"{m['stem']}{m['suffix'] or ''}" in names and q.is_file():
                q.unlink(missing_ok=True)
                n += 1
    return n
