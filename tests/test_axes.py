"""Rig files land the right way up: glTF Y up / +Z front (a rotation on the root node), USD ``upAxis``
Y or Z (and a rotation on the SkelRoot only when needed), FBX through Blender with its axis settings.

Each format is read back with its node/prim transform applied (nfrtool's GLB reader, pxr) and, where
installed, by a real client: the Khronos validator, three.js in headless Chromium (the viewer page
reports where it puts the vertices), Blender (the FBX). A Z-up head facing -y (a game avatar, in cm)
is built in code; the shared Rocketbox head runs through the command line when ../shared and the
ICT FaceKit are there.
"""
from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from nfrtool.exchange.gltf import quaternion_matrix, read_glb, rotation_quaternion, write_glb
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.exchange.names import AU_NAMES, N_AU
from nfrtool.exchange.rigfile import describe_axes, write_rig_file
from nfrtool.faces.procedural import IDENTITIES, expression_offsets, grid_face
from nfrtool.standardize.axes import CUBE_ROTATIONS, axes_rotation

#: canonical (up +y, front +z) -> a Z-up avatar facing -y
TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _face(n: int = 20):
    """A canonical face (cm, up +y, front +z) and its 53 deltas."""
    v, f = grid_face(IDENTITIES["bo"], n=n)
    d = np.stack([expression_offsets(v, np.eye(N_AU)[i]) for i in range(N_AU)])
    return v, f, d


def _zup(v: np.ndarray, d: np.ndarray):
    """The same face as a Z-up avatar facing -y (points and deltas rotated)."""
    return v @ TO_Z_UP.T, d @ TO_Z_UP.T


def test_quaternions_of_the_24_axis_rotations():
    for R in CUBE_ROTATIONS:
        q = rotation_quaternion(R)
        assert q[3] >= 0 and np.isclose(np.linalg.norm(q), 1)
        np.testing.assert_allclose(quaternion_matrix(q), R, atol=1e-12)


def test_axes_rotation_of_a_z_up_avatar():
    np.testing.assert_allclose(axes_rotation("-y", "+z") @ TO_Z_UP, np.eye(3), atol=1e-12)


def test_glb_root_node_turns_a_z_up_head_upright(tmp_path):
    """The vertices stay the input's; the node's rotation (and scale to metres) puts the face looking
    +Z with its top at +Y, as glTF defines; a Y-up input writes the same bytes with or without axes."""
    from test_gltf import validate

    v, f, d = _face()
    vz, dz = _zup(v, d)
    R = axes_rotation("-y", "+z")
    p = write_glb(tmp_path / "zup.glb", Mesh(vz, f), dz, list(AU_NAMES), unit_m=0.01, axes=R)
    validate(p, tmp_path)
    c = read_glb(p)
    np.testing.assert_allclose(c.vertices[:len(v)], vz, atol=1e-5)  # the input's coordinates
    np.testing.assert_allclose(c.world()[:len(v)], v * 0.01, atol=1e-6)  # upright, looking +Z, metres
    np.testing.assert_allclose(c.world(c.deltas[3]) - c.matrix[:3, 3], d[3] * 0.01, atol=1e-6)
    node = c.doc["nodes"][0]
    assert node["extras"]["nfrtool"] == {"inputFront": "-y", "inputUp": "+z"}
    w = c.world()[:len(v)]
    nose, top = int(np.argmax(v[:, 2])), int(np.argmax(v[:, 1]))
    assert w[nose, 2] == pytest.approx(w[:, 2].max()) and w[top, 1] == pytest.approx(w[:, 1].max())
    a = write_glb(tmp_path / "x" / "a.glb", Mesh(v, f), d, list(AU_NAMES), unit_m=0.01)
    b = write_glb(tmp_path / "y" / "a.glb", Mesh(v, f), d, list(AU_NAMES), unit_m=0.01, axes=np.eye(3))
    assert a.read_bytes() == b.read_bytes()
    assert "rotation" not in read_glb(a).doc["nodes"][0]
    with pytest.raises(ValueError):
        write_glb(tmp_path / "bad.glb", Mesh(v, f), d, list(AU_NAMES), axes=np.diag([1.0, 1.0, -1.0]))


@pytest.mark.parametrize("front, up", [("-y", "+z"), ("+y", "+z"), ("+z", "+y"), ("-x", "+y"), ("+z", "+x"),
                                       ("+x", "-z")])
