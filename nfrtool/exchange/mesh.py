"""Mesh and sequence input/output.

Vertex order is identity: nothing is merged, dropped or reordered on read.
Polygons are fan-triangulated (``[p0, pk, pk+1]``), deterministically.
OBJ texture coordinates and normals are kept per face corner so that a deformed
mesh written back keeps its UV layout. Every write is atomic (temp file + rename).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MeshError, NfrError, UsageError
from nfrtool.core.fs import atomic_path, remove_stale_temps  # noqa: F401  (public re-export)
from nfrtool.core.paths import natural_key

#: suffixes read / written; the readers and writers themselves are in :data:`MESH_READERS` /
#: :data:`MESH_WRITERS` (adding a format = one function + one table entry)
MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")
WRITE_SUFFIXES = (".obj", ".ply")


@dataclass
class Mesh:
    """A triangle mesh as read from disk.

    vertices: (V, 3) float64, file units.  faces: (F, 3) int64.
    uv: (T, 2) float64 or None; face_uv: (F, 3) int64 indices into ``uv`` or None.
    normals: (N, 3) float64 or None; face_normals_idx: (F, 3) int64 or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    normals: np.ndarray | None = None
    face_normals_idx: np.ndarray | None = None
    path: Path | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def with_vertices(self, vertices: np.ndarray) -> Mesh:
        """Same topology and UVs, new positions (V, 3). Stored normals are dropped (they would be stale)."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape != self.vertices.shape:
            raise ValueError(f"with_vertices: shape {v.shape} != {self.vertices.shape}")
        return replace(self, vertices=v, normals=None, face_normals_idx=None)


# --------------------------------------------------------------------------- atomic writes
# (their home is nfrtool.core.fs; re-exported here for the public ``nfrtool.io`` API)


# --------------------------------------------------------------------------- reading

def _fan(poly: list[int]) -> list[tuple[int, int, int]]:
    return [(poly[0], poly[k], poly[k + 1]) for k in range(1, len(poly) - 1)]


def _read_obj(path: Path, vertices_only: bool = False) -> Mesh:
    text = _obj_decode(path)
    vlines, vtlines, vnlines, flines = _obj_split_lines(text, vertices_only)
    if not vlines:
        raise MeshError("no vertices (empty or not an OBJ file)", path)
    vertices = _obj_rows(vlines, 3, "vertex", path)
    uv = _obj_rows(vtlines, 2, "texture coordinate", path) if vtlines else None
    normals = _obj_rows(vnlines, 3, "normal", path) if vnlines else None
    if vertices_only:
        return Mesh(vertices, np.zeros((0, 3), np.int64), path=path)
    nv, nt, nn = len(vertices), 0 if uv is None else len(uv), 0 if normals is None else len(normals)
    fast_faces = _fast_faces(flines, nv)
    if fast_faces is not None:  # plain triangles "f a b c": no per-triangle Python loop
        return Mesh(vertices, fast_faces, path=path)
    fv, ft, fn, has_t, has_n = _obj_faces(flines, (nv, nt, nn), path)
    faces = np.array(fv, dtype=np.int64).reshape(-1, 3)
    face_uv = np.array(ft, dtype=np.int64).reshape(-1, 3) if (has_t and uv is not None and ft) else None
    face_n = np.array(fn, dtype=np.int64).reshape(-1, 3) if (has_n and normals is not None and fn) else None
    return Mesh(vertices, faces, uv if face_uv is not None else None, face_uv,
                normals if face_n is not None else None, face_n, path=path)


def _obj_decode(path: Path) -> str:
    """The OBJ file's text (UTF-8, else Latin-1); MeshError when it holds binary data (NUL bytes)."""
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        try:
            text = path.read_bytes().decode("latin-1")
            if "\x00" in text:
                raise UnicodeDecodeError("x", b"", 0, 1, "nul")
        except UnicodeDecodeError:
            raise MeshError("not a text OBJ file (binary data)", path) from None
    if "\x00" in text:
        raise MeshError("not a text OBJ file (binary data)", path)
    return text


