"""Mesh standardization: make any face mesh look like NFR's training template.

Pipeline (paper, "Data Augmentation and Standardization"; every step is reported):

1. optional decimation of huge inputs (fast-simplification; surviving original vertices only);
2. repair with pymeshlab: duplicate and unreferenced vertices, null and duplicate faces,
   non-manifold edges and vertices, coherent orientation. Original vertex indices ride
   along as a custom per-vertex scalar attribute, so every output vertex knows its input
   vertex (:attr:`StandardizeReport.kept_vertices`);
3. interior and floating parts: connected components that are small relative to the
   largest or hidden from outside (pymeshlab's CPU ambient occlusion) are dropped:
   eyeballs, teeth, tongue, eyelashes, floating scan shells;
4. canonical frame: units to centimetres, centring, orientation from PCA and the
   identity frame (24 axis rotations each) refined by a symmetric similarity ICP against
   the ICT ``high`` template (centred at its mean; face looking +z, up +y); the best fit
   wins. ``up``/``front`` overrides fix the initial axes;
5. eye and mouth cut: the template's eye and mouth openings (boundary loops), nudged
   locally onto the input, are projected in the front (xy) view; input faces inside an
   opening (and, within a larger margin, faces hidden by ambient occlusion: mouth bag,
   eye sockets) are removed, and only the outer surface is kept. Openings the input
   already has are left alone. ``cut_mask`` removes given vertices instead.

The output is ``standardized = report.apply(user_vertices)``, i.e.
``matrix @ [x, 1]`` on the kept vertices; :meth:`StandardizeReport.to_user` maps results
back. Sequences reuse one report on every frame (shared topology).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from .errors import MeshError, NfrError, UsageError
from .geometry import boundary_loops, connected_components, face_areas, face_centroids, face_normals
from .io import Mesh, units_scale

# ICT FaceKit ranges (see nfrtool.ict.REGIONS); duplicated here so the template loader
# works without building the full rig.
_ICT_HIGH_STOP = 11248  # Face 0..9408 + Head and Neck 9409..11247
_ICT_NARROW_FACE_STOP = 6706  # "Narrow face area" 0..6705

#: Hidden-vertex threshold on ambient occlusion normalised to [0, 1].
AO_HIDDEN = 0.03
#: Components with less area than this fraction of the largest are dropped.
MIN_COMPONENT_AREA = 0.1


# --------------------------------------------------------------------------- template

@dataclass
class StdTemplate:
    """The standardization target: vertices (V,3) cm centred at their mean, faces,
    ``core`` (mask of front-face vertices used for coverage), and facial ``openings``
    (name -> ordered boundary loop vertex ids)."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    core: np.ndarray
    openings: dict[str, np.ndarray]
    offset: np.ndarray  # the mean that was subtracted (template source frame -> centred)

    _tree: cKDTree | None = None

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.vertices)
        return self._tree


def _classify_openings(v: np.ndarray, f: np.ndarray) -> dict[str, np.ndarray]:
    """Eye and mouth loops of a centred, canonical (+z front, +y up) template."""
    loops = boundary_loops(f)
    zr = v[:, 2].max() - v[:, 2].min()
    cands = []
    for lp in loops:
        c = v[lp].mean(axis=0)
        ext = np.ptp(v[lp], axis=0)
        if c[2] > v[:, 2].max() - 0.4 * zr and ext[0] < 0.5 * np.ptp(v[:, 0]) and len(lp) >= 6:
            cands.append((lp, c))
    out: dict[str, np.ndarray] = {}
    if not cands:
        return out
    # the lowest is the mouth when three or more openings are found
    cands.sort(key=lambda t: t[1][1])
    if len(cands) >= 3:
        out["mouth"] = cands[0][0]
        cands = cands[1:]
    for lp, c in cands[:2]:
        out["eye_left" if c[0] > 0 else "eye_right"] = lp
    return out


