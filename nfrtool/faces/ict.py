"""ICT FaceKit: the linear face model NFR's synthetic data comes from.

The model (ICT-FaceKit ``FaceXModel/``)::

    mesh = neutral + sum_k w_id[k] * (identityK - neutral) + sum_j w_ex[j] * (expressionJ - neutral)

with 100 PCA identity modes (``identity000..099.obj``) and the 53 expression shapes
named in ``vertex_indices.json`` (same order as :data:`nfrtool.aus.AU_NAMES`).
Coordinates are centimetres. All shapes share the neutral's topology (26,719 vertices,
quads, fan-triangulated exactly as :func:`nfrtool.io.read_mesh` does).

Parsing the 154 OBJ files takes ~20 s; the arrays are cached as ``.npy`` files under
``<cache>/ict/<key>/`` (``<cache>`` = ``cache_dir`` or ``$NFRTOOL_CACHE`` or
``~/.cache/nfrtool``), keyed by the files' names, sizes and mtimes, so later loads take
well under a second.

Templates (:func:`make_template`) are vertex subsets of the full rig, so that the rig
stays exactly linear on them:

* ``full``: everything (26,719 vertices, 52,220 triangles, eyeballs, teeth, ...);
* ``high``: the Face and Head-and-Neck regions only (vertices 0..11247) and the faces
  entirely inside them: the interior parts are dropped and eyes and mouth are open holes;
* ``low``: ``high`` decimated with fast-simplification to about 3,700 vertices / 7,000
  triangles (the paper's template has 3,694 / 7,007). Every output vertex is one surviving
  original vertex (not a quadric-optimal position), the border is preserved, and faces
  that would be degenerate or flipped at the original positions are repaired.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MeshError, NfrError, UsageError
from nfrtool.core.fs import atomic_dir, save_npz, write_json
from nfrtool.core.paths import cache_root, find_facekit
from nfrtool.core.progress import debug, info, progress_bar
from nfrtool.exchange.mesh import Mesh, read_mesh, read_vertices, write_mesh
from nfrtool.exchange.names import AU_NAMES, N_AU
from nfrtool.geometry.remesh import decimate_keep_ids, improve_slivers, normal_agreement, repair_flips

#: Vertex ranges ``name -> (start, stop)`` (stop exclusive) of the ICT FaceKit README's
#: "Face Model Topology" table (whose ranges are written inclusive, ``[0:9408]``).
REGIONS: dict[str, tuple[int, int]] = {
    "face": (0, 9409),
    "head_and_neck": (9409, 11248),
    "mouth_socket": (11248, 13294),
    "eye_socket_left": (13294, 13678),
    "eye_socket_right": (13678, 14062),
    "gums_and_tongue": (14062, 17039),
    "teeth": (17039, 21451),
    "eyeball_left": (21451, 23021),
    "eyeball_right": (23021, 24591),
    "lacrimal_fluid_left": (24591, 24795),
    "lacrimal_fluid_right": (24795, 24999),
    "eye_blend_left": (24999, 25023),
    "eye_blend_right": (25023, 25047),
    "eye_occlusion_left": (25047, 25199),
    "eye_occlusion_right": (25199, 25351),
    "eyelashes_left": (25351, 26035),
    "eyelashes_right": (26035, 26719),
}
#: Number of identity (PCA) modes.
N_IDENTITY = 100

#: Multi-PIE 68-point landmark vertex indices (0-based) from the ICT FaceKit README
#: (equal to ``idx_to_landmark_verts`` in ``vertex_indices.json``). All lie in the Face region.
LANDMARKS_68: tuple[int, ...] = (
    1225, 1888, 1052, 367, 1719, 1722, 2199, 1447, 966, 3661, 4390, 3927, 3924, 2608, 3272,
    4088, 3443, 268, 493, 1914, 2044, 1401, 3615, 4240, 4114, 2734, 2509, 978, 4527, 4942,
    4857, 1140, 2075, 1147, 4269, 3360, 1507, 1542, 1537, 1528, 1518, 1511, 3742, 3751, 3756,
    3721, 3725, 3732, 5708, 5695, 2081, 0, 4275, 6200, 6213, 6346, 6461, 5518, 5957, 5841,
    5702, 5711, 5533, 6216, 6207, 6470, 5517, 5966,
)

TEMPLATES = ("full", "high", "low")
#: Target size of the ``low`` template (the paper's: 3,694 vertices, 7,007 triangles).
LOW_TARGET_FACES = 7100

_CACHE_VERSION = 1
_TEMPLATE_VERSION = 1


# --------------------------------------------------------------------------- locating files

def _ict_cache(cache_dir: str | Path | None) -> Path:
    return (Path(cache_dir) if cache_dir is not None else cache_root()) / "ict"


def _expression_names(model: Path) -> list[str]:
    jpath = model / "vertex_indices.json"
    try:
        names = json.loads(jpath.read_text())["expressions"]
    except (ValueError, KeyError, TypeError) as exc:
        raise NfrError(f"cannot read the 'expressions' list ({exc})", jpath) from None
    if list(names) != list(AU_NAMES):
        raise NfrError(f"expression names differ from nfrtool's 53 ICT names "
                       f"({len(names)} names, first mismatch: "
                       f"{next((a for a, b in zip(names, AU_NAMES) if a != b), '?')!r})", jpath)
    return list(names)


def _source_files(model: Path) -> list[Path]:
    names = _expression_names(model)
    files = [model / "generic_neutral_mesh.obj"]
    files += [model / f"identity{k:03d}.obj" for k in range(N_IDENTITY)]
    files += [model / f"{n}.obj" for n in names]
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise NfrError(f"{len(missing)} model file(s) missing (first: {missing[0].name})", model)
    return files


def _cache_key(model: Path, files: list[Path]) -> str:
    h = hashlib.sha1(f"ict-v{_CACHE_VERSION}".encode())
    for f in files + [model / "vertex_indices.json"]:
        st = f.stat()
        h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------- the rig

@dataclass
class ICTRig:
    """The ICT linear model on the full mesh or on a template's vertex subset.

    neutral (V, 3), identity (100, V, 3), expression (53, V, 3): float64 modes
    (shape − neutral). faces (F, 3) int64. uv (T, 2) / face_uv (F, 3) for export (may be
    None). vertex_ids: indices into the full rig (None for the full rig itself).
    """

    neutral: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    names: tuple[str, ...] = AU_NAMES
    vertex_ids: np.ndarray | None = None
    template: str = "full"
    key: str = ""
    source: Path | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @staticmethod
    def _weights(w, k: int, what: str) -> np.ndarray | None:
        if w is None:
            return None
        a = np.asarray(w, dtype=np.float64)
        if a.ndim not in (1, 2) or a.shape[-1] != k:
            raise UsageError(f"{what} weights must have shape ({k},) or (B, {k}), got {a.shape}")
        return a

    def evaluate(self, identity_weights=None, expression_weights=None) -> np.ndarray:
        """Vertex positions (V, 3), or (B, V, 3) when either weight array is (B, K).

        ``identity_weights`` (100,) / (B, 100), ``expression_weights`` (53,) / (B, 53); None
        means all zero. A single vector is broadcast against a batch.
        """
        wi = self._weights(identity_weights, self.identity.shape[0], "identity")
        we = self._weights(expression_weights, self.expression.shape[0], "expression")
        batched = (wi is not None and wi.ndim == 2) or (we is not None and we.ndim == 2)
        V = self.n_vertices
        if batched:
            b = {x.shape[0] for x in (wi, we) if x is not None and x.ndim == 2}
            if len(b) > 1:
                raise UsageError(f"identity and expression batches differ in size ({sorted(b)})")
            B = b.pop()
            out = np.broadcast_to(self.neutral.reshape(1, -1), (B, 3 * V)).copy()
        else:
            out = self.neutral.reshape(-1).copy()
        for w, modes in ((wi, self.identity), (we, self.expression)):
            if w is not None:
                out += w @ modes.reshape(modes.shape[0], -1)
        return out.reshape(-1, V, 3) if batched else out.reshape(V, 3)

    def restrict(self, template: Template) -> ICTRig:
        """This rig on a template's vertices (modes sliced; faces/UVs from the template)."""
        if self.vertex_ids is not None:
            raise UsageError("restrict() needs the full rig (this one is already restricted)")
        ids = np.asarray(template.vertex_ids, dtype=np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= self.n_vertices):
            raise UsageError(f"template {template.name!r} indexes vertices outside the rig")
        return replace(
            self, neutral=self.neutral[ids], identity=np.ascontiguousarray(self.identity[:, ids]),
            expression=np.ascontiguousarray(self.expression[:, ids]), faces=template.faces.copy(),
            uv=self.uv if template.face_uv is not None else None, face_uv=template.face_uv,
            vertex_ids=ids.copy(), template=template.name)

    def mesh(self, vertices: np.ndarray | None = None) -> Mesh:
        """A :class:`Mesh` with this rig's topology and UVs (positions default to the neutral)."""
        v = self.neutral if vertices is None else np.asarray(vertices, dtype=np.float64)
        if v.shape != self.neutral.shape:
            raise UsageError(f"vertices {v.shape} do not match the rig ({self.neutral.shape})")
        return Mesh(v.copy(), self.faces.copy(), self.uv, self.face_uv,
                    meta={"template": self.template})


