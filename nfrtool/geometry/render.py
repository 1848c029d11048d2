"""Headless rendering of face meshes (pyrender offscreen) and picture helpers.

Canonical frame (as the authors' release renders it): centimetres, face centred at the origin,
looking +z, up +y, about 20 cm tall. The camera is a perspective camera at
:data:`CAMERA_DISTANCE` cm on +z ('front') or +x ('side') looking at the
origin, with a field of view that fits a 25 cm box centred at the origin.
Shading: Lambert, grey albedo 0.5 (or per-vertex colours), one point light at
the camera position (no distance fall-off, two-sided), flat per triangle by
default; white background. Shading is computed here in numpy and drawn
unlit by OpenGL, so images are deterministic for a given platform.

``import nfrtool.render`` never touches OpenGL; pyrender is imported when the
first :class:`Renderer` is created, after choosing a headless platform
(``PYOPENGL_PLATFORM``: EGL first, then OSMesa; an existing value is kept).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from nfrtool.core.errors import NfrError
from nfrtool.geometry.mesh import check_arrays

__all__ = ["Renderer", "gl_platform", "look_at", "heatmap_colors", "contact_sheet", "save_png", "project_front", "draw_points",
           "CAMERA_DISTANCE", "YFOV", "BOX_SIZE", "ALBEDO"]

#: camera distance from the origin (cm)
CAMERA_DISTANCE = 70.0
#: edge of the canonical box that must be in view (cm)
BOX_SIZE = 25.0
#: vertical field of view (radians): the near face of the box (z = +12.5) fits with 5 % margin
YFOV = 2.0 * math.atan(1.05 * (BOX_SIZE / 2) / (CAMERA_DISTANCE - BOX_SIZE / 2))
#: grey albedo
ALBEDO = 0.5
#: camera clipping planes (cm)
ZNEAR, ZFAR = 1.0, 1000.0
#: depth range mapped to [1, 0] by :meth:`Renderer.render_features` (the canonical box)
DEPTH_NEAR, DEPTH_FAR = CAMERA_DISTANCE - BOX_SIZE / 2, CAMERA_DISTANCE + BOX_SIZE / 2

_PLATFORM: str | None = None


# --------------------------------------------------------------------------- GL platform


def _egl_usable() -> bool:
    """True when libEGL loads and offers a display (device enumeration or default)."""
    try:
        egl = ctypes.CDLL("libEGL.so.1")
    except OSError:
        name = ctypes.util.find_library("EGL")
        if not name:
            return False
        try:
            egl = ctypes.CDLL(name)
        except OSError:
            return False
    try:
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        addr = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
        if addr:
            query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.c_void_p,
                                     ctypes.POINTER(ctypes.c_int))(addr)
            n = ctypes.c_int(0)
            return bool(query(0, None, ctypes.byref(n))) and n.value > 0
        egl.eglGetDisplay.restype = ctypes.c_void_p
        egl.eglGetDisplay.argtypes = [ctypes.c_void_p]
        egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        display = egl.eglGetDisplay(None)
        return bool(display) and bool(egl.eglInitialize(display, None, None))
    except Exception:
        return False


def _osmesa_usable() -> bool:
    for name in ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so", ctypes.util.find_library("OSMesa")):
        if not name:
            continue
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


_NO_PLATFORM = ("no OpenGL platform for headless rendering: install libegl1 libegl-mesa0 "
                "libgl1-mesa-dri (apt) for EGL, or libosmesa6 (apt) for OSMesa")


def gl_platform() -> str:
    """Choose (once) and return the PyOpenGL platform: 'egl', 'osmesa' or a preset value.

    Sets ``PYOPENGL_PLATFORM`` unless it is already set or OpenGL is already imported.
    Raises :class:`NfrError` when neither EGL nor OSMesa can be loaded.
    """
    global _PLATFORM
    if _PLATFORM is not None:
        return _PLATFORM
    preset = os.environ.get("PYOPENGL_PLATFORM")
    if preset:
        _PLATFORM = preset
    elif "OpenGL" in sys.modules:  # someone imported PyOpenGL first: its platform is fixed
        _PLATFORM = os.environ.get("PYOPENGL_PLATFORM", "default")
    elif _egl_usable():
        _PLATFORM = os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    elif _osmesa_usable():
        _PLATFORM = os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    else:
        raise NfrError(_NO_PLATFORM)
    return _PLATFORM


def _import_pyrender():
    gl_platform()
    try:
        import pyrender  # noqa: PLC0415  (lazy on purpose: the platform must be chosen first)
    except ImportError as err:
        raise NfrError(f"cannot import pyrender ({err}): pip install pyrender-maintained") from err
    return pyrender


def _create_offscreen(size: int):
    """(pyrender module, OffscreenRenderer of size x size)."""
    pyrender = _import_pyrender()
    return pyrender, pyrender.OffscreenRenderer(size, size)


def release_offscreen(renderer) -> None:
    """Free a pyrender ``OffscreenRenderer`` without terminating the EGL display it shares with every
    other context of the process (pyrender's own ``delete`` calls ``eglTerminate``, which leaves the
    other renderers alive but unusable: EGL_BAD_DISPLAY). The one way contexts are freed here."""
    platform = getattr(renderer, "_platform", None)
    display = getattr(platform, "_egl_display", None)
    if display is not None and getattr(platform, "_egl_context", None) is not None:
        try:
            from OpenGL import EGL  # noqa: PLC0415  (loaded already: the renderer runs on it)
        except ImportError:  # the interpreter is shutting down
            return

        try:
            platform.make_current()
            renderer._renderer.delete()  # GL objects, while the context is current
        except Exception:
            pass
        try:
            EGL.eglMakeCurrent(display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
            EGL.eglDestroyContext(display, platform._egl_context)
        except Exception:
            pass
        platform._egl_context = None
        platform._egl_display = None  # left initialised for the others
        renderer._renderer = renderer._platform = None  # pyrender's __del__ then finds nothing to free
        return
    try:
        renderer.delete()
    except Exception:  # a context whose display is already gone
        pass


def _switch_to_osmesa() -> bool:
    """After EGL failed at context creation: drop the loaded GL modules and use OSMesa."""
    global _PLATFORM
    if _PLATFORM != "egl" or not _osmesa_usable():
        return False
    for name in [m for m in sys.modules if m == "OpenGL" or m.startswith(("OpenGL.", "pyrender"))]:
        del sys.modules[name]
    os.environ["PYOPENGL_PLATFORM"] = "osmesa"
    _PLATFORM = "osmesa"
    return True


# --------------------------------------------------------------------------- camera & shading


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world pose (OpenGL convention: camera looks along its -z, +y is image up); the
    one camera pose of the package (this module's views, the landmark renders)."""
    z = eye - target
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


