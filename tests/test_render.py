"""Offscreen rendering (pyrender, EGL or OSMesa) and picture helpers."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from nfrtool.core.errors import NfrError
from nfrtool.geometry.render import BOX_SIZE, CAMERA_DISTANCE, Renderer, contact_sheet, heatmap_colors, save_png


@pytest.fixture(scope="module")
def renderer(skip_or_fail):
    try:
        r = Renderer(size=128)
    except NfrError as err:  # no GL platform on this machine: skip, but never under CI=true
        skip_or_fail(f"no OpenGL: {err}")
    yield r
    r.close()


def _grow(mask: np.ndarray, n: int = 2) -> np.ndarray:
    """Dilate a boolean image by n pixels (silhouette pixels are anti-aliased in RGB)."""
    m = mask.copy()
    for _ in range(n):
        g = m.copy()
        g[1:] |= m[:-1]
        g[:-1] |= m[1:]
        g[:, 1:] |= m[:, :-1]
        g[:, :-1] |= m[:, 1:]
        m = g
    return m


def _sphere(radius: float = 8.0, center=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces)


def test_import_does_not_touch_opengl():
    code = "import sys, nfrtool.geometry.render; assert 'OpenGL' not in sys.modules and 'pyrender' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.gl
def test_render_sphere(renderer):
    V, F = _sphere()
    rgb, depth = renderer.render(V, F)
    assert rgb.shape == (128, 128, 3) and rgb.dtype == np.float32
    assert depth.shape == (128, 128) and depth.dtype == np.float32
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0
    fg = depth > 0
    assert 0.1 < fg.mean() < 0.6  # the sphere is in view and framed, not filling the image
    assert np.all(rgb[~_grow(fg)] == 1.0)  # white background (anti-aliased silhouette aside)
    assert rgb[~_grow(~fg)].max() <= 0.5 + 1 / 255  # albedo 0.5
    c = 64
    assert fg[c, c] and abs(depth[c, c] - (CAMERA_DISTANCE - 8.0)) < 0.2
    assert rgb[c, c, 0] > rgb[fg][:, 0].mean()  # facing the light: brightest near the centre
    np.testing.assert_allclose(rgb[..., 0], rgb[..., 1])  # grey


@pytest.mark.gl
def test_deterministic(renderer):
    V, F = _sphere()
    a = renderer.render(V, F)
    b = renderer.render(V, F)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.gl
def test_nearer_surface_has_smaller_depth(renderer):
    V1, F1 = _sphere(3.0, (-6.0, 0.0, 8.0))  # nearer to the camera (camera on +z)
    V2, F2 = _sphere(3.0, (6.0, 0.0, -8.0))
    V = np.vstack([V1, V2])
    F = np.vstack([F1, F2 + len(V1)])
    _, depth = renderer.render(V, F)
    left, right = depth[:, :64], depth[:, 64:]
    assert (left > 0).any() and (right > 0).any()
    assert left[left > 0].min() < right[right > 0].min()
    assert abs(left[left > 0].min() - (CAMERA_DISTANCE - 11.0)) < 0.3


@pytest.mark.gl
def test_canonical_box_fits(renderer):
    box = trimesh.creation.box(extents=[BOX_SIZE] * 3)
    _, depth = renderer.render(box.vertices, box.faces)
    fg = depth > 0
    assert fg[64, 64] and not fg[0].any() and not fg[-1].any() and not fg[:, 0].any() and not fg[:, -1].any()
    assert fg.mean() > 0.8


@pytest.mark.gl
def test_front_vs_side(renderer):
    V, F = _sphere(6.0)
    V = V * np.array([0.6, 1.0, 1.4])  # deeper than wide: the two views differ
    front, _ = renderer.render(V, F, view="front")
    side, _ = renderer.render(V, F, view="side")
    assert np.abs(front - side).mean() > 0.01
    with pytest.raises(NfrError):
        renderer.render(V, F, view="top")


@pytest.mark.gl
def test_vertex_colors(renderer):
    V, F = _sphere()
    color = np.zeros_like(V)
    color[:, 0] = 1.0
    rgb, depth = renderer.render(V, F, color=color)
    fg = depth > 0
    inside = ~_grow(~fg)
    assert rgb[inside][:, 0].max() > 0.9 and rgb[inside][:, 1:].max() == 0.0


@pytest.mark.gl
def test_features_and_batch(renderer):
    V, F = _sphere()
    feat = renderer.render_features(V, F)
    assert feat.shape == (4, 128, 128) and feat.dtype == np.float32
    assert feat.min() >= 0.0 and feat.max() <= 1.0
    fg = feat[3] > 0
    assert np.all(feat[:, ~_grow(fg)] == 0.0)  # background 0 in all channels
    assert np.all(feat[3, ~fg] == 0.0)
    assert feat[3, 64, 64] > feat[3].max() - 1e-3  # nearest point: the largest normalised depth
    assert feat[:3, ~_grow(~fg)].min() >= 0.5 - 1e-6  # 1 - grey
    batch = renderer.render_batch([V, V * 0.8], F)
    assert batch.shape == (2, 4, 128, 128)
    np.testing.assert_array_equal(batch[0], feat)
    assert not np.array_equal(batch[0], batch[1])


def test_heatmap_colors():
    values = np.linspace(-1.0, 3.0, 101)
    c = heatmap_colors(values, vmax=2.0)
    assert c.shape == (101, 3) and c.min() >= 0.0 and c.max() <= 1.0
    lum = c @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(lum) >= -1e-12) and lum[-1] > lum[0] + 0.5  # monotone, dark to light
    np.testing.assert_allclose(c[0], heatmap_colors([0.0], vmax=2.0)[0])  # clipped below
    np.testing.assert_allclose(c[-1], heatmap_colors([2.0], vmax=2.0)[0])  # clipped above
    auto = heatmap_colors(np.array([0.0, 5.0, np.nan]))
    np.testing.assert_allclose(auto[1], c[-1])  # vmax defaults to the largest finite value
    np.testing.assert_allclose(auto[2], 0.5)  # NaN is grey
    np.testing.assert_allclose(auto[0], c[25])  # 0 is the bottom of the scale


def test_contact_sheet_and_png(tmp_path):
    from PIL import Image

    images = [np.full((20, 30, 3), v, dtype=np.float32) for v in (0.0, 0.5, 1.0)] + [np.zeros((10, 10, 3), np.uint8)]
    sheet = contact_sheet(images, ncols=3, labels=["a", "b", "c", "d"])
    assert sheet.shape == (40, 90, 3) and sheet.dtype == np.uint8
    assert sheet[15, 15, 0] == 0 and sheet[15, 45, 0] == 128 and sheet[30, 70, 0] == 255
    assert sheet[:12, :10].max() > 0  # label box drawn on the black tile
    assert contact_sheet(images, ncols=2).shape == (40, 60, 3)
    out = save_png(tmp_path / "sub" / "sheet.png", sheet)
    assert out.is_file() and not list(out.parent.glob("*.tmp"))
    np.testing.assert_array_equal(np.asarray(Image.open(out)), sheet)


def test_no_gl_platform_is_a_clear_error():
    code = (
        "import os; os.environ.pop('PYOPENGL_PLATFORM', None)\n"
        "import nfrtool.geometry.render as R\n"
        "from nfrtool.core.errors import NfrError\n"
        "R._egl_usable = lambda: False; R._osmesa_usable = lambda: False\n"
        "try:\n    R.Renderer(32)\nexcept NfrError as e:\n    assert 'libosmesa6' in str(e) and 'libegl1' in str(e), e\n"
        "else:\n    raise SystemExit('no error')\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_look_at_known_poses():
    """The one camera pose (the renderer's views and the landmark renders): from +z towards the
    origin it is a pure translation; from +x the camera's -z looks along -x, +y stays up."""
    from nfrtool.geometry.render import look_at

    up = np.array([0.0, 1.0, 0.0])
    P = look_at(np.array([0.0, 0.0, 5.0]), np.zeros(3), up)
    expect = np.eye(4)
    expect[2, 3] = 5.0
    np.testing.assert_allclose(P, expect, atol=1e-15)
    S = look_at(np.array([3.0, 0.0, 0.0]), np.zeros(3), up)
    np.testing.assert_allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(-S[:3, 2], [-1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(S[:3, 1], up, atol=1e-15)
    np.testing.assert_allclose(S[:3, 3], [3.0, 0.0, 0.0])