def make_std_template(vertices: np.ndarray, faces: np.ndarray, core: np.ndarray | None = None,
                      name: str = "custom") -> StdTemplate:
    """A standardization target from a canonical-frame mesh (cm, +z front, +y up)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    used = np.unique(f)
    offset = v[used].mean(axis=0)
    vc = v - offset
    if core is None:
        core = vc[:, 2] > np.percentile(vc[used, 2], 60)
    return StdTemplate(name, vc, f, np.asarray(core, bool), _classify_openings(vc, f), offset)


_TEMPLATE_CACHE: dict[str, StdTemplate] = {}


def ict_template(facekit: str | Path | None = None) -> StdTemplate:
    """The ICT ``high`` template (Face + Head and Neck, vertices 0..11247) as a StdTemplate.

    ``facekit``: ICT-FaceKit root or its FaceXModel folder; default ``$NFRTOOL_FACEKIT``
    or an extracted copy under the nfrtool cache.
    """
    from .core.paths import resolve_facekit

    model = resolve_facekit(facekit)
    if model is None:
        raise UsageError("no ICT FaceKit found for the standardization template: pass --facekit "
                         "or set NFRTOOL_FACEKIT to the ICT-FaceKit folder")
    key = str(model.resolve())
    if key in _TEMPLATE_CACHE:
        return _TEMPLATE_CACHE[key]
    from .io import read_mesh  # noqa: PLC0415

    m = read_mesh(model / "generic_neutral_mesh.obj", check=False)
    keep = np.all(m.faces < _ICT_HIGH_STOP, axis=1)
    f = m.faces[keep]
    v = m.vertices[:_ICT_HIGH_STOP]
    core = np.zeros(len(v), bool)
    core[:_ICT_NARROW_FACE_STOP] = True
    t = make_std_template(v, f, core, name="ict-high")
    _TEMPLATE_CACHE[key] = t
    return t


# --------------------------------------------------------------------------- report

@dataclass
class StandardizeReport:
    """What :func:`standardize_mesh` did. ``as_dict()`` is JSON-able (index arrays are
    summarised unless ``indices=True``).

    matrix: 4x4 user -> standardized (units, scale, rotation and translation included);
    rotation/translation/scale: its parts (``matrix[:3,:3] = units_factor*scale*rotation``);
    kept_vertices (V',) input vertex per output vertex; faces (F',3) output faces.
    """

    path: str | None = None
    n_vertices_in: int = 0
    n_faces_in: int = 0
    n_vertices_out: int = 0
    n_faces_out: int = 0
    units: str = "cm"
    units_factor: float = 1.0
    scale: float = 1.0
    rotation: list = field(default_factory=lambda: np.eye(3).tolist())
    translation: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    matrix: list = field(default_factory=lambda: np.eye(4).tolist())
    fit_error_cm: float = 0.0
    decimated_from: int | None = None
    repair: dict = field(default_factory=dict)
    removed_components: int = 0
    removed_component_faces: int = 0
    removed_hidden_faces: int = 0
    cut_faces: int = 0
    cut_mask_vertices: int = 0
    openings: dict = field(default_factory=dict)
    n_cut_loops: int = 0
    n_boundary_loops: int = 0
    size_cm: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    kept_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    kept_faces: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))

    # -- transforms
    @property
    def M(self) -> np.ndarray:
        return np.asarray(self.matrix, np.float64)

    def transform(self, vertices: np.ndarray) -> np.ndarray:
        """User-frame points (…,3) -> standardized frame."""
        M = self.M
        return np.asarray(vertices, np.float64) @ M[:3, :3].T + M[:3, 3]

    def to_user(self, vertices: np.ndarray) -> np.ndarray:
        """Standardized-frame points (…,3) -> the user's frame and units."""
        M = self.M
        return (np.asarray(vertices, np.float64) - M[:3, 3]) @ np.linalg.inv(M[:3, :3]).T

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        """A frame with the input's topology, (V,3) or (B,V,3) -> standardized (…, V', 3)."""
        v = np.asarray(vertices, np.float64)
        if v.shape[-2] != self.n_vertices_in:
            raise MeshError(f"frame has {v.shape[-2]} vertices, the standardized mesh expects {self.n_vertices_in}")
        return self.transform(v[..., self.kept_vertices, :])

    def as_dict(self, indices: bool = False) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("kept_vertices", "kept_faces", "faces")}
        if indices:
            d["kept_vertices"] = np.asarray(self.kept_vertices).tolist()
            d["kept_faces"] = np.asarray(self.kept_faces).tolist()
        return d

    def to_json(self, indices: bool = False) -> str:
        return json.dumps(self.as_dict(indices), indent=1)

    def summary(self) -> str:
        name = Path(self.path).name if self.path else "mesh"
        ops = ",".join(f"{k}:{v}" for k, v in self.openings.items()) or "none"
        return (f"{name}: {self.n_vertices_in}v/{self.n_faces_in}f -> {self.n_vertices_out}v/{self.n_faces_out}f, "
                f"units {self.units}, scale {self.scale:.3g}, fit {self.fit_error_cm:.2f} cm, "
                f"dropped {self.removed_components} parts, cut {self.cut_faces} faces, "
                f"{self.n_boundary_loops} loops (openings {ops})")


# --------------------------------------------------------------------------- small helpers

def parse_axis(spec: str | None) -> np.ndarray | None:
    """'+y', '-z', 'x' ... -> unit vector, or None."""
    if spec is None or spec == "":
        return None
    s = spec.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in ("x", "y", "z"):
        raise UsageError(f"axis {spec!r} must be one of +x -x +y -y +z -z")
    a = np.zeros(3)
    a["xyz".index(s)] = sign
    return a


def _cube_rotations() -> list[np.ndarray]:
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for sx in (1, -1):
            for sy in (1, -1):
                for sz in (1, -1):
                    R = np.zeros((3, 3))
                    R[0, perm[0]], R[1, perm[1]], R[2, perm[2]] = sx, sy, sz
                    if np.linalg.det(R) > 0:
                        out.append(R)
    return out


_CUBE = _cube_rotations()


def _sample_surface(v: np.ndarray, f: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = face_areas(v, f)
    tot = a.sum()
    if tot <= 0:
        return v[np.unique(f)]
    idx = rng.choice(len(f), size=n, p=a / tot)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, v[f[idx]])