def _obj_split_lines(text: str, vertices_only: bool
                     ) -> tuple[list[str], list[str], list[str], list[tuple[int, str]]]:
    """The bodies of the ``v``, ``vt`` and ``vn`` lines, and (line number, body) of the ``f`` lines."""
    vlines: list[str] = []
    vtlines: list[str] = []
    vnlines: list[str] = []
    flines: list[tuple[int, str]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.startswith("v "):
            vlines.append(line[2:])
        elif line.startswith("vt "):
            vtlines.append(line[3:])
        elif line.startswith("vn "):
            vnlines.append(line[3:])
        elif line.startswith("f ") and not vertices_only:
            flines.append((lineno, line[2:]))
    return vlines, vtlines, vnlines, flines


def _obj_parse_rows(rows: list[str], width: int, what: str, path: Path) -> np.ndarray:
    """Rows of at least ``width`` numbers, one by one; MeshError naming the first malformed row."""
    out = np.empty((len(rows), width))
    try:
        for i, r in enumerate(rows):
            parts = r.split()
            if len(parts) < width:
                raise ValueError
            out[i] = [float(p) for p in parts[:width]]
    except ValueError:
        raise MeshError(f"{what} {i + 1} is malformed ({r.strip()[:40]!r}; truncated file?)", path) from None
    return out


def _obj_rows(lines: list[str], width: int, what: str, path: Path) -> np.ndarray:
    """(len(lines), width) float64 rows: the fast parse, else the row-by-row one."""
    fast = _fast_rows(lines, width)
    return fast if fast is not None else _obj_parse_rows(lines, width, what, path)


def _obj_index(tok: str, n: int, lineno: int, path: Path) -> int:
    """A 1-based (or negative, relative) OBJ index as a 0-based one; MeshError when out of range."""
    k = int(tok)
    k = k - 1 if k > 0 else n + k
    if not 0 <= k < n:
        raise MeshError(f"line {lineno}: face index {tok} out of range (1..{n})", path)
    return k


def _obj_face(lineno: int, body: str, counts: tuple[int, int, int], path: Path
              ) -> tuple[list[int], list[int], list[int]]:
    """One face line's vertex, texture-coordinate and normal indices (0-based)."""
    nv, nt, nn = counts
    toks = body.split()
    if len(toks) < 3:
        raise MeshError(f"line {lineno}: face with {len(toks)} vertices (truncated file?)", path)
    pv, pt, pn = [], [], []
    try:
        for tok in toks:
            parts = tok.split("/")
            pv.append(_obj_index(parts[0], nv, lineno, path))
            if len(parts) > 1 and parts[1]:
                pt.append(_obj_index(parts[1], nt, lineno, path))
            if len(parts) > 2 and parts[2]:
                pn.append(_obj_index(parts[2], nn, lineno, path))
    except ValueError:
        raise MeshError(f"line {lineno}: malformed face {body.strip()[:40]!r}", path) from None
    return pv, pt, pn


def _obj_faces(flines: list[tuple[int, str]], counts: tuple[int, int, int], path: Path):
    """Fan-triangulated (vertex, uv, normal) corner triples of the face lines, and whether every face
    had uv / normal indices: ``(fv, ft, fn, has_t, has_n)``."""
    fv: list[tuple[int, int, int]] = []
    ft: list[tuple[int, int, int]] = []
    fn: list[tuple[int, int, int]] = []
    has_t = has_n = True
    for lineno, body in flines:
        pv, pt, pn = _obj_face(lineno, body, counts, path)
        fv.extend(_fan(pv))
        if len(pt) == len(pv):
            ft.extend(_fan(pt))
        else:
            has_t = False
        if len(pn) == len(pv):
            fn.extend(_fan(pn))
        else:
            has_n = False
    return fv, ft, fn, has_t, has_n


def _fast_rows(lines: list[str], width: int, dtype=np.float64) -> np.ndarray | None:
    """Rows of exactly ``width`` numbers parsed in one go; None when a row differs (then parse slowly)."""
    if not lines:
        return np.zeros((0, width), dtype)
    if any(n != width for n in map(len, map(str.split, lines))):
        return None
    try:
        return np.array(" ".join(lines).split(), dtype=dtype).reshape(len(lines), width)
    except ValueError:
        return None


def _fast_faces(flines: list[tuple[int, str]], nv: int) -> np.ndarray | None:
    """(F, 3) int64 faces when every face line is a plain in-range triangle ``f a b c``; else None."""
    bodies = [b for _, b in flines]
    if any("/" in b for b in bodies):
        return None
    flat = _fast_rows(bodies, 3, np.int64)
    if flat is None:
        return None
    f = np.where(flat > 0, flat - 1, nv + flat)
    if f.size and (f.min() < 0 or f.max() >= nv or np.any(flat == 0)):
        return None
    return f


def _read_trimesh(path: Path) -> Mesh:
    import trimesh

    try:
        # PLY: never split vertices at UV seams (fix_texture) — vertex order is the user's
        extra = {"fix_texture": False} if path.suffix.lower() == ".ply" else {}
        tm = trimesh.load(str(path), process=False, force="mesh", skip_materials=True, **extra)
    except Exception as exc:  # trimesh raises many types on garbage
        msg = str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__
        raise MeshError(f"cannot parse {path.suffix[1:].upper()} file ({msg})", path) from None
    vertices = np.asarray(getattr(tm, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(tm, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise MeshError("no vertices (empty or unreadable file)", path)
    corner = _ply_corner_uvs(tm, len(faces)) if path.suffix.lower() == ".ply" else None
    if corner is not None:  # per-face texcoord lists (seams): one UV per triangle corner
        return Mesh(vertices, faces, corner, np.arange(3 * len(faces), dtype=np.int64).reshape(-1, 3), path=path)
    uv = None
    vis = getattr(tm, "visual", None)
    if vis is not None and getattr(vis, "uv", None) is not None and len(vis.uv) == len(vertices):
        uv = np.asarray(vis.uv, dtype=np.float64)
    return Mesh(vertices, faces, uv, faces.copy() if uv is not None else None, path=path)


def _ply_corner_uvs(tm, n_faces: int) -> np.ndarray | None:
    """(3F, 2) per-corner UVs from a PLY's ``texcoord`` face lists (all triangles), else None."""
    try:
        tc = tm.metadata["_ply_raw"]["face"]["data"]["texcoord"]
        tc = np.asarray(tc["f1"] if getattr(tc, "dtype", None) is not None and tc.dtype.names else tc.tolist(),
                        dtype=np.float64)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError):
        return None
    if tc.shape != (n_faces, 6) or not np.all(np.isfinite(tc)):
        return None
    return tc.reshape(-1, 2)


def read_mesh(path: str | Path, check: bool = True) -> Mesh:
    """Read an OBJ, PLY (ASCII/binary), OFF or STL file.

    Raises :class:`MeshError` (one line, naming the file) when the file is missing, empty,
    truncated, has out-of-range indices, non-finite coordinates, or no usable triangles.
    With ``check`` the mesh also goes through :func:`nfrtool.geometry.validate_mesh`.
    """
    path = Path(path)
    if not path.exists():
        raise MeshError("no such file", path)
    if path.is_dir():
        raise MeshError("is a folder, not a mesh file", path)
    if path.stat().st_size == 0:
        raise MeshError("empty file", path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshError(f"unsupported mesh format {suffix!r} (use {', '.join(MESH_SUFFIXES)})", path)
    mesh = MESH_READERS[suffix](path)
    if check:
        from nfrtool.geometry.mesh import validate_mesh

        report = validate_mesh(mesh.vertices, mesh.faces, path=path)
        mesh.meta["validation"] = report
    return mesh


def read_blendshape_set(path: str | Path, n_vertices: int) -> dict[str, np.ndarray]:
    """Named target shapes (name -> (V, 3)) from a folder or a zip of ``<name>.obj``/``.ply``...
    (one per shape; ``neutral`` skipped). Every target must have ``n_vertices`` vertices (the
    neutral's); :class:`MeshError` naming the file otherwise, or when there is none."""
    import tempfile
    import zipfile

    path = Path(path)
    if not path.exists():
        raise MeshError("no such blendshape folder or zip", path)
    out: dict[str, np.ndarray] = {}

    def take(name: str, p: Path, shown: str) -> None:
        if Path(name).stem.lower() == "neutral" or Path(name).suffix.lower() not in MESH_SUFFIXES:
            return
        v = read_mesh(p, check=False).vertices
        if v.shape != (n_vertices, 3):
            raise MeshError(f"target {Path(name).stem} has {len(v)} vertices, the neutral {n_vertices}", shown)
        out[Path(name).stem] = v

    if path.is_dir():
        for p in sorted(path.iterdir(), key=natural_key):
            take(p.name, p, str(p))
    elif zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z, tempfile.TemporaryDirectory() as tmp:
            for n in sorted(z.namelist(), key=natural_key):
                if n.endswith("/"):
                    continue
                p = Path(tmp) / Path(n).name
                p.write_bytes(z.read(n))
                take(n, p, f"{path}:{n}")
    else:
        raise MeshError("not a folder or zip of blendshape targets", path)
    if not out:
        raise MeshError("no blendshape targets found", path)
    return out


def read_target_deltas(path: str | Path, neutral: np.ndarray) -> dict[str, np.ndarray]:
    """An artist's blendshape targets as displacements {name: (V, 3)} from the rest ``neutral`` (V, 3):
    a folder or zip of target meshes (:func:`read_blendshape_set`) or an ``.npz`` with ``names`` (S,)
    and ``deltas`` (S, V, 3) (already displacements). :class:`MeshError` naming the file otherwise."""
    nv = np.asarray(neutral, np.float64)
    path = Path(path)
    if path.suffix.lower() != ".npz":
        return {k: v - nv for k, v in read_blendshape_set(path, len(nv)).items()}
    try:
        with np.load(path, allow_pickle=False) as z:
            names, deltas = [str(n) for n in z["names"]], np.asarray(z["deltas"], np.float64)
    except (OSError, KeyError, ValueError) as err:
        raise MeshError(f"not an npz of blendshape deltas with 'names' and 'deltas' ({err})", path) from err
    if deltas.shape != (len(names), len(nv), 3):
        raise MeshError(f"deltas have shape {deltas.shape}, expected ({len(names)}, {len(nv)}, 3)", path)
    return dict(zip(names, deltas))


#: largest share of non-manifold edges (shared by 3+ triangles) a mesh may have and still count as a surface
MAX_NON_MANIFOLD = 0.05


def check_surface(mesh: Mesh, max_non_manifold: float = MAX_NON_MANIFOLD) -> Mesh:
    """Raise :class:`MeshError` unless ``mesh`` is (mostly) a 2-manifold surface; returns it.

    Commands that need a surface (Laplacian operators, standardization, augmentation) call
    this; a few non-manifold edges, as scans have, pass. Reading alone (``check``, ``render``) does not.
    """
    from nfrtool.geometry.mesh import edges_with_counts

    if mesh.n_faces == 0:
        raise MeshError("no faces (a point cloud, not a mesh)", mesh.path)
    _, counts = edges_with_counts(np.asarray(mesh.faces))
    bad = int(np.sum(counts > 2))
    if bad > max_non_manifold * len(counts):
        raise MeshError(f"not a surface: {bad} of {len(counts)} edges are shared by 3 or more triangles "
                        f"(non-manifold); repair the mesh first", mesh.path)
    return mesh


def read_vertices(path: str | Path) -> np.ndarray:
    """Only the (V, 3) float64 vertex positions of a mesh file (fast path for rigs)."""
    path = Path(path)
    if not path.exists():
        raise MeshError("no such file", path)
    if path.suffix.lower() == ".obj":
        return _read_obj(path, vertices_only=True).vertices
    return read_mesh(path, check=False).vertices


# --------------------------------------------------------------------------- writing

def _fmt_rows(prefix: str, arr: np.ndarray, fmt: str) -> str:
    if len(arr) == 0:
        return ""
    line = prefix + " " + " ".join([fmt] * arr.shape[1]) + "\n"
    return (line * len(arr)) % tuple(np.asarray(arr).ravel().tolist())  # one formatting call, no row loop


#: formatted OBJ face blocks by topology: a sequence writes the same faces (and UVs) every frame
_FACE_TEXT: dict[bytes, str] = {}


def _obj_face_text(mesh: Mesh) -> str:
    import hashlib

    f1 = np.ascontiguousarray(mesh.faces, dtype=np.int64) + 1
    t1 = None
    if mesh.uv is not None and mesh.face_uv is not None:
        t1 = np.ascontiguousarray(mesh.face_uv, dtype=np.int64) + 1
    h = hashlib.blake2b(f1.tobytes(), digest_size=16)
    h.update(b"|" if t1 is None else t1.tobytes())
    key = h.digest() + len(f1).to_bytes(8, "little")
    text = _FACE_TEXT.get(key)
    if text is None:
        if t1 is not None:
            stacked = np.stack([f1, t1], axis=2).reshape(-1).tolist()
            text = ("f %d/%d %d/%d %d/%d\n" * len(f1)) % tuple(stacked)
        elif len(f1):
            text = _fmt_rows("f", f1, "%d")
        else:
            text = ""
        if len(_FACE_TEXT) >= 8:
            _FACE_TEXT.pop(next(iter(_FACE_TEXT)))
        _FACE_TEXT[key] = text
    return text


def _write_obj(path: Path, mesh: Mesh) -> None:
    parts = ["# written by nfrtool\n", _fmt_rows("v", mesh.vertices, "%.8g")]
    if mesh.uv is not None and mesh.face_uv is not None:
        parts.append(_fmt_rows("vt", mesh.uv, "%.8g"))
    parts.append(_obj_face_text(mesh))
    with open(path, "w") as fh:
        fh.write("".join(parts))


def _ply_uv_layout(mesh: Mesh) -> tuple[str, np.ndarray | None]:
    """How a PLY keeps the mesh's UVs: ``("vertex", (V, 2))`` when every vertex has one UV,
    ``("face", (F, 6))`` per-corner ``texcoord`` lists when some vertex has several (seams),
    ``("none", None)`` without UVs."""
    if mesh.uv is None or mesh.face_uv is None:
        return "none", None
    uv = np.asarray(mesh.uv, np.float64)
    fuv = np.asarray(mesh.face_uv, np.int64)
    f = np.asarray(mesh.faces, np.int64)
    per_vertex = np.full((mesh.n_vertices, 2), np.nan)
    per_vertex[f.ravel()] = uv[fuv.ravel()]
    if np.allclose(per_vertex[f.ravel()], uv[fuv.ravel()]) and not np.isnan(per_vertex[f.ravel()]).any():
        return "vertex", np.nan_to_num(per_vertex)
    return "face", uv[fuv].reshape(len(f), 6)


def _write_ply(path: Path, mesh: Mesh) -> None:
    """Binary little-endian PLY; UVs as per-vertex ``s``/``t`` (no seams) or per-face ``texcoord``
    lists (MeshLab / Blender convention, when a vertex has several UVs)."""
    v = np.asarray(mesh.vertices, dtype="<f4")
    f = np.asarray(mesh.faces)
    layout, uv = _ply_uv_layout(mesh)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by nfrtool\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        + ("property float s\nproperty float t\n" if layout == "vertex" else "")
        + f"element face {len(f)}\nproperty list uchar int vertex_indices\n"
        + ("property list uchar float texcoord\n" if layout == "face" else "")
        + "end_header\n"
    )
    vrec = np.zeros(len(v), dtype=[("p", "<f4", (3,))] + ([("uv", "<f4", (2,))] if layout == "vertex" else []))
    vrec["p"] = v
    if layout == "vertex":
        vrec["uv"] = uv
    frec = np.zeros(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))]
                    + ([("m", "u1"), ("tc", "<f4", (6,))] if layout == "face" else []))
    frec["n"] = 3
    frec["idx"] = f
    if layout == "face":
        frec["m"] = 6
        frec["tc"] = uv
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vrec.tobytes())
        fh.write(frec.tobytes())


