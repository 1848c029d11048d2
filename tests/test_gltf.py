"""glTF export: normals, UVs (seams), material/texture, sparse targets, animation, ARKit names.

Every written file goes through this module's own spec checks (:func:`fallback_report`: byte
ranges, accessor bounds against the data, index ranges, target counts) and, when Node and the npm
package ``gltf-validator`` are installed (``npm install -g gltf-validator``; required under CI=true),
through the Khronos glTF validator; values are read back independently (pygltflib + the bytes
decoded here); a Blender round trip runs when Blender is installed.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import pytest
from conftest import under_ci

from nfrtool.exchange.gltf import gltf_layout, read_glb, read_glb_targets, write_glb
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.exchange.names import (
    ARKIT_SHAPE_NAMES,
    AU_INDEX,
    AU_NAMES,
    N_AU,
    arkit_to_ict,
    ict_to_arkit,
    ict_to_arkit_name,
    shapes_for_names,
    weights_for_names,
    weights_from_names,
)
from nfrtool.exchange.rigfile import write_rig_file
from nfrtool.exchange.weights import read_weights, write_weights
from nfrtool.faces.procedural import IDENTITIES, expression_offsets, grid_face
from nfrtool.geometry.mesh import vertex_normals

_VALIDATE_JS = """
const fs = require('fs');
const v = require('gltf-validator');
v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])), {maxIssues: 200})
  .then(r => console.log(JSON.stringify(r))).catch(e => { console.error(String(e)); process.exit(2); });
