"""Where nfrtool finds and keeps things: the cache root, the ICT FaceKit, the packaged model.

One resolver for each, used by every command and library function:

* :func:`cache_root` — ``$NFRTOOL_CACHE`` or ``~/.cache/nfrtool``; :func:`cache_dir` a sub-folder.
* :func:`facekit_candidates` / :func:`resolve_facekit` — the ICT FaceKit: the explicit ``--facekit``
  folder, then ``$NFRTOOL_FACEKIT``, then ``<cache>/ICT-FaceKit``. Nothing else is searched (so what a
  test run or another tool left somewhere never changes what ``--method auto`` does).
* :data:`PACKAGE_MODEL` — the NFR checkpoint shipped inside the package.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

from nfrtool.core.errors import NfrError
from nfrtool.core.fs import atomic_path, remove_stale_temps  # noqa: F401  (public re-export)

#: environment variables nfrtool reads
ENV_CACHE = "NFRTOOL_CACHE"
ENV_FACEKIT = "NFRTOOL_FACEKIT"

#: the NFR model shipped with the package
PACKAGE_MODEL = Path(__file__).resolve().parents[1] / "assets" / "nfr-default.pt"


def cache_root() -> Path:
    """``$NFRTOOL_CACHE`` or ``~/.cache/nfrtool`` (not created)."""
    env = os.environ.get(ENV_CACHE)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "nfrtool"


def cache_dir(*parts: str, root: str | Path | None = None) -> Path:
    """``<root or cache_root()>/<parts...>`` (not created)."""
    return (Path(root).expanduser() if root is not None else cache_root()).joinpath(*parts)


def facekit_candidates(explicit: str | Path | None = None) -> list[Path]:
    """Where to look for the ICT FaceKit, in order: ``explicit``, ``$NFRTOOL_FACEKIT``, the cache.

    With ``explicit`` only that folder is returned (a wrong ``--facekit`` is an error, not a hint).
    """
    if explicit is not None:
        return [Path(explicit).expanduser()]
    out = []
    env = os.environ.get(ENV_FACEKIT)
    if env:
        out.append(Path(env).expanduser())
    out.append(cache_root() / "ICT-FaceKit")
    return out


def find_facekit(path: str | Path) -> Path:
    """The ``FaceXModel/`` folder of an ICT-FaceKit checkout, given its root or that folder."""
    p = Path(path).expanduser()
    if not p.exists():
        raise NfrError("no such folder (expected the ICT-FaceKit repository root or its FaceXModel/ folder)", p)
    for cand in (p, p / "FaceXModel"):
        if (cand / "generic_neutral_mesh.obj").is_file() and (cand / "vertex_indices.json").is_file():
            return cand
    raise NfrError("not an ICT-FaceKit folder: found no FaceXModel/generic_neutral_mesh.obj and "
                   "vertex_indices.json (give the repository root or its FaceXModel/ folder)", p)


def resolve_facekit(explicit: str | Path | None = None) -> Path | None:
    """The ``FaceXModel/`` folder of the first usable candidate, or None when none is.

    An ``explicit`` folder that is not an ICT FaceKit raises the validator's error.
    """
    if explicit is not None:
        return find_facekit(explicit)
    for cand in facekit_candidates():
        try:
            return find_facekit(cand)
        except NfrError:
            continue
    return None


# --------------------------------------------------------------------------- sequences

def natural_key(s: str | Path) -> list:
    """Sort key that puts ``f2`` before ``f10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(s))]
