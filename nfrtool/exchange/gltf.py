"""glTF 2.0 binary (.glb) export of a face with named morph targets (blendshapes) and animation.

What an animator's tools need from the file (Blender, three.js, Unreal, Babylon, Ready Player Me):

* the mesh with **per-vertex normals** (smooth shading) and the input's **UVs**; a vertex the OBJ
  gives several UVs (a seam) is split: glTF vertices ``0..V-1`` are the input's, in its order, each
  with its first UV, and the seam copies follow (``primitive.extras.nfrtool.splitFrom`` lists the
  input vertex each copy came from);
* **morph targets** with POSITION and NORMAL deltas, named in ``mesh.extras.targetNames`` (what
  three.js, Blender and Babylon read); a target that moves few vertices is stored as a **sparse
  accessor** (only the moved vertices);
* a plain PBR **material** (``pbrMetallicRoughness``), textured with the image the OBJ's ``.mtl``
  names (``map_Kd``, PNG or JPEG) when there is one;
* optionally default morph **weights** (a posed rig) and a morph-weight **animation** (one value per
  target per frame, linear interpolation, times at the recording's frame rate);
* glTF's axes (Y up, the face looking +Z) whatever the input's: the vertices stay in the input's
  coordinates and the root node carries the **rotation** from the input's axes to glTF's (and the
  scale to metres), so a Y-up, +Z-facing input gives the same bytes as before.

The file is written by hand (JSON + one binary chunk) and checked by the Khronos glTF validator
in the tests; :func:`read_glb` reads it back (sparse accessors included) without other libraries.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfrtool.core.fs import atomic_path
from nfrtool.exchange.mesh import Mesh

_FLOAT, _U16, _U32 = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_DTYPE = {_FLOAT: np.float32, _U16: np.uint16, _U32: np.uint32, 5121: np.uint8}


@dataclass(frozen=True)
class GltfParams:
    """Tunables of the glTF export."""

    #: a displacement shorter than this share of the mesh's extent counts as "does not move" (float32 noise)
    still_tol: float = 1e-7
    #: a normal delta shorter than this (unit normals) counts as no change
    normal_tol: float = 1e-5
    #: store a target sparse when it moves fewer than this share of vertices (16 or 14 bytes per
    #: moved vertex against 12 per vertex dense: break-even near 0.8)
    sparse_below: float = 0.6
    #: base colour (linear RGBA) of the material when there is no texture
    base_color: tuple[float, float, float, float] = (0.80, 0.66, 0.58, 1.0)
    roughness: float = 0.65
    metallic: float = 0.0
    #: write morph-target normals (smooth shading that follows the expression)
    target_normals: bool = True


GLTF = GltfParams()


# --------------------------------------------------------------------------- layout


@dataclass
class GltfLayout:
    """How the input mesh becomes glTF vertices.

    src: (V',) indices into the input's vertices (``src[:V] == arange(V)``, then seam copies);
    uv: (V', 2) glTF texture coordinates (origin top-left) or None; faces: (F, 3) into V'.
    """

    src: np.ndarray
    uv: np.ndarray | None
    faces: np.ndarray
    n_input: int

    @property
    def split_from(self) -> np.ndarray:
        return self.src[self.n_input:]



def check_animation(animation, n_targets: int, fps: float) -> np.ndarray:
    """Morph-weight animation (T, n_targets) as float64, checked (T >= 1, fps > 0); ValueError otherwise."""
    a = np.asarray(animation, np.float64)
    if a.ndim != 2 or a.shape[1] != n_targets or len(a) == 0:
        raise ValueError(f"animation {a.shape} does not match {n_targets} targets")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return a


def gltf_layout(mesh: Mesh) -> GltfLayout:
    """Split vertices with several UVs so every glTF vertex has one; input order kept first."""
    V = mesh.n_vertices
    faces = np.asarray(mesh.faces, np.int64)
    if mesh.uv is None or mesh.face_uv is None or len(mesh.uv) == 0:
        return GltfLayout(np.arange(V), None, faces, V)
    T = len(mesh.uv)
    corners, tcs = faces.ravel(), np.asarray(mesh.face_uv, np.int64).ravel()
    uniq, inv = np.unique(corners * T + tcs, return_inverse=True)
    pair_v, pair_t = uniq // T, uniq % T
    _, first_corner = np.unique(corners, return_index=True)  # each used vertex's first corner
    primary = inv[first_corner]
    new = np.empty(len(uniq), np.int64)
    new[primary] = pair_v[primary]
    extra = np.setdiff1d(np.arange(len(uniq)), primary)
    new[extra] = V + np.arange(len(extra))
    src = np.concatenate([np.arange(V), pair_v[extra]])
    uv = np.zeros((len(src), 2))
    uv[new] = mesh.uv[pair_t]
    uv[:, 1] = 1.0 - uv[:, 1]  # OBJ: origin bottom-left; glTF: top-left
    return GltfLayout(src, uv, new[inv].reshape(-1, 3), V)


def gltf_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(…, V, 3) unit area-weighted vertex normals; (0, 0, 1) where a vertex has none."""
    from nfrtool.geometry.mesh import vertex_normals

    n = vertex_normals(vertices, faces)
    bad = np.linalg.norm(n, axis=-1) < 0.5
    n[bad] = (0.0, 0.0, 1.0)
    return n


def find_texture(mesh: Mesh) -> Path | None:
    """The diffuse texture (``map_Kd``) the OBJ's ``.mtl`` names, when it exists; else None."""
    p = mesh.path
    if p is None or Path(p).suffix.lower() != ".obj" or not Path(p).exists():
        return None
    mtls = []
    with open(p, "rb") as fh:
        for line in fh:
            if line.startswith(b"mtllib"):
                mtls += line.decode("utf-8", "replace").split(None, 1)[1:]
    for m in mtls:
        mtl = Path(p).parent / m.strip()
        if not mtl.is_file():
            continue
        for line in mtl.read_text(errors="replace").splitlines():
            toks = line.strip().split()
            if toks and toks[0].lower() == "map_kd" and len(toks) > 1:
                tex = (mtl.parent / toks[-1].replace("\\", "/"))
                if tex.is_file():
                    return tex
    return None


def _image_mime(path: Path) -> str | None:
    head = Path(path).read_bytes()[:4]
    if head.startswith(b"\x89PNG"):
        return "image/png"
    if head.startswith(b"\xff\xd8"):
        return "image/jpeg"
    return None


# --------------------------------------------------------------------------- writer


class _Builder:
    def __init__(self):
        self.blobs: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        v = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        pad = (-len(data)) % 4
        self.blobs.append(data + b"\0" * pad)
        self.size += len(data) + pad
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, acc_type: str, target: int | None = None, minmax: bool = False,
                 ctype: int = _FLOAT) -> int:
        arr = np.ascontiguousarray(arr, _DTYPE[ctype])
        acc = {"bufferView": self.view(arr.tobytes(), target), "componentType": ctype,
               "count": int(len(arr)), "type": acc_type}
        if minmax:
            self._minmax(acc, arr)
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def sparse_vec3(self, dense: np.ndarray, moved: np.ndarray, minmax: bool) -> int:
        """A VEC3 float accessor of ``len(dense)`` zeros with ``dense[moved]`` filled in (sparse)."""
        idx = np.flatnonzero(moved)
        if len(idx) == 0:
            idx = np.array([0])  # glTF wants at least one sparse element
        ctype = _U16 if len(dense) <= 65535 else _U32
        acc = {"componentType": _FLOAT, "count": int(len(dense)), "type": "VEC3",
               "sparse": {"count": int(len(idx)),
                          "indices": {"bufferView": self.view(idx.astype(_DTYPE[ctype]).tobytes()),
                                      "componentType": ctype},
                          "values": {"bufferView": self.view(np.ascontiguousarray(dense[idx], np.float32).tobytes())}}}
        if minmax:
            self._minmax(acc, np.where(moved[:, None], dense, 0.0).astype(np.float32))
        self.accessors.append(acc)
        return len(self.accessors) - 1

    @staticmethod
    def _minmax(acc: dict, arr: np.ndarray) -> None:
        a = arr.reshape(len(arr), -1).astype(np.float32)
        acc["min"] = [float(x) for x in a.min(axis=0)]
        acc["max"] = [float(x) for x in a.max(axis=0)]

    def target_vec3(self, dense: np.ndarray, moved: np.ndarray, sparse_below: float, minmax: bool) -> int:
        if moved.sum() < sparse_below * len(dense):
            return self.sparse_vec3(dense, moved, minmax)
        return self.accessor(np.where(moved[:, None], dense, 0.0), "VEC3", _ARRAY_BUFFER, minmax)


# --------------------------------------------------------------------------- axes


def check_axes(axes) -> np.ndarray | None:
    """``axes`` as a (3, 3) proper rotation (orthonormal, det +1), or None; ValueError otherwise."""
    if axes is None:
        return None
    R = np.asarray(axes, np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise ValueError(f"axes must be a 3x3 rotation, got {R.tolist()}")
    return R


def rotation_quaternion(R: np.ndarray) -> list[float]:
    """The unit quaternion ``[x, y, z, w]`` (glTF's order) of the rotation matrix R (3, 3), w >= 0."""
    R = np.asarray(R, np.float64)
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x, y, z = np.copysign(x, R[2, 1] - R[1, 2]), np.copysign(y, R[0, 2] - R[2, 0]), np.copysign(z, R[1, 0] - R[0, 1])
    if w < 1e-12:  # a half turn: the signs come from the off-diagonal products
        k = int(np.argmax([x * x, y * y, z * z]))
        q = np.array([abs(x), abs(y), abs(z)])
        for j in range(3):
            if j != k:
                q[j] = np.copysign(q[j], R[k, j] + R[j, k])
        x, y, z = q
    q = np.array([x, y, z, w]) / np.linalg.norm([x, y, z, w])
    return [float(c) for c in np.round(q, 12)]


def quaternion_matrix(q) -> np.ndarray:
    """The rotation matrix (3, 3) of a unit quaternion ``[x, y, z, w]``."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def node_matrix(node: dict) -> np.ndarray:
    """A glTF node's local transform (4, 4), column vectors: ``matrix``, or T * R * S."""
    if "matrix" in node:
        return np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # glTF stores column-major
    M = np.eye(4)
    M[:3, :3] = quaternion_matrix(node.get("rotation", [0, 0, 0, 1])) * np.asarray(node.get("scale", [1, 1, 1]))
    M[:3, 3] = node.get("translation", [0, 0, 0])
    return M


def axis_name(v: np.ndarray) -> str:
    """'+x', '-z', ... of an axis-aligned vector (3,) (its largest component)."""
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] > 0 else "-") + "xyz"[k]


