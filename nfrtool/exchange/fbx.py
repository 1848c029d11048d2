"""FBX through Blender: ``--format fbx`` / ``-o rig.fbx`` when Blender is installed (never required).

FBX is a closed format with no maintained Python writer, so nfrtool writes its own .glb (named
morph targets, normals, UVs, animation) and lets Blender convert it: Blender's glTF importer
turns the morph targets into shape keys (names kept) and the weight animation into a shape-key
action, and its FBX exporter writes those as FBX blend shapes and blend-shape channel curves —
what Maya, MotionBuilder, Unity and Unreal import. By hand, the same route is::

    blender -b --python-expr "import bpy; bpy.ops.import_scene.gltf(filepath='rig.glb'); \\
        bpy.ops.export_scene.fbx(filepath='rig.fbx', bake_anim=True, add_leaf_bones=False)"

Blender is found as ``$NFRTOOL_BLENDER`` or ``blender`` on the PATH. Blender 3.4's glTF add-on
(Debian 12's ``blender`` package) still uses ``np.bool``, which NumPy 1.24 removed; the script
below restores the alias before importing (:data:`NUMPY_SHIM`), so the system NumPy can stay.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MissingComponentError, NfrError
from nfrtool.core.fs import atomic_path
from nfrtool.exchange.mesh import Mesh

#: what the Blender scripts run first: Blender 3.4's glTF add-on uses ``np.bool`` (gone in NumPy 1.24)
NUMPY_SHIM = "import numpy as np\nif not hasattr(np, 'bool'):\n    np.bool = bool\n"

_GLB_TO_FBX = NUMPY_SHIM + r"""
import sys
import bpy
src, dst, fps, forward, up = sys.argv[sys.argv.index("--") + 1:][:5]
fps = float(fps)
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps = max(1, round(fps))
scene.render.fps_base = scene.render.fps / fps
bpy.ops.import_scene.gltf(filepath=src)  # frames follow the scene's fps; the root node's rotation comes along
animated = False
for ob in scene.objects:
    keys = ob.data.shape_keys if ob.type == "MESH" else None
    if keys and keys.animation_data and keys.animation_data.action:
        lo, hi = keys.animation_data.action.frame_range
        scene.frame_start, scene.frame_end = int(round(lo)), int(round(hi))  # the take's range, not 1-250
        animated = True
bpy.ops.export_scene.fbx(filepath=dst, object_types={"MESH"}, bake_anim=animated, bake_anim_use_all_actions=False,
                         bake_anim_use_nla_strips=False, bake_anim_simplify_factor=0.0,
                         bake_anim_force_startend_keying=True, add_leaf_bones=False, use_mesh_modifiers=False,
                         axis_forward=forward, axis_up=up, apply_unit_scale=True, path_mode="COPY",
                         embed_textures=True)
print("NFRTOOL_FBX_OK", animated, scene.frame_start, scene.frame_end)
"""


@dataclass(frozen=True)
class BlenderParams:
    """How nfrtool runs Blender."""

    #: seconds a conversion may take before it is stopped
    timeout_s: float = 900.0
    #: the FBX file's axes (Blender's exporter settings): the face's front (Blender's -Y, glTF's +Z)
    #: becomes FBX +Z and its up FBX +Y -- the Y-up convention of Maya, MotionBuilder and Unity,
    #: the same as the glTF's
    axis_forward: str = "-Z"
    axis_up: str = "Y"


BLENDER = BlenderParams()


def find_blender() -> str | None:
    """The Blender executable: ``$NFRTOOL_BLENDER`` or ``blender`` on the PATH; None when absent."""
    env = os.environ.get("NFRTOOL_BLENDER")
    if env:
        return env if Path(env).exists() or shutil.which(env) else None
    return shutil.which("blender")


#: the exact command that installs what FBX output needs (or point $NFRTOOL_BLENDER at a Blender)
BLENDER_INSTALL = "apt-get install blender"


def require_blender(path: str | Path | None = None, blender: str | None = None) -> str:
    """The Blender executable (``blender`` or :func:`find_blender`); :class:`MissingComponentError`
    (exit 3) naming the install command when there is none."""
    exe = blender or find_blender()
    if exe is None:
        raise MissingComponentError("FBX output needs Blender (or set NFRTOOL_BLENDER to one)", BLENDER_INSTALL, path)
    return exe


def run_blender(script: str, args: list[str], blender: str | None = None,
                timeout_s: float = BLENDER.timeout_s) -> str:
    """Run ``script`` in headless Blender (factory settings) with ``args`` after ``--``; its output."""
    exe = require_blender(None, blender)
    cmd = [exe, "-b", "--factory-startup", "--python-exit-code", "1", "--python-expr", script, "--", *args]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise NfrError(f"Blender did not finish within {timeout_s:.0f} s") from None
    if r.returncode != 0:
        tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]
        raise NfrError(f"Blender failed (exit {r.returncode}): {tail[0][:200]}")
    return r.stdout


def glb_to_fbx(glb: str | Path, out: str | Path, fps: float = 30.0, blender: str | None = None) -> Path:
    """Convert a .glb (nfrtool's or any) to FBX with Blender, atomically; returns ``out``."""
    out = Path(out)
    with atomic_path(out) as tmp:
        log = run_blender(_GLB_TO_FBX, [str(glb), str(tmp), str(float(fps)), BLENDER.axis_forward, BLENDER.axis_up],
                          blender)
        if "NFRTOOL_FBX_OK" not in log or not tmp.exists() or tmp.stat().st_size == 0:
            raise NfrError("Blender wrote no FBX", out)
    return out


def write_fbx(path: str | Path, mesh: Mesh, deltas: np.ndarray, names, *, weights=None, animation=None,
              fps: float = 30.0, unit_m: float | None = None, texture=True, axes: np.ndarray | None = None,
              blender: str | None = None) -> Path:
    """:func:`nfrtool.gltf.write_glb`'s arguments, written as FBX through Blender (see module docstring).

    ``axes`` (3, 3): the input's axes -> glTF's (up +Y, front +Z), on the glTF's root node; Blender
    imports it as the object's rotation and the exporter writes :data:`BLENDER`'s axis settings, so
    the face arrives upright and looking forward; the take's first and last frame are the scene's
    range (the FBX take's start and end)."""
    from nfrtool.exchange.gltf import write_glb

    require_blender(path, blender)
    with tempfile.TemporaryDirectory(prefix="nfrtool-fbx-") as tmp:
        glb = write_glb(Path(tmp) / (Path(path).stem + ".glb"), mesh, deltas, names, weights=weights,
                        animation=animation, fps=fps, unit_m=unit_m, texture=texture, axes=axes)
        return glb_to_fbx(glb, path, fps=fps, blender=blender)