"""


def _validator_root() -> str | None:
    """The global node_modules folder holding gltf-validator, or None."""
    if not shutil.which("node") or not shutil.which("npm"):
        return None
    root = subprocess.run(["npm", "root", "-g"], capture_output=True, text=True).stdout.strip()
    return root if root and os.path.isdir(os.path.join(root, "gltf-validator")) else None


_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def glb_chunks(data: bytes) -> tuple[dict, bytes]:
    """(JSON document, BIN chunk) of a GLB, parsed here from the container (spec 2.0, section 4.4)."""
    import struct

    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2 or length != len(data):
        raise ValueError(f"GLB header: magic {magic!r}, version {version}, length {length} != {len(data)}")
    jlen, jtype = struct.unpack_from("<I4s", data, 12)
    if jtype != b"JSON":
        raise ValueError("first chunk is not JSON")
    doc = json.loads(data[20:20 + jlen].rstrip(b" \0"))
    blob = b""
    if 20 + jlen < len(data):
        blen, btype = struct.unpack_from("<I4s", data, 20 + jlen)
        if btype != b"BIN\0":
            raise ValueError("second chunk is not BIN")
        blob = data[28 + jlen:28 + jlen + blen]
    return doc, blob


def glb_bytes(doc: dict, blob: bytes) -> bytes:
    """A GLB container of ``doc`` and ``blob`` (to write deliberately broken files)."""
    import struct

    j = json.dumps(doc).encode()
    j += b" " * (-len(j) % 4)
    blob = blob + b"\0" * (-len(blob) % 4)
    body = struct.pack("<I4s", len(j), b"JSON") + j + struct.pack("<I4s", len(blob), b"BIN\0") + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def accessor_array(doc: dict, blob: bytes, i: int) -> np.ndarray:
    """Accessor ``i`` decoded here from the bytes (strides and sparse substitution per the spec)."""
    a = doc["accessors"][i]
    n, dt = _NCOMP[a["type"]], np.dtype(_COMPONENT[a["componentType"]])
    out = np.zeros((a["count"], n), dt)
    if "bufferView" in a:
        bv = doc["bufferViews"][a["bufferView"]]
        start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
        stride = bv.get("byteStride") or n * dt.itemsize
        for k in range(a["count"]):
            out[k] = np.frombuffer(blob, dt, n, start + k * stride)
    sp = a.get("sparse")
    if sp:
        iv, vv = sp["indices"], sp["values"]
        ib, vb = doc["bufferViews"][iv["bufferView"]], doc["bufferViews"][vv["bufferView"]]
        idx = np.frombuffer(blob, _COMPONENT[iv["componentType"]], sp["count"],
                            ib.get("byteOffset", 0) + iv.get("byteOffset", 0))
        out[idx] = np.frombuffer(blob, dt, sp["count"] * n,
                                 vb.get("byteOffset", 0) + vv.get("byteOffset", 0)).reshape(-1, n)
    return out


def _fallback_buffers(doc: dict, blob: bytes) -> list[str]:
    """Buffer and bufferView byte ranges against the BIN chunk."""
    errors: list[str] = []
    buffers = doc.get("buffers", [])
    if len(buffers) != 1 or buffers[0]["byteLength"] > len(blob) or len(blob) - buffers[0]["byteLength"] > 3:
        errors.append(f"BUFFER: byteLength {[b['byteLength'] for b in buffers]} vs BIN chunk {len(blob)}")
    size = buffers[0]["byteLength"] if buffers else 0
    for k, bv in enumerate(doc.get("bufferViews", [])):
        if bv.get("byteOffset", 0) + bv["byteLength"] > size:
            errors.append(f"BUFFER_VIEW_TOO_LONG: bufferView {k}")
    return errors


def _fallback_accessors(doc: dict, blob: bytes) -> tuple[list[str], dict]:
    """Accessor types, byte ranges, sparse indices, floats and min/max against the data; returns the decoded arrays too."""
    errors: list[str] = []
    buffers = doc.get("buffers", [])
    size = buffers[0]["byteLength"] if buffers else 0
    arrays = {}
    for k, a in enumerate(doc.get("accessors", [])):
        if a.get("componentType") not in _COMPONENT or a.get("type") not in _NCOMP or a.get("count", 0) < 1:
            errors.append(f"ACCESSOR_INVALID: accessor {k}")
            continue
        n, isz = _NCOMP[a["type"]], np.dtype(_COMPONENT[a["componentType"]]).itemsize
        views = [("", a.get("bufferView"), a.get("byteOffset", 0), a["count"] * n * isz)]
        if a.get("sparse"):
            sp = a["sparse"]
            views += [("sparse indices ", sp["indices"]["bufferView"], sp["indices"].get("byteOffset", 0),
                       sp["count"] * np.dtype(_COMPONENT[sp["indices"]["componentType"]]).itemsize),
                      ("sparse values ", sp["values"]["bufferView"], sp["values"].get("byteOffset", 0),
                       sp["count"] * n * isz)]
        bad = False
        for what, v, off, need in views:
            if v is None:
                continue
            if v >= len(doc["bufferViews"]) or off + need > doc["bufferViews"][v]["byteLength"]:
                errors.append(f"ACCESSOR_TOO_LONG: accessor {k} {what}(bufferView {v})")
                bad = True
        if bad or any(bv.get("byteOffset", 0) + bv["byteLength"] > min(size, len(blob))
                      for bv in [doc["bufferViews"][x[1]] for x in views if x[1] is not None]):
            continue
        arr = accessor_array(doc, blob, k)
        arrays[k] = arr
        if a.get("sparse"):
            sp = a["sparse"]
            ib = doc["bufferViews"][sp["indices"]["bufferView"]]
            idx = np.frombuffer(blob, _COMPONENT[sp["indices"]["componentType"]], sp["count"],
                                ib.get("byteOffset", 0) + sp["indices"].get("byteOffset", 0)).astype(np.int64)
            if idx.max() >= a["count"] or (np.diff(idx) <= 0).any():
                errors.append(f"ACCESSOR_SPARSE_INDICES: accessor {k}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            errors.append(f"ACCESSOR_INVALID_FLOAT: accessor {k}")
        for key, red in (("min", np.min), ("max", np.max)):
            if key in a:
                want = red(arr, axis=0).astype(np.float64)
                got = np.asarray(a[key], np.float64)
                if got.shape != want.shape or not np.allclose(got, want, rtol=0, atol=1e-6 * max(1.0, np.abs(want).max())):
                    errors.append(f"ACCESSOR_{key.upper()}_MISMATCH: accessor {k}: {got} != data {want}")
    return errors, arrays


def _fallback_meshes(doc: dict, arrays: dict) -> list[str]:
    """POSITION and its bounds, attribute and target counts, index ranges, weights and target names."""
    errors: list[str] = []
    for mi, mesh in enumerate(doc.get("meshes", [])):
        for pi, prim in enumerate(mesh["primitives"]):
            attrs = prim["attributes"]
            if "POSITION" not in attrs:
                errors.append(f"MESH_PRIMITIVE_NO_POSITION: mesh {mi}")
                continue
            pos = doc["accessors"][attrs["POSITION"]]
            nv = pos["count"]
            if "min" not in pos or "max" not in pos:
                errors.append(f"MESH_PRIMITIVE_ACCESSOR_WITHOUT_BOUNDS: POSITION of mesh {mi}")
            for name, ai in attrs.items():
                if doc["accessors"][ai]["count"] != nv:
                    errors.append(f"MESH_PRIMITIVE_UNEQUAL_ACCESSOR_COUNT: {name} of mesh {mi}")
            if "indices" in prim and prim["indices"] in arrays:
                ind = arrays[prim["indices"]].astype(np.int64).ravel()
                if prim.get("mode", 4) == 4 and len(ind) % 3:
                    errors.append(f"MESH_PRIMITIVE_INDICES: {len(ind)} indices is no triangle list")
                if len(ind) and ind.max() >= nv:
                    errors.append(f"ACCESSOR_INDEX_OOB: mesh {mi} index {ind.max()} >= {nv} vertices")
            targets = prim.get("targets", [])
            for ti, t in enumerate(targets):
                if set(t) != set(targets[0]):
                    errors.append(f"MESH_PRIMITIVES_UNEQUAL_TARGETS_ATTRIBUTES: target {ti}")
                for name, ai in t.items():
                    if doc["accessors"][ai]["count"] != nv:
                        errors.append(f"MESH_PRIMITIVE_MORPH_TARGET_INVALID_COUNT: target {ti} {name}")
                    if name == "POSITION" and not ("min" in doc["accessors"][ai] and "max" in doc["accessors"][ai]):
                        errors.append(f"MESH_PRIMITIVE_ACCESSOR_WITHOUT_BOUNDS: target {ti}")
            if pi == 0:
                n_t = len(targets)
                if "weights" in mesh and len(mesh["weights"]) != n_t:
                    errors.append(f"MESH_INVALID_WEIGHTS_COUNT: {len(mesh['weights'])} weights, {n_t} targets")
                names = (mesh.get("extras") or {}).get("targetNames")
                if names is not None and len(names) != n_t:
                    errors.append(f"targetNames: {len(names)} names, {n_t} targets")
    return errors


def _fallback_animations(doc: dict, arrays: dict) -> list[str]:
    """Sampler input bounds, increasing times and output counts per target."""
    errors: list[str] = []
    for ai_, anim in enumerate(doc.get("animations", [])):
        for ch in anim["channels"]:
            smp = anim["samplers"][ch["sampler"]]
            tin, tout = doc["accessors"][smp["input"]], doc["accessors"][smp["output"]]
            if "min" not in tin or "max" not in tin:
                errors.append(f"ANIMATION_SAMPLER_INPUT_ACCESSOR_WITHOUT_BOUNDS: animation {ai_}")
            times = arrays.get(smp["input"])
            if times is not None and ((np.diff(times.ravel()) <= 0).any() or times.min() < 0):
                errors.append(f"ANIMATION_SAMPLER_INPUT_ACCESSOR_NON_INCREASING: animation {ai_}")
            if ch["target"]["path"] == "weights":
                node = doc["nodes"][ch["target"]["node"]]
                n_t = len(doc["meshes"][node["mesh"]]["primitives"][0].get("targets", [])) if "mesh" in node else 0
                if not n_t or tout["count"] != tin["count"] * n_t:
                    errors.append(f"ANIMATION_SAMPLER_OUTPUT_ACCESSOR_INVALID_COUNT: {tout['count']} != "
                                  f"{tin['count']} x {n_t} targets")
    return errors


def fallback_report(path) -> dict:
    """The spec rules that matter, checked here when the Khronos validator is absent: the GLB
    container, buffer/bufferView/accessor byte ranges, accessor min/max against the data, index
    ranges, attribute/target counts, target names and weights per target, animation samplers."""
    errors: list[str] = []
    try:
        doc, blob = glb_chunks(open(path, "rb").read())
    except (ValueError, OSError) as exc:
        return {"issues": {"numErrors": 1, "numWarnings": 0, "messages": [str(exc)]}, "validator": "fallback"}
    errors = _fallback_buffers(doc, blob)
    acc_errors, arrays = _fallback_accessors(doc, blob)
    errors += acc_errors + _fallback_meshes(doc, arrays) + _fallback_animations(doc, arrays)
    return {"issues": {"numErrors": len(errors), "numWarnings": 0, "messages": errors}, "validator": "fallback"}




def khronos_report(path, tmp_path) -> dict | None:
    """The Khronos validator's report (through node), or None when it is not installed."""
    root = _validator_root()
    if root is None:
        return None
    script = tmp_path / "validate.js"
    script.write_text(_VALIDATE_JS)
    r = subprocess.run(["node", str(script), str(path)], capture_output=True, text=True,
                       env={**os.environ, "NODE_PATH": root}, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def validate(path, tmp_path) -> dict:
    """The file passes this module's own spec checks (:func:`fallback_report`, always) and the
    Khronos validator (errors and warnings 0) when installed; under CI=true the validator is required."""
    fb = fallback_report(path)
    assert fb["issues"]["numErrors"] == 0, fb["issues"]["messages"]
    rep = khronos_report(path, tmp_path)
    if rep is None:
        if under_ci():
            pytest.fail("CI=true: the Khronos glTF validator is required (npm install -g gltf-validator)")
        return fb
    issues = rep["issues"]
    bad = [m for m in issues["messages"] if m["severity"] <= 1]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, bad
    return rep


def independent_glb(path) -> dict:
    """A GLB read by pygltflib (the JSON) and :func:`accessor_array` (the bytes), not by nfrtool:
    positions, dense morph targets, target names, default weights, node scale, animation times/weights."""
    import pygltflib

    g = pygltflib.GLTF2().load(str(path))
    doc, blob = json.loads(g.to_json()), g.binary_blob()
    mesh = doc["meshes"][0]
    prim = mesh["primitives"][0]
    out = {"doc": doc, "positions": accessor_array(doc, blob, prim["attributes"]["POSITION"]).astype(np.float64),
           "indices": accessor_array(doc, blob, prim["indices"]).astype(np.int64).reshape(-1, 3),
           "targets": np.stack([accessor_array(doc, blob, t["POSITION"]) for t in prim["targets"]]).astype(np.float64),
           "names": mesh["extras"]["targetNames"], "weights": np.asarray(mesh.get("weights", []), np.float64),
           "scale": doc["nodes"][0].get("scale", [1.0, 1.0, 1.0]), "times": None, "animation": None,
           "pos_min": doc["accessors"][prim["attributes"]["POSITION"]]["min"],
           "pos_max": doc["accessors"][prim["attributes"]["POSITION"]]["max"]}
    if doc.get("animations"):
        smp = doc["animations"][0]["samplers"][0]
        out["times"] = accessor_array(doc, blob, smp["input"]).ravel().astype(np.float64)
        out["animation"] = accessor_array(doc, blob, smp["output"]).reshape(len(out["times"]), -1).astype(np.float64)
    return out


def _face(n=24, seam=True):
    """A procedural face with UVs; with ``seam`` the right half's triangles use a second UV set."""
    v, f = grid_face(IDENTITIES["ada"], n=n)
    uv = (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0)
    if not seam:
        return Mesh(v, f, uv, f.copy())
    fu = f.copy()
    right = v[f].mean(axis=1)[:, 0] > 0
    fu[right] += len(uv)
    return Mesh(v, f, np.concatenate([uv, uv * 0.5 + 0.5]), fu)


def _deltas(v):
    """The 53 procedural shapes, made local (moves under 1 % of a shape's largest are dropped)."""
    d = np.stack([expression_offsets(v, np.eye(N_AU)[i]) for i in range(N_AU)])
    size = np.linalg.norm(d, axis=2, keepdims=True)
    return np.where(size > 0.01 * size.max(axis=1, keepdims=True), d, 0.0)


def test_layout_splits_seams_and_keeps_input_order():
    m = _face()
    lay = gltf_layout(m)
    V = m.n_vertices
    assert np.array_equal(lay.src[:V], np.arange(V)) and len(lay.src) > V  # seam copies appended
    # every face corner sees its own OBJ position and UV (v flipped for glTF's top-left origin)
    np.testing.assert_array_equal(lay.src[lay.faces], m.faces)
    np.testing.assert_allclose(lay.uv[lay.faces][..., 0], m.uv[m.face_uv][..., 0])
    np.testing.assert_allclose(lay.uv[lay.faces][..., 1], 1 - m.uv[m.face_uv][..., 1])
    # no seam: no split
    assert len(gltf_layout(_face(seam=False)).src) == V


def test_glb_roundtrip_normals_sparse_animation(tmp_path):
    m = _face()
    d = _deltas(m.vertices)
    rng = np.random.default_rng(0)
    anim = rng.uniform(0, 1, (25, N_AU))
    p = write_glb(tmp_path / "face.glb", m, d, list(AU_NAMES), animation=anim, fps=30.0, unit_m=0.01)
    rep = validate(p, tmp_path)
    c = read_glb(p)
    V = m.n_vertices
    assert c.n_input == V and c.names == list(AU_NAMES)
    np.testing.assert_allclose(c.vertices[:V], m.vertices, atol=1e-5)
    np.testing.assert_allclose(c.deltas[:, :V], d, atol=4e-6)  # float32; moves under 1e-7 x extent stored as 0
    np.testing.assert_allclose(c.deltas[:, V:], d[:, gltf_layout(m).split_from], atol=4e-6)
    # smooth shading: unit per-vertex normals = area-weighted vertex normals of the input topology
    n0 = vertex_normals(m.vertices, m.faces)
    np.testing.assert_allclose(c.normals[:V], n0, atol=1e-6)
    j = AU_INDEX["jawOpen"]
    nj = vertex_normals(m.vertices + d[j], m.faces)
    assert np.abs(c.normal_deltas[j, :V] - (nj - n0)).max() < 2e-5
    # sparse accessors for the local shapes: fewer stored values than a dense file
    acc = c.doc["accessors"]
    blink = acc[c.doc["meshes"][0]["primitives"][0]["targets"][AU_INDEX["eyeBlink_L"]]["POSITION"]]
    moved = int((np.linalg.norm(d[AU_INDEX["eyeBlink_L"]][gltf_layout(m).src], axis=1) > 0).sum())
    assert blink["sparse"]["count"] == moved < 0.3 * V
    dense_bytes = N_AU * 2 * len(c.vertices) * 12
    assert p.stat().st_size < 0.6 * dense_bytes
    # the animation: one weight per target per frame at 30 fps, node scaled to metres
    np.testing.assert_allclose(c.times, np.arange(25) / 30.0, atol=1e-6)
    np.testing.assert_allclose(c.animation, anim, atol=1e-6)
    assert c.doc["nodes"][0]["scale"] == [0.01] * 3
    assert c.uv is not None and c.doc["materials"][0]["pbrMetallicRoughness"]["metallicFactor"] == 0.0
    assert rep["issues"]["numErrors"] == 0 and fallback_report(p)["issues"]["numErrors"] == 0
    # read back without nfrtool: bounds, node transform, names, sampler times, targets
    g = independent_glb(p)
    np.testing.assert_allclose(g["positions"][:V], m.vertices, atol=1e-5)
    np.testing.assert_allclose(g["pos_min"], m.vertices.min(0), atol=1e-5)
    np.testing.assert_allclose(g["pos_max"], m.vertices.max(0), atol=1e-5)
    assert g["scale"] == [0.01] * 3 and g["names"] == list(AU_NAMES)
    np.testing.assert_allclose(g["times"], np.arange(25) / 30.0, atol=1e-7)
    np.testing.assert_allclose(g["animation"], anim, atol=1e-7)
    np.testing.assert_allclose(g["targets"][:, :V], d, atol=4e-6)
    np.testing.assert_array_equal(gltf_layout(m).src[g["indices"]], m.faces)
    # the old reader gives input-order arrays
    v2, d2, names = read_glb_targets(p)
    assert v2.shape == m.vertices.shape and d2.shape == d.shape and names == list(AU_NAMES)


def _corrupt(path, out, edit):
    """A copy of the GLB at ``path`` with ``edit(doc, blob: bytearray)`` applied."""
    doc, blob = glb_chunks(path.read_bytes())
    blob = bytearray(blob)
    edit(doc, blob)
    out.write_bytes(glb_bytes(doc, bytes(blob)))
    return out


def _bump_max(doc, blob):
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    acc["max"][1] -= 0.5  # the bound no longer holds the data


def _index_oob(doc, blob):
    prim = doc["meshes"][0]["primitives"][0]
    a = doc["accessors"][prim["indices"]]
    bv = doc["bufferViews"][a["bufferView"]]
    dt = np.dtype(_COMPONENT[a["componentType"]])
    at = bv.get("byteOffset", 0) + a.get("byteOffset", 0) + 4 * dt.itemsize
    n = doc["accessors"][prim["attributes"]["POSITION"]]["count"]
    blob[at:at + dt.itemsize] = np.array([n + 3], dt).tobytes()  # index 4 points past the vertices


def _view_too_long(doc, blob):
    doc["bufferViews"][0]["byteLength"] += len(blob)


def _weights_count(doc, blob):
    doc["meshes"][0]["weights"] = doc["meshes"][0]["weights"][:-1]


def _sampler_count(doc, blob):
    out = doc["animations"][0]["samplers"][0]["output"]
    doc["accessors"][out]["count"] -= 1


def _time_bounds(doc, blob):
    doc["accessors"][doc["animations"][0]["samplers"][0]["input"]]["max"] = [99.0]


@pytest.mark.parametrize("edit, code", [(_bump_max, "ACCESSOR_MAX_MISMATCH"), (_index_oob, "ACCESSOR_INDEX_OOB"),
                                        (_view_too_long, "BUFFER_VIEW_TOO_LONG"),
                                        (_weights_count, "MESH_INVALID_WEIGHTS_COUNT"),
                                        (_sampler_count, "ANIMATION_SAMPLER_OUTPUT_ACCESSOR_INVALID_COUNT"),
                                        (_time_bounds, "ACCESSOR_MAX_MISMATCH")])
def test_fallback_validator_catches_broken_files(tmp_path, edit, code):
    """The fallback checks (no Khronos validator needed) pass the written file and report each
    deliberate break: a wrong accessor max, an index past the vertices, a bufferView past the
    buffer, a weights/targets count mismatch, a short animation output, wrong time bounds."""
    m = _face(n=10)
    d = _deltas(m.vertices)[:4]
    p = write_glb(tmp_path / "ok.glb", m, d, list(AU_NAMES[:4]), animation=np.full((3, 4), 0.5), fps=30.0)
    assert fallback_report(p)["issues"]["numErrors"] == 0
    # the rewritten container of an unchanged document is still clean (the corruption is the edit alone)
    assert fallback_report(_corrupt(p, tmp_path / "same.glb", lambda doc, blob: None))["issues"]["numErrors"] == 0
    bad = _corrupt(p, tmp_path / "bad.glb", edit)
    rep = fallback_report(bad)
    assert rep["issues"]["numErrors"] >= 1 and any(code in msg for msg in rep["issues"]["messages"]), rep
    k = khronos_report(bad, tmp_path)  # the Khronos validator agrees, where installed
    if k is not None and edit is not _weights_count:  # (targetNames/weights counts: the validator warns, not errs)
        assert k["issues"]["numErrors"] >= 1, k["issues"]["messages"][:3]


def test_texture_from_mtl(tmp_path):
    import imageio.v3 as iio

    m = _face(seam=False)
    img = (np.indices((16, 16)).sum(0) % 2 * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "skin.png", np.stack([img] * 3, axis=-1))
    (tmp_path / "face.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd -bm 1.0 skin.png\n")
    write_mesh(tmp_path / "plain.obj", m)
    text = (tmp_path / "plain.obj").read_text()
    (tmp_path / "face.obj").write_text("mtllib face.mtl\nusemtl skin\n" + text)
    mesh = read_mesh(tmp_path / "face.obj")
    p = write_glb(tmp_path / "tex.glb", mesh, np.zeros((1, *m.vertices.shape)), ["none"])
    validate(p, tmp_path)
    doc = read_glb(p).doc
    assert doc["images"][0]["mimeType"] == "image/png"
    assert doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] == {"index": 0}
    # no .mtl: a plain material, no image
    p2 = write_glb(tmp_path / "plain.glb", read_mesh(tmp_path / "plain.obj"), np.zeros((1, *m.vertices.shape)), ["x"])
    assert "images" not in read_glb(p2).doc


