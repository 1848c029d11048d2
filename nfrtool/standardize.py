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
   identity frame (24 axis rotations each) refined by a staged symmetric similarity ICP against
   the ICT ``high`` template (centred at its mean; face looking +z, up +y), plus a top-crop
   search for busts. Every distinct pose found is judged on the whole input by the same score:
   how well it covers the template's face core, its median fit, and independent evidence of the
   face — the depth relief of nose, eye sockets and mouth (front-most depth on a grid, quadratic
   trend removed, correlated with the template's; a sphere, a box or the back of a head has
   none). The lowest score wins; ``report.confidence`` says how clearly (relief and margin over
   the best other orientation), below 0.5 a warning names the ``--front/--up`` fix, and a mesh
   with no face evidence is refused (MeshError). ``up``/``front`` fix the axes;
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
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .core.progress import warn
from .errors import MeshError, NfrError, UsageError
from .geometry import (
    boundary_loops,
    connected_components,
    face_areas,
    face_centroids,
    face_normals,
    similarity_transform,
)
from .ict import REGIONS as ICT_REGIONS
from .io import Mesh, units_scale

# ICT FaceKit ranges (see nfrtool.ict.REGIONS); duplicated here so the template loader
# works without building the full rig.
_ICT_HIGH_STOP = ICT_REGIONS["head_and_neck"][1]  # Face + Head and Neck: the ICT "high" template
_ICT_NARROW_FACE_STOP = 6706  # "Narrow face area" 0..6705



@dataclass(frozen=True)
class FaceSize:
    """How big a face is (cm): the one table of size checks in standardization."""

    typical_extent_cm: float = 24.0  #: largest extent of a face with some head
    search_extent_cm: tuple = (12.0, 45.0)  #: outside (guessed units): the search tries rescaled starts
    output_extent_cm: tuple = (13.0, 60.0)  #: outside after standardization: a warning
    #: with explicit --units, a fitted scale outside this range says the units are probably wrong
    explicit_units_scale: tuple = (0.5, 2.0)


FACE_SIZE = FaceSize()


@dataclass(frozen=True)
class CutParams:
    """Tunables of the part filter and of the eye/mouth cut (template frame, cm). The cut's
    thresholds must agree with each other: they are all here."""

    opening_front_depth: float = 0.4  #: template openings: loops in the front part of the depth range...
    opening_max_width: float = 0.5  #: ...narrower than this fraction of the template's width...
    opening_min_loop: int = 6  #: ...with at least this many vertices
    core_percentile: float = 60.0  #: a custom template's face core: vertices in front of this depth percentile
    ao_hidden: float = 0.03  #: hidden-vertex threshold on ambient occlusion normalised to [0, 1]
    ao_visible_premerge: float = 0.15  #: before merging: a vertex this visible counts as seen
    min_component_area: float = 0.1  #: parts with less area than this fraction of the largest are dropped
    min_visible_fraction: float = 0.5  #: parts with fewer visible vertices than this are interior
    glued_shared_max: float = 0.9  #: small parts sharing less of their border than this are glued on
    post_cut_min_area: float = 0.2  #: after the cut: fragments below this fraction of the largest go
    margin: float = 0.08  #: the opening polygon grown by this fraction for the cut
    eye_depth_cm: float = 3.5  #: how deep behind an opening's rim faces are cut
    mouth_depth_cm: float = 4.5
    front_window_cm: float = 4.0  #: how far in front of an opening's rim faces are cut
    existing_grow: float = 1.5  #: an input hole whose centre lies in the opening grown this much...
    existing_front_cm: float = 3.0  #: ...at most this far in front of the rim...
    existing_max_size: float = 4.0  #: ...at most this many opening sizes wide, is the opening itself
    existing_min_loop: int = 4
    hidden_grow: float = 1.8  #: hidden faces (mouth bag, sockets) removed within this grown polygon
    nudge_radius: float = 1.8  #: local ICP patch: opening radius times this (at least nudge_min_cm)
    nudge_min_cm: float = 1.5
    nudge_near: float = 2.0  #: input points within this times the patch radius
    nudge_min_points: int = 30
    nudge_iters: int = 15
    nudge_quantile: float = 0.8
    nudge_scale: tuple = (0.75, 1.3)
    nudge_max_shift: float = 0.8  #: of the patch radius; more, or a larger rotation: keep the rigid placement
    nudge_max_angle_deg: float = 25.0
    loop_count_grow: float = 2.0  #: an output loop counts as a facial opening within this grown polygon
    loop_count_depth_cm: float = 5.0


