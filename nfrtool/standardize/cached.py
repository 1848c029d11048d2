"""Standardization through the content-keyed cache."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from nfrtool.core.cache import cache_key, complete, from_doc, load, save, split, to_doc
from nfrtool.core.fs import json_default

__all__ = ['standardize_cached']


# --------------------------------------------------------------------------- cached steps


def standardize_cached(mesh, template=None, **options) -> tuple[Any, Any]:
    """:func:`nfrtool.standardize.standardize_mesh` (same arguments), cached by the mesh's content
    (vertices, faces, UVs) + options + template; returns (standardized Mesh, StandardizeReport)."""
    from nfrtool.exchange.mesh import Mesh
    from nfrtool.standardize.axes import Pose
    from nfrtool.standardize.pipeline import standardize_mesh
    from nfrtool.standardize.report import StandardizeReport

    arrays = [mesh.vertices, mesh.faces]
    for extra in (mesh.uv, mesh.face_uv):
        arrays.append(np.zeros(0) if extra is None else extra)
    tkey = None if template is None else (getattr(template, "name", "") + ":" + hashlib.sha1(
        np.ascontiguousarray(template.vertices, np.float64).tobytes()).hexdigest())
    pose = Pose.of(options.pop("pose", None), front=options.pop("front", None), up=options.pop("up", None))
    opts = {k: (str(v) if isinstance(v, Path) else v) for k, v in options.items() if k != "facekit"}
    opts.update(pose.options())  # the same key for front=/up= and pose=
    key = cache_key("standardize", arrays, {"options": opts, "template": str(tkey)},
                    modules=("nfrtool.standardize", "nfrtool.geometry", "nfrtool.exchange"))
    hit = load("standardize", key)
    if hit is not None and complete(Mesh, hit, "m_", skip=("path", "meta", "uv", "face_uv", "normals", "face_normals_idx")) and \
            complete(StandardizeReport, hit, "r_"):
        try:
            std = from_doc(Mesh, hit, "m_", path=mesh.path, meta={})
            rep = from_doc(StandardizeReport, hit, "r_", path=None if mesh.path is None else str(mesh.path))
            return std, rep
        except (TypeError, ValueError):
            pass
    std, rep = standardize_mesh(mesh, template=template, pose=pose, **options)
    doc = {k: v for k, v in to_doc(std, "m_").items() if v is not None and k not in ("m_path", "m_meta")}
    doc.update(to_doc(rep, "r_"))
    try:
        json.dumps(split(doc)[1], default=json_default)
    except TypeError:
        return std, rep  # something not storable: no caching
    save("standardize", key, {k: v for k, v in doc.items()})
    return std, rep