def _parse_model(model: Path, files: list[Path], progress: bool) -> dict[str, np.ndarray]:
    base = read_mesh(files[0], check=False)
    V = base.n_vertices
    neutral = base.vertices
    modes = np.empty((len(files) - 1, V, 3))
    for i, f in enumerate(progress_bar(files[1:], desc="parsing ICT FaceKit", disable=not progress)):
        v = read_vertices(f)
        if v.shape != (V, 3):
            raise MeshError(f"{len(v)} vertices, the neutral has {V}", f)
        np.subtract(v, neutral, out=modes[i])
    out = {"neutral": neutral, "identity": modes[:N_IDENTITY], "expression": modes[N_IDENTITY:],
           "faces": base.faces}
    if base.uv is not None and base.face_uv is not None:
        out["uv"] = base.uv
        out["face_uv"] = base.face_uv
    return out


_ARRAYS = ("neutral", "identity", "expression", "faces", "uv", "face_uv")


def _write_cache_dir(dest: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write arrays as .npy into ``dest`` atomically (temp folder + rename; a concurrent writer's copy wins)."""
    with atomic_dir(dest) as tmp:
        for k, a in arrays.items():
            np.save(tmp / f"{k}.npy", a)
        write_json(tmp / "meta.json", meta, indent=1)


def load_rig(facekit: str | Path, cache_dir: str | Path | None | bool = None, progress: bool = True) -> ICTRig:
    """Load the ICT FaceKit linear model (full mesh).

    ``facekit``: the ICT-FaceKit repository root or its ``FaceXModel/`` folder.
    ``cache_dir``: cache root (``<cache_dir>/ict/<key>/``); None = ``$NFRTOOL_CACHE`` or
    ``~/.cache/nfrtool``; False = no cache (always parse).
    """
    model = find_facekit(facekit)
    files = _source_files(model)
    key = _cache_key(model, files)
    cdir = None if cache_dir is False else _ict_cache(None if cache_dir is True else cache_dir) / key
    arrays = None
    if cdir is not None and (cdir / "meta.json").is_file():
        try:
            arrays = {k: np.load(cdir / f"{k}.npy") for k in _ARRAYS if (cdir / f"{k}.npy").is_file()}
            if arrays["neutral"].shape[0] != arrays["identity"].shape[1]:
                raise ValueError("inconsistent cache")
            debug(f"ICT rig from cache {cdir}")
        except (OSError, ValueError, KeyError) as exc:
            debug(f"ignoring broken ICT cache {cdir}: {exc}")
            arrays = None
    if arrays is None:
        info(f"parsing ICT FaceKit at {model} (once; cached afterwards)" if cdir is not None
             else f"parsing ICT FaceKit at {model}")
        arrays = _parse_model(model, files, progress)
        if cdir is not None:
            try:
                _write_cache_dir(cdir, arrays, {"version": _CACHE_VERSION, "model": str(model),
                                                "files": len(files), "key": key})
            except OSError as exc:
                info(f"warning: cannot write ICT cache {cdir} ({exc})")
    return ICTRig(
        neutral=np.asarray(arrays["neutral"], np.float64), identity=np.asarray(arrays["identity"], np.float64),
        expression=np.asarray(arrays["expression"], np.float64), faces=np.asarray(arrays["faces"], np.int64),
        uv=arrays.get("uv"), face_uv=arrays.get("face_uv"), names=tuple(_expression_names(model)),
        key=key, source=model)


# --------------------------------------------------------------------------- templates

@dataclass
class Template:
    """A vertex subset of the full ICT mesh with its own triangulation.

    vertex_ids (V',) int64 into the full rig; faces (F', 3) int64 in template indexing;
    face_uv (F', 3) into the full rig's ``uv`` (None when unknown).
    """

    name: str
    vertex_ids: np.ndarray
    faces: np.ndarray
    face_uv: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertex_ids))

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))