CUT = CutParams()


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
        if (c[2] > v[:, 2].max() - CUT.opening_front_depth * zr and ext[0] < CUT.opening_max_width * np.ptp(v[:, 0])
                and len(lp) >= CUT.opening_min_loop):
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
        core = vc[:, 2] > np.percentile(vc[used, 2], CUT.core_percentile)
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
    pose: dict = field(default_factory=dict)
    pose_candidates: list = field(default_factory=list)
    confidence: float = 1.0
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


def axes_rotation(front: str | None = None, up: str | None = None) -> np.ndarray:
    """The axis rotation (3, 3) taking the input's ``front`` axis to +z and ``up`` to +y
    ('+x', '-z', ...; either may be None: the first matching axis rotation is taken)."""
    f, u = parse_axis(front), parse_axis(up)
    if f is not None and u is not None and abs(float(f @ u)) > 0.5:
        raise UsageError("--up and --front must be different axes")
    for R in _CUBE:
        if (u is None or np.allclose(R @ u, [0, 1, 0])) and (f is None or np.allclose(R @ f, [0, 0, 1])):
            return R
    raise UsageError("--up and --front must be different axes")  # unreachable for valid axes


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


@dataclass(frozen=True)
class AlignParams:
    """Tunables of the pose search: a staged similarity ICP of the input onto the template from
    many initial poses, then a choice among the distinct poses found (distances in cm)."""

    n_samples: int = 6000  #: input surface samples used by the ICP
    fwd_quantile: float = 0.85  #: ICP pairs kept, input -> template (closest fraction)
    rev_quantile: float = 0.7  #: ICP pairs kept, template face core -> input
    rev_weight: float = 1.0  #: weight of the reverse pairs
    score_fwd_quantile: float = 0.9  #: trimmed-mean score, input -> template
    score_rev_quantile: float = 0.8  #: trimmed-mean score, template core -> input
    scale_step: float = 2.0  #: the scale may change by at most this factor per ICP step
    core_points: int = 1500  #: template core points of the cheap stages
    core_fine_points: int = 4000  #: template core points of the final fit and of the coverage
    #: (input points, core points, ICP iterations, distinct poses kept) per pruning stage
    stages: tuple = ((250, 250, 3, 12), (700, 600, 8, 4))
    final_iters: int = 30
    final_stride: int = 3  #: every n-th input sample in the final fit
    distinct_angle_deg: float = 30.0  #: poses closer than this (and distinct_shift) are one pose
    distinct_shift_cm: float = 4.0
    distinct_scale_ratio: float = 1.25
    coverage_quantile: float = 0.9  #: trimmed mean of the coverage (template core -> input)
    bust_scale: float = 2.0  #: a bust spans ~2x a head: extra initial scale when units are guessed
    scale_guess_min_ratio: float = 1.4  #: add an initial scale only if it differs by more than this
    crop_trigger_cm: float = 0.5  #: median fit above which the top-crop search (busts) runs
    crop_trigger_relief: float = 0.5  #: ...or face relief below which it runs
    crop_keep: int = 2  #: distinct poses of each crop judged
    final_keep: int = 3  #: distinct poses (besides the whole search's best) refined at the end
    crop_fraction: float = 0.55  #: the kept top part of the extent along the candidate up axis
    crop_min_points: int = 500
    crop_max_kept: float = 0.9  #: skip crops that keep more than this fraction
    crop_up_cos: float = 0.8  #: initial rotations whose up is within this cosine of the crop axis
    face_refine_iters: int = 20  #: final ICP on the input inside the template face core's box (0: off)
    face_box_margin_cm: float = 1.0
    face_refine_tolerance: float = 0.05  #: keep the face refinement unless it worsens the score more
    neck_margin_cm: float = 1.0  #: input below the template's neck bottom by more than this is not fitted
    fit_weight: float = 0.5  #: weight of the median fit in the score (it favours shrinking busts)
    stage_relief_stride: int = 4  #: every n-th relief sample in the pruning stages
    relief_weight: float = 2.0  #: cm of score per unit of missing face relief (1 - correlation)
    confidence_warn: float = 0.5  #: below this confidence a warning names the --front/--up fix
    confidence_relief: tuple = (0.3, 0.6)  #: face relief mapped to confidence 0..1
    confidence_margin: float = 0.5  #: score margin over the best other orientation for confidence 1
    other_pose_deg: float = 45.0  #: a candidate this far in rotation is another orientation
    poor_fit_cm: float = 1.0  #: median fit above which a warning is given
    #: face evidence = relief correlation (best over proportions) - coverage / 1 cm; below this the mesh is
    #: not a face (measured: wild heads 0.37..0.68, a 35 % wider avatar 0.34; box -0.11, sphere -0.4, hand -0.56)
    face_min_evidence: float = 0.1
    face_max_fit_cm: float = 2.0  #: a median fit above this is not a face either


