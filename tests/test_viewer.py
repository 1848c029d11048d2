"""`nfrtool view`: a self-contained page; in headless Chromium it loads, lists the morph targets,
and a weight (set through the URL fragment, as a slider sets it) changes the rendered pixels."""
from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from nfrtool.exchange.gltf import write_glb
from nfrtool.exchange.mesh import Mesh
from nfrtool.exchange.names import AU_NAMES, N_AU
from nfrtool.exchange.viewer import THREE_VERSION, write_viewer
from nfrtool.faces.procedural import IDENTITIES, expression_offsets, grid_face

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    d = tmp_path_factory.mktemp("view")
    v, f = grid_face(IDENTITIES["ada"], n=40)
    deltas = np.stack([expression_offsets(v, np.eye(N_AU)[i]) for i in range(N_AU)])
    anim = np.zeros((31, N_AU))
    anim[:, AU_NAMES.index("jawOpen")] = np.linspace(0, 1, 31)
    write_glb(d / "rig.glb", Mesh(v, f), deltas, list(AU_NAMES))
    write_glb(d / "take.glb", Mesh(v, f), deltas, list(AU_NAMES), animation=anim, fps=30.0)
    return write_viewer(d / "rig.glb", d / "rig.html"), write_viewer(d / "take.glb", d / "take.html")


def test_page_is_self_contained(pages):
    text = pages[0].read_text()
    assert f"three.js {THREE_VERSION}" in text
    assert not re.search(r"<script[^>]+src=|<link[^>]+href=", text)  # nothing fetched
    imports = re.search(r'<script type="importmap">(.*?)</script>', text, re.S).group(1)
    assert set(re.findall(r'"(\w+):', imports)) == {"data"}  # every module inlined


def _chrome(url: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                           "--enable-unsafe-swiftshader", "--window-size=640,480", "--hide-scrollbars",
                           "--virtual-time-budget=8000", *args, url], capture_output=True, text=True, timeout=120)


def _shot(page, fragment: str, out):
    _chrome(f"file://{page}#{fragment}", f"--screenshot={out}")
    import imageio.v3 as iio

    return iio.imread(out)[..., :3].astype(np.int16)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="Chromium not installed (apt-get install chromium)")
def test_page_in_headless_chromium(pages, tmp_path):
    rig, take = pages
    dom = _chrome(f"file://{rig}", "--dump-dom").stdout
    assert 'data-ready="1"' in dom, re.search(r'<div id="error">([^<]*)', dom)
    listed = re.findall(r'<label class="name" title="([^"]+)"', dom)
    assert listed == list(AU_NAMES)
    a = _shot(rig, "t=0", tmp_path / "a.png")
    b = _shot(rig, "jawOpen=1", tmp_path / "b.png")
    a2 = _shot(rig, "jawOpen=0", tmp_path / "a2.png")
    view = slice(0, 640 - 280)  # the 3D view, left of the slider panel
    assert a[:, view].std() > 10  # a face was drawn, not a blank canvas
    assert np.abs(a[:, view] - a2[:, view]).max() == 0  # deterministic
    changed = np.abs(a[:, view] - b[:, view]).max(axis=2) > 30
    assert changed.mean() > 0.005  # the jaw opened
    # the animated file: a play button, and the frame at 1 s differs from the one at 0 s
    dom = _chrome(f"file://{take}#t=0", "--dump-dom").stdout
    anim = re.search(r'<div id="anim"([^>]*)>', dom)  # the play controls: present, and shown for a take
    assert anim is not None and "hidden" not in anim.group(1), anim and anim.group(0)
    t0, t1 = _shot(take, "t=0", tmp_path / "t0.png"), _shot(take, "t=1", tmp_path / "t1.png")
    assert (np.abs(t0[:, view] - t1[:, view]).max(axis=2) > 30).mean() > 0.005