_VIEWS = {
    "front": look_at(np.array([0.0, 0.0, CAMERA_DISTANCE]), np.zeros(3), np.array([0.0, 1.0, 0.0])),
    "side": look_at(np.array([CAMERA_DISTANCE, 0.0, 0.0]), np.zeros(3), np.array([0.0, 1.0, 0.0])),
}


def _shade(V: np.ndarray, F: np.ndarray, eye: np.ndarray, color: np.ndarray | None,
           flat: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions, faces, rgb) of the drawn mesh with Lambert shading baked in."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    if flat:
        P = V[F].reshape(-1, 3)  # unshared corners: one normal per triangle
        Fd = np.arange(len(P), dtype=np.int64).reshape(-1, 3)
        n = np.repeat(fn, 3, axis=0)
        albedo = np.full((len(P), 3), ALBEDO) if color is None else color[F].reshape(-1, 3)
        light_at = np.repeat(V[F].mean(axis=1), 3, axis=0)
    else:
        P, Fd = V, F
        n = np.zeros_like(V)
        for i in range(3):
            np.add.at(n, F[:, i], fn)
        albedo = np.full((len(V), 3), ALBEDO) if color is None else color
        light_at = V
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    to_light = eye[None, :] - light_at
    to_light /= np.maximum(np.linalg.norm(to_light, axis=1, keepdims=True), 1e-30)
    lambert = np.abs(np.sum(n * to_light, axis=1))  # two-sided: scans are not consistently oriented
    return P, Fd, np.clip(albedo * lambert[:, None], 0.0, 1.0)