def write_glb(path: str | Path, mesh: Mesh, deltas: np.ndarray, names: list[str] | tuple[str, ...], *,
              weights: np.ndarray | None = None, animation: np.ndarray | None = None,
              fps: float = 30.0, texture: str | Path | None | bool = True, unit_m: float | None = None,
              axes: np.ndarray | None = None, params: GltfParams = GLTF) -> Path:
    """Write ``mesh`` (the neutral) with morph targets, atomically; returns ``path``.

    deltas: (S, V, 3) displacements (mesh units) of the S targets named ``names``;
    weights: (S,) default morph weights (a pose; zeros when None);
    animation: (N, S) morph weights per frame, played at ``fps`` (frame i at i / fps seconds);
    texture: True = the image the OBJ's ``.mtl`` names (if any), a path = that PNG/JPEG, False/None = none;
    unit_m: metres per mesh unit (0.01 for cm) written as the node's scale, glTF being in metres;
    axes: (3, 3) rotation taking the input's axes to glTF's (its front to +Z, its up to +Y), written as
    the node's rotation (None or identity: none); the vertices stay in the input's coordinates.
    """
    R = check_axes(axes)
    v = np.asarray(mesh.vertices, np.float64)
    d = np.asarray(deltas, np.float64)
    S = len(names)
    if d.shape != (S, *v.shape):
        raise ValueError(f"deltas {d.shape} / names {S} do not match vertices {v.shape}")
    lay = gltf_layout(mesh)
    extent = float(np.max(np.ptp(v, axis=0))) if len(v) else 1.0
    b = _Builder()
    attrs = {"POSITION": b.accessor(v[lay.src], "VEC3", _ARRAY_BUFFER, minmax=True)}
    n0 = gltf_normals(v, mesh.faces)
    attrs["NORMAL"] = b.accessor(n0[lay.src], "VEC3", _ARRAY_BUFFER)
    if lay.uv is not None:
        attrs["TEXCOORD_0"] = b.accessor(lay.uv, "VEC2", _ARRAY_BUFFER)
    indices = b.accessor(lay.faces.reshape(-1), "SCALAR", _ELEMENT_ARRAY_BUFFER,
                         ctype=_U16 if len(lay.src) <= 65535 else _U32)
    targets = _glb_targets(b, v, d, mesh.faces, n0, lay, extent, params)

    doc: dict = {"asset": {"version": "2.0", "generator": "nfrtool"}, "scene": 0}
    material = _glb_material(b, doc, mesh, texture, lay, params)
    prim = {"attributes": attrs, "indices": indices, "material": 0, "mode": 4, "targets": targets,
            "extras": {"nfrtool": {"inputVertices": lay.n_input, "splitFrom": lay.split_from.tolist()}}}
    w0 = np.zeros(S) if weights is None else np.asarray(weights, np.float64).reshape(S)
    name = Path(path).stem
    doc["meshes"] = [{"name": name, "primitives": [prim], "weights": [float(x) for x in w0],
                      "extras": {"targetNames": list(names)}}]
    node = {"name": name, "mesh": 0}
    if R is not None and not np.allclose(R, np.eye(3)):
        node["rotation"] = rotation_quaternion(R)
        node["extras"] = {"nfrtool": {"inputFront": axis_name(R.T[:, 2]), "inputUp": axis_name(R.T[:, 1])}}
    if unit_m is not None and unit_m != 1.0:
        node["scale"] = [float(unit_m)] * 3
    doc["nodes"] = [node]
    doc["scenes"] = [{"name": name, "nodes": [0]}]
    doc["materials"] = [material]
    if animation is not None:
        doc["animations"] = _glb_animations(b, animation, S, fps)
    doc["accessors"] = b.accessors
    doc["bufferViews"] = b.views
    doc["buffers"] = [{"byteLength": b.size}]
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(_glb_bytes(doc, b"".join(b.blobs)))
    return path