def test_arkit_names_roundtrip(capsys):
    assert len(ARKIT_SHAPE_NAMES) == 52 and ARKIT_SHAPE_NAMES[0] == "eyeBlinkLeft"
    assert {"browInnerUp", "cheekPuff", "tongueOut", "jawOpen", "mouthSmileLeft"} <= set(ARKIT_SHAPE_NAMES)
    assert ict_to_arkit_name("eyeBlink_L") == "eyeBlinkLeft" and ict_to_arkit_name("cheekPuff_R") == "cheekPuff"
    assert sorted({ict_to_arkit_name(n) for n in AU_NAMES}) == sorted(set(ARKIT_SHAPE_NAMES) - {"tongueOut"})
    rng = np.random.default_rng(1)
    w = rng.uniform(0, 1, (6, N_AU))
    for a, b in (("browInnerUp_L", "browInnerUp_R"), ("cheekPuff_L", "cheekPuff_R")):
        w[:, AU_INDEX[b]] = w[:, AU_INDEX[a]]  # what a Live Link import gives
    arkit = weights_for_names(w, "arkit")
    np.testing.assert_allclose(arkit, ict_to_arkit(w))
    np.testing.assert_allclose(weights_from_names(arkit, "arkit"), w)  # round trip (pairs equal)
    np.testing.assert_allclose(arkit_to_ict(arkit, ARKIT_SHAPE_NAMES), w)
    # merged shapes evaluate like the ICT pairs under those weights; tongueOut is empty, with a warning
    d = rng.normal(size=(N_AU, 30, 3))
    s, names = shapes_for_names(d, "arkit")
    assert "tongue" in capsys.readouterr().err
    assert s.shape == (52, 30, 3) and not s[names.index("tongueOut")].any()
    np.testing.assert_allclose(np.einsum("na,avk->nvk", arkit, s), np.einsum("na,avk->nvk", w, d), atol=1e-12)
    np.testing.assert_allclose(s[names.index("browInnerUp")], d[AU_INDEX["browInnerUp_L"]] + d[AU_INDEX["browInnerUp_R"]])
    assert shapes_for_names(d, "ict")[1] == AU_NAMES


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_weights_file_with_arkit_names(tmp_path, suffix):
    w = np.random.default_rng(2).uniform(0, 1, (4, N_AU))
    w[:, AU_INDEX["cheekPuff_R"]] = w[:, AU_INDEX["cheekPuff_L"]]
    w[:, AU_INDEX["browInnerUp_R"]] = w[:, AU_INDEX["browInnerUp_L"]]
    write_weights(tmp_path / f"w{suffix}", w, names="arkit")
    if suffix == ".csv":
        header = (tmp_path / "w.csv").read_text().splitlines()[0].split(",")
        assert header == ["frame", *ARKIT_SHAPE_NAMES]
    back, _ = read_weights(tmp_path / f"w{suffix}")
    np.testing.assert_allclose(back, w, atol=1e-6)