def _umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None,
             scale_range: tuple[float, float] = (1e-6, 1e6)) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted similarity (s, R, t) minimising sum w |s R src + t - dst|^2."""
    if w is None:
        w = np.ones(len(src))
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    C = (xd * w[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(C)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = float(w @ np.sum(xs * xs, axis=1))
    s = float(np.trace(np.diag(S) @ D) / max(var, 1e-30))
    s = float(np.clip(s, *scale_range))
    t = mu_d - s * R @ mu_s
    return s, R, t


def _points_in_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule: (N,2) points inside the closed (M,2) polygon."""
    x, y = p[:, 0][:, None], p[:, 1][:, None]
    x1, y1 = poly[:, 0][None], poly[:, 1][None]
    x2, y2 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    cond = (y1 > y) != (y2 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    return (np.sum(cond & (x < xint), axis=1) % 2) == 1


# --------------------------------------------------------------------------- pymeshlab stages

def _pml_mesh(v: np.ndarray, f: np.ndarray, vid: np.ndarray, fid: np.ndarray):
    import pymeshlab as ml  # noqa: PLC0415

    m = ml.Mesh(vertex_matrix=np.ascontiguousarray(v, np.float64), face_matrix=np.ascontiguousarray(f, np.int32))
    m.add_vertex_custom_scalar_attribute(np.asarray(vid, np.float64), "orig")
    m.add_face_custom_scalar_attribute(np.asarray(fid, np.float64), "orig")
    ms = ml.MeshSet()
    ms.add_mesh(m)
    return ms


def _pml_get(ms) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    m = ms.current_mesh()
    v = np.asarray(m.vertex_matrix(), np.float64)
    f = np.asarray(m.face_matrix(), np.int64)
    vid = np.rint(m.vertex_custom_scalar_attribute_array("orig")).astype(np.int64)
    fid = np.rint(m.face_custom_scalar_attribute_array("orig")).astype(np.int64)
    return v, f, vid, fid


def _span(v: np.ndarray) -> float:
    return float(np.max(np.ptp(v, axis=0))) or 1.0


def _repair(v, f, vid, fid, v_in) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """pymeshlab repair; ``v_in`` are the input positions that ``vid`` indexes."""
    _repair_source = v_in
    ms = _pml_mesh(v, f, vid, fid)
    nv0, nf0 = len(v), len(f)
    rep = {}
    ms.meshing_remove_duplicate_vertices()
    rep["merged_vertices"] = nv0 - ms.current_mesh().vertex_number()
    n = ms.current_mesh().face_number()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    rep["removed_null_or_duplicate_faces"] = n - ms.current_mesh().face_number()
    n = ms.current_mesh().face_number()
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    rep["removed_non_manifold_faces"] = n - ms.current_mesh().face_number()
    n = ms.current_mesh().vertex_number()
    ms.meshing_repair_non_manifold_vertices()
    rep["split_non_manifold_vertices"] = ms.current_mesh().vertex_number() - n
    ms.meshing_remove_unreferenced_vertices()
    try:
        ms.meshing_re_orient_faces_coherently()
    except Exception as exc:  # pymeshlab refuses on residual non-manifoldness
        rep["orientation_warning"] = str(exc).splitlines()[0][:80]
    ms.meshing_remove_unreferenced_vertices()
    out = list(_pml_get(ms))
    # vertices created by a filter (split non-manifold vertices) may carry no attribute:
    # re-identify any output vertex whose position differs from its claimed input vertex
    v_in = _repair_source
    bad = np.flatnonzero((out[2] < 0) | (out[2] >= len(v_in)) |
                         (np.abs(v_in[np.clip(out[2], 0, len(v_in) - 1)] - out[0]).max(axis=1) > 1e-9 * _span(v_in)))
    if len(bad):
        d, j = cKDTree(v_in).query(out[0][bad])
        out[2][bad] = j
        rep["reidentified_vertices"] = int(len(bad))
    out = tuple(out)
    rep["vertices"] = len(out[0])
    rep["faces"] = len(out[1])
    rep["unreferenced_vertices_removed"] = int(nv0 - len(np.unique(f)))
    del nf0
    return (*out, rep)


def _ambient_occlusion(v: np.ndarray, f: np.ndarray, rays: int = 64) -> np.ndarray:
    """Per-vertex ambient occlusion normalised to [0, 1] (1 = fully visible), pymeshlab CPU."""
    import pymeshlab as ml  # noqa: PLC0415

    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=np.ascontiguousarray(v), face_matrix=np.ascontiguousarray(f, np.int32)))
    ms.compute_scalar_ambient_occlusion(rays=int(rays))  # CPU only: the _gpu variant aborts headless
    ao = np.asarray(ms.current_mesh().vertex_scalar_array(), np.float64)
    if len(ao) != len(v):  # should not happen (no vertex changes), be safe
        return np.ones(len(v))
    mx = ao.max()
    return ao / mx if mx > 0 else np.ones(len(v))