# --------------------------------------------------------------------------- renderer


class Renderer:
    """Offscreen renderer of canonical-frame face meshes; create once and reuse.

    ``Renderer(size=256, flat=True)``: square images of ``size`` pixels; ``flat``
    shades per triangle (the CNN input) instead of per vertex.
    """

    def __init__(self, size: int = 256, flat: bool = True):
        self.size = int(size)
        self.flat = bool(flat)
        try:
            pyrender, self._renderer = _create_offscreen(self.size)
        except NfrError:
            raise
        except Exception as err:
            if not _switch_to_osmesa():
                raise NfrError(f"cannot create an offscreen OpenGL context on platform "
                               f"{gl_platform()!r} ({err}); {_NO_PLATFORM}") from err
            try:
                pyrender, self._renderer = _create_offscreen(self.size)
            except NfrError:
                raise
            except Exception as err2:
                raise NfrError(f"cannot create an offscreen OpenGL context ({err2}); {_NO_PLATFORM}") from err2
        self._pyrender = pyrender
        self.platform = gl_platform()
        self._scene = pyrender.Scene(bg_color=np.array([1.0, 1.0, 1.0, 1.0]), ambient_light=np.zeros(3))
        self._camera = pyrender.PerspectiveCamera(yfov=YFOV, znear=ZNEAR, zfar=ZFAR, aspectRatio=1.0)
        self._camera_node = self._scene.add(self._camera, pose=_VIEWS["front"])
        self._material = pyrender.MetallicRoughnessMaterial(baseColorFactor=np.ones(4), doubleSided=True)

    def render(self, vertices: np.ndarray, faces: np.ndarray, view: Literal["front", "side"] = "front",
               color: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Render one mesh (vertices (V,3) cm, faces (F,3), optional per-vertex albedo (V,3) in [0,1]).

        Returns rgb (H,W,3) float32 in [0,1] (white background) and depth
        (H,W) float32: distance along the camera axis in cm, 0 on background.
        """
        if view not in _VIEWS:
            raise NfrError(f"view must be 'front' or 'side', not {view!r}")
        V, F = check_arrays(vertices, faces)
        if color is not None:
            color = np.asarray(color, dtype=np.float64)
            if color.shape != V.shape:
                raise NfrError(f"color must be (V,3) = {V.shape}, got {color.shape}")
        pose = _VIEWS[view]
        P, Fd, rgb = _shade(V, F, pose[:3, 3], color, self.flat)
        pr = self._pyrender
        prim = pr.Primitive(positions=P.astype(np.float32), indices=Fd.astype(np.uint32),
                            color_0=np.hstack([rgb, np.ones((len(rgb), 1))]).astype(np.float32),
                            material=self._material, mode=pr.constants.GLTF.TRIANGLES)
        node = self._scene.add(pr.Mesh([prim]))
        self._scene.set_pose(self._camera_node, pose)
        try:
            image, depth = self._renderer.render(self._scene, flags=pr.RenderFlags.FLAT)
        finally:
            self._scene.remove_node(node)
        return (np.asarray(image[..., :3], dtype=np.float32) / 255.0), np.asarray(depth, dtype=np.float32)

    def render_features(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """CNN input (4,H,W) float32: 1 − front RGB, then depth mapped to [0,1].

        Depth: 1 at the near face of the canonical box (z = +12.5 cm), 0 at
        its far face; background 0 in all four channels.
        """
        rgb, depth = self.render(vertices, faces, view="front")
        fg = depth > 0
        d = np.where(fg, np.clip((DEPTH_FAR - depth) / (DEPTH_FAR - DEPTH_NEAR), 0.0, 1.0), 0.0)
        out = np.empty((4, self.size, self.size), dtype=np.float32)
        out[:3] = np.moveaxis(1.0 - rgb, -1, 0)
        out[3] = d
        return out

    def render_batch(self, vertices_list: Sequence[np.ndarray], faces: np.ndarray) -> np.ndarray:
        """(B,4,H,W) float32 CNN inputs for B meshes sharing ``faces``."""
        out = np.empty((len(vertices_list), 4, self.size, self.size), dtype=np.float32)
        for b, V in enumerate(vertices_list):
            out[b] = self.render_features(V, faces)
        return out

    def close(self) -> None:
        """Free the OpenGL context."""
        r = getattr(self, "_renderer", None)
        if r is not None:
            self._renderer = None
            release_offscreen(r)

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()


# --------------------------------------------------------------------------- pictures

# viridis-like perceptual colormap: 9 anchors, luminance increasing from dark purple to yellow
_CMAP = np.array([
    [0.267, 0.005, 0.329],
    [0.283, 0.141, 0.458],
    [0.230, 0.322, 0.546],
    [0.173, 0.449, 0.558],
    [0.128, 0.567, 0.551],
    [0.158, 0.684, 0.502],
    [0.369, 0.789, 0.383],
    [0.678, 0.864, 0.190],
    [0.993, 0.906, 0.144],
])


def heatmap_colors(values: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """Per-vertex colours (V,3) float64 in [0,1] for values (V,) (e.g. errors in cm).

    0 (and below) is dark purple, ``vmax`` (default: max of values) and above is
    yellow; NaN is mid grey.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    finite = np.isfinite(v)
    if vmax is None:
        vmax = float(np.max(v[finite])) if finite.any() else 1.0
    vmax = float(vmax) if vmax and vmax > 0 else 1.0
    t = np.clip(np.where(finite, v, 0.0) / vmax, 0.0, 1.0) * (len(_CMAP) - 1)
    i = np.minimum(np.floor(t).astype(np.int64), len(_CMAP) - 2)
    f = (t - i)[:, None]
    rgb = _CMAP[i] * (1.0 - f) + _CMAP[i + 1] * f
    rgb[~finite] = 0.5
    return rgb


def _to_uint8(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype == np.uint8:
        return a
    if a.dtype == bool:
        return a.astype(np.uint8) * 255
    return (np.clip(np.nan_to_num(a.astype(np.float64)), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def project_front(points: np.ndarray, size: int) -> np.ndarray:
    """Pixel (x right, y down) positions (P, 2) of canonical points (P, 3) cm in a ``size`` image of
    :meth:`Renderer.render`'s front view (perspective camera at :data:`CAMERA_DISTANCE` on +z)."""
    P = np.asarray(points, np.float64)
    depth = CAMERA_DISTANCE - P[:, 2]
    t = math.tan(YFOV / 2)
    return np.stack([(0.5 + 0.5 * P[:, 0] / (depth * t)) * size, (0.5 - 0.5 * P[:, 1] / (depth * t)) * size], 1)


def draw_points(image: np.ndarray, xy: np.ndarray, color=(0.1, 0.3, 0.95), radius: int = 2) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) float with squares of ``color`` at the pixels ``xy`` (P, 2)
    (rows with NaN are skipped): landmarks on a sheet."""
    out = np.array(image, copy=True)
    h, w = out.shape[:2]
    for x, y in np.asarray(xy, np.float64):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        i, j = int(round(y)), int(round(x))
        out[max(i - radius, 0):min(i + radius + 1, h), max(j - radius, 0):min(j + radius + 1, w)] = color
    return out


def contact_sheet(images: Sequence[np.ndarray], ncols: int, labels: Sequence[str] | None = None) -> np.ndarray:
    """Tile images ((H,W,3) float in [0,1] or uint8) row-major into (rows·H, ncols·W, 3) uint8.

    Cells take the largest image size (smaller images top-left, white padding);
    ``labels`` are drawn in each cell's top-left corner.
    """
    from PIL import Image, ImageDraw  # noqa: PLC0415

    if len(images) == 0:
        raise NfrError("contact_sheet: no images")
    if labels is not None and len(labels) != len(images):
        raise NfrError(f"contact_sheet: {len(labels)} labels for {len(images)} images")
    tiles = []
    for im in images:
        a = _to_uint8(im)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=2)
        tiles.append(a[..., :3])
    ncols = max(1, min(int(ncols), len(tiles)))
    nrows = -(-len(tiles) // ncols)
    h = max(t.shape[0] for t in tiles)
    w = max(t.shape[1] for t in tiles)
    sheet = np.full((nrows * h, ncols * w, 3), 255, dtype=np.uint8)
    for n, t in enumerate(tiles):
        r, c = divmod(n, ncols)
        sheet[r * h:r * h + t.shape[0], c * w:c * w + t.shape[1]] = t
    if labels is not None:
        pil = Image.fromarray(sheet)
        draw = ImageDraw.Draw(pil)
        for n, text in enumerate(labels):
            if not text:
                continue
            r, c = divmod(n, ncols)
            x, y = c * w + 3, r * h + 2
            box = draw.textbbox((x, y), str(text))
            draw.rectangle((box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1), fill=(255, 255, 255))
            draw.text((x, y), str(text), fill=(0, 0, 0))
        sheet = np.asarray(pil)
    return sheet


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write image ((H,W), (H,W,3) or (H,W,4); float in [0,1] or uint8) as PNG, atomically."""
    from PIL import Image  # noqa: PLC0415

    path = Path(path)
    a = _to_uint8(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise NfrError(f"save_png: image must be (H,W), (H,W,3) or (H,W,4), got {a.shape}", path)
    from nfrtool.core.fs import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        Image.fromarray(np.ascontiguousarray(a)).save(fh, format="PNG")
    return path


# --------------------------------------------------------------------------- previews for users


def fit_to_box(vertices: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Centre and scale vertices (V,3) (any units) so they fill the canonical 25 cm box.

    With ``reference`` the centre and scale come from it (so frames of a sequence and a
    pair of meshes being compared share one framing).
    """
    ref = np.asarray(vertices if reference is None else reference, dtype=np.float64)
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    scale = 0.85 * BOX_SIZE / max(float(np.max(hi - lo)), 1e-12)
    return (np.asarray(vertices, dtype=np.float64) - (lo + hi) / 2) * scale


def preview_images(frames: Sequence[np.ndarray], faces: np.ndarray, views: Sequence[str] = ("front",),
                   colors: Sequence[np.ndarray | None] | None = None, size: int = 256,
                   fit: bool = True) -> list[np.ndarray]:
    """Shaded previews (H,W,3) float32 of each frame (V,3) and view, frame-major order.

    ``fit`` frames everything with the first frame's box (any units, any placement).
    """
    out = []
    with Renderer(size=size, flat=False) as r:
        for i, v in enumerate(frames):
            vv = fit_to_box(v, frames[0]) if fit else np.asarray(v)
            c = None if colors is None else colors[i]
            for view in views:
                out.append(r.render(vv, faces, view=view, color=c)[0])
    return out


def distance_heatmap(a: np.ndarray, b: np.ndarray, faces: np.ndarray, size: int = 256,
                     vmax: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Front/side images of mesh ``b`` coloured by per-vertex distance to ``a`` (same topology).

    Returns (image (H, 2W, 3) uint8 with a colour bar row, distances (V,) in mesh units).
    """
    d = np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1)
    col = heatmap_colors(d, vmax=vmax)
    imgs = preview_images([b], faces, views=("front", "side"), colors=[col], size=size)
    sheet = contact_sheet(imgs, ncols=2, labels=[f"max {d.max():.3g}", f"mean {d.mean():.3g}"])
    bar = (heatmap_colors(np.linspace(0, 1, sheet.shape[1]), vmax=1.0) * 255).astype(np.uint8)
    return np.concatenate([sheet, np.repeat(bar[None], 12, axis=0)], axis=0), d


def save_animation(path: str | Path, images: Sequence[np.ndarray], fps: float = 24.0) -> Path:
    """Write frames (H,W,3) as GIF or MP4 (by suffix) with imageio, atomically."""
    import imageio.v2 as imageio

    from nfrtool.core.fs import atomic_path

    path = Path(path)
    frames = [_to_uint8(im) for im in images]
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".gif":
            imageio.mimsave(tmp, frames, duration=1000.0 / fps, loop=0)  # Pillow plugin: milliseconds per frame
        else:
            try:
                imageio.mimsave(tmp, frames, fps=fps)
            except Exception as err:
                raise NfrError(f"cannot write {path.suffix} video: `pip install imageio-ffmpeg`, or use .gif "
                               f"({type(err).__name__})", path) from None
    return path