def test_rig_file_arkit_pose(tmp_path):
    m = _face(seam=False)
    d = _deltas(m.vertices)
    w = np.zeros(N_AU)
    w[AU_INDEX["jawOpen"]] = 0.7
    w[AU_INDEX["browInnerUp_L"]] = w[AU_INDEX["browInnerUp_R"]] = 0.4
    p = write_rig_file(tmp_path / "posed.glb", m, d, names="arkit", weights=w)
    validate(p, tmp_path)
    c = read_glb(p)
    assert c.names == list(ARKIT_SHAPE_NAMES)
    assert c.weights[c.names.index("jawOpen")] == pytest.approx(0.7)
    np.testing.assert_allclose(np.einsum("s,svk->vk", c.weights, c.deltas), np.einsum("s,svk->vk", w, d), atol=1e-5)


def _blender_check_script():
    from nfrtool.exchange.fbx import NUMPY_SHIM

    return NUMPY_SHIM + r"""
import sys, json
import bpy
src, out = sys.argv[sys.argv.index("--") + 1:][:2]
bpy.ops.wm.read_factory_settings(use_empty=True)
(bpy.ops.import_scene.fbx if src.endswith(".fbx") else bpy.ops.import_scene.gltf)(filepath=src)
ob = next(o for o in bpy.context.scene.objects if o.type == "MESH")
me = ob.data
keys = me.shape_keys.key_blocks
arr = {}
for k in keys:
    a = np.zeros(len(me.vertices) * 3)
    k.data.foreach_get("co", a)
    arr[k.name] = a.reshape(-1, 3)
np.savez(out, **arr)
json.dump({"smooth": all(p.use_smooth for p in me.polygons), "uv": [u.name for u in me.uv_layers],
           "keys": [k.name for k in keys], "scale": list(ob.scale),
           "animated": bool(me.shape_keys.animation_data and me.shape_keys.animation_data.action)},
          open(out + ".json", "w"))
"""


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("blender") is None, reason="Blender not installed (apt-get install blender)")
def test_blender_imports_arkit_shape_keys(tmp_path):
    """Blender's glTF importer: ARKit-named shape keys equal to the shapes, smooth, with UVs; FBX keeps them."""
    from nfrtool.exchange.fbx import run_blender

    m = _face()
    d = _deltas(m.vertices)
    anim = np.random.default_rng(3).uniform(0, 1, (12, N_AU))
    glb = write_rig_file(tmp_path / "face.glb", m, d, names="arkit", animation=anim, fps=30.0, unit_m=0.01)
    shapes, names = shapes_for_names(d, "arkit", warn_tongue=False)
    run_blender(_blender_check_script(), [str(glb), str(tmp_path / "k.npz")])
    info = json.loads((tmp_path / "k.npz.json").read_text())
    keys = np.load(tmp_path / "k.npz")
    assert info["keys"] == ["Basis", *ARKIT_SHAPE_NAMES] and info["smooth"] and info["uv"] and info["animated"]
    assert info["scale"] == pytest.approx([0.01] * 3)
    V = m.n_vertices
    to_gltf = lambda a: np.stack([a[:, 0], a[:, 2], -a[:, 1]], axis=1)  # Blender Z-up -> glTF Y-up  # noqa: E731
    basis = to_gltf(keys["Basis"])[:V]
    np.testing.assert_allclose(basis, m.vertices, atol=1e-5)
    for name in ("jawOpen", "eyeBlinkLeft", "browInnerUp", "tongueOut"):
        np.testing.assert_allclose(to_gltf(keys[name])[:V] - basis, shapes[names.index(name)], atol=2e-5)
    fbx = write_rig_file(tmp_path / "face.fbx", m, d, names="arkit", animation=anim, fps=30.0)
    run_blender(_blender_check_script(), [str(fbx), str(tmp_path / "f.npz")])
    info = json.loads((tmp_path / "f.npz.json").read_text())
    assert info["keys"] == ["Basis", *ARKIT_SHAPE_NAMES] and info["animated"] and info["uv"]


