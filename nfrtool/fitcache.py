"""Never redo a fit: results of slow per-mesh steps cached by content hash + options.

A cache entry lives in ``<cache_root()>/fits/<kind>/<key>.npz`` (arrays) + ``<key>.json`` (the
rest), written atomically (:mod:`nfrtool.core.fs`) — a killed run never leaves half an entry,
two runs racing both end with a valid one. The key hashes :data:`CACHE_VERSION`, the source
code of the modules that compute the result (so any change to them invalidates the cache), the
mesh's vertices and faces (bytes, dtype, shape) and the options (JSON).

Cached kinds: ``standardize`` (:func:`standardize_cached`: the standardized mesh + its report),
``neutral`` (:func:`fit_neutral_cached`: :class:`nfrtool.fit.NeutralFit`), ``deltas``
(:func:`blendshape_deltas_cached`) and ``register`` (the transfer back end's registration).
``$NFRTOOL_NO_FIT_CACHE=1`` turns it off. Unreadable or stale entries are recomputed.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .core.paths import cache_dir

__all__ = ["CACHE_VERSION", "cache_key", "memo", "standardize_cached", "fit_neutral_cached",
           "blendshape_deltas_cached", "enabled"]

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
            _SOURCE_HASH[name] = hashlib.sha1(Path(mod.__file__).read_bytes()).hexdigest()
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


def _split(doc: dict) -> tuple[dict, dict]:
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
    from .core.fs import save_npz, write_json

    arrays, rest = _split(doc)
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


def _to_doc(obj, prefix: str) -> dict:
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, Path):
            v = str(v)
        out[f"{prefix}{f.name}"] = v
    return out


def _from_doc(cls, doc: dict, prefix: str, **override):
    kw = {}
    for f in dataclasses.fields(cls):
        k = f"{prefix}{f.name}"
        if f.name in override:
            kw[f.name] = override[f.name]
        elif k in doc:
            kw[f.name] = doc[k]
    return cls(**kw)


def _complete(cls, doc: dict, prefix: str, skip=()) -> bool:
    """Does the entry hold every field of ``cls`` (the class may have changed)?"""
    return all(f"{prefix}{f.name}" in doc or f.name in skip for f in dataclasses.fields(cls))


# --------------------------------------------------------------------------- cached steps


def standardize_cached(mesh, template=None, **options) -> tuple[Any, Any]:
    """:func:`nfrtool.standardize.standardize_mesh` (same arguments), cached by the mesh's content
    (vertices, faces, UVs) + options + template; returns (standardized Mesh, StandardizeReport)."""
    from .io import Mesh
    from .standardize import StandardizeReport, standardize_mesh

    arrays = [mesh.vertices, mesh.faces]
    for extra in (mesh.uv, mesh.face_uv):
        arrays.append(np.zeros(0) if extra is None else extra)
    tkey = None if template is None else (getattr(template, "name", "") + ":" + hashlib.sha1(
        np.ascontiguousarray(template.vertices, np.float64).tobytes()).hexdigest())
    opts = {k: (str(v) if isinstance(v, Path) else v) for k, v in options.items() if k != "facekit"}
    key = cache_key("standardize", arrays, {"options": opts, "template": str(tkey)},
                    modules=("nfrtool.standardize", "nfrtool.geometry", "nfrtool.io"))
    hit = load("standardize", key)
    if hit is not None and _complete(Mesh, hit, "m_", skip=("path", "meta", "uv", "face_uv", "normals", "face_normals_idx")) and \
            _complete(StandardizeReport, hit, "r_"):
        try:
            std = _from_doc(Mesh, hit, "m_", path=mesh.path, meta={})
            rep = _from_doc(StandardizeReport, hit, "r_", path=None if mesh.path is None else str(mesh.path))
            return std, rep
        except (TypeError, ValueError):
            pass
    std, rep = standardize_mesh(mesh, template=template, **options)
    doc = {k: v for k, v in _to_doc(std, "m_").items() if v is not None and k not in ("m_path", "m_meta")}
    doc.update(_to_doc(rep, "r_"))
    try:
        json.dumps(_split(doc)[1], default=_json_default)
    except TypeError:
        return std, rep  # something not storable: no caching
    save("standardize", key, {k: v for k, v in doc.items()})
    return std, rep


def _json_default(o):
    if isinstance(o, (np.integer, np.floating)):
        return o.item()
    raise TypeError(type(o))


def _rig_key(rig) -> str:
    return f"{getattr(rig, 'key', '')}:{getattr(rig, 'template', '')}:{rig.neutral.shape}"


def fit_neutral_cached(vertices: np.ndarray, faces: np.ndarray, rig, **options):
    """:func:`nfrtool.fit.fit_neutral` cached by (vertices, faces, rig, options)."""
    from .fit import NeutralFit, fit_neutral

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    key = cache_key("neutral", [v, f], {"rig": _rig_key(rig), **options}, modules=("nfrtool.fit", "nfrtool.geometry"))
    hit = load("neutral", key)
    if hit is not None and _complete(NeutralFit, hit, "n_"):
        try:
            nf = _from_doc(NeutralFit, hit, "n_")
            nf.scale = float(nf.scale)
            nf.residual = float(nf.residual)
            return nf
        except (TypeError, ValueError):
            pass
    nf = fit_neutral(v, f, rig, **options)
    save("neutral", key, _to_doc(nf, "n_"))
    return nf


def blendshape_deltas_cached(fit, rig, vertices: np.ndarray, faces: np.ndarray, **options) -> np.ndarray:
    """:func:`nfrtool.fit.blendshape_deltas` (53, V, 3) cached by (fit, mesh, rig, options)."""
    from .fit import blendshape_deltas

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    key = cache_key("deltas", [v, f, np.asarray(fit.vertices), np.asarray(fit.triangle), np.asarray(fit.bary)],
                    {"rig": _rig_key(rig), **{k: (v_ if not isinstance(v_, np.ndarray) else v_.tolist())
                                              for k, v_ in options.items()}},
                    modules=("nfrtool.fit", "nfrtool.geometry"))
    doc = memo("deltas", key, lambda: {"deltas": blendshape_deltas(fit, rig, v, f, **options)})
    return np.asarray(doc["deltas"])
