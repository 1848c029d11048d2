"""One-file rig outputs (.glb, .usda/.usdc/.usd, .fbx): the suffix -> writer table (:data:`RIG_WRITERS`)
that the jobs layer writes through; each writer module is imported only when its suffix is asked for."""
from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from nfrtool.exchange.mesh import Mesh

# --------------------------------------------------------------------------- one-file rigs

#: suffix -> (module, writer) of each one-file rig format; the writers share one signature
#: ``(path, mesh, deltas, names, *, weights, animation, fps, unit_m, texture) -> Path``
RIG_WRITERS: dict[str, tuple[str, str]] = {
    ".glb": ("nfrtool.exchange.gltf", "write_glb"),
    ".fbx": ("nfrtool.exchange.fbx", "write_fbx"),
    ".usda": ("nfrtool.exchange.usd", "write_usd"),
    ".usdc": ("nfrtool.exchange.usd", "write_usd"),
    ".usd": ("nfrtool.exchange.usd", "write_usd"),
}

#: suffixes of the one-file rig outputs (the neutral + named blendshapes [+ animation])
RIG_SUFFIXES = (".glb", ".usda", ".usdc", ".usd", ".fbx")


def is_rig_file(path: str | Path) -> bool:
    """Whether ``path`` names a one-file rig output (.glb, .usda/.usdc/.usd, .fbx)."""
    return Path(path).suffix.lower() in RIG_SUFFIXES


def write_rig_file(path: str | Path, mesh: Mesh, deltas: np.ndarray, *, names: str = "arkit",
                   weights: np.ndarray | None = None, animation: np.ndarray | None = None, fps: float = 30.0,
                   unit_m: float | None = None, texture: str | Path | None | bool = True,
                   warn_tongue: bool = True) -> Path:
    """The neutral ``mesh`` with its 53 ICT-order blendshapes ``deltas`` (53, V, 3) in one file.

    The format follows the suffix (:data:`RIG_SUFFIXES`); ``names`` (``arkit``|``ict``) names the
    targets (:func:`nfrtool.aus.shapes_for_names`); ``weights`` (53,) is a default pose and
    ``animation`` (N, 53) per-frame ICT weights at ``fps``, both mapped to the chosen names;
    ``warn_tongue``: say that ARKit's ``tongueOut`` is an empty shape.
    """
    from nfrtool.core.errors import UsageError
    from nfrtool.exchange.names import shapes_for_names, weights_for_names

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in RIG_SUFFIXES:
        raise UsageError(f"{path}: one-file rig outputs are {', '.join(RIG_SUFFIXES)}")
    d, shape_names = shapes_for_names(deltas, names, warn_tongue=warn_tongue)
    w = None if weights is None else weights_for_names(np.asarray(weights)[None], names)[0]
    a = None if animation is None else weights_for_names(animation, names)
    kw = dict(weights=w, animation=a, fps=fps, unit_m=unit_m, texture=texture)
    module, func = RIG_WRITERS[suffix]
    writer = getattr(importlib.import_module(module), func)
    return writer(path, mesh, d, shape_names, **kw)