# --------------------------------------------------------------------------- the commands (CliRunner)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """An untrained tiny NFR checkpoint (plumbing) and a procedural target + source frames."""
    from conftest import write_plumbing_files

    d = tmp_path_factory.mktemp("cli")
    write_plumbing_files(d, n_points=700, grid_n=24)
    return d


def _cli(*args):
    from click.testing import CliRunner

    from nfrtool.cli import cli

    r = CliRunner().invoke(cli, ["--quiet", *map(str, args)])
    assert r.exit_code == 0, r.output
    return r


def _opts(tiny):
    return ["--model", tiny / "tiny.pt", "--no-standardize"]


def test_blendshapes_names_and_formats(tiny, tmp_path):
    out = tmp_path / "bs"
    _cli("blendshapes", tiny / "tgt.obj", "-o", out, "--names", "arkit", "--format", "glb,usda", *_opts(tiny))
    objs = {p.stem for p in out.glob("*.obj")}
    assert objs == {"neutral", *ARKIT_SHAPE_NAMES}
    neutral = read_mesh(out / "neutral.obj").vertices
    glb, usda = out / "tgt_blendshapes.glb", out / "tgt_blendshapes.usda"
    validate(glb, tmp_path)
    v, d, names = read_glb_targets(glb)
    assert names == list(ARKIT_SHAPE_NAMES)
    for name in ("jawOpen", "browInnerUp", "eyeBlinkLeft", "tongueOut"):
        shape = read_mesh(out / f"{name}.obj").vertices
        np.testing.assert_allclose(v + d[names.index(name)], shape, atol=1e-5)
    assert not d[names.index("tongueOut")].any()
    pytest.importorskip("pxr")
    from nfrtool.exchange.usd import read_usd

    c = read_usd(usda)
    assert c.names == list(ARKIT_SHAPE_NAMES)
    j = names.index("jawOpen")
    np.testing.assert_allclose(c.points + c.deltas[j], read_mesh(out / "jawOpen.obj").vertices, atol=1e-5)
    np.testing.assert_allclose(c.points, neutral, atol=1e-5)
    # default: ICT-named OBJs (53), ARKit-named glb
    out2 = tmp_path / "bs2"
    _cli("blendshapes", tiny / "tgt.obj", "-o", out2, *_opts(tiny))
    assert len(list(out2.glob("*.obj"))) == 54 and (out2 / "eyeBlink_L.obj").exists()
    assert read_glb_targets(out2 / "tgt_blendshapes.glb")[2] == list(ARKIT_SHAPE_NAMES)


