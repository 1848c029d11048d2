"""One-file rig outputs (.glb, .usda/.usdc/.usd, .fbx): the suffix -> writer table (:data:`RIG_WRITERS`)
that the jobs layer writes through, and the suffix -> requirement table (:data:`RIG_REQUIREMENTS`) that
:func:`check_rig_outputs` checks before any work; each writer module is imported only when its suffix
is asked for.

Axes: every format gets its own convention whatever the input's (``axes``, the rotation from the
input's axes to up +Y, front +Z): glTF (and FBX, made from it) a rotation on the root node, USD
``upAxis`` Y or Z (and a rotation on the SkelRoot only for an input in neither convention). The
vertices stay in the input's coordinates, order and units.
"""
from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from nfrtool.exchange.mesh import Mesh

# --------------------------------------------------------------------------- one-file rigs

#: suffix -> (module, writer) of each one-file rig format; the writers share one signature
#: ``(path, mesh, deltas, names, *, weights, animation, fps, unit_m, texture, axes) -> Path``
RIG_WRITERS: dict[str, tuple[str, str]] = {
    ".glb": ("nfrtool.exchange.gltf", "write_glb"),
    ".fbx": ("nfrtool.exchange.fbx", "write_fbx"),
    ".usda": ("nfrtool.exchange.usd", "write_usd"),
    ".usdc": ("nfrtool.exchange.usd", "write_usd"),
    ".usd": ("nfrtool.exchange.usd", "write_usd"),
}

#: suffixes of the one-file rig outputs (the neutral + named blendshapes [+ animation])
RIG_SUFFIXES = (".glb", ".usda", ".usdc", ".usd", ".fbx")

#: suffix -> (module, check) of the optional component a format needs: ``check(path)`` raises
#: :class:`~nfrtool.core.errors.MissingComponentError` (exit 3, the install command) when it is absent
RIG_REQUIREMENTS: dict[str, tuple[str, str]] = {
    ".fbx": ("nfrtool.exchange.fbx", "require_blender"),
    ".usda": ("nfrtool.exchange.usd", "require_usd"),
    ".usdc": ("nfrtool.exchange.usd", "require_usd"),
    ".usd": ("nfrtool.exchange.usd", "require_usd"),
}


def check_rig_outputs(paths, name_files: bool = True) -> None:
    """Check, before any work, that every optional component the rig files ``paths`` need is installed
    (usd-core for .usd*, Blender for .fbx); non-rig paths are ignored. Raises
    :class:`~nfrtool.core.errors.MissingComponentError` for the first one missing (naming the file
    unless ``name_files`` is False: ``paths`` are then bare suffixes such as ``.usdc``)."""
    for p in paths:
        need = RIG_REQUIREMENTS.get(Path(f"x{p}" if str(p).startswith(".") else p).suffix.lower())
        if need is not None:
            getattr(importlib.import_module(need[0]), need[1])(p if name_files else None)


def is_rig_file(path: str | Path) -> bool:
    """Whether ``path`` names a one-file rig output (.glb, .usda/.usdc/.usd, .fbx)."""
    return Path(path).suffix.lower() in RIG_SUFFIXES


def describe_axes(path: str | Path, axes: np.ndarray | None) -> dict:
    """How the rig file ``path`` carries the input's axes (``axes``: to up +Y, front +Z, or None), for
    reports: the file's ``convention`` and ``how`` (what was written to reach it; vertices stay)."""
    rotated = axes is not None and not np.allclose(axes, np.eye(3))
    suffix = Path(path).suffix.lower()
    if suffix in (".usda", ".usdc", ".usd"):
        from nfrtool.exchange.usd import usd_axes

        token, rot = usd_axes(axes)
        return {"convention": f"upAxis {token}" + (" (front -Y)" if token == "Z" else " (front +Z)"),
                "how": "a rotation on the SkelRoot" if rot is not None else "upAxis only (no rotation needed)"}
    how = "a rotation on the root node" if rotated else "none needed"
    if suffix == ".fbx":
        from nfrtool.exchange.fbx import BLENDER

        return {"convention": f"FBX: up +Y, front +Z (Blender's exporter: axis_up {BLENDER.axis_up}, "
                              f"axis_forward {BLENDER.axis_forward})",
                "how": how + " of the glTF Blender converts"}
    return {"convention": "glTF: up +Y, front +Z", "how": how}


def write_rig_file(path: str | Path, mesh: Mesh, deltas: np.ndarray, *, names: str = "arkit",
                   weights: np.ndarray | None = None, animation: np.ndarray | None = None, fps: float = 30.0,
                   unit_m: float | None = None, texture: str | Path | None | bool = True,
                   axes: np.ndarray | None = None, warn_tongue: bool = True) -> Path:
    """The neutral ``mesh`` with its 53 ICT-order blendshapes ``deltas`` (53, V, 3) in one file.

    The format follows the suffix (:data:`RIG_SUFFIXES`); ``names`` (``arkit``|``ict``) names the
    targets (:func:`nfrtool.aus.shapes_for_names`); ``weights`` (53,) is a default pose and
    ``animation`` (N, 53) per-frame ICT weights at ``fps``, both mapped to the chosen names;
    ``unit_m``: metres per mesh unit; ``axes`` (3, 3): the rotation from the mesh's axes to up +Y,
    front +Z (None: it is in them), each format writes it its way (module docstring);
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
    kw = dict(weights=w, animation=a, fps=fps, unit_m=unit_m, texture=texture, axes=axes)
    module, func = RIG_WRITERS[suffix]
    writer = getattr(importlib.import_module(module), func)
    return writer(path, mesh, d, shape_names, **kw)
