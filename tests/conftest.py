"""Shared fixtures: locating ../shared data (skip only when CI is unset and it is absent).

Isolation: at import time (before any nfrtool code runs) the whole session gets a fresh temporary
``$NFRTOOL_CACHE`` and no ``$NFRTOOL_FACEKIT``, so nothing reads the user's cache and ``--method
auto`` cannot switch back ends because of what an earlier run left behind. The ICT FaceKit test copy
is extracted to a persistent folder that is *not* under any cache root
(``$NFRTOOL_TEST_DATA``, default ``~/.cache/nfrtool-test-data``) and tests pass it explicitly
(``--facekit`` / ``facekit=``). The parsed-ICT-array cache (``<cache>/ict``, keyed by the FaceKit
files' names, sizes and mtimes) is linked to ``<test data>/ict-cache`` so a session does not re-parse
the FaceKit (~20 s); it holds no FaceKit folder and so cannot change what ``auto`` finds.
"""
from __future__ import annotations

import atexit
import os
import shutil
import tarfile
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

_SESSION_CACHE = Path(tempfile.mkdtemp(prefix="nfrtool-test-cache-"))
os.environ["NFRTOOL_CACHE"] = str(_SESSION_CACHE)
os.environ.pop("NFRTOOL_FACEKIT", None)
atexit.register(shutil.rmtree, _SESSION_CACHE, True)


def under_ci() -> bool:
    """True when ``$CI`` says this is a CI run (missing data or GL then fail instead of skip)."""
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def shared_dir() -> Path:
    """``$NFRTOOL_SHARED`` or ``../shared`` beside the repository."""
    return Path(os.environ.get("NFRTOOL_SHARED", REPO.parent / "shared"))


def test_data_root() -> Path:
    """Persistent extracted test data: ``$NFRTOOL_TEST_DATA`` or ``~/.cache/nfrtool-test-data``."""
    env = os.environ.get("NFRTOOL_TEST_DATA")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "nfrtool-test-data"


def _link_parsed_ict_cache() -> None:
    shared = test_data_root() / "ict-cache"
    link = _SESSION_CACHE / "ict"
    try:
        shared.mkdir(parents=True, exist_ok=True)
        if not link.exists():
            link.symlink_to(shared, target_is_directory=True)
    except OSError:  # read-only home: every session parses the FaceKit once
        pass


_link_parsed_ict_cache()


def require_shared(rel: str) -> Path:
    """Path of a shared data file; fails under CI=true when missing, else skips."""
    p = shared_dir() / rel
    if not p.exists():
        _skip_or_fail(f"shared data not present: {p}")
    return p


def _skip_or_fail(reason: str):
    """Skip, except under CI=true where what is missing is a failure."""
    if under_ci():
        pytest.fail(f"{reason} (CI=true: not skipped)")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def skip_or_fail():
    """``skip_or_fail(reason)``: skip the test, or fail it under CI=true."""
    return _skip_or_fail


def cache_root() -> Path:
    """This session's temporary ``$NFRTOOL_CACHE``."""
    return _SESSION_CACHE


@pytest.fixture(scope="session")
def facekit_dir() -> Path:
    """ICT-FaceKit repository root, extracted once from ../shared into the persistent test-data folder."""
    archive = require_shared("data/ict-facekit.tar.xz")
    dest = test_data_root() / f"ict-{archive.stat().st_size}"
    root = dest / "ICT-FaceKit"
    if not (root / "FaceXModel" / "vertex_indices.json").exists():
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + f".tmp{os.getpid()}")
        tmp.mkdir(parents=True, exist_ok=True)
        with tarfile.open(archive) as tf:
            tf.extractall(tmp, filter="data")
        if not dest.exists():
            tmp.rename(dest)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    return root


@pytest.fixture(scope="session")
def arkit_csv() -> Path:
    return require_shared("data/arkit/alexdjulin_rom_3.csv")


@pytest.fixture(scope="session")
def wild_dir() -> Path:
    return require_shared("data/wild")


def write_plumbing_files(d: Path, n_points: int, grid_n: int, frames: int = 4):
    """Into folder ``d``: an untrained tiny NFR checkpoint ``tiny.pt`` (plumbing), a procedural target
    ``tgt.obj`` (``n_points`` Delaunay points) and ``frames`` source frames ``src/f{i}.obj`` (one grid
    topology, ``grid_n`` per side). Returns the frames' weights (frames, 53)."""
    import torch

    from nfrtool.exchange.mesh import write_mesh
    from nfrtool.faces.procedural import IDENTITIES, delaunay_face, expression_offsets, grid_face, keyframed_performance
    from nfrtool.nn.checkpoint import save_checkpoint
    from nfrtool.nn.model import NFR, preset

    torch.manual_seed(0)
    save_checkpoint(d / "tiny.pt", NFR(preset("tiny", use_image=False)), step=0, meta={"note": "plumbing"})
    tv, tf = delaunay_face(IDENTITIES["bo"], n_points=n_points)
    write_mesh(d / "tgt.obj", vertices=tv, faces=tf)
    sv, sf = grid_face(IDENTITIES["ada"], n=grid_n)
    w = keyframed_performance(frames)
    for i in range(frames):
        write_mesh(d / "src" / f"f{i}.obj", vertices=sv + expression_offsets(sv, w[i]), faces=sf)
    return w