def _subset_template(name: str, faces: np.ndarray, face_uv: np.ndarray | None, keep_face: np.ndarray) -> Template:
    f = faces[keep_face]
    ids = np.unique(f)
    remap = np.full(int(faces.max()) + 1, -1, np.int64)
    remap[ids] = np.arange(len(ids))
    return Template(name, ids.astype(np.int64), remap[f], None if face_uv is None else face_uv[keep_face])


def _high_template(rig: ICTRig) -> Template:
    stop = REGIONS["head_and_neck"][1]
    keep = np.all(rig.faces < stop, axis=1)
    return _subset_template("high", rig.faces, rig.face_uv, keep)


def _corner_uvs(rig: ICTRig, high: Template, faces_local: np.ndarray) -> np.ndarray | None:
    """UV index per corner of new faces: among each vertex's UV indices, the one nearest the face's."""
    if rig.uv is None or rig.face_uv is None:
        return None
    hv = high.faces.reshape(-1)
    ht = high.face_uv.reshape(-1)
    order = np.lexsort((ht, hv))
    hv, ht = hv[order], ht[order]
    pairs = np.unique(np.stack([hv, ht], 1), axis=0)
    starts = np.searchsorted(pairs[:, 0], np.arange(high.n_vertices))
    ends = np.searchsorted(pairs[:, 0], np.arange(high.n_vertices), side="right")
    uv = rig.uv
    out = np.empty_like(faces_local)
    for fi, tri in enumerate(faces_local):
        cands = [pairs[starts[v]:ends[v], 1] for v in tri]
        if any(len(c) > 1 for c in cands):
            # pick the combination of candidates with the smallest UV triangle perimeter
            best, best_d = None, np.inf
            for a in cands[0]:
                for b in cands[1]:
                    for c in cands[2]:
                        d = (np.linalg.norm(uv[a] - uv[b]) + np.linalg.norm(uv[b] - uv[c])
                             + np.linalg.norm(uv[c] - uv[a]))
                        if d < best_d:
                            best, best_d = (a, b, c), d
            out[fi] = best
        else:
            out[fi] = [c[0] for c in cands]
    return out


