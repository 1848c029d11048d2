"""glTF 2.0 binary (.glb) export of a mesh with named morph targets (blendshapes).

Morph target names go in ``mesh.extras.targetNames`` (the convention three.js, Blender and
Babylon read), so they survive loading.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .core.fs import atomic_path
from .io import Mesh


def write_glb(path: str | Path, mesh: Mesh, deltas: np.ndarray, names: list[str]) -> Path:
    """Write ``mesh`` (neutral) with morph targets ``deltas`` (S, V, 3) named ``names``, atomically."""
    import pygltflib as g

    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.uint32)
    d = np.asarray(deltas, np.float32)
    if d.shape[1:] != v.shape or len(names) != len(d):
        raise ValueError(f"deltas {d.shape} / names {len(names)} do not match vertices {v.shape}")
    blobs: list[bytes] = []
    views, accessors = [], []

    def add(arr: np.ndarray, target: int | None, acc_type: str, ctype: int, minmax: bool) -> int:
        offset = sum(len(b) for b in blobs)
        data = arr.tobytes()
        pad = (-len(data)) % 4
        blobs.append(data + b"\0" * pad)
        views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(data), target=target))
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=len(arr), type=acc_type)
        if minmax:
            acc.min = arr.min(axis=0).astype(float).tolist()
            acc.max = arr.max(axis=0).astype(float).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    pos = add(v, g.ARRAY_BUFFER, g.VEC3, g.FLOAT, True)
    idx = add(f.reshape(-1), g.ELEMENT_ARRAY_BUFFER, g.SCALAR, g.UNSIGNED_INT, False)
    targets = [{"POSITION": add(di, g.ARRAY_BUFFER, g.VEC3, g.FLOAT, True)} for di in d]
    prim = g.Primitive(attributes=g.Attributes(POSITION=pos), indices=idx, targets=targets)
    gmesh = g.Mesh(primitives=[prim], weights=[0.0] * len(d), extras={"targetNames": list(names)})
    doc = g.GLTF2(
        asset=g.Asset(generator="nfrtool", version="2.0"),
        scenes=[g.Scene(nodes=[0])], scene=0, nodes=[g.Node(mesh=0, name=Path(path).stem)],
        meshes=[gmesh], accessors=accessors, bufferViews=views,
        buffers=[g.Buffer(byteLength=sum(len(b) for b in blobs))],
    )
    doc.set_binary_blob(b"".join(blobs))
    path = Path(path)
    with atomic_path(path) as tmp:
        doc.save_binary(str(tmp))
    return path


def read_glb_targets(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read back (vertices (V,3), deltas (S,V,3), names) with pygltflib (used by tests and users)."""
    import pygltflib as g

    doc = g.GLTF2().load(str(path))
    blob = doc.binary_blob()

    def arr(i: int) -> np.ndarray:
        a = doc.accessors[i]
        bv = doc.bufferViews[a.bufferView]
        raw = np.frombuffer(blob, np.float32, count=a.count * 3, offset=bv.byteOffset + (a.byteOffset or 0))
        return raw.reshape(a.count, 3)

    prim = doc.meshes[0].primitives[0]
    v = arr(prim.attributes.POSITION)
    d = np.stack([arr(t["POSITION"]) for t in prim.targets]) if prim.targets else np.zeros((0, *v.shape))
    names = list((doc.meshes[0].extras or {}).get("targetNames", []))
    return v, d, names