@pytest.mark.slow
def test_animate_rig_retarget_write_one_file(tiny, tmp_path):
    from nfrtool.exchange.names import ARKIT_NAMES

    # a 60 fps Live Link take of 9 frames: jaw opening
    rows = ["Timecode,BlendShapeCount," + ",".join(ARKIT_NAMES)]
    for i in range(9):
        vals = ["0"] * 52
        vals[ARKIT_NAMES.index("JawOpen")] = f"{i / 8:.3f}"
        rows.append(f"10:00:00:{i:02d}.000,52," + ",".join(vals))
    (tmp_path / "take.csv").write_text("\n".join(rows) + "\n")
    _cli("animate", tiny / "tgt.obj", "--arkit", tmp_path / "take.csv", "-o", tmp_path / "take.glb", *_opts(tiny))
    validate(tmp_path / "take.glb", tmp_path)
    c = read_glb(tmp_path / "take.glb")
    assert c.names == list(ARKIT_SHAPE_NAMES) and c.animation.shape == (9, 52)
    np.testing.assert_allclose(c.times, np.arange(9) / 60.0, atol=1e-6)  # the recording's rate
    np.testing.assert_allclose(c.animation[:, c.names.index("jawOpen")], np.arange(9) / 8, atol=1e-3)
    _cli("animate", tiny / "tgt.obj", "--arkit", tmp_path / "take.csv", "-o", tmp_path / "half.glb", "--every", "2",
         "--names", "ict", *_opts(tiny))
    c = read_glb(tmp_path / "half.glb")
    assert c.names == list(AU_NAMES) and c.animation.shape == (5, 53)
    np.testing.assert_allclose(c.times, np.arange(5) / 30.0, atol=1e-6)
    # rig --set: a posed rig file
    _cli("rig", tiny / "tgt.obj", "--set", "jawOpen=0.8", "--set", "browInnerUp=0.5", "-o", tmp_path / "posed.glb",
         *_opts(tiny))
    c = read_glb(tmp_path / "posed.glb")
    assert c.animation is None and c.weights[c.names.index("jawOpen")] == pytest.approx(0.8)
    assert c.weights[c.names.index("browInnerUp")] == pytest.approx(0.5)
    # retarget: the codes found drive one animated file
    _cli("retarget", tiny / "src", tiny / "tgt.obj", "-o", tmp_path / "ret.glb", "--codes", tmp_path / "codes.csv",
         "--fps", "24", *_opts(tiny))
    c = read_glb(tmp_path / "ret.glb")
    codes, _ = read_weights(tmp_path / "codes.csv")
    assert c.animation.shape == (4, 52) and c.doc["animations"][0]["extras"]["fps"] == 24.0
    np.testing.assert_allclose(c.animation, ict_to_arkit(codes), atol=1e-5)
    # the viewer page of the take
    _cli("view", tmp_path / "take.glb", "-o", tmp_path / "take.html")
    assert (tmp_path / "take.html").stat().st_size > 500_000