def _low_template(rig: ICTRig, high: Template, target_faces: int) -> Template:
    from nfrtool.geometry.mesh import boundary_loops, validate_mesh, vertex_normals

    hv = rig.neutral[high.vertex_ids]
    kept, faces = decimate_keep_ids(hv, high.faces, target_faces)
    v = hv[kept]
    ref_n = vertex_normals(hv, high.faces)[kept]
    faces = repair_flips(v, faces, ref_n)
    faces = improve_slivers(v, faces, ref_n)
    # drop vertices no face references any more
    used = np.unique(faces)
    remap = np.full(len(kept), -1, np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[faces]
    kept = kept[used]
    v = hv[kept]
    n_loops_high = len(boundary_loops(high.faces))
    n_loops = len(boundary_loops(faces))
    rep = validate_mesh(v, faces)
    n_flipped = int(np.sum(normal_agreement(v, faces, ref_n[used]) <= 0))
    problems = [w for w in rep.warnings]
    if n_loops != n_loops_high:
        problems.append(f"{n_loops} boundary loops (the high template has {n_loops_high})")
    if n_flipped:
        problems.append(f"{n_flipped} faces flipped against the high template")
    if problems:
        info("warning: low ICT template: " + "; ".join(problems))
    vertex_ids = high.vertex_ids[kept]
    # UV corners are looked up in high-template indexing (kept[faces])
    face_uv = _corner_uvs(rig, high, kept[faces]) if high.face_uv is not None else None
    return Template("low", vertex_ids.astype(np.int64), faces, face_uv,
                    meta={"target_faces": int(target_faces), "boundary_loops": n_loops,
                          "flipped_faces": n_flipped, "components": rep.components,
                          "non_manifold_edges": rep.non_manifold_edges})


def make_template(rig: ICTRig, name: str = "low", cache_dir: str | Path | None | bool = None,
                  target_faces: int = LOW_TARGET_FACES) -> Template:
    """The ``full``, ``high`` or ``low`` template of the full rig (see module docstring).

    Deterministic. The ``low`` template is cached under ``<cache>/ict/templates/``
    (``cache_dir`` as in :func:`load_rig`; False = no cache).
    """
    if name not in TEMPLATES:
        raise UsageError(f"unknown ICT template {name!r} (use {', '.join(TEMPLATES)})")
    if rig.vertex_ids is not None:
        raise UsageError("make_template needs the full rig from load_rig(), not a restricted one")
    if name == "full":
        return Template("full", np.arange(rig.n_vertices, dtype=np.int64), rig.faces.copy(),
                        None if rig.face_uv is None else rig.face_uv.copy())
    high = _high_template(rig)
    if name == "high":
        return high
    path = None
    if cache_dir is not False and rig.key:
        path = (_ict_cache(None if cache_dir is True else cache_dir) / "templates"
                / f"{rig.key}-low-{target_faces}-v{_TEMPLATE_VERSION}.npz")
        if path.is_file():
            try:
                z = np.load(path)
                fu = z["face_uv"] if "face_uv" in z.files else None
                return Template("low", z["vertex_ids"].astype(np.int64), z["faces"].astype(np.int64),
                                None if fu is None else fu.astype(np.int64),
                                meta=json.loads(str(z["meta"])))
            except (OSError, ValueError, KeyError) as exc:
                debug(f"ignoring broken template cache {path}: {exc}")
    info("decimating the ICT template (once; cached afterwards)" if path else "decimating the ICT template")
    low = _low_template(rig, high, target_faces)
    if path is not None:
        try:
            extra = {} if low.face_uv is None else {"face_uv": low.face_uv}
            save_npz(path, vertex_ids=low.vertex_ids, faces=low.faces, meta=json.dumps(low.meta), **extra)
        except OSError as exc:
            info(f"warning: cannot write template cache {path} ({exc})")
    return low


def template_landmarks(rig: ICTRig, template: Template) -> np.ndarray:
    """(68,) template-local vertex indices for :data:`LANDMARKS_68`: the landmark vertex itself
    where the template keeps it, else the template vertex nearest to it on the neutral."""
    from scipy.spatial import cKDTree

    if rig.vertex_ids is not None:
        raise UsageError("template_landmarks needs the full rig")
    lm = np.asarray(LANDMARKS_68, np.int64)
    pos = {int(g): i for i, g in enumerate(template.vertex_ids)}
    out = np.array([pos.get(int(g), -1) for g in lm], np.int64)
    missing = out < 0
    if missing.any():
        _, nn = cKDTree(rig.neutral[template.vertex_ids]).query(rig.neutral[lm[missing]])
        out[missing] = nn
    return out


def load_template_rig(facekit: str | Path, template: str = "low", cache_dir=None, progress: bool = True) -> ICTRig:
    """``load_rig`` + ``make_template`` + ``restrict`` in one call."""
    rig = load_rig(facekit, cache_dir=cache_dir, progress=progress)
    return rig if template == "full" else rig.restrict(make_template(rig, template, cache_dir=cache_dir))


# --------------------------------------------------------------------------- export

def parse_weight_list(text: str | Path, k: int, what: str = "identity") -> np.ndarray:
    """Weights from ``"0.5,-1,2"`` (comma/space separated; shorter lists are zero-padded) or a
    ``.npy`` / text file holding up to ``k`` numbers."""
    s = str(text)
    p = Path(s)
    if p.is_file():  # a file's content is data: its problems name the file (exit 1)
        try:
            if p.suffix.lower() == ".npy":
                vals = np.load(p, allow_pickle=False).astype(np.float64).reshape(-1)
            else:
                vals = np.array(p.read_bytes().decode("utf-8").replace(",", " ").split(), dtype=np.float64)
        except (ValueError, OSError, EOFError):  # UnicodeDecodeError is a ValueError
            raise NfrError(f"{what} weights: not a file of numbers (binary data or text that is not numbers)",
                           p) from None
        if vals.size > k:
            raise NfrError(f"{what} weights: {vals.size} values, the rig has {k}", p)
    else:
        try:
            vals = np.array(s.replace(",", " ").split(), dtype=np.float64)
        except ValueError:
            raise UsageError(f"{what} weights {s!r}: expected numbers separated by commas") from None
    if vals.size > k:
        raise UsageError(f"{what} weights: {vals.size} values given, the rig has {k}")
    out = np.zeros(k)
    out[: vals.size] = vals
    return out


def identity_vector(identity: int | None = None, identity_weights=None, random_identity: int | None = None,
                    n: int = N_IDENTITY) -> np.ndarray:
    """(100,) identity weights from the export options (they add up when combined)."""
    w = np.zeros(n)
    if identity_weights is not None:
        w += (parse_weight_list(identity_weights, n) if isinstance(identity_weights, (str, Path))
              else np.asarray(identity_weights, np.float64).reshape(n))
    if random_identity is not None:
        w += np.random.default_rng(int(random_identity)).standard_normal(n)
    if identity is not None:
        if not 0 <= int(identity) < n:
            raise UsageError(f"identity index {identity}: must be 0..{n - 1}")
        w[int(identity)] += 1.0
    return w


def export_shape(facekit: str | Path, out: str | Path, template: str = "full", identity: int | None = None,
                 identity_weights=None, random_identity: int | None = None, expression=None,
                 cache_dir=None, progress: bool = True) -> Path:
    """Evaluate the ICT rig and write the mesh (OBJ keeps the neutral's UVs; or PLY).

    ``expression``: (53,) weights, or a list of ``NAME=VALUE`` strings.
    """
    from nfrtool.exchange.weights import parse_assignments

    if expression is None:
        we = np.zeros(N_AU)
    elif isinstance(expression, (list, tuple)) and all(isinstance(x, str) for x in expression):
        we = parse_assignments(list(expression))
    else:
        we = np.asarray(expression, np.float64).reshape(N_AU)
    wi = identity_vector(identity, identity_weights, random_identity)
    rig = load_template_rig(facekit, template, cache_dir=cache_dir, progress=progress)
    verts = rig.evaluate(wi, we)
    return write_mesh(out, rig.mesh(verts))


#: the one-line reason when a FaceKit is needed and none was found (the CLI names the flag)
FACEKIT_MISSING = "this needs the ICT FaceKit: give the FaceKit folder or set NFRTOOL_FACEKIT"


def load_fit_rig(facekit: str | Path | None = None) -> ICTRig:
    """The full rig restricted to the ``high`` template: what dense fits (rig back end, template
    points of the basis decoder) run against. ``facekit`` as :func:`nfrtool.core.paths.facekit_candidates`;
    :class:`UsageError` when no candidate holds the FaceKit."""
    from nfrtool.core.paths import facekit_candidates

    for c in facekit_candidates(facekit):
        try:
            full = load_rig(c)
            break
        except NfrError:
            continue
    else:
        raise UsageError(FACEKIT_MISSING)
    return full.restrict(make_template(full, "high"))