def _glb_targets(b: _Builder, v: np.ndarray, d: np.ndarray, faces: np.ndarray, n0: np.ndarray,
                 lay: GltfLayout, extent: float, params: GltfParams) -> list[dict]:
    """The morph targets' accessors (POSITION, and NORMAL when ``params.target_normals``), one dict a target."""
    targets = []
    for s in range(len(d)):
        ds = d[s][lay.src]
        moved = np.linalg.norm(ds, axis=1) > params.still_tol * extent
        t = {"POSITION": b.target_vec3(ds, moved, params.sparse_below, minmax=True)}
        if params.target_normals:
            dn = (gltf_normals(v + d[s], faces) - n0)[lay.src] if moved.any() else np.zeros_like(ds)
            t["NORMAL"] = b.target_vec3(dn, np.linalg.norm(dn, axis=1) > params.normal_tol, params.sparse_below,
                                        minmax=False)
        targets.append(t)
    return targets


def _glb_material(b: _Builder, doc: dict, mesh: Mesh, texture, lay: GltfLayout, params: GltfParams) -> dict:
    """The face material; with a PNG/JPEG texture (and UVs) its image, sampler and texture go into
    ``doc`` and the image into the buffer (a warning, and a plain material, for other images)."""
    material = {"name": "face", "pbrMetallicRoughness": {"baseColorFactor": list(params.base_color),
                                                          "metallicFactor": params.metallic,
                                                          "roughnessFactor": params.roughness}}
    tex_path = find_texture(mesh) if texture is True else (Path(texture) if texture else None)
    if tex_path is not None and lay.uv is not None:
        mime = _image_mime(tex_path)
        if mime is None:
            from nfrtool.core.progress import warn

            warn(f"{tex_path}: texture is not PNG or JPEG; the glTF gets a plain material")
        else:
            doc["images"] = [{"bufferView": b.view(tex_path.read_bytes()), "mimeType": mime, "name": tex_path.stem}]
            doc["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}]
            doc["textures"] = [{"source": 0, "sampler": 0}]
            material["pbrMetallicRoughness"]["baseColorFactor"] = [1.0, 1.0, 1.0, 1.0]
            material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0}
    return material