def _decimate(v: np.ndarray, f: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Decimate to about max_faces; returns (faces in input vertex indices of survivors, survivors)."""
    import fast_simplification  # noqa: PLC0415

    ratio = 1.0 - max_faces / len(f)
    _, _, collapses = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32),
                                                   target_reduction=ratio, return_collapses=True)
    _, f2, mapping = fast_simplification.replay_simplification(v.astype(np.float32), f.astype(np.int32), collapses)
    mapping = np.asarray(mapping, np.int64)
    f2 = np.asarray(f2, np.int64)
    removed = np.zeros(len(v), bool)
    removed[np.asarray(collapses, np.int64)[:, 1]] = True
    surv = np.flatnonzero(~removed)
    orig = np.full(f2.max() + 1 if len(f2) else 0, -1, np.int64)
    orig[mapping[surv]] = surv
    if (orig < 0).any():  # a mapping without a survivor: fall back to any preimage
        miss = np.flatnonzero(orig < 0)
        for k in miss:
            orig[k] = int(np.flatnonzero(mapping == k)[0])
    return orig[f2], orig


# --------------------------------------------------------------------------- alignment

FWD_Q, REV_Q, REV_W = 0.85, 0.7, 1.0
ROBUST_START, ROBUST_DECAY, ROBUST_MIN = 1e6, 1.0, 1e6  # robust weights off (measured worse)


class _Fitter:
    """Symmetric similarity ICP of input points onto the template."""

    def __init__(self, tpl: StdTemplate, pts: np.ndarray):
        self.tpl = tpl
        self.pts = pts
        self.tree_in = cKDTree(pts)
        core = tpl.vertices[tpl.core]
        step = max(1, len(core) // 1500)
        self.core = core[::step]
        self.core_fine = core[:: max(1, len(core) // 4000)]

    def score(self, s, R, t, pts=None, core=None) -> float:
        pts = self.pts if pts is None else pts
        core = self.core if core is None else core
        d1, _ = self.tpl.tree.query(s * pts @ R.T + t)
        back = ((core - t) @ R) / s
        d2, _ = self.tree_in.query(back)
        d2 = d2 * s
        q1, q2 = np.quantile(d1, 0.9), np.quantile(d2, 0.8)
        return float(d1[d1 <= q1].mean() + REV_W * d2[d2 <= q2].mean())

    def icp(self, s, R, t, iters=20, pts=None, core=None, free_rot=True, it0=0):
        pts = self.pts if pts is None else pts
        core = self.core if core is None else core
        tv = self.tpl.vertices
        for it in range(iters):
            y = s * pts @ R.T + t
            d1, j1 = self.tpl.tree.query(y)
            back = ((core - t) @ R) / s
            d2, j2 = self.tree_in.query(back)
            d2 = d2 * s
            m1 = d1 <= max(np.quantile(d1, FWD_Q), 1e-9)
            m2 = d2 <= max(np.quantile(d2, REV_Q), 1e-9)
            sig = max(ROBUST_MIN, ROBUST_START * ROBUST_DECAY ** (it + it0))
            w1 = sig ** 2 / (sig ** 2 + d1[m1] ** 2)
            w2 = sig ** 2 / (sig ** 2 + d2[m2] ** 2)
            src = np.concatenate([pts[m1], self.pts[j2[m2]]])
            dst = np.concatenate([tv[j1[m1]], core[m2]])
            s2, R2, t2 = _umeyama(src, dst, np.concatenate([w1, REV_W * w2]), scale_range=(s * 0.5, s * 2.0))
            conv = abs(s2 / s - 1) < 1e-5 and np.abs(R2 - R).max() < 1e-5 and np.abs(t2 - t).max() < 1e-4
            s, R, t = s2, R2, t2
            if conv:
                break
        return s, R, t


CROP_TRIGGER = 0.5  #: median fit distance (cm) above which the crop search runs
CROP_FRACTION = 0.55  #: the kept top part of the extent along the candidate up axis


def _coverage(tpl: StdTemplate, fit: "_Fitter", s: float, R: np.ndarray, t: np.ndarray) -> float:
    """Trimmed mean distance (cm) from the template's face core to the whole input (pose s, R, t)."""
    back = ((fit.core_fine - t) @ R) / s
    d, _ = fit.tree_in.query(back)
    d = d * s
    return float(d[d <= np.quantile(d, 0.9)].mean())


def _search(tpl: StdTemplate, pts: np.ndarray, fit: "_Fitter", rots: list, units_auto: bool):
    """Staged similarity-ICP search over initial rotations and scales -> (score, s, R, t)."""
    c0 = pts.mean(axis=0)
    # initial scales
    scales = [1.0]
    ext = float(np.max(np.ptp(pts, axis=0)))
    if units_auto and not 12.0 < ext < 45.0:  # implausible head size: units are a guess
        s_ext = 24.0 / max(ext, 1e-12)
        for k in (1.0, 2.0):  # a face or head fills the extent; a bust is ~2x a head
            if abs(math.log(k * s_ext)) > math.log(1.4):
                scales.append(k * s_ext)
    tc_all = tpl.vertices.mean(axis=0)
    tc_core = tpl.vertices[tpl.core].mean(axis=0)
    cands = []
    for R in rots:
        for s in scales:
            for tc in (tc_all, tc_core):
                t = tc - s * R @ c0
                cands.append((s, R, t))
    # staged pruning: many cheap fits, then fewer and finer ones
    rng2 = np.random.default_rng(2)
    stages = [(250, 250, 3, 12), (700, 600, 8, 3)]
    pool = cands
    for npts, ncore, iters, keep_n in stages:
        P = pts[rng2.choice(len(pts), size=min(npts, len(pts)), replace=False)]
        Cc = fit.core[:: max(1, len(fit.core) // ncore)]
        res = []
        for s, R, t in pool:
            s, R, t = fit.icp(s, R, t, iters=iters, pts=P, core=Cc)
            res.append((fit.score(s, R, t, P, Cc), s, R, t))
        res.sort(key=lambda q: q[0])
        pool = [(s, R, t) for _, s, R, t in res[:keep_n]]
    best = None
    for s, R, t in pool:
        s, R, t = fit.icp(s, R, t, iters=30, pts=pts[::3], core=fit.core_fine, it0=5)
        sc = fit.score(s, R, t, pts=pts[::3], core=fit.core_fine)
        if best is None or sc < best[0]:
            best = (sc, s, R, t)
    return best


def _align(v: np.ndarray, f: np.ndarray, tpl: StdTemplate, k_units: float, units_auto: bool,
           up: np.ndarray | None, front: np.ndarray | None) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Similarity (s, R, t) mapping user-frame (cm-converted) points onto the template."""
    x = v * k_units
    pts = _sample_surface(x, f, 6000, seed=0)
    c0 = pts.mean(axis=0)
    fit = _Fitter(tpl, pts)

    # initial rotations
    rots: list[np.ndarray] = []
    if up is not None or front is not None:
        for R in _CUBE:
            if up is not None and not np.allclose(R @ up, [0, 1, 0]):
                continue
            if front is not None and not np.allclose(R @ front, [0, 0, 1]):
                continue
            rots.append(R)
        if not rots:
            raise UsageError("--up and --front must be different axes")
    else:
        C = np.cov((pts - c0).T)
        _, E = np.linalg.eigh(C)
        E = E[:, ::-1]
        if np.linalg.det(E) < 0:
            E[:, 2] *= -1
        base = [np.eye(3), E.T]
        for B in base:
            for Q in _CUBE:
                rots.append(Q @ B)
    best = _search(tpl, pts, fit, rots, units_auto)
    # closed busts: shoulders can pull the whole-mesh fit to a wrong pose. When the fit is
    # poor, also fit the top part along each axis (head + neck) and keep whichever pose
    # covers the template's face best on the *whole* input
    d1, _ = tpl.tree.query(best[1] * pts @ best[2].T + best[3])
    if float(np.median(d1)) > CROP_TRIGGER:
        rev = _coverage(tpl, fit, *best[1:])
        for ax in np.concatenate([np.eye(3), -np.eye(3)]):
            proj = pts @ ax
            keep = proj > proj.max() - CROP_FRACTION * np.ptp(proj)
            if keep.sum() < 500 or keep.mean() > 0.9:
                continue
            sub = pts[keep]
            r_up = [R for R in rots if float((R @ ax)[1]) > 0.8]
            if not r_up:
                continue
            cand = _search(tpl, sub, _Fitter(tpl, sub), r_up, True)
            cr = _coverage(tpl, fit, *cand[1:])
            if cr < 0.8 * rev:
                best, rev = cand, cr
    sc, s, R, t = best
    d1, _ = tpl.tree.query(s * pts @ R.T + t)
    return s, R, t, float(np.median(d1))


# --------------------------------------------------------------------------- cut

def _nudge_loop(tpl: StdTemplate, loop: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Move a template opening loop onto the (aligned) input by a local similarity ICP."""
    tv = tpl.vertices
    lc = tv[loop].mean(axis=0)
    rad = float(np.max(np.linalg.norm(tv[loop][:, :2] - lc[:2], axis=1)))
    r = max(1.8 * rad, 1.5)
    patch = tv[np.linalg.norm(tv - lc, axis=1) < r]
    near = x[np.linalg.norm(x - lc, axis=1) < 2.0 * r]
    loop_pts = tv[loop]
    if len(near) < 30 or len(patch) < 30:
        return loop_pts
    tree = cKDTree(near)
    s, R, t = 1.0, np.eye(3), np.zeros(3)
    for _ in range(15):
        y = s * patch @ R.T + t
        d, j = tree.query(y)
        m = d <= max(np.quantile(d, 0.8), 1e-9)
        s, R, t = _umeyama(patch[m], near[j[m]], scale_range=(0.75, 1.3))
    shift = s * lc @ R.T + t - lc
    ang = math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    if np.linalg.norm(shift) > 0.8 * r or ang > 25:  # implausible: keep the rigid placement
        return loop_pts
    return s * loop_pts @ R.T + t


def _cut_openings(x: np.ndarray, f: np.ndarray, ao: np.ndarray, tpl: StdTemplate,
                  margin: float = 0.08) -> tuple[np.ndarray, dict]:
    """Mask of faces to remove for the eye/mouth openings, and per-opening status."""
    remove = np.zeros(len(f), bool)
    status = {}
    if not tpl.openings:
        return remove, status
    cen = face_centroids(x, f)
    hidden_face = np.all(ao[f] < AO_HIDDEN, axis=1)
    loops = boundary_loops(f)
    for name, loop in tpl.openings.items():
        lp = _nudge_loop(tpl, loop, x)
        c2 = lp[:, :2].mean(axis=0)
        poly = lp[:, :2]
        zc = float(lp[:, 2].mean())
        size = float(np.max(np.linalg.norm(poly - c2, axis=1)))
        depth = 3.5 if name.startswith("eye") else 4.5
        # an opening the input already has?
        have = False
        big = c2 + (poly - c2) * 1.5
        for bl in loops:
            pc = x[bl].mean(axis=0)
            ext = float(np.max(np.ptp(x[bl][:, :2], axis=0)))
            if (_points_in_polygon(pc[None, :2], big)[0] and zc - depth < pc[2] < zc + 3.0
                    and ext < 4 * size and len(bl) >= 4):
                have = True
                break
        zwin = (cen[:, 2] > zc - depth) & (cen[:, 2] < zc + 4.0)
        inner = c2 + (poly - c2) * (1.0 + margin)
        inside = zwin & _points_in_polygon(cen[:, :2], inner)
        wide = c2 + (poly - c2) * 1.8
        deep = (cen[:, 2] > zc - 2 * depth) & (cen[:, 2] < zc + 4.0)
        hid = hidden_face & deep & _points_in_polygon(cen[:, :2], wide)
        if have:
            sel = hid
            status[name] = "existing"
        else:
            sel = inside | hid
            status[name] = "cut" if inside.any() else "missing"
        remove |= sel
    return remove, status


def _component_filter(v: np.ndarray, f: np.ndarray, ao: np.ndarray | None,
                      min_area: float = MIN_COMPONENT_AREA) -> np.ndarray:
    """Mask of faces to keep: components >= min_area * largest and not hidden."""
    if len(f) == 0:
        return np.zeros(0, bool)
    n, lab = connected_components(f, len(v))
    if n <= 1:
        return np.ones(len(f), bool)
    flab = lab[f[:, 0]]
    area = np.bincount(flab, weights=face_areas(v, f), minlength=n)
    keep_c = area >= min_area * area.max()
    if ao is not None:
        vis = np.bincount(lab[lab >= 0], weights=(ao[lab >= 0] >= AO_HIDDEN).astype(float), minlength=n)
        cnt = np.bincount(lab[lab >= 0], minlength=n)
        frac = vis / np.maximum(cnt, 1)
        big = int(np.argmax(area))
        keep_c &= (frac >= 0.5) | (np.arange(n) == big)
    return keep_c[flab]


def _subset(v, f, vid, fid, keep_face):
    f2 = f[keep_face]
    used = np.unique(f2)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f2], vid[used], fid[keep_face], used


# --------------------------------------------------------------------------- main API

def _load_cut_mask(cut_mask) -> np.ndarray:
    if isinstance(cut_mask, (str, Path)):
        p = Path(cut_mask)
        try:
            text = p.read_bytes().decode("utf-8")
        except OSError as exc:
            raise NfrError(f"cannot read cut mask ({exc.strerror})", p) from None
        except UnicodeDecodeError:
            raise NfrError("not a text cut mask (binary data?)", p) from None
        try:
            if p.suffix.lower() == ".json":
                data = json.loads(text)
                if isinstance(data, dict):
                    data = data.get("vertices", data.get("indices", []))
                idx = np.asarray(data, np.int64).reshape(-1)
            else:
                lines = [ln.split("#", 1)[0] for ln in text.splitlines()]
                idx = np.asarray([int(t) for ln in lines for t in ln.replace(",", " ").split()], np.int64)
        except (ValueError, TypeError, OverflowError):
            raise NfrError("cut mask must list integer vertex indices", p) from None
        if len(idx) == 0:
            raise NfrError("empty cut mask: lists no vertex indices", p)
        return idx
    return np.asarray(cut_mask, np.int64).reshape(-1)


def standardize_mesh(mesh: Mesh, template: StdTemplate | None = None, units: str = "auto",
                     up: str | None = None, front: str | None = None, cut: str = "auto",
                     cut_mask=None, max_faces: int | None = None,
                     facekit: str | Path | None = None) -> tuple[Mesh, StandardizeReport]:
    """Standardize one face mesh (see module docstring). Returns (Mesh in cm, template frame; report).

    units: 'mm'|'cm'|'m'|'auto'; up/front: axis overrides in the input frame ('+y', '-z', ...);
    cut: 'auto' (cut eyes/mouth) or 'none'; cut_mask: vertex indices (array or file of
    integers / JSON list) to remove instead of the automatic cut; max_faces: decimate larger
    inputs first (the output keeps original vertices only, so the mapping stays exact).
    """
    if cut not in ("auto", "none"):
        raise UsageError(f"cut must be 'auto' or 'none', not {cut!r}")
    tpl = template if template is not None else ict_template(facekit)
    path = None if mesh.path is None else str(mesh.path)
    V0 = np.asarray(mesh.vertices, np.float64)
    F0 = np.asarray(mesh.faces, np.int64)
    rep = StandardizeReport(path=path, n_vertices_in=len(V0), n_faces_in=len(F0))
    up_v, front_v = parse_axis(up), parse_axis(front)
    if up_v is not None and front_v is not None and abs(float(up_v @ front_v)) > 0.5:
        raise UsageError("--up and --front must be different axes")
    k_units, uname = units_scale(units, V0[np.unique(F0)] if len(F0) else V0)
    rep.units, rep.units_factor = uname, float(k_units)

    # 1. decimation
    v, f = V0, F0
    vid = np.arange(len(V0), dtype=np.int64)
    fid = np.arange(len(F0), dtype=np.int64)
    if max_faces is not None and len(F0) > max_faces:
        fd, _ = _decimate(V0, F0, int(max_faces))
        rep.decimated_from = len(F0)
        f = fd
        fid = np.full(len(f), -1, np.int64)  # decimated faces have no input face

    # 2. pre-merge floating parts (eyelashes etc. that touch the face only at duplicate
    #    vertices): hidden and small components of the input's own topology
    ao0 = _ambient_occlusion(v, f)
    keep = _component_filter_small_hidden(v, f, ao0)
    n_drop_pre = int((~keep).sum())
    if n_drop_pre:
        v, f, vid, fid, used = _subset(v, f, vid, fid, keep)
        ao0 = ao0[used]
    # repair
    v, f, vid, fid, rep.repair = _repair(v, f, vid, fid, V0)
    if len(f) == 0:
        raise MeshError("no usable faces after repair", path)
    # 3. components
    ao = _ambient_occlusion(v, f)
    keep = _component_filter(v, f, ao)
    n_before = connected_components(f, len(v))[0]
    rep.removed_component_faces = int((~keep).sum()) + n_drop_pre
    v, f, vid, fid, used = _subset(v, f, vid, fid, keep)
    ao = ao[used]
    rep.removed_components = n_before - connected_components(f, len(v))[0] + (1 if n_drop_pre else 0)

    # 4. alignment
    s, R, t, err = _align(v, f, tpl, k_units, units == "auto", up_v, front_v)
    rep.scale, rep.fit_error_cm = float(s), err
    rep.rotation = R.tolist()
    rep.translation = t.tolist()
    M = np.eye(4)
    M[:3, :3] = s * k_units * R
    M[:3, 3] = t
    rep.matrix = M.tolist()
    x = v @ M[:3, :3].T + M[:3, 3]
    # outward orientation: normals point away from the head centre
    n = face_normals(x, f)
    a = face_areas(x, f)
    c = face_centroids(x, f)
    if float(np.sum(a * np.einsum("ij,ij->i", n, c))) < 0:
        f = f[:, [0, 2, 1]]
        rep.repair["flipped_orientation"] = True

    # 5. cut
    if cut_mask is not None:
        idx = _load_cut_mask(cut_mask)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(V0)):
            if isinstance(cut_mask, (str, Path)):  # a file's content: bad data naming the file
                raise NfrError(f"cut mask index out of range (0..{len(V0) - 1})", cut_mask)
            raise UsageError(f"cut mask index out of range (0..{len(V0) - 1})")
        drop_v = np.isin(vid, idx)
        rm = np.any(drop_v[f], axis=1)
        rep.cut_mask_vertices = int(len(np.unique(idx)))
        rep.cut_faces = int(rm.sum())
        rep.openings = {"mask": "cut"}
    elif cut == "auto":
        rm, rep.openings = _cut_openings(x, f, ao, tpl)
        rep.cut_faces = int(rm.sum())
    else:
        rm = np.zeros(len(f), bool)
    if rm.any():
        keep = ~rm
        x, f, vid, fid, used = _subset(x, f, vid, fid, keep)
        ao = ao[used]
        keep = _component_filter(x, f, None, min_area=0.2)
        x, f, vid, fid, used = _subset(x, f, vid, fid, keep)
    if len(f) == 0:
        raise MeshError("nothing left after standardization (wrong --up/--front or cut mask?)", path)
    loops = boundary_loops(f)
    rep.n_boundary_loops = len(loops)
    rep.n_cut_loops = _count_facial_loops(x, loops, tpl)
    rep.kept_vertices = vid
    rep.kept_faces = fid
    rep.faces = f
    rep.n_vertices_out, rep.n_faces_out = len(x), len(f)
    rep.size_cm = np.ptp(x, axis=0).round(3).tolist()
    ext = float(np.max(np.ptp(x, axis=0)))
    if not 13.0 < ext < 60.0:
        rep.warnings.append(f"implausible size after standardization ({ext:.1f} cm)")
    if err > 1.0:
        rep.warnings.append(f"poor fit to the template (median {err:.2f} cm): check --up/--front")
    uv, fuv = carried_uvs(mesh, F0, rep)
    out = Mesh(x, f, uv=uv, face_uv=fuv, path=mesh.path, meta={"standardize": rep})
    return out, rep


def carried_uvs(mesh: Mesh, faces_in: np.ndarray, rep: StandardizeReport) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The input's texture coordinates on the standardized faces: (uv (T, 2), face_uv (F', 3)) or (None, None).

    Each kept face takes its input face's UV corners, matched corner by corner through
    ``kept_vertices`` (repair may have re-oriented a face).
    """
    if mesh.uv is None or mesh.face_uv is None or len(rep.kept_faces) == 0:
        return None, None
    fid = np.asarray(rep.kept_faces, np.int64)
    src = np.asarray(faces_in, np.int64)[fid]  # (F', 3) input vertex ids
    want = np.asarray(rep.kept_vertices, np.int64)[np.asarray(rep.faces, np.int64)]  # (F', 3)
    eq = src[:, None, :] == want[:, :, None]  # (F', corner out, corner in)
    pos = np.where(eq.any(axis=2), np.argmax(eq, axis=2), np.arange(3)[None, :])
    return np.asarray(mesh.uv), np.take_along_axis(np.asarray(mesh.face_uv, np.int64)[fid], pos, axis=1)


def _component_filter_small_hidden(v, f, ao) -> np.ndarray:
    """Before merging duplicate vertices: drop small components that are hidden or that
    touch other components only at part of their border (eyelashes, lacrimal and occlusion
    meshes glued to the eyelids); UV-seam fragments share their whole border and stay."""
    n, lab = connected_components(f, len(v))
    if n <= 1:
        return np.ones(len(f), bool)
    flab = lab[f[:, 0]]
    area = np.bincount(flab, weights=face_areas(v, f), minlength=n)
    small = area < MIN_COMPONENT_AREA * area.max()
    if not small.any():
        return np.ones(len(f), bool)
    vis = np.bincount(lab[lab >= 0], weights=(ao[lab >= 0] >= 0.15).astype(float), minlength=n)
    cnt = np.bincount(lab[lab >= 0], minlength=n)
    hidden = vis / np.maximum(cnt, 1) < 0.5
    # border vertices whose position also occurs in another component
    _, inv = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    lab_ok = lab >= 0
    # positions seen in >1 component: check both directions
    lo = np.full(inv.max() + 1, np.iinfo(np.int64).max, np.int64)
    hi = np.full(inv.max() + 1, -1, np.int64)
    np.minimum.at(lo, inv[lab_ok], lab[lab_ok])
    np.maximum.at(hi, inv[lab_ok], lab[lab_ok])
    multi = lo != hi
    border = np.zeros(len(v), bool)
    for L in boundary_loops(f):
        border[L] = True
    bcnt = np.bincount(lab[border & lab_ok], minlength=n)
    bsh = np.bincount(lab[border & lab_ok], weights=multi[inv[border & lab_ok]].astype(float), minlength=n)
    shared = bsh / np.maximum(bcnt, 1)
    glued = (bsh > 0) & (shared < 0.9)
    drop = small & (hidden | glued)
    return ~drop[flab]


def _count_facial_loops(x: np.ndarray, loops: list[np.ndarray], tpl: StdTemplate) -> int:
    """Boundary loops that sit at one of the template's eye/mouth openings."""
    k = 0
    for name, lp in tpl.openings.items():
        poly = tpl.vertices[lp]
        c2 = poly[:, :2].mean(axis=0)
        big = c2 + (poly[:, :2] - c2) * 2.0
        zc = poly[:, 2].mean()
        for bl in loops:
            pc = x[bl].mean(axis=0)
            if _points_in_polygon(pc[None, :2], big)[0] and abs(pc[2] - zc) < 5.0:
                k += 1
                break
    return k