def test_usd_up_axis_and_root_rotation(tmp_path, front, up):
    """upAxis Z for a ±z-up input (no rotation when it faces -y), Y otherwise (no rotation for +y up,
    +z front); with the SkelRoot's transform, the points are the canonical face in that convention."""
    pytest.importorskip("pxr", reason="usd-core not installed (pip install usd-core)")
    from nfrtool.exchange.usd import Y_UP_TO_Z_UP, read_usd

    v, f, d = _face(14)
    R = axes_rotation(front, up)
    user = v @ R  # the canonical face expressed in the input's axes (R maps input -> canonical)
    p = write_rig_file(tmp_path / "face.usda", Mesh(user, f), d @ R, names="ict", unit_m=0.001, axes=R,
                       animation=np.zeros((5, N_AU)), fps=25.0)
    c = read_usd(p)
    assert c.up_axis == ("Z" if up[1] == "z" else "Y") and c.meters_per_unit == pytest.approx(0.001)
    np.testing.assert_allclose(c.points, user, atol=1e-4)  # the input's coordinates
    world = c.points @ c.world[:3, :3].T + c.world[:3, 3]
    expect = v @ (Y_UP_TO_Z_UP.T if c.up_axis == "Z" else np.eye(3))
    np.testing.assert_allclose(world, expect, atol=1e-4)
    plain = (front, up) in (("-y", "+z"), ("+z", "+y"))
    assert np.allclose(c.world, np.eye(4)) == plain
    assert ("xformOp:transform" in p.read_text()) == (not plain)
    assert describe_axes(p, R)["how"].startswith("upAxis only" if plain else "a rotation")
    assert c.time_range == (0.0, 4.0) and c.fps == 25.0  # the take's start and end


def _chrome_probe(page, indices) -> list:
    from test_viewer import CHROMIUM, _chrome

    assert CHROMIUM is not None
    for _ in range(2):  # a second try: headless Chromium on a loaded 2-core machine can run out of its
        dom = _chrome(f"file://{page}#probe={','.join(map(str, indices))}", "--dump-dom").stdout  # time budget
        if 'data-ready="1"' in dom:
            break
    assert 'data-ready="1"' in dom, re.search(r'<div id="error">([^<]*)', dom)
    probe = json.loads(re.search(r'data-probe="([^"]+)"', dom).group(1).replace("&quot;", '"'))
    return probe


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="Chromium not installed (apt-get install chromium)")
def test_threejs_shows_a_z_up_head_upright(tmp_path):
    """Real client: three.js (the viewer page in headless Chromium) puts the Z-up head's vertices
    where the upright face has them: the nose tip frontmost (+Z), the top highest (+Y), in metres."""
    from nfrtool.exchange.viewer import write_viewer

    v, f, d = _face()
    vz, dz = _zup(v, d)
    p = write_glb(tmp_path / "zup.glb", Mesh(vz, f), dz, list(AU_NAMES), unit_m=0.01, axes=axes_rotation("-y", "+z"))
    page = write_viewer(p, tmp_path / "zup.html")
    nose, top = int(np.argmax(v[:, 2])), int(np.argmax(v[:, 1]))
    probe = np.asarray(_chrome_probe(page, [nose, top]))
    np.testing.assert_allclose(probe, v[[nose, top]] * 0.01, atol=1e-5)  # where the canonical face has them
    assert probe[0, 2] > probe[1, 2] and probe[1, 1] > probe[0, 1]  # the nose in front, the top above


_BLENDER_AXES = r"""
import sys, json
import bpy
src, out = sys.argv[sys.argv.index("--") + 1:][:2]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.fbx(filepath=src)
ob = next(o for o in bpy.context.scene.objects if o.type == "MESH")
pts = [list(ob.matrix_world @ v.co) for v in ob.data.vertices]
keys = ob.data.shape_keys
act = keys.animation_data.action if keys is not None and keys.animation_data is not None else None
rng = list(act.frame_range) if act is not None else [None, None]
json.dump({"points": pts, "start": rng[0], "end": rng[1]}, open(out, "w"))
"""


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("blender") is None, reason="Blender not installed (apt-get install blender)")
def test_fbx_of_a_z_up_head_imports_upright_in_blender(tmp_path):
    """Real client: Blender imports the FBX of the Z-up head looking -Y, top +Z (Blender's own
    convention), and the take's 12 frames as the shape-key action's range (Blender's FBX importer
    leaves the scene range alone; the file carries the take's)."""
    from nfrtool.exchange.fbx import NUMPY_SHIM, run_blender

    v, f, d = _face(14)
    vz, dz = _zup(v, d)
    p = write_rig_file(tmp_path / "zup.fbx", Mesh(vz, f), dz, names="arkit", unit_m=0.01,
                       axes=axes_rotation("-y", "+z"), animation=np.zeros((12, N_AU)), fps=30.0)
    run_blender(NUMPY_SHIM + _BLENDER_AXES, [str(p), str(tmp_path / "b.json")])
    r = json.loads((tmp_path / "b.json").read_text())
    pts = np.asarray(r["points"])
    nose, top = int(np.argmax(v[:, 2])), int(np.argmax(v[:, 1]))
    assert pts[nose, 1] == pytest.approx(pts[:, 1].min()) and pts[top, 2] == pytest.approx(pts[:, 2].max())  # -Y, +Z
    assert r["end"] is not None and r["end"] - r["start"] == pytest.approx(11)