@dataclass(frozen=True)
class ReliefParams:
    """The face's depth relief: front-most depth on an xy grid over the template's face core, with
    a quadratic trend removed (a sphere or box has none; nose, eye sockets and mouth do)."""

    cell_cm: float = 0.8
    n_samples: int = 40000  #: input surface samples for the depth map
    margin_cm: float = -0.5  #: grow (+) or shrink (-) the core's xy box
    min_cells: int = 40  #: fewer filled cells: no evidence (correlation 0)
    scales_x: tuple = (0.8, 0.9, 1.0, 1.12, 1.25)  #: face proportions tried for the is-it-a-face evidence
    scales_y: tuple = (0.9, 1.0, 1.12)


ALIGN = AlignParams()
RELIEF = ReliefParams()


class _Fitter:
    """Symmetric similarity ICP of input points onto the template."""

    def __init__(self, tpl: StdTemplate, pts: np.ndarray, params: AlignParams = ALIGN):
        self.tpl = tpl
        self.pts = pts
        self.p = params
        self.tree_in = cKDTree(pts)
        core = tpl.vertices[tpl.core]
        self.core = core[:: max(1, len(core) // params.core_points)]
        self.core_fine = core[:: max(1, len(core) // params.core_fine_points)]

    def score(self, s, R, t, pts=None, core=None) -> float:
        pts = self.pts if pts is None else pts
        core = self.core if core is None else core
        d1, _ = self.tpl.tree.query(s * pts @ R.T + t)
        back = ((core - t) @ R) / s
        d2, _ = self.tree_in.query(back)
        d2 = d2 * s
        q1, q2 = np.quantile(d1, self.p.score_fwd_quantile), np.quantile(d2, self.p.score_rev_quantile)
        return float(d1[d1 <= q1].mean() + self.p.rev_weight * d2[d2 <= q2].mean())

    def coverage(self, s, R, t) -> float:
        """Trimmed mean distance (cm) from the template's face core to the whole input."""
        back = ((self.core_fine - t) @ R) / s
        d, _ = self.tree_in.query(back)
        d = d * s
        return float(d[d <= np.quantile(d, self.p.coverage_quantile)].mean())

    def icp(self, s, R, t, iters=20, pts=None, core=None):
        pts = self.pts if pts is None else pts
        core = self.core if core is None else core
        tv = self.tpl.vertices
        p = self.p
        for _ in range(iters):
            y = s * pts @ R.T + t
            d1, j1 = self.tpl.tree.query(y)
            back = ((core - t) @ R) / s
            d2, j2 = self.tree_in.query(back)
            d2 = d2 * s
            m1 = d1 <= max(np.quantile(d1, p.fwd_quantile), 1e-9)
            m2 = d2 <= max(np.quantile(d2, p.rev_quantile), 1e-9)
            src = np.concatenate([pts[m1], self.pts[j2[m2]]])
            dst = np.concatenate([tv[j1[m1]], core[m2]])
            w = np.concatenate([np.ones(int(m1.sum())), np.full(int(m2.sum()), p.rev_weight)])
            s2, R2, t2 = similarity_transform(src, dst, w, scale_range=(s / p.scale_step, s * p.scale_step))
            conv = abs(s2 / s - 1) < 1e-5 and np.abs(R2 - R).max() < 1e-5 and np.abs(t2 - t).max() < 1e-4
            s, R, t = s2, R2, t2
            if conv:
                break
        return s, R, t


def _rot_angle(R1: np.ndarray, R2: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))))


def _distinct(res: list, n: int, params: AlignParams) -> list:
    """The n best of (score, s, R, t) sorted by score, skipping near-duplicates of better ones."""
    out: list = []
    for r in sorted(res, key=lambda q: q[0]):
        dup = any(_rot_angle(r[2], o[2]) < params.distinct_angle_deg
                  and abs(math.log(r[1] / o[1])) < math.log(params.distinct_scale_ratio)
                  and float(np.linalg.norm(r[3] - o[3])) < params.distinct_shift_cm for o in out)
        if not dup:
            out.append(r)
        if len(out) >= n:
            break
    return out


def _search(tpl: StdTemplate, pts: np.ndarray, fit: _Fitter, rots: list, units_auto: bool,
            params: AlignParams = ALIGN, sizes: FaceSize | None = None, evidence=None) -> list:
    """Staged similarity-ICP search over initial rotations and scales -> distinct (score, s, R, t)
    poses, best first (the last stage's number of them)."""
    sizes = FACE_SIZE if sizes is None else sizes
    c0 = pts.mean(axis=0)
    scales = [1.0]
    ext = float(np.max(np.ptp(pts, axis=0)))
    lo, hi = sizes.search_extent_cm
    if units_auto and not lo < ext < hi:  # implausible head size: units are a guess
        s_ext = sizes.typical_extent_cm / max(ext, 1e-12)
        for k in (1.0, params.bust_scale):  # a face or head fills the extent; a bust is ~2x a head
            if abs(math.log(k * s_ext)) > math.log(params.scale_guess_min_ratio):
                scales.append(k * s_ext)
    tc_all = tpl.vertices.mean(axis=0)
    tc_core = tpl.vertices[tpl.core].mean(axis=0)
    pool = [(s, R, tc - s * R @ c0) for R in rots for s in scales for tc in (tc_all, tc_core)]
    rng2 = np.random.default_rng(2)
    res: list = []
    for npts, ncore, iters, keep_n in params.stages:
        P = pts[rng2.choice(len(pts), size=min(npts, len(pts)), replace=False)]
        Cc = fit.core[:: max(1, len(fit.core) // ncore)]
        res = []
        for s, R, t in pool:
            s, R, t = fit.icp(s, R, t, iters=iters, pts=P, core=Cc)
            sc = fit.score(s, R, t, P, Cc) + (0.0 if evidence is None else evidence(s, R, t))
            res.append((sc, s, R, t))
        res = _distinct(res, keep_n, params)
        pool = [(s, R, t) for _, s, R, t in res]
    return res


def _relief(pts: np.ndarray, box: tuple, params: ReliefParams = RELIEF) -> np.ndarray:
    """Detrended front-most depth (cm) per xy cell of ``box`` (x0, x1, y0, y1); NaN where empty."""
    x0, x1, y0, y1 = box
    c = params.cell_cm
    nx, ny = max(2, int(round((x1 - x0) / c))), max(2, int(round((y1 - y0) / c)))
    ix = np.floor((pts[:, 0] - x0) / c).astype(np.int64)
    iy = np.floor((pts[:, 1] - y0) / c).astype(np.int64)
    ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    D = np.full(nx * ny, -np.inf)
    np.maximum.at(D, iy[ok] * nx + ix[ok], pts[ok, 2])
    gx, gy = np.meshgrid(x0 + c * (np.arange(nx) + 0.5), y0 + c * (np.arange(ny) + 0.5))
    gx, gy = gx.ravel(), gy.ravel()
    fin = np.isfinite(D)
    if fin.sum() < params.min_cells:
        return np.full(nx * ny, np.nan)
    A = np.stack([np.ones_like(gx), gx, gy, gx * gx, gy * gy, gx * gy], axis=1)
    coef, *_ = np.linalg.lstsq(A[fin], D[fin], rcond=None)
    out = np.full(nx * ny, np.nan)
    out[fin] = D[fin] - A[fin] @ coef
    return out


def _relief_box(tpl: StdTemplate, params: ReliefParams = RELIEF) -> tuple:
    core = tpl.vertices[tpl.core]
    m = params.margin_cm
    return (float(core[:, 0].min() - m), float(core[:, 0].max() + m),
            float(core[:, 1].min() - m), float(core[:, 1].max() + m))


def _relief_match(tpl_relief: np.ndarray, pts_canon: np.ndarray, box: tuple,
                  params: ReliefParams = RELIEF) -> tuple[float, float]:
    """(correlation, amplitude ratio) of the input's face relief against the template's."""
    r = _relief(pts_canon, box, params)
    ok = np.isfinite(r) & np.isfinite(tpl_relief)
    if ok.sum() < params.min_cells:
        return 0.0, 0.0
    a = tpl_relief[ok] - tpl_relief[ok].mean()
    b = r[ok] - r[ok].mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    if den <= 1e-12:
        return 0.0, 0.0
    return float(a @ b) / den, float(np.std(b) / max(np.std(a), 1e-12))


@dataclass
class _Pose:
    s: float
    R: np.ndarray
    t: np.ndarray
    fit_cm: float = 0.0  #: median distance input -> template
    coverage_cm: float = 0.0  #: trimmed mean distance template face core -> input
    relief: float = 0.0  #: face relief correlation with the template's
    relief_amp: float = 0.0
    score: float = 0.0  #: what the choice minimises
    relief_scaled: float = 0.0  #: the best relief correlation over face proportions (RELIEF.scales_*)
    evidence: float = 0.0  #: relief_scaled - coverage (cm): below AlignParams.face_min_evidence, not a face
    source: str = "whole"
    fitter: _Fitter | None = None  #: the fitter (input points) that found the pose

    def summary(self) -> dict:
        fr = _axis_name(self.R.T @ np.array([0.0, 0.0, 1.0]))
        up = _axis_name(self.R.T @ np.array([0.0, 1.0, 0.0]))
        return {"front": fr, "up": up, "fit_cm": round(self.fit_cm, 3), "coverage_cm": round(self.coverage_cm, 3),
                "relief": round(self.relief, 3), "score": round(self.score, 3), "search": self.source}


def _confidence(best: _Pose, cands: list[_Pose], params: AlignParams = ALIGN) -> tuple[float, _Pose | None]:
    """Confidence in [0, 1] that ``best`` is the face's pose, and the best other orientation.

    The weaker of two pieces of evidence: the face relief found (nose, eye sockets, mouth) and
    the score margin over the best candidate facing or pointing up elsewhere."""
    lo, hi = params.confidence_relief
    c_relief = float(np.clip((best.relief - lo) / (hi - lo), 0.0, 1.0))
    others = [c for c in cands if c is not best and _rot_angle(c.R, best.R) > params.other_pose_deg]
    if not others:
        return round(c_relief, 3), None
    other = min(others, key=lambda c: c.score)
    c_margin = float(np.clip((other.score - best.score) / params.confidence_margin, 0.0, 1.0))
    return round(min(c_relief, c_margin), 3), other


def _axis_name(v: np.ndarray) -> str:
    """Nearest axis name ('+x', '-z', ...) of a direction in the input frame."""
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] >= 0 else "-") + "xyz"[k]


def _align(v: np.ndarray, f: np.ndarray, tpl: StdTemplate, k_units: float, units_auto: bool,
           up: np.ndarray | None, front: np.ndarray | None,
           params: AlignParams = ALIGN) -> tuple[_Pose, list[_Pose]]:
    """Similarity (s, R, t) mapping user-frame (cm-converted) points onto the template.

    Returns the chosen pose and every distinct candidate (best first). Each candidate is scored
    by its coverage of the template's face core, its median fit and its face relief (nose, eye
    sockets, mouth: independent of the ICP's own objective); the lowest score wins.
    """
    x = v * k_units
    pts = _sample_surface(x, f, params.n_samples, seed=0)
    dense = _sample_surface(x, f, RELIEF.n_samples, seed=1)
    c0 = pts.mean(axis=0)
    fit = _Fitter(tpl, pts, params)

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
        for B in (np.eye(3), E.T):
            for Q in _CUBE:
                rots.append(Q @ B)
    box = _relief_box(tpl)
    tpl_relief = _relief(_sample_surface(tpl.vertices, tpl.faces, RELIEF.n_samples, seed=1), box)

    y_floor = float(tpl.vertices[:, 1].min()) - params.neck_margin_cm

    coarse = dense[:: params.stage_relief_stride]

    def missing_relief(s, R, t) -> float:
        """The pruning stages rank poses by their ICP score plus the face relief they lack, so
        a face that the similarity fit matches badly (stylized proportions) is not pruned."""
        return params.relief_weight * (1.0 - _relief_match(tpl_relief, s * coarse @ R.T + t, box)[0])

    def judge(p: _Pose) -> _Pose:
        """Score a pose on the whole input: coverage of the face core, median fit, face relief."""
        s, R, t = p.s, p.R, p.t
        y = s * pts @ R.T + t
        head = y[:, 1] > y_floor  # shoulders below the template's neck are no part of the fit
        p.fit_cm = float(np.median(tpl.tree.query(y[head] if head.sum() >= params.crop_min_points else y)[0]))
        p.coverage_cm = fit.coverage(s, R, t)
        p.relief, p.relief_amp = _relief_match(tpl_relief, s * dense @ R.T + t, box)
        p.score = p.coverage_cm + params.fit_weight * p.fit_cm + params.relief_weight * (1.0 - p.relief)
        return p

    def refine(p: _Pose) -> _Pose:
        """Final ICP on the points that found the pose (a crop stays a crop), judged again."""
        fitter = p.fitter
        s, R, t = fitter.icp(p.s, p.R, p.t, iters=params.final_iters, pts=fitter.pts[:: params.final_stride],
                             core=fitter.core_fine)
        return judge(_Pose(s, R, t, source=p.source))

    core = tpl.vertices[tpl.core]
    lo, hi = core.min(axis=0) - params.face_box_margin_cm, core.max(axis=0) + params.face_box_margin_cm

    def face_refine(p: _Pose) -> _Pose:
        """The chosen pose refined on the input's face only (inside the face core's box): necks,
        shoulders and hair no longer pull the eyes and mouth off the template's."""
        y = p.s * pts @ p.R.T + p.t
        inside = np.all((y > lo) & (y < hi), axis=1)
        if inside.sum() < params.crop_min_points:
            return p
        face = _Fitter(tpl, pts[inside], params)
        s, R, t = face.icp(p.s, p.R, p.t, iters=params.face_refine_iters, pts=face.pts, core=face.core_fine)
        q = judge(_Pose(s, R, t, source=p.source + " + face"))
        return q if q.score <= p.score + params.face_refine_tolerance else p

    def distinct(poses: list[_Pose]) -> list[_Pose]:
        uniq: list[_Pose] = []
        for p in sorted(poses, key=lambda q: q.score):
            if not any(_rot_angle(p.R, o.R) < params.distinct_angle_deg
                       and float(np.linalg.norm(p.t - o.t)) < params.distinct_shift_cm for o in uniq):
                uniq.append(p)
        return uniq

    found = [judge(_Pose(s, R, t, source="whole", fitter=fit))
             for _, s, R, t in _search(tpl, pts, fit, rots, units_auto, params, evidence=missing_relief)]
    first = min(found, key=lambda q: q.score)
    best = refine(first)
    # closed busts: shoulders can pull the whole-mesh fit to a wrong pose. When the fit is
    # poor or the face relief weak, also fit the top part along each axis (head + neck)
    if best.fit_cm > params.crop_trigger_cm or best.relief < params.crop_trigger_relief:
        for ax in np.concatenate([np.eye(3), -np.eye(3)]):
            proj = pts @ ax
            keep = proj > proj.max() - params.crop_fraction * np.ptp(proj)
            if keep.sum() < params.crop_min_points or keep.mean() > params.crop_max_kept:
                continue
            r_up = [R for R in rots if float((R @ ax)[1]) > params.crop_up_cos]
            if not r_up:
                continue
            sub = _Fitter(tpl, pts[keep], params)
            found += [judge(_Pose(s, R, t, source="top-crop " + _axis_name(ax), fitter=sub))
                      for _, s, R, t in _search(tpl, sub.pts, sub, r_up, True, params,
                                                evidence=missing_relief)[: params.crop_keep]]
    # the stage poses are judged as found; the few best distinct ones are refined and judged again
    final = distinct([best] + [refine(p) for p in distinct(found)[: params.final_keep] if p is not first])
    rest = [p for p in distinct(found) if all(_rot_angle(p.R, q.R) > params.distinct_angle_deg for q in final)]
    uniq = final + rest
    if params.face_refine_iters:
        uniq[0] = face_refine(uniq[0])
    # is it a face at all? the relief again, allowing other proportions (artists' heads), against coverage
    b = uniq[0]
    canon = b.s * dense @ b.R.T + b.t
    b.relief_scaled = max(_relief_match(tpl_relief, canon * [1.0 / sx, 1.0 / sy, 1.0], box)[0]
                          for sx in RELIEF.scales_x for sy in RELIEF.scales_y)
    b.evidence = b.relief_scaled - b.coverage_cm
    return b, uniq


# --------------------------------------------------------------------------- cut

def _nudge_loop(tpl: StdTemplate, loop: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Move a template opening loop onto the (aligned) input by a local similarity ICP."""
    tv = tpl.vertices
    lc = tv[loop].mean(axis=0)
    c = CUT
    rad = float(np.max(np.linalg.norm(tv[loop][:, :2] - lc[:2], axis=1)))
    r = max(c.nudge_radius * rad, c.nudge_min_cm)
    patch = tv[np.linalg.norm(tv - lc, axis=1) < r]
    near = x[np.linalg.norm(x - lc, axis=1) < c.nudge_near * r]
    loop_pts = tv[loop]
    if len(near) < c.nudge_min_points or len(patch) < c.nudge_min_points:
        return loop_pts
    tree = cKDTree(near)
    s, R, t = 1.0, np.eye(3), np.zeros(3)
    for _ in range(c.nudge_iters):
        y = s * patch @ R.T + t
        d, j = tree.query(y)
        m = d <= max(np.quantile(d, c.nudge_quantile), 1e-9)
        s, R, t = similarity_transform(patch[m], near[j[m]], scale_range=c.nudge_scale)
    shift = s * lc @ R.T + t - lc
    ang = math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    if np.linalg.norm(shift) > c.nudge_max_shift * r or ang > c.nudge_max_angle_deg:  # implausible: keep the rigid placement
        return loop_pts
    return s * loop_pts @ R.T + t


def _cut_openings(x: np.ndarray, f: np.ndarray, ao: np.ndarray, tpl: StdTemplate,
                  params: CutParams = CUT) -> tuple[np.ndarray, dict]:
    """Mask of faces to remove for the eye/mouth openings, and per-opening status."""
    c = params
    remove = np.zeros(len(f), bool)
    status = {}
    if not tpl.openings:
        return remove, status
    cen = face_centroids(x, f)
    hidden_face = np.all(ao[f] < c.ao_hidden, axis=1)
    loops = boundary_loops(f)
    for name, loop in tpl.openings.items():
        lp = _nudge_loop(tpl, loop, x)
        c2 = lp[:, :2].mean(axis=0)
        poly = lp[:, :2]
        zc = float(lp[:, 2].mean())
        size = float(np.max(np.linalg.norm(poly - c2, axis=1)))
        depth = c.eye_depth_cm if name.startswith("eye") else c.mouth_depth_cm
        # an opening the input already has?
        have = False
        big = c2 + (poly - c2) * c.existing_grow
        for bl in loops:
            pc = x[bl].mean(axis=0)
            ext = float(np.max(np.ptp(x[bl][:, :2], axis=0)))
            if (_points_in_polygon(pc[None, :2], big)[0] and zc - depth < pc[2] < zc + c.existing_front_cm
                    and ext < c.existing_max_size * size and len(bl) >= c.existing_min_loop):
                have = True
                break
        zwin = (cen[:, 2] > zc - depth) & (cen[:, 2] < zc + c.front_window_cm)
        inner = c2 + (poly - c2) * (1.0 + c.margin)
        inside = zwin & _points_in_polygon(cen[:, :2], inner)
        wide = c2 + (poly - c2) * c.hidden_grow
        deep = (cen[:, 2] > zc - 2 * depth) & (cen[:, 2] < zc + c.front_window_cm)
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
                      min_area: float = CUT.min_component_area) -> np.ndarray:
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
        vis = np.bincount(lab[lab >= 0], weights=(ao[lab >= 0] >= CUT.ao_hidden).astype(float), minlength=n)
        cnt = np.bincount(lab[lab >= 0], minlength=n)
        frac = vis / np.maximum(cnt, 1)
        big = int(np.argmax(area))
        keep_c &= (frac >= CUT.min_visible_fraction) | (np.arange(n) == big)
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
                     facekit: str | Path | None = None, quiet: bool = False) -> tuple[Mesh, StandardizeReport]:
    """Standardize one face mesh (see module docstring). Returns (Mesh in cm, template frame; report).

    units: 'mm'|'cm'|'m'|'auto'; up/front: axis overrides in the input frame ('+y', '-z', ...);
    cut: 'auto' (cut eyes/mouth) or 'none'; cut_mask: vertex indices (array or file of
    integers / JSON list) to remove instead of the automatic cut; max_faces: decimate larger
    inputs first (the output keeps original vertices only, so the mapping stays exact).
    Warnings (uncertain pose, poor fit, odd size) go to ``report.warnings`` and, unless ``quiet``,
    to stderr. A mesh that does not look like a face raises MeshError (unless up/front are given).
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
    pose, cands = _align(v, f, tpl, k_units, units == "auto", up_v, front_v)
    s, R, t, err = pose.s, pose.R, pose.t, pose.fit_cm
    rep.scale, rep.fit_error_cm = float(s), err
    rep.pose = {**pose.summary(), "face_evidence": round(pose.evidence, 3)}
    rep.pose_candidates = [c.summary() for c in cands[:4]]
    rep.confidence, other = _confidence(pose, cands)
    fixed = up_v is not None or front_v is not None
    if pose.evidence < ALIGN.face_min_evidence or pose.fit_cm > ALIGN.face_max_fit_cm:
        what = (f"no face found (nose, eye and mouth relief {pose.relief_scaled:.2f}, template face coverage "
                f"{pose.coverage_cm:.2f} cm, fit {pose.fit_cm:.2f} cm)")
        ext = float(np.max(np.ptp(v[np.unique(f)], axis=0))) * k_units if len(f) else 0.0
        lo, hi = FACE_SIZE.search_extent_cm
        if units != "auto" and not lo < ext < hi:  # the given units make it no face-sized thing
            raise MeshError(f"does not look like a face in --units {units}: {ext:.3g} cm across (a face with some "
                            f"head is {lo:g}-{hi:g} cm); check --units (or --units auto)", path)
        if not fixed:  # with the user's axes it is taken as a face, with a warning
            raise MeshError(f"does not look like a face: {what}; if it is one, pass its --front/--up", path)
        rep.warnings.append(f"{what}: is the mesh a face?")
    if rep.confidence < ALIGN.confidence_warn:
        hint = ("check --front/--up" if fixed or other is None else
                f"if the face is wrong, pass its axes, e.g. --front {other.summary()['front']} --up {other.summary()['up']}")
        rep.warnings.append(f"uncertain pose (confidence {rep.confidence:.2f}): face found looking {rep.pose['front']}, "
                            f"up {rep.pose['up']} in the input's axes; {hint}")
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
        keep = _component_filter(x, f, None, min_area=CUT.post_cut_min_area)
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
    lo, hi = FACE_SIZE.output_extent_cm
    if not lo < ext < hi:
        rep.warnings.append(f"implausible size after standardization ({ext:.1f} cm): check --units")
    if err > ALIGN.poor_fit_cm:
        rep.warnings.append(f"poor fit to the template (median {err:.2f} cm): check --up/--front")
    s_lo, s_hi = FACE_SIZE.explicit_units_scale
    if units != "auto" and not s_lo <= rep.scale <= s_hi:
        rep.warnings.append(f"the face fitted at {rep.scale:.3g}x its size in the given --units {units}: "
                            "the units are probably wrong (or try --units auto)")
    for w in rep.warnings if not quiet else ():
        warn(f"{path or 'mesh'}: standardization: {w}")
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
    small = area < CUT.min_component_area * area.max()
    if not small.any():
        return np.ones(len(f), bool)
    vis = np.bincount(lab[lab >= 0], weights=(ao[lab >= 0] >= CUT.ao_visible_premerge).astype(float), minlength=n)
    cnt = np.bincount(lab[lab >= 0], minlength=n)
    hidden = vis / np.maximum(cnt, 1) < CUT.min_visible_fraction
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
    glued = (bsh > 0) & (shared < CUT.glued_shared_max)
    drop = small & (hidden | glued)
    return ~drop[flab]


def _count_facial_loops(x: np.ndarray, loops: list[np.ndarray], tpl: StdTemplate) -> int:
    """Boundary loops that sit at one of the template's eye/mouth openings."""
    k = 0
    for lp in tpl.openings.values():
        poly = tpl.vertices[lp]
        c2 = poly[:, :2].mean(axis=0)
        big = c2 + (poly[:, :2] - c2) * CUT.loop_count_grow
        zc = poly[:, 2].mean()
        for bl in loops:
            pc = x[bl].mean(axis=0)
            if _points_in_polygon(pc[None, :2], big)[0] and abs(pc[2] - zc) < CUT.loop_count_depth_cm:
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