def standardize_sequence(meshes: Sequence[Mesh] | np.ndarray, faces: np.ndarray | None = None,
                         neutral: Mesh | np.ndarray | None = None, **kw) -> tuple[list[Mesh], StandardizeReport]:
    """Standardize frames sharing one topology with one transform and one cut.

    ``meshes``: Mesh objects, or an (N, V, 3) array with ``faces``. The report is computed
    on ``neutral`` (default: the first frame) and applied to every frame.
    """
    if isinstance(meshes, np.ndarray):
        if faces is None:
            raise UsageError("standardize_sequence: give faces with a vertex array")
        frames = np.asarray(meshes, np.float64)
        first = Mesh(frames[0], np.asarray(faces, np.int64))
    else:
        if len(meshes) == 0:
            raise UsageError("standardize_sequence: no frames")
        first = meshes[0]
        frames = np.stack([np.asarray(m.vertices, np.float64) for m in meshes])
        for m in meshes[1:]:
            if m.n_vertices != first.n_vertices or not np.array_equal(m.faces, first.faces):
                raise MeshError("topology differs from the first frame", m.path)
    ref = first
    if neutral is not None:
        ref = neutral if isinstance(neutral, Mesh) else Mesh(np.asarray(neutral, np.float64), first.faces)
        if ref.n_vertices != first.n_vertices:
            raise MeshError("neutral's vertex count differs from the sequence's", ref.path)
    _, rep = standardize_mesh(ref, **kw)
    out_v = rep.apply(frames)
    paths = [None] * len(frames) if isinstance(meshes, np.ndarray) else [m.path for m in meshes]
    uv, fuv = carried_uvs(ref if ref.uv is not None else first, first.faces, rep)
    outs = [Mesh(out_v[i], rep.faces.copy(), uv=uv, face_uv=fuv, path=paths[i], meta={"standardize": rep})
            for i in range(len(frames))]
    return outs, rep