def test_encode_names_arkit(tiny, tmp_path):
    _cli("encode", tiny / "src", "-o", tmp_path / "w.csv", "--names", "arkit", *_opts(tiny))
    header = (tmp_path / "w.csv").read_text().splitlines()[0].split(",")
    assert header == ["frame", *ARKIT_SHAPE_NAMES]
    w, frames = read_weights(tmp_path / "w.csv")
    assert w.shape == (4, 53) and frames == [f"f{i}" for i in range(4)]


def test_rig_file_errors(tiny, tmp_path, monkeypatch):
    from click.testing import CliRunner

    from nfrtool.cli import cli

    monkeypatch.setenv("NFRTOOL_BLENDER", str(tmp_path / "no-blender"))
    r = CliRunner().invoke(cli, ["blendshapes", str(tiny / "tgt.obj"), "-o", str(tmp_path / "b"), "--format", "fbx",
                                 *map(str, _opts(tiny))])
    # a missing optional component: exit 3, the install command, nothing written (tests/test_reports.py has more)
    assert r.exit_code == 3 and "apt-get install blender" in r.output and not (tmp_path / "b").exists()
    r = CliRunner().invoke(cli, ["blendshapes", str(tiny / "tgt.obj"), "-o", str(tmp_path / "b"), "--format", "obj"])
    assert r.exit_code == 2
    r = CliRunner().invoke(cli, ["view", str(tiny / "tgt.obj")])
    assert r.exit_code == 2