def _glb_animations(b: _Builder, animation: np.ndarray, S: int, fps: float) -> list[dict]:
    """The ``animations`` entry: the (N, S) weights, linearly interpolated, frame i at i / fps seconds."""
    a = check_animation(animation, S, fps)
    times = np.arange(len(a), dtype=np.float64) / fps
    tin = b.accessor(times, "SCALAR", minmax=True)
    tout = b.accessor(a.reshape(-1), "SCALAR")
    return [{"name": "performance", "samplers": [{"input": tin, "output": tout, "interpolation": "LINEAR"}],
             "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
             "extras": {"fps": float(fps), "frames": int(len(a))}}]


def _glb_bytes(doc: dict, blob: bytes) -> bytes:
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    blob += b"\0" * ((-len(blob)) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return b"".join([struct.pack("<4sII", b"glTF", 2, total), struct.pack("<I4s", len(js), b"JSON"), js,
                     struct.pack("<I4s", len(blob), b"BIN\0"), blob])


# --------------------------------------------------------------------------- reader


@dataclass
class GlbContents:
    """What :func:`read_glb` returns, in glTF vertex order (V' >= V input vertices).

    vertices (V', 3); faces (F, 3); normals (V', 3) or None; uv (V', 2) (glTF origin) or None;
    deltas / normal_deltas (S, V', 3); names (S,); weights (S,); times (N,) s and
    animation (N, S) or None; n_input: V (rows ``:V`` are the input's vertices in its order);
    matrix (4, 4): the mesh node's transform (glTF's scene frame, metres, column vectors).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    uv: np.ndarray | None
    deltas: np.ndarray
    normal_deltas: np.ndarray | None
    names: list[str]
    weights: np.ndarray
    times: np.ndarray | None = None
    animation: np.ndarray | None = None
    n_input: int = 0
    doc: dict = field(default_factory=dict)
    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))

    def world(self, points: np.ndarray | None = None) -> np.ndarray:
        """``points`` (…, 3) (default the vertices) through the node's transform: where a glTF client
        puts them (metres, Y up, the face looking +Z)."""
        p = self.vertices if points is None else np.asarray(points, np.float64)
        return p @ self.matrix[:3, :3].T + self.matrix[:3, 3]


def _split_glb(raw: bytes, path) -> tuple[dict, bytes]:
    from nfrtool.core.errors import MeshError

    if len(raw) < 20 or raw[:4] != b"glTF":
        raise MeshError("not a binary glTF (.glb) file", path)
    n, kind = struct.unpack_from("<I4s", raw, 12)
    doc = json.loads(raw[20:20 + n])
    blob = b""
    off = 20 + n
    if off + 8 <= len(raw):
        m, kind = struct.unpack_from("<I4s", raw, off)
        blob = raw[off + 8:off + 8 + m]
    return doc, blob


def _accessor(doc: dict, blob: bytes, i: int) -> np.ndarray:
    a = doc["accessors"][i]
    w = _WIDTH[a["type"]]
    count = a["count"]
    out = np.zeros((count, w), _DTYPE[a["componentType"]])
    if "bufferView" in a:
        bv = doc["bufferViews"][a["bufferView"]]
        item = np.dtype(_DTYPE[a["componentType"]]).itemsize * w
        stride = bv.get("byteStride", item)
        start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
        if stride == item:
            out = np.frombuffer(blob, _DTYPE[a["componentType"]], count * w, start).reshape(count, w).copy()
        else:
            for k in range(count):
                out[k] = np.frombuffer(blob, _DTYPE[a["componentType"]], w, start + k * stride)
    if "sparse" in a:
        sp = a["sparse"]
        ib, vb = doc["bufferViews"][sp["indices"]["bufferView"]], doc["bufferViews"][sp["values"]["bufferView"]]
        idx = np.frombuffer(blob, _DTYPE[sp["indices"]["componentType"]], sp["count"],
                            ib.get("byteOffset", 0) + sp["indices"].get("byteOffset", 0))
        vals = np.frombuffer(blob, _DTYPE[a["componentType"]], sp["count"] * w,
                             vb.get("byteOffset", 0) + sp["values"].get("byteOffset", 0)).reshape(-1, w)
        out[idx.astype(np.int64)] = vals
    return out if w > 1 else out[:, 0]


def read_glb(path: str | Path) -> GlbContents:
    """Read the first mesh of a .glb (dense and sparse accessors), its targets and animation."""
    doc, blob = _split_glb(Path(path).read_bytes(), path)
    gm = doc["meshes"][0]
    prim = gm["primitives"][0]
    acc = lambda i: _accessor(doc, blob, i).astype(np.float64)  # noqa: E731
    v = acc(prim["attributes"]["POSITION"])
    at = prim["attributes"]
    faces = acc(prim["indices"]).astype(np.int64).reshape(-1, 3) if "indices" in prim else \
        np.arange(len(v)).reshape(-1, 3)
    targets = prim.get("targets", [])
    deltas = np.stack([acc(t["POSITION"]) for t in targets]) if targets else np.zeros((0, *v.shape))
    nd = np.stack([acc(t["NORMAL"]) for t in targets]) if targets and all("NORMAL" in t for t in targets) else None
    names = list((gm.get("extras") or {}).get("targetNames", []))
    weights = np.asarray(gm.get("weights", [0.0] * len(targets)), np.float64)
    times = anim = None
    for an in doc.get("animations", []):
        for ch in an["channels"]:
            if ch["target"].get("path") == "weights":
                smp = an["samplers"][ch["sampler"]]
                times = acc(smp["input"])
                anim = acc(smp["output"]).reshape(len(times), -1)
                break
    n_input = int(((prim.get("extras") or {}).get("nfrtool") or {}).get("inputVertices", len(v)))
    node = next((n for n in doc.get("nodes", []) if n.get("mesh") == 0), {})
    return GlbContents(v, faces, acc(at["NORMAL"]) if "NORMAL" in at else None,
                       acc(at["TEXCOORD_0"]) if "TEXCOORD_0" in at else None, deltas, nd, names, weights,
                       times, anim, n_input, doc, node_matrix(node))


def read_glb_targets(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(vertices (V, 3), deltas (S, V, 3), names) in the input mesh's vertex order (seam copies dropped)."""
    c = read_glb(path)
    n = c.n_input
    return c.vertices[:n], c.deltas[:, :n], c.names
