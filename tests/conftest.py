"""Shared fixtures: locating ../shared data (skip only when CI is unset and it is absent)."""
from __future__ import annotations

import os
import tarfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    """``$NFRTOOL_SHARED`` or ``../shared`` beside the repository."""
    return Path(os.environ.get("NFRTOOL_SHARED", REPO.parent / "shared"))


def require_shared(rel: str) -> Path:
    """Path of a shared data file; fails under CI=true when missing, else skips."""
    p = shared_dir() / rel
    if not p.exists():
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"shared data missing under CI: {p}")
        pytest.skip(f"shared data not present: {p}")
    return p


def cache_root() -> Path:
    return Path(os.environ.get("NFRTOOL_CACHE", Path.home() / ".cache" / "nfrtool"))


@pytest.fixture(scope="session")
def facekit_dir() -> Path:
    """ICT-FaceKit repository root, extracted once from ../shared into the cache."""
    archive = require_shared("data/ict-facekit.tar.xz")
    dest = cache_root() / "test-data" / f"ict-{archive.stat().st_size}"
    root = dest / "ICT-FaceKit"
    if not (root / "FaceXModel" / "vertex_indices.json").exists():
        tmp = dest.with_name(dest.name + f".tmp{os.getpid()}")
        tmp.mkdir(parents=True, exist_ok=True)
        with tarfile.open(archive) as tf:
            tf.extractall(tmp, filter="data")
        tmp.rename(dest) if not dest.exists() else None
    return root


@pytest.fixture(scope="session")
def arkit_csv() -> Path:
    return require_shared("data/arkit/alexdjulin_rom_3.csv")


@pytest.fixture(scope="session")
def wild_dir() -> Path:
    return require_shared("data/wild")