@pytest.mark.slow
@pytest.mark.facekit
def test_rocketbox_head_rig_file_faces_forward(tmp_path, facekit_dir):
    """The shared Rocketbox head (Z up, cm, facing -y): ``rig -o x.glb`` / ``x.usda`` through the
    command line (standardization finds the pose) write a GLB whose node turns it to look +Z, up +Y,
    and a Z-up USD stage in centimetres; the report says so."""
    from click.testing import CliRunner
    from conftest import require_shared

    from nfrtool.cli import cli

    src = require_shared("data/wild/rigged/rocketbox_f002_head_neutral.obj")
    tiny = _tiny_model(tmp_path)
    outs = [tmp_path / "rb.glb"] + ([tmp_path / "rb.usda"] if _has_pxr() else [])
    for out in outs:
        r = CliRunner().invoke(cli, ["-q", "rig", str(src), "--set", "jawOpen=0.5", "-o", str(out), "--method", "nfr",
                                     "--model", str(tiny), "--facekit", str(facekit_dir), "--json",
                                     str(out.with_suffix(".json"))])
        assert r.exit_code == 0, r.output
        rep = json.loads(out.with_suffix(".json").read_text())
        assert rep["axes"]["input"] == {"front": "-y", "up": "+z", "source": "standardization"}
        assert rep["standardization"][0]["pose"] == {"front": "-y", "up": "+z"}
    c = read_glb(outs[0])
    R = c.matrix[:3, :3] / 0.01
    np.testing.assert_allclose(R @ [0, -1, 0], [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0], atol=1e-9)
    n = read_mesh(src).n_vertices  # its sealed lips were split: the copies come after the input's vertices
    assert rep["standardization"][0]["lips_split"] and c.n_input == n + rep["standardization"][0]["added_vertices"]
    np.testing.assert_allclose(c.vertices[:n], read_mesh(src).vertices, atol=1e-4)  # the input's coordinates
    if len(outs) > 1:
        from nfrtool.exchange.usd import read_usd

        u = read_usd(outs[1])
        assert u.up_axis == "Z" and u.meters_per_unit == pytest.approx(0.01) and np.allclose(u.world, np.eye(4))


def _has_pxr() -> bool:
    import importlib.util

    return importlib.util.find_spec("pxr") is not None


def _tiny_model(d):
    """An untrained tiny NFR checkpoint (plumbing: the axes do not depend on the shapes)."""
    import torch

    from nfrtool.nn.checkpoint import save_checkpoint
    from nfrtool.nn.model import NFR, preset

    torch.manual_seed(0)
    save_checkpoint(d / "tiny.pt", NFR(preset("tiny", use_image=False)), step=0, meta={"note": "plumbing"})
    return d / "tiny.pt"


def test_no_axes_written_for_canonical_inputs(tmp_path):
    """``--no-standardize`` (canonical inputs) and no --front/--up: no rotation anywhere."""
    from nfrtool.jobs.retarget import output_axes
    from nfrtool.standardize.axes import Pose
    from nfrtool.standardize.frame import prepare

    v, f, _ = _face(10)
    write_mesh(tmp_path / "c.obj", vertices=v, faces=f)
    tp = prepare(read_mesh(tmp_path / "c.obj"), standardize=False)
    assert output_axes(tp, Pose())[0] is None
    R, rep = output_axes(tp, Pose("-y", "+z"))
    assert rep == {"front": "-y", "up": "+z", "source": "given"}
    np.testing.assert_allclose(R @ TO_Z_UP, np.eye(3), atol=1e-12)
