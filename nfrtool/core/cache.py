"""The content-keyed cache of fits (keyed by input arrays, options and the source of the modules that compute them)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from nfrtool.core.paths import cache_dir

__all__ = ['CACHE_VERSION', 'cache_key', 'memo', 'enabled']

#: bump to invalidate every entry (format change)
CACHE_VERSION = 1

_SOURCE_HASH: dict[str, str] = {}


def enabled() -> bool:
    return os.environ.get("NFRTOOL_NO_FIT_CACHE", "").lower() not in ("1", "true", "yes")


def _module_hash(name: str) -> str:
    """sha1 of a module's source file (``nfrtool.fit`` etc.)."""
    if name not in _SOURCE_HASH:
        import importlib

        mod = importlib.import_module(name)
        try:
            root = Path(mod.__file__)
            files = sorted(root.parent.rglob("*.py")) if root.name == "__init__.py" else [root]
            digest = hashlib.sha1()
            for f in files:  # a package: every module in it
                digest.update(f.read_bytes())
            _SOURCE_HASH[name] = digest.hexdigest()
        except (OSError, TypeError):
            _SOURCE_HASH[name] = "?"
    return _SOURCE_HASH[name]


def cache_key(kind: str, arrays: list[np.ndarray], options: dict, modules: tuple[str, ...] = ()) -> str:
    """Hex key of (version, kind, the modules' source, arrays' bytes/dtype/shape, options as JSON)."""
    h = hashlib.sha256()
    h.update(f"v{CACHE_VERSION}:{kind}:".encode())
    for m in modules:
        h.update(f"{m}={_module_hash(m)};".encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(json.dumps(options, sort_keys=True, default=str).encode())
    return h.hexdigest()[:32]


def split(doc: dict) -> tuple[dict, dict]:
    """{name: value} -> (arrays for npz, JSON-able rest)."""
    arrays, rest = {}, {}
    for k, v in doc.items():
        if isinstance(v, np.ndarray):
            arrays[k] = v
        else:
            rest[k] = v
    return arrays, rest


def _paths(kind: str, key: str) -> tuple[Path, Path]:
    d = cache_dir("fits", kind)
    return d / f"{key}.npz", d / f"{key}.json"


def load(kind: str, key: str) -> dict | None:
    """The stored entry, or None (missing, unreadable or disabled)."""
    if not enabled():
        return None
    pz, pj = _paths(kind, key)
    if not (pz.exists() and pj.exists()):
        return None
    try:
        rest = json.loads(pj.read_text())
        with np.load(pz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, json.JSONDecodeError):
        return None
    if rest.get("__version__") != CACHE_VERSION:
        return None
    rest.pop("__version__", None)
    return {**rest, **arrays}


def save(kind: str, key: str, doc: dict) -> None:
    """Store an entry atomically (arrays first, then the JSON that makes it valid)."""
    if not enabled():
        return
    from nfrtool.core.fs import save_npz, write_json

    arrays, rest = split(doc)
    pz, pj = _paths(kind, key)
    try:
        save_npz(pz, **arrays)
        write_json(pj, {"__version__": CACHE_VERSION, **rest}, indent=None)
    except OSError:  # a read-only cache never fails a job
        pass


def memo(kind: str, key: str, compute: Callable[[], dict]) -> dict:
    """``load`` or ``compute()`` + ``save``."""
    hit = load(kind, key)
    if hit is not None:
        return hit
    doc = compute()
    save(kind, key, doc)
    return doc


# --------------------------------------------------------------------------- dataclasses


def to_doc(obj, prefix: str) -> dict:
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, Path):
            v = str(v)
        out[f"{prefix}{f.name}"] = v
    return out


def from_doc(cls, doc: dict, prefix: str, **override):
    kw = {}
    for f in dataclasses.fields(cls):
        k = f"{prefix}{f.name}"
        if f.name in override:
            kw[f.name] = override[f.name]
        elif k in doc:
            kw[f.name] = doc[k]
    return cls(**kw)


def complete(cls, doc: dict, prefix: str, skip=()) -> bool:
    """Does the entry hold every field of ``cls`` (the class may have changed)?"""
    return all(f"{prefix}{f.name}" in doc or f.name in skip for f in dataclasses.fields(cls))


def rig_key(rig) -> str:
    return f"{getattr(rig, 'key', '')}:{getattr(rig, 'template', '')}:{rig.neutral.shape}"