#: mesh readers by suffix: ``reader(path) -> Mesh`` (vertex order kept, polygons fan-triangulated)
MESH_READERS = {".obj": _read_obj, ".ply": _read_trimesh, ".off": _read_trimesh, ".stl": _read_trimesh}
#: mesh writers by suffix: ``writer(tmp_path, mesh)`` (called inside :func:`atomic_path`)
MESH_WRITERS = {".obj": _write_obj, ".ply": _write_ply}
assert tuple(MESH_READERS) == MESH_SUFFIXES and tuple(MESH_WRITERS) == WRITE_SUFFIXES


def write_mesh(path: str | Path, mesh: Mesh | None = None, *, vertices: np.ndarray | None = None,
               faces: np.ndarray | None = None) -> Path:
    """Write OBJ or binary PLY by suffix (both keep UVs), atomically. Returns the path."""
    path = Path(path)
    if mesh is None:
        if vertices is None or faces is None:
            raise ValueError("write_mesh needs a Mesh or vertices and faces")
        mesh = Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    suffix = path.suffix.lower()
    if suffix not in WRITE_SUFFIXES:
        raise UsageError(f"{path}: cannot write {suffix!r} meshes (use .obj or .ply)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise NfrError("refusing to write non-finite vertex coordinates", path)
    with atomic_path(path) as tmp:
        MESH_WRITERS[suffix](tmp, mesh)
    return path
