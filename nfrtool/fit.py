"""Classical, model-free ICT FaceKit rig fitting (the baseline NFR is compared with).

Everything here works on plain numpy arrays in the *canonical ICT frame*: centimetres,
face looking +z, up +y, roughly centred (what :func:`nfrtool.standardize.standardize_mesh`
produces). ``rig`` is an :class:`nfrtool.ict.ICTRig`, normally restricted to a template
(``rig.restrict(make_template(rig, 'high' | 'low'))``); the full rig works too but is slow.

* :func:`fit_neutral` -- similarity transform + identity (+ a little expression) by
  two-way closest-point ICP and regularised linear least squares (similarity linearised
  and solved with the coefficients), then a non-rigid
  refinement of the template onto the mesh (Laplacian-smooth offsets, decreasing
  stiffness), and the mesh -> fitted-template correspondence.
* :func:`blendshape_deltas` -- the 53 ICT expression displacements carried onto the mesh
  (deformation-gradient Poisson solve softly anchored to barycentric copying, with a
  distance falloff so far-away parts stay still).
* :func:`fit_expressions` -- inverse rig on a sequence of meshes of any topology, no
  neutral given: shared identity and pose, per-frame expression weights in [0, 1]. The
  frames' vertices are treated as material points: one embedding per vertex on the
  template, shared by all frames, fitted with the rig by variable-projected Gauss-Newton
  (closest points alone cannot see motion along the surface).
* :func:`retarget_with_rig` -- linear-rig retargeting between two meshes of any topology.

Model: the fitted template in the mesh's frame is
``X = s * (neutral + identity.T @ w_id + expression.T @ w_ex) @ R.T + t``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from .errors import UsageError
from .geometry import (
    edges_with_counts,
    face_areas,
    face_normals,
    gradient_operator,
    similarity_transform,
    vertex_areas,
    vertex_normals,
)

__all__ = ["NeutralFit", "ExpressionFit", "Correspondence", "FitParams", "Opening", "closest_points", "fit_neutral",
           "mesh_to_template", "blendshape_deltas", "fit_expressions", "retarget_with_rig", "find_openings",
           "side_labels", "contour_pairs", "rim_correspondence", "relax_stretch", "noise_floor"]


# --------------------------------------------------------------------------- closest points

@dataclass
class Correspondence:
    """Closest point on a triangle mesh for each query point.

    triangle (Q,) int64 face index; bary (Q, 3) barycentric coordinates on that face;
    point (Q, 3) the closest point; distance (Q,) in the vertices' units (cm);
    on_boundary (Q,) bool: the closest point lies on a boundary edge of the mesh.
    """

    triangle: np.ndarray
    bary: np.ndarray
    point: np.ndarray
    distance: np.ndarray
    on_boundary: np.ndarray


def _closest_bary(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (n, 3) of the closest point on triangles T (n, 3, 3) to p (n, 3)."""
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    den = va + vb + vc
    den = np.where(np.abs(den) < 1e-30, 1e-30, den)
    v, w = vb / den, vc / den
    bary = np.stack([1 - v - w, v, w], 1)
    n = len(p)
    z, o = np.zeros(n), np.ones(n)

    def put(mask, bb):
        bary[mask] = bb[mask]

    def sdiv(x, y):
        return x / np.where(y == 0, 1.0, y)

    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = sdiv(d1, d1 - d3)
    put(m, np.stack([1 - t, t, z], 1))
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = sdiv(d2, d2 - d6)
    put(m, np.stack([1 - t, z, t], 1))
    m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t = sdiv(d4 - d3, (d4 - d3) + (d5 - d6))
    put(m, np.stack([z, 1 - t, t], 1))
    put((d1 <= 0) & (d2 <= 0), np.stack([o, z, z], 1))
    put((d3 >= 0) & (d4 <= d3), np.stack([z, o, z], 1))
    put((d6 >= 0) & (d5 <= d6), np.stack([z, z, o], 1))
    return bary


def _boundary_edge_mask(faces: np.ndarray) -> np.ndarray:
    """(F, 3) bool: edge k of face f (corners k, k+1) is a boundary edge."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return (counts[inv.reshape(-1)] == 1).reshape(3, -1).T


class _Surface:
    """A triangle mesh prepared for closest-point queries (KD-tree on face centroids)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, bmask: np.ndarray | None = None):
        self.v = np.asarray(vertices, np.float64)
        self.f = np.asarray(faces, np.int64)
        self.tri = self.v[self.f]
        self.tree = cKDTree(self.tri.mean(axis=1))
        self.bmask = _boundary_edge_mask(self.f) if bmask is None else bmask
        e = np.linalg.norm(self.tri - np.roll(self.tri, 1, axis=1), axis=2)
        self.max_edge = float(e.max()) if len(e) else 0.0
        self._fn = None
        self._subs: dict = {}
        self._sub_labels = None

    def without_label(self, labels: np.ndarray, bad: int):
        """(sub-surface, triangle ids) of the triangles with no vertex labelled ``bad``
        (boundary flags of the full mesh kept); None when every triangle qualifies or none does."""
        if labels is not self._sub_labels:
            self._subs, self._sub_labels = {}, labels
        if bad not in self._subs:
            keep = ~np.any(np.asarray(labels)[self.f] == bad, axis=1)
            if keep.all() or not keep.any():
                self._subs[bad] = None
            else:
                idx = np.flatnonzero(keep)
                self._subs[bad] = (_Surface(self.v, self.f[idx], self.bmask[idx]), idx)
        return self._subs[bad]

    @property
    def face_normals(self) -> np.ndarray:
        if self._fn is None:
            self._fn = face_normals(self.v, self.f)
        return self._fn

    def query(self, p: np.ndarray, k: int = 8) -> Correspondence:
        p = np.asarray(p, np.float64)
        k = int(min(k, len(self.f)))
        _, cand = self.tree.query(p, k=k)
        cand = cand.reshape(len(p), k)
        best_d = np.full(len(p), np.inf)
        best_t = np.zeros(len(p), np.int64)
        best_b = np.zeros((len(p), 3))
        for j in range(k):
            t = cand[:, j]
            T = self.tri[t]
            b = _closest_bary(T, p)
            d = np.linalg.norm(np.einsum("nk,nkd->nd", b, T) - p, axis=1)
            m = d < best_d
            best_d[m], best_t[m], best_b[m] = d[m], t[m], b[m]
        q = np.einsum("nk,nkd->nd", best_b, self.tri[best_t])
        # on edge k (corners k, k+1) <=> bary of the opposite corner (k+2) vanishes
        bm = self.bmask[best_t]
        on_b = np.zeros(len(p), bool)
        for kk in range(3):
            on_b |= bm[:, kk] & (best_b[:, (kk + 2) % 3] < 1e-6)
        return Correspondence(best_t, best_b, q, best_d, on_b)


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, k: int = 8) -> Correspondence:
    """Closest point on the mesh (vertices (V,3), faces (F,3)) for each of points (Q,3)."""
    return _Surface(vertices, faces).query(points, k=k)


# --------------------------------------------------------------------------- parameters

@dataclass(frozen=True)
class FitParams:
    """Tunables of the neutral fit's correspondence (lengths in cm unless said otherwise).

    Lips and eyelids (:func:`find_openings`): an opening is a boundary loop (the mouth slit,
    an eye), split at its two corners (extreme points along the face's left-right axis) into
    an upper and a lower side. ``side_radius``: vertices within this fraction of the
    opening's width (graph distance along the surface) of a side take that side's label;
    ``corner_margin``: a vertex must be closer to its side than to the other by this
    fraction of the width (vertices near the corners stay free). Labelled vertices only
    correspond to triangles of the other mesh that carry no vertex of the *other* side.
    ``match_dist``: a mesh loop matches a template opening when its centre lies within this
    fraction of the template opening's width and its width is within ``width_ratio`` (×, ÷).
    ``contour_weight``: weight of the rim-to-rim (arc-length) pairs in the non-rigid
    refinement, relative to all closest-point pairs of one direction (which sum to 1).
    ``exact_rims``: openings whose rim vertices
    take the template rim point at the same arc length (:func:`rim_correspondence`; on the
    ARKit face mesh this removes a zig-zag of the mouth rim in mouthFunnel, but closes the
    eyes less well in eyeBlink, hence the mouth only). ``rim_mode``: rim points paired by
    closest point on the other rim's same side (``"closest"``, corners on corners) or by equal
    normalised arc length (``"arc"``). ``rim_tol``: all this only for openings whose rims the
    fitted model misses (median rim-to-rim distance after the coefficient fit above this
    fraction of the opening's width): a mesh the rig already fits there keeps plain closest
    points (ICT's own faces, re-triangulated, are fitted better without), and only when the
    mesh's rim vertices lie farther than ``rim_fit_tol`` (median, units) from the model's
    surface (where the model fits the lips that closely, closest points are already right).
    ``corner_tol``: a
    mesh loop is an opening only when neither of its corners lies more than this fraction of the
    template opening's width *inside* the fitted template's corner along the left-right axis (a
    slit cut part-way along closed lips is not the mouth); ``corner_off_tol``: nor more than this
    fraction off that axis (up-down, depth). Corners *outside* the template's are bounded by
    ``width_ratio`` only: a mouth or eye wider than ICT's is still that opening (the ARKit face
    mesh's eyes are 1.2x ICT's, an artist's head's mouth 1.37x; without their labels the
    eyelids or lips were not kept apart).
    """

    side_radius: float = 0.35
    corner_margin: float = 0.06
    match_dist: float = 0.5
    width_ratio: float = 2.0
    contour_weight: float = 1.0
    sided: bool = True
    exact_rims: tuple[str, ...] = ("mouth",)
    rim_mode: str = "closest"
    rim_tol: float = 0.04
    rim_fit_tol: float = 0.01
    corner_tol: float = 0.15
    corner_off_tol: float = 0.35
    rigid_iters: int = 6
    rigid_wide_iters: int = 2
    rigid_wide: float = 2.0
    thr_factor: float = 4.0
    thr_min: float = 0.5
    refine_thr_factor: float = 5.0
    refine_thr_min: float = 0.2
    refine_thr_max: float = 1.0
    refine_eps: float = 1e-3
    final_thr: float = 1.0


DEFAULT_PARAMS = FitParams()


# --------------------------------------------------------------------------- lips and eyelids

#: side labels: 1/2 upper/lower lip, 3/4 upper/lower lid of the eye at +x, 5/6 at -x (0 = free)
OPENING_LABELS = {"mouth": (1, 2), "eye_pos_x": (3, 4), "eye_neg_x": (5, 6)}


def _conflict(label: int) -> int:
    """The label of the other side of the same opening (0 for 0)."""
    return 0 if label == 0 else (label + 1 if label % 2 else label - 1)


@dataclass
class Opening:
    """One opening of a mesh split at its corners.

    loop: (n,) boundary loop vertex ids; upper, lower: (m,) vertex ids of each side ordered
    from the corner at -x to the corner at +x, corners included in both; width: corner
    distance (units); labels: (upper, lower) side labels (see :data:`OPENING_LABELS`).
    """

    name: str
    loop: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    width: float
    labels: tuple[int, int]


def _split_loop(vertices: np.ndarray, loop: np.ndarray, ax: np.ndarray, ay: np.ndarray):
    """Split a boundary loop at its extreme points along ``ax``: (upper, lower, width), each
    side ordered from the -ax corner to the +ax corner (both corners included); upper is the
    side with the larger mean coordinate along ``ay``."""
    p = vertices[loop]
    u = p @ ax
    i0, i1 = int(np.argmin(u)), int(np.argmax(u))
    n = len(loop)
    a = loop[np.arange(i0, i0 + ((i1 - i0) % n) + 1) % n]  # i0 -> i1 forwards
    b = loop[np.arange(i1, i1 + ((i0 - i1) % n) + 1) % n][::-1]  # i0 -> i1 backwards
    if (vertices[a] @ ay).mean() < (vertices[b] @ ay).mean():
        a, b = b, a
    return a, b, float(np.linalg.norm(p[i1] - p[i0]))


def _template_openings(X: np.ndarray, faces: np.ndarray) -> list[Opening]:
    """Mouth and eye openings of the ICT template at positions X (rig frame: +x left-right,
    +y up): the outer boundary (largest loop) is skipped; the mouth is the widest loop near
    the midline, each eye the widest loop on its side above the mouth."""
    from .geometry import boundary_loops

    loops = [L for L in boundary_loops(faces) if len(L) >= 6]
    if len(loops) < 2:
        return []
    ext = [float(np.ptp(X[L], axis=0).max()) for L in loops]
    outer = int(np.argmax(ext))
    span = ext[outer]
    cands = [(L, X[L].mean(axis=0), float(np.ptp(X[L][:, 0]))) for i, L in enumerate(loops) if i != outer]
    out: list[Opening] = []
    ex, ey = np.eye(3)[0], np.eye(3)[1]
    mid = [c for c in cands if abs(c[1][0]) < 0.1 * span]
    mouth_y = None
    if mid:
        L, c, _ = max(mid, key=lambda c: c[2])
        up, lo, w = _split_loop(X, L, ex, ey)
        out.append(Opening("mouth", L, up, lo, w, OPENING_LABELS["mouth"]))
        mouth_y = c[1]
    for name, sgn in (("eye_pos_x", 1.0), ("eye_neg_x", -1.0)):
        side = [c for c in cands if sgn * c[1][0] > 0.1 * span and (mouth_y is None or c[1][1] > mouth_y)]
        if side:
            L, c, _ = max(side, key=lambda c: c[2])
            up, lo, w = _split_loop(X, L, ex, ey)
            out.append(Opening(name, L, up, lo, w, OPENING_LABELS[name]))
    return out


def find_openings(vertices: np.ndarray, faces: np.ndarray, template_X: np.ndarray, template_openings,
                  rotation: np.ndarray, params: FitParams = DEFAULT_PARAMS) -> list[Opening]:
    """The mesh's openings matching the template's (mouth slit, eyes), in the mesh frame.

    vertices (V, 3), faces (F, 3); template_X (Vt, 3): the template posed in the mesh frame;
    template_openings: :func:`_template_openings` of the template; rotation (3, 3): rig ->
    mesh rotation (its columns give the face's left-right and up axes in the mesh frame).
    A template opening without a mesh loop of similar place and width (a closed mouth, a mesh
    without eye holes) has no match and is left out.
    """
    from .geometry import boundary_loops

    ax, ay = rotation[:, 0], rotation[:, 1]
    loops = [L for L in boundary_loops(faces) if len(L) >= 4]
    used: set[int] = set()
    out: list[Opening] = []
    for to in template_openings:
        tc = template_X[to.loop].mean(axis=0)
        tw = float(np.ptp(template_X[to.loop] @ ax))
        best, best_d = None, np.inf
        for i, L in enumerate(loops):
            if i in used:
                continue
            p = vertices[L]
            w = float(np.ptp(p @ ax))
            d = float(np.linalg.norm(p.mean(axis=0) - tc))
            if d < params.match_dist * tw and 1 / params.width_ratio < w / max(tw, 1e-12) < params.width_ratio \
                    and d < best_d:
                best, best_d = i, d
        if best is None:
            continue
        up, lo, w = _split_loop(vertices, loops[best], ax, ay)
        dc = vertices[[up[0], up[-1]]] - template_X[[to.upper[0], to.upper[-1]]]  # (2, 3): -x, +x corner
        along = dc @ ax
        inward = np.array([along[0], -along[1]])  # > 0: the mesh's corner lies inside the template's
        off = np.linalg.norm(dc - along[:, None] * ax[None], axis=1)
        if inward.max() > params.corner_tol * tw or off.max() > params.corner_off_tol * tw:
            continue
        used.add(best)
        out.append(Opening(to.name, loops[best], up, lo, w, to.labels))
    return out


def side_labels(vertices: np.ndarray, faces: np.ndarray, openings, params: FitParams = DEFAULT_PARAMS) -> np.ndarray:
    """(V,) int8 side label of every vertex (0 = free; see :data:`OPENING_LABELS`): the side of
    the nearest rim (graph distance along the mesh's edges) within ``side_radius`` × width,
    when it is nearer than the other side's rim by ``corner_margin`` × width."""
    from scipy.sparse.csgraph import dijkstra

    V = len(vertices)
    lab = np.zeros(V, np.int8)
    if not openings:
        return lab
    e, _ = edges_with_counts(faces)
    ln = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    G = sp.coo_matrix((np.r_[ln, ln], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(V, V)).tocsr()
    for o in openings:
        r = params.side_radius * o.width
        corners = {int(o.upper[0]), int(o.upper[-1])}
        d = []
        for side in (o.upper, o.lower):
            src = np.array([i for i in side if int(i) not in corners], np.int64)
            if len(src) == 0:
                break
            d.append(dijkstra(G, directed=False, indices=src, min_only=True, limit=1.5 * r))
        if len(d) < 2:
            continue
        du, dl = d
        m = params.corner_margin * o.width
        lab[(du < r) & (du + m < dl) & (lab == 0)] = o.labels[0]
        lab[(dl < r) & (dl + m < du) & (lab == 0)] = o.labels[1]
    return lab


def _polyline_at(P: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Points (n, 3) at normalised arc lengths u (n,) in [0, 1] along the polyline P (m, 3)."""
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
    s = s / max(s[-1], 1e-12)
    return np.stack([np.interp(u, s, P[:, k]) for k in range(3)], 1)


def _closest_on_polyline(P: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For points q (n, 3) the closest point on the polyline P (m, 3): (segment j (n,), t (n,) in
    [0, 1]) with the point ``(1 - t) P[j] + t P[j + 1]``."""
    a, b = P[:-1], P[1:]
    ab = b - a
    t = np.einsum("nsd,sd->ns", q[:, None, :] - a[None], ab) / np.maximum(np.einsum("sd,sd->s", ab, ab), 1e-300)
    t = np.clip(t, 0.0, 1.0)
    d = np.linalg.norm(a[None] + t[..., None] * ab[None] - q[:, None, :], axis=-1)
    j = np.argmin(d, axis=1)
    return j, t[np.arange(len(q)), j]


def contour_pairs(template_X: np.ndarray, template_openings, vertices: np.ndarray, openings,
                  mode: str = "closest"):
    """Rim-to-rim pairs: every template rim vertex of a matched opening paired with a point on
    the same side of the mesh's rim: the closest one (``mode="closest"``; corners to corners),
    or the one at the same normalised arc length (``"arc"``). Returns (template vertex ids (n,),
    mesh-frame targets (n, 3))."""
    byname = {o.name: o for o in openings}
    ti, tg = [], []
    for to in template_openings:
        o = byname.get(to.name)
        if o is None:
            continue
        for ts, ms in ((to.upper, o.upper), (to.lower, o.lower)):
            Tp, Mp = template_X[ts], vertices[ms]
            if mode == "arc":
                tgt = _polyline_at(Mp, _arc_params(Tp))
            else:
                j, t = _closest_on_polyline(Mp, Tp)
                tgt = (1 - t)[:, None] * Mp[j] + t[:, None] * Mp[j + 1]
                tgt[0], tgt[-1] = Mp[0], Mp[-1]
            ti.append(ts)
            tg.append(tgt)
    if not ti:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    ti, tg = np.concatenate(ti), np.concatenate(tg)
    _, first = np.unique(ti, return_index=True)  # corners appear in both sides
    return ti[first], tg[first]


def _arc_params(P: np.ndarray) -> np.ndarray:
    """Normalised arc length (m,) in [0, 1] at the vertices of a polyline P (m, 3)."""
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
    return s / max(s[-1], 1e-12)


def rim_correspondence(template_X: np.ndarray, template_faces: np.ndarray, template_openings,
                       vertices: np.ndarray, openings, mode: str = "closest"):
    """Exact rim correspondence: every rim vertex of a matched mesh opening lands on the same
    side of the template's rim: its closest point there (``mode="closest"``; corners on
    corners) or the point at the same normalised arc length (``"arc"``).

    Returns (mesh vertex ids (n,), template triangle (n,), barycentric (n, 3)), the points
    lying on the template's boundary edges.
    """
    tf = np.asarray(template_faces, np.int64)
    byname = {o.name: o for o in openings}
    e2f: dict = {}
    v2f: dict = {}
    vi, tri, bar = [], [], []
    for to in template_openings:
        o = byname.get(to.name)
        if o is None:
            continue
        if not e2f:
            for f, (a, b, c) in enumerate(tf):
                for x, y in ((a, b), (b, c), (c, a)):
                    e2f.setdefault((min(x, y), max(x, y)), f)
                    v2f.setdefault(int(x), f)
        for ts, ms in ((to.upper, o.upper), (to.lower, o.lower)):
            if mode == "arc":
                ut = _arc_params(template_X[ts])
                um = _arc_params(vertices[ms])
                j = np.clip(np.searchsorted(ut, um, side="right") - 1, 0, len(ts) - 2)
                lam = np.clip((um - ut[j]) / np.maximum(ut[j + 1] - ut[j], 1e-12), 0.0, 1.0)
            else:
                j, lam = _closest_on_polyline(template_X[ts], vertices[ms])
                j[0], lam[0], j[-1], lam[-1] = 0, 0.0, len(ts) - 2, 1.0
            for m_id, a, b, lm in zip(ms, ts[j], ts[j + 1], lam):
                f = e2f.get((min(a, b), max(a, b)))
                w = np.zeros(3)
                if f is None:  # not one edge (a loop through a pinched vertex): the nearer end
                    a = a if lm < 0.5 else b
                    f = v2f.get(int(a))
                    if f is None:
                        continue
                    w[list(tf[f]).index(a)] = 1.0
                else:
                    w[list(tf[f]).index(a)] += 1.0 - lm
                    w[list(tf[f]).index(b)] += lm
                vi.append(int(m_id)), tri.append(f), bar.append(w)
    if not vi:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.array(vi, np.int64), np.array(tri, np.int64), np.array(bar)


def _face_labels(labels: np.ndarray | None, faces: np.ndarray) -> np.ndarray | None:
    """(F,) side label of each face: its vertices' one non-zero label (0 when none or mixed)."""
    if labels is None:
        return None
    fl = np.asarray(labels)[faces]
    mx, mn = fl.max(axis=1), np.where(fl > 0, fl, 127).min(axis=1)
    return np.where((mx > 0) & (mx == mn), mx, 0).astype(np.int8)


def _rim_gaps(template_X: np.ndarray, template_openings, vertices: np.ndarray, openings) -> dict:
    """{opening name: median distance (units) of the mesh's rim vertices to the same side of the
    template's rim}, for the matched openings."""
    byname = {o.name: o for o in openings}
    out = {}
    for to in template_openings:
        o = byname.get(to.name)
        if o is None:
            continue
        d = []
        for ts, ms in ((to.upper, o.upper), (to.lower, o.lower)):
            Tp, q = template_X[ts], vertices[ms]
            j, t = _closest_on_polyline(Tp, q)
            d.append(np.linalg.norm((1 - t)[:, None] * Tp[j] + t[:, None] * Tp[j + 1] - q, axis=1))
        out[o.name] = float(np.median(np.concatenate(d)))
    return out


def _query_sided(surf: _Surface, p: np.ndarray, qlab: np.ndarray | None, slab: np.ndarray | None,
                 k: int = 8) -> Correspondence:
    """Closest points on ``surf`` for points p (Q, 3) with side labels qlab (Q,): a labelled
    point only sees triangles with no vertex of the other side (surface labels slab (V,))."""
    if qlab is None or slab is None or not np.any(qlab):
        return surf.query(p, k=k)
    qlab = np.asarray(qlab)
    free = qlab == 0
    n = len(p)
    out = Correspondence(np.zeros(n, np.int64), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n), np.zeros(n, bool))

    def put(mask, c, tri_map=None):
        out.triangle[mask] = c.triangle if tri_map is None else tri_map[c.triangle]
        out.bary[mask], out.point[mask], out.distance[mask], out.on_boundary[mask] = (
            c.bary, c.point, c.distance, c.on_boundary)

    if free.any():
        put(free, surf.query(p[free], k=k))
    for L in np.unique(qlab[~free]):
        m = qlab == L
        sub = surf.without_label(slab, _conflict(int(L)))
        if sub is None:
            put(m, surf.query(p[m], k=k))
        else:
            s, tri_map = sub
            put(m, s.query(p[m], k=k), tri_map)
    return out


# --------------------------------------------------------------------------- small helpers

def _uniform_laplacian(faces: np.ndarray, n: int) -> sp.csr_matrix:
    e, _ = edges_with_counts(faces)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    A = (A + A.T).tocsr()
    deg = np.asarray(A.sum(axis=1)).reshape(-1)
    return (sp.eye(n) - sp.diags(1.0 / np.maximum(deg, 1)) @ A).tocsr()


def _bary_matrix(tri: np.ndarray, bary: np.ndarray, faces: np.ndarray, n: int) -> sp.csr_matrix:
    rows = np.repeat(np.arange(len(tri)), 3)
    return sp.csr_matrix((bary.reshape(-1), (rows, faces[tri].reshape(-1))), shape=(len(tri), n))


def _check_mesh(vertices, faces, what="mesh"):
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise UsageError(f"{what} vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise UsageError(f"{what} faces must be (F, 3), got {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise UsageError(f"{what} face index out of range")
    if not np.all(np.isfinite(v)):
        raise UsageError(f"{what} has non-finite vertices")
    return v, f


def _falloff(d: np.ndarray, near: float, far: float) -> np.ndarray:
    """1 below ``near``, 0 beyond ``far``, smoothstep between."""
    x = np.clip((d - near) / max(far - near, 1e-12), 0.0, 1.0)
    return 1.0 - x * x * (3 - 2 * x)


def _landmark_rows(rig) -> np.ndarray | None:
    """Template-local indices of LANDMARKS_68 (-1 where the template lacks one)."""
    from .ict import LANDMARKS_68

    lm = np.asarray(LANDMARKS_68, np.int64)
    if rig.vertex_ids is None:
        return lm
    pos = {int(g): i for i, g in enumerate(rig.vertex_ids)}
    return np.array([pos.get(int(g), -1) for g in lm], np.int64)


# --------------------------------------------------------------------------- the linear model

class _Model:
    """The rig's selected modes as a dense (K, V, 3) basis around the neutral."""

    def __init__(self, rig, use_identity: bool = True, use_expression: bool = True):
        parts, self.kinds = [], []
        if use_identity:
            parts.append(rig.identity)
            self.kinds += ["id"] * rig.identity.shape[0]
        if use_expression:
            parts.append(rig.expression)
            self.kinds += ["ex"] * rig.expression.shape[0]
        self.B = np.concatenate(parts, axis=0) if parts else np.zeros((0,) + rig.neutral.shape)
        self.neutral = rig.neutral
        self.kinds = np.array(self.kinds)

    def shape(self, c: np.ndarray) -> np.ndarray:
        return self.neutral + np.tensordot(c, self.B, axes=1)


def _rows(B: np.ndarray, base: np.ndarray, corr_idx, corr_w, target, normal, w, beta):
    """Linear least-squares rows for correspondences in the rig frame.

    Model point = sum_k corr_w[:, k] * (base + B c)[corr_idx[:, k]]. Rows: point-to-plane
    (weight 1) + point-to-point (weight beta), each scaled by sqrt(w). Returns (A, b).
    """
    Bc = np.einsum("nk,jnkd->njd", corr_w, B[:, corr_idx])  # (n, K, 3)
    x0 = np.einsum("nk,nkd->nd", corr_w, base[corr_idx])  # (n, 3)
    r0 = target - x0
    sw = np.sqrt(w)[:, None]
    Ap = np.einsum("njd,nd->nj", Bc, normal) * sw
    bp = np.einsum("nd,nd->n", r0, normal) * sw[:, 0]
    Aq = (np.sqrt(beta) * sw[:, :, None] * np.transpose(Bc, (0, 2, 1))).reshape(-1, B.shape[0])
    bq = (np.sqrt(beta) * sw * r0).reshape(-1)
    return np.concatenate([Ap, Aq]), np.concatenate([bp, bq])


def _bounded_solve(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, x0=None,
                   max_iter: int = 100) -> np.ndarray:
    """min 1/2 c^T H c - g^T c subject to lo <= c <= hi (H SPD): projected Newton with an
    active set (Bertsekas) and a projected backtracking line search."""
    H = 0.5 * (H + H.T)
    if np.all(np.isinf(lo)) and np.all(np.isinf(hi)):
        return sla.solve(H, g, assume_a="pos")
    x = np.clip(sla.solve(H, g, assume_a="pos") if x0 is None else np.asarray(x0, np.float64), lo, hi)

    def f(z):
        return 0.5 * z @ H @ z - g @ z

    fx = f(x)
    for _ in range(max_iter):
        grad = H @ x - g
        eps = 1e-9
        act = ((x <= lo + eps) & (grad > 0)) | ((x >= hi - eps) & (grad < 0))
        free = ~act
        if not free.any():
            break
        d = np.zeros_like(x)
        try:
            d[free] = -sla.solve(H[np.ix_(free, free)], grad[free], assume_a="pos")
        except (np.linalg.LinAlgError, ValueError):
            d[free] = -grad[free]
        step, ok = 1.0, False
        for _ in range(30):
            xn = np.clip(x + step * d, lo, hi)
            fn = f(xn)
            if fn <= fx - 1e-4 * abs(grad @ (x - xn)) or fn < fx:
                ok = True
                break
            step *= 0.5
        if not ok:
            break
        converged = np.max(np.abs(xn - x)) < 1e-9
        x, fx = xn, fn
        if converged:
            break
    return x


# --------------------------------------------------------------------------- correspondences

@dataclass
class _Pairs:
    """Two-way correspondences between the posed template X and a mesh P (mesh frame)."""

    t_idx: np.ndarray  # template vertices matched to the mesh (template -> mesh)
    t_target: np.ndarray
    t_normal: np.ndarray  # mesh face normal at the target
    t_w: np.ndarray
    m_idx: np.ndarray  # (n, 3) template vertex ids of the closest template triangle (mesh -> template)
    m_bary: np.ndarray
    m_target: np.ndarray  # mesh vertex positions
    m_normal: np.ndarray  # mesh vertex normal
    m_w: np.ndarray
    median: float


def _pairs(X, tf, mesh: _Surface, mesh_vn, thr, cos_min, t_bmask, m_sub=None, t_sub=None, sides=None) -> _Pairs:
    """Two-way closest-point pairs; ``sides`` = (template labels (Vt,), mesh labels (V,)) keeps
    each labelled vertex on triangles of its own side (see :func:`side_labels`)."""
    t_lab, m_lab = sides if sides is not None else (None, None)
    tn = vertex_normals(X, tf)
    ti = np.arange(len(X)) if t_sub is None else t_sub
    used = np.zeros(len(X), bool)
    used[tf.reshape(-1)] = True
    ti = ti[used[ti]]
    c1 = _query_sided(mesh, X[ti], None if t_lab is None else t_lab[ti], m_lab)
    n1 = mesh.face_normals[c1.triangle]
    dot1 = np.einsum("ij,ij->i", tn[ti], n1)
    ok1 = (c1.distance < thr) & (dot1 > cos_min) & ~c1.on_boundary
    tsurf = _Surface(X, tf, t_bmask)
    mi = np.arange(len(mesh.v)) if m_sub is None else m_sub
    c2 = _query_sided(tsurf, mesh.v[mi], None if m_lab is None else m_lab[mi], t_lab)
    n2 = tsurf.face_normals[c2.triangle]
    dot2 = np.einsum("ij,ij->i", mesh_vn[mi], n2)
    ok2 = (c2.distance < thr) & (dot2 > cos_min) & ~c2.on_boundary
    w1 = np.clip((dot1[ok1] - cos_min) / (1 - cos_min), 0.05, 1.0)
    w2 = np.clip((dot2[ok2] - cos_min) / (1 - cos_min), 0.05, 1.0)
    # equal say for both directions, normalised by count
    w1 = w1 / max(ok1.sum(), 1)
    w2 = w2 / max(ok2.sum(), 1)
    dd = np.concatenate([c1.distance[ok1], c2.distance[ok2]])
    return _Pairs(ti[ok1], c1.point[ok1], n1[ok1], w1, tf[c2.triangle[ok2]], c2.bary[ok2], mesh.v[mi][ok2],
                  mesh_vn[mi][ok2], w2, float(np.median(dd)) if len(dd) else np.inf)


def _pair_points(pr: _Pairs, X: np.ndarray):
    """(template points, mesh points, weights) of all pairs at template positions X."""
    src = np.concatenate([X[pr.t_idx], np.einsum("nk,nkd->nd", pr.m_bary, X[pr.m_idx])])
    dst = np.concatenate([pr.t_target, pr.m_target])
    return src, dst, np.concatenate([pr.t_w, pr.m_w])


def _subsample(n: int, m: int | None, seed: int = 0) -> np.ndarray | None:
    if m is None or n <= m:
        return None
    return np.sort(np.random.default_rng(seed).choice(n, m, replace=False))


# --------------------------------------------------------------------------- neutral fit

@dataclass
class NeutralFit:
    """Result of :func:`fit_neutral` (all positions in the input mesh's frame and units).

    scale, rotation (3,3), translation (3,): the similarity mapping rig space into the mesh
    frame (``x_mesh = scale * rotation @ x_rig + translation``).
    identity (100,), expression (53,) in [0, 1]: rig coefficients.
    model_vertices (Vt, 3): the rig at those coefficients, mapped into the mesh frame.
    vertices (Vt, 3): the fitted template after non-rigid refinement (on the mesh surface).
    faces (Ft, 3): the template's triangles.
    triangle (V,), bary (V, 3), distance (V,): for every input vertex the closest fitted
    template triangle, its barycentric coordinates and the distance (see mesh_to_template).
    residual: median distance (mesh units) of accepted correspondences after refinement.
    labels (V,) int8, template_labels (Vt,) int8: lip/eyelid side labels of the mesh's and
    the template's vertices (:func:`side_labels`; None when no opening was matched).
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    model_vertices: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    distance: np.ndarray
    residual: float = float("nan")
    info: dict = field(default_factory=dict)
    labels: np.ndarray | None = None
    template_labels: np.ndarray | None = None

    def to_mesh_frame(self, rig_vectors: np.ndarray) -> np.ndarray:
        """Rig-space displacement vectors (..., 3) -> mesh frame (scale and rotation only)."""
        return self.scale * np.asarray(rig_vectors) @ self.rotation.T

    def transfer(self, per_template: np.ndarray) -> np.ndarray:
        """Per-template-vertex quantities (..., Vt, C) carried to the input vertices (..., V, C)
        by barycentric interpolation on the closest fitted-template triangle."""
        a = np.asarray(per_template)
        idx = self.faces[self.triangle]  # (V, 3)
        return np.einsum("vk,...vkc->...vc", self.bary, a[..., idx, :])


def _initial_translations(P: np.ndarray, rig) -> list[np.ndarray]:
    cands = [np.zeros(3)]
    d = P.mean(axis=0) - rig.neutral.mean(axis=0)
    if np.linalg.norm(d) > 0.5:
        cands.append(d)
    # face-only meshes: match the front (nose tip region) of both
    front_m = P[np.argmax(P[:, 2])]
    front_t = rig.neutral[np.argmax(rig.neutral[:, 2])]
    d2 = front_m - front_t
    if all(np.linalg.norm(d2 - c) > 0.5 for c in cands):
        cands.append(d2)
    return cands


def fit_neutral(vertices: np.ndarray, faces: np.ndarray, rig, n_iter: int = 15, landmarks=None, *,
                expression: bool = True, refine: bool = True, lam_identity: float = 5e-5,
                lam_expression: float = 1e-2, max_dist: float = 3.0, normal_cos: float = 0.5,
                max_points: int | None = 3000, refine_steps=(30.0, 10.0, 3.0, 1.0, 0.3),
                landmark_weight: float = 0.1, joint_pose: bool = True,
                params: FitParams | None = None) -> NeutralFit:
    """Fit the ICT rig (template ``rig``) to a neutral face mesh in the canonical ICT frame.

    vertices (V, 3) float64 cm, faces (F, 3). ``landmarks``: optional (68, 3) mesh-frame
    positions of the Multi-PIE points :data:`nfrtool.ict.LANDMARKS_68` (NaN rows ignored)
    or (68,) mesh vertex indices (-1 ignored). ``n_iter``: ICP iterations of the
    coefficient fit. ``expression``: also fit the 53 expression weights in [0, 1] with a
    ridge prior (neutral scans are rarely perfectly neutral). ``lam_identity``,
    ``lam_expression``: ridge weights (cm^2 per unit weight^2, relative to the mean
    squared residual); the default identity ridge leaves ~0.3 mm mean error on the rig's
    own output re-triangulated (1e-6 gives ~0.07 mm but was slightly worse on a foreign
    face's auto-rig). ``max_dist``: initial rejection distance (cm), shrinking with the
    fit. ``refine``: run the non-rigid refinement with Laplacian stiffness ``refine_steps``.
    ``joint_pose``: solve the similarity (linearised: rotation, translation, log-scale)
    together with the coefficients in every iteration instead of only alternating with
    Umeyama (scale and the size-like identity modes otherwise trade off slowly: ~1 mm bias).
    ``params`` (:class:`FitParams`): the correspondence's other tunables. With
    ``params.sided`` the lips and eyelids are kept apart: the mesh's mouth slit and eye
    openings are matched to the template's (:func:`find_openings`), each split at its corners
    into an upper and a lower rim; vertices near a rim only correspond to the same side of
    the other mesh, and the refinement pulls the template's rims onto the mesh's (arc length
    along each side) -- for openings whose rims the fitted model misses (``rim_tol``). The
    openings kept apart, the rim gaps (``rim_gaps``) are in ``info``; labels in
    :attr:`NeutralFit.labels`.
    """
    prm = DEFAULT_PARAMS if params is None else params
    P, F = _check_mesh(vertices, faces)
    mesh = _Surface(P, F)
    mesh_vn = vertex_normals(P, F)
    tf = rig.faces
    t_bmask = _boundary_edge_mask(tf)
    model = _Model(rig, True, expression)
    K = model.B.shape[0]
    c = np.zeros(K)
    is_id = model.kinds == "id"
    lo = np.where(is_id, -np.inf, 0.0)
    hi = np.where(is_id, np.inf, 1.0)
    reg = np.where(is_id, lam_identity, lam_expression)
    m_sub = _subsample(len(P), max_points, 1)
    t_sub = _subsample(len(rig.neutral), max_points, 2)

    lm_t, lm_p = None, None
    if landmarks is not None:
        lm = np.asarray(landmarks)
        rows = _landmark_rows(rig)
        if lm.ndim == 1:
            lmi = lm.astype(np.int64)
            good = (lmi >= 0) & (rows >= 0)
            lm_t, lm_p = rows[good], P[lmi[good]]
        else:
            lm = lm.astype(np.float64)
            good = np.all(np.isfinite(lm), axis=1) & (rows >= 0)
            lm_t, lm_p = rows[good], lm[good]

    # --- rigid initialisation: a few similarity-ICP runs from candidate translations
    best = None
    Y = model.shape(c)
    for t0 in _initial_translations(P, rig):
        s, R, t = 1.0, np.eye(3), t0.copy()
        for it in range(prm.rigid_iters):
            X = s * Y @ R.T + t
            wide = it < prm.rigid_wide_iters
            thr = max_dist * (prm.rigid_wide if wide else 1.0)
            pr = _pairs(X, tf, mesh, mesh_vn, thr, 0.0 if wide else normal_cos, t_bmask, m_sub, t_sub)
            src, dst, w = _pair_points(pr, X)
            if lm_t is not None:
                src = np.concatenate([src, X[lm_t]])
                dst = np.concatenate([dst, lm_p])
                w = np.concatenate([w, np.full(len(lm_t), landmark_weight / len(lm_t))])
            if len(src) < 10:
                break
            ds, dR, dt = similarity_transform(src, dst, w, scale=it >= 1)
            s, R, t = ds * s, dR @ R, ds * dR @ t + dt
        X = s * Y @ R.T + t
        pr = _pairs(X, tf, mesh, mesh_vn, max_dist, normal_cos, t_bmask, m_sub, t_sub)
        n_ok = len(pr.t_idx) + len(pr.m_idx)
        score = pr.median / max(n_ok, 1) ** 0.5  # prefer many, close correspondences
        if best is None or score < best[0]:
            best = (score, s, R, t)
    _, s, R, t = best

    sides, m_open, t_use = None, [], []
    # --- alternate: correspondences, similarity, coefficients
    thr = max_dist
    for _ in range(n_iter):
        Y = model.shape(c)
        X = s * Y @ R.T + t
        pr = _pairs(X, tf, mesh, mesh_vn, thr, normal_cos, t_bmask, m_sub, t_sub, sides)
        thr = float(np.clip(prm.thr_factor * pr.median, prm.thr_min, max_dist))
        l_t, l_p, l_w = lm_t, lm_p, landmark_weight
        src, dst, w = _pair_points(pr, X)
        if l_t is not None:
            src = np.concatenate([src, X[l_t]])
            dst = np.concatenate([dst, l_p])
            w = np.concatenate([w, np.full(len(l_t), l_w / len(l_t))])
        ds, dR, dt = similarity_transform(src, dst, w)
        s, R, t = ds * s, dR @ R, ds * dR @ t + dt
        c, s, R, t = _solve_coeffs(model, pr, s, R, t, c, reg, lo, hi, l_t, l_p, l_w, pose=joint_pose)

    Y = model.shape(c)
    Xm = s * Y @ R.T + t
    # --- lips and eyelids: where the fitted model's rims miss the mesh's, keep the sides apart
    gaps: dict = {}
    on_model: dict = {}
    t_open = _template_openings(rig.neutral, tf) if prm.sided else []
    if t_open:
        m_open = find_openings(P, F, Xm, t_open, R, prm)
        gaps = _rim_gaps(Xm, t_open, P, m_open)
        xs = _Surface(Xm, tf, t_bmask)
        on_model = {o.name: float(np.median(xs.query(P[o.loop]).distance)) for o in m_open}
        m_open = [o for o in m_open if gaps[o.name] > prm.rim_tol * o.width and on_model[o.name] > prm.rim_fit_tol]
        if m_open:
            names = {o.name for o in m_open}
            t_lab = side_labels(rig.neutral, tf, t_open, prm)
            t_lab = np.where(np.isin(t_lab, [lab for o in t_open if o.name in names for lab in o.labels]), t_lab, 0)
            sides = (t_lab.astype(np.int8), side_labels(P, F, m_open, prm))
            t_use = [o for o in t_open if o.name in names]
    contours = (lambda X_: contour_pairs(X_, t_use, P, m_open, prm.rim_mode)) \
        if t_use and prm.contour_weight > 0 else None
    X = _refine(Xm, tf, mesh, mesh_vn, t_bmask, normal_cos, refine_steps, m_sub, t_sub, sides=sides,
                contours=contours, params=prm) if refine else Xm
    tsurf = _Surface(X, tf, t_bmask)
    corr = _query_sided(tsurf, P, None if sides is None else sides[1], None if sides is None else sides[0])
    t_exact = [o for o in t_use if o.name in prm.exact_rims]
    if t_exact:
        rv, rt, rb = rim_correspondence(X, tf, t_exact, P, m_open, prm.rim_mode)
        corr.triangle[rv], corr.bary[rv] = rt, rb
        corr.point[rv] = np.einsum("nk,nkd->nd", rb, X[tf[rt]])
        corr.distance[rv] = np.linalg.norm(corr.point[rv] - P[rv], axis=1)
    pr = _pairs(X, tf, mesh, mesh_vn, prm.final_thr, normal_cos, t_bmask, m_sub, t_sub, sides)
    wid = c[is_id]
    wex = c[~is_id] if expression else np.zeros(rig.expression.shape[0])
    info = {"model_median": float(np.median(_Surface(Xm, tf, t_bmask).query(P).distance)),
            "openings": [o.name for o in m_open], "rim_gaps": gaps,
            "rim_on_model": on_model}
    return NeutralFit(float(s), R, t, wid, wex, Xm, X, tf.copy(), corr.triangle, corr.bary, corr.distance,
                      pr.median, info=info, labels=None if sides is None else sides[1],
                      template_labels=None if sides is None else sides[0])


def _pose_basis(Y: np.ndarray, c0: np.ndarray) -> np.ndarray:
    """(7, Vt, 3) first-order effect on rig-space points Y (Vt, 3) of a small similarity about
    c0 (3,): rotation vector (3, radians), translation (3, cm), log-scale (1)."""
    d = Y - c0
    z = np.zeros(len(Y))
    rot = [np.stack([z, -d[:, 2], d[:, 1]], 1), np.stack([d[:, 2], z, -d[:, 0]], 1),
           np.stack([-d[:, 1], d[:, 0], z], 1)]  # e_k x d
    tr = [np.broadcast_to(np.eye(3)[k], Y.shape) for k in range(3)]
    return np.stack(rot + tr + [d])


def _apply_pose_step(s, R, t, p, c0):
    """Compose the similarity (s, R, t) with the small rig-space step p (7,) of :func:`_pose_basis`."""
    from scipy.spatial.transform import Rotation

    Rw = Rotation.from_rotvec(p[:3]).as_matrix()
    k = float(np.exp(p[6]))
    # x_rig -> k Rw (x_rig - c0) + c0 + tau, then the old similarity
    return s * k, R @ Rw, t + s * R @ (c0 + p[3:6] - k * Rw @ c0)


def _solve_coeffs(model: _Model, pr: _Pairs, s, R, t, c, reg, lo, hi, lm_t=None, lm_p=None, lm_w=0.1,
                  beta: float = 0.1, pose: bool = False):
    """One regularised (bounded) least-squares update of the rig coefficients c (K,).

    With ``pose`` the similarity is linearised and solved jointly (Gauss-Newton step);
    returns (c, s, R, t)."""
    B = model.B
    if pose:
        Y = model.shape(c)
        c0 = Y.mean(axis=0)
        B = np.concatenate([B, _pose_basis(Y, c0)])
        reg = np.concatenate([reg, np.full(7, 1e-9)])
        lo = np.concatenate([lo, np.full(7, -np.inf)])
        hi = np.concatenate([hi, np.full(7, np.inf)])
        c = np.concatenate([c, np.zeros(7)])
    base = model.neutral
    A, b = _normal_eq(B, base, pr, s, R, t, beta)
    H, g = A, b
    if lm_t is not None and len(lm_t):
        tgt = (lm_p - t) @ R / s
        idx = lm_t[:, None]
        Al, bl = _rows(B, base, idx, np.ones((len(lm_t), 1)), tgt, np.zeros_like(tgt),
                       np.full(len(lm_t), lm_w / len(lm_t)), 1.0)
        H, g = H + Al.T @ Al, g + Al.T @ bl
    H = H + np.diag(reg)
    x = _bounded_solve(H, g, lo, hi, c)
    if not pose:
        return x, s, R, t
    s, R, t = _apply_pose_step(s, R, t, x[-7:], c0)
    return x[:-7], s, R, t


def _normal_eq(B, base, pr: _Pairs, s, R, t, beta=0.1):
    """Normal equations (H, g) of the two-way correspondences, in rig space, scaled by s^2."""
    # mesh-frame targets -> rig frame; residuals then scale by 1/s, so weight by s^2 to stay in cm
    tt = (pr.t_target - t) @ R / s
    tn = pr.t_normal @ R
    mt = (pr.m_target - t) @ R / s
    mn = pr.m_normal @ R
    A1, b1 = _rows(B, base, pr.t_idx[:, None], np.ones((len(pr.t_idx), 1)), tt, tn, pr.t_w * s * s, beta)
    A2, b2 = _rows(B, base, pr.m_idx, pr.m_bary, mt, mn, pr.m_w * s * s, beta)
    A = np.concatenate([A1, A2]).astype(np.float32)
    return (A.T @ A).astype(np.float64), np.concatenate([A1, A2]).T @ np.concatenate([b1, b2])


def _refine(X0, tf, mesh, mesh_vn, t_bmask, normal_cos, steps, m_sub, t_sub, per_step: int = 2, *,
            sides=None, contours=None, params: FitParams = DEFAULT_PARAMS):
    """Non-rigid refinement: offsets D minimising two-way closest-point distances +
    alpha |L D|^2 + eps |D|^2, for decreasing alpha (uniform Laplacian, point-to-point).
    ``sides``: side labels for :func:`_pairs`; ``contours``: X -> (template ids, mesh-frame
    targets) rim-to-rim pairs with total weight ``params.contour_weight``."""
    V = len(X0)
    L = _uniform_laplacian(tf, V)
    LtL = (L.T @ L).tocsr()
    D = np.zeros_like(X0)
    thr = params.refine_thr_max
    for alpha in steps:
        for _ in range(per_step):
            X = X0 + D
            pr = _pairs(X, tf, mesh, mesh_vn, thr, normal_cos, t_bmask, None, None, sides)
            thr = float(np.clip(params.refine_thr_factor * pr.median, params.refine_thr_min, params.refine_thr_max))
            n1, n2 = len(pr.t_idx), len(pr.m_idx)
            S1 = sp.csr_matrix((np.ones(n1), (np.arange(n1), pr.t_idx)), shape=(n1, V))
            S2 = _bary_matrix(np.arange(n2), pr.m_bary, pr.m_idx, V)
            W1, W2 = sp.diags(pr.t_w), sp.diags(pr.m_w)
            # unit scale: data weights sum to ~2; Laplacian weighted per vertex
            A = (S1.T @ W1 @ S1 + S2.T @ W2 @ S2) + (alpha / V) * LtL + (params.refine_eps / V) * sp.eye(V)
            rhs = S1.T @ (W1 @ (pr.t_target - S1 @ X0)) + S2.T @ (W2 @ (pr.m_target - S2 @ X0))
            if contours is not None:
                ct, cp = contours(X)
                if len(ct):
                    n3 = len(ct)
                    S3 = sp.csr_matrix((np.ones(n3), (np.arange(n3), ct)), shape=(n3, V))
                    W3 = sp.diags(np.full(n3, params.contour_weight / n3))
                    A = A + S3.T @ W3 @ S3
                    rhs = rhs + S3.T @ (W3 @ (cp - S3 @ X0))
            D = spla.splu(A.tocsc()).solve(rhs)
    return X0 + D


def mesh_to_template(fit: NeutralFit, vertices: np.ndarray,
                     labels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each of vertices (V, 3) (mesh frame): (closest fitted-template triangle (V,),
    barycentric coordinates (V, 3), distance (V,)). ``labels`` (V,): lip/eyelid side labels
    of the points (e.g. ``fit.labels`` for the fitted mesh's own vertices) keep each
    labelled point on its side of the template."""
    tl = fit.template_labels if labels is not None else None
    c = _query_sided(_Surface(fit.vertices, fit.faces), np.asarray(vertices, np.float64), labels, tl)
    return c.triangle, c.bary, c.distance


# --------------------------------------------------------------------------- blendshapes

def relax_stretch(vertices: np.ndarray, faces: np.ndarray, deltas: np.ndarray, limit: float = 2.5,
                  rings: int = 1, n_iter: int = 4, reference: np.ndarray | None = None,
                  reference_factor: float = 1.5, mask: np.ndarray | None = None,
                  edge_power: float = 2.0) -> np.ndarray:
    """Smooth displacements where they stretch edges: deltas (K, V, 3) on the mesh (vertices
    (V, 3), faces (F, 3)); for each shape, the vertices of edges stretched beyond ``limit`` x
    their rest length (grown by ``rings`` rings) get the harmonic interpolation of the
    displacements around them, ``n_iter`` times. Elsewhere unchanged. The Laplacian weighs each
    edge by 1 / rest length ** ``edge_power``: with 2 the interpolation minimises the squared
    change of length *relative* to each edge's own, the quantity the stretch check counts (0 =
    uniform weights, which on a mesh with a few tiny triangles at the mouth corners spread the
    far neighbours' motion over those and stretched them more: an artist's head, jawOpen 9 -> 15
    edges over 3x; with 2: 0; the ARKit face mesh's jawOpen 6 -> 0, worst ratio 8.3 -> 2.6).
    ``reference`` (V, 3): where each vertex sits on the source of the displacements (e.g.
    its fitted-template point); then only edges stretched ``reference_factor`` x more than
    the same displacements stretch the reference segment are smoothed (a blink that closes
    the source's eye keeps its stretch; a narrow lip strip mapped onto a wide one does not).
    ``mask`` (V,) bool: only edges with both ends in it count."""
    from .geometry import edge_stretch

    P = np.asarray(vertices, np.float64)
    out = np.array(deltas, np.float64, copy=True)
    V = len(P)
    e, _ = edges_with_counts(np.asarray(faces, np.int64))
    ij = (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])
    A = sp.coo_matrix((np.ones(2 * len(e)), ij), shape=(V, V)).tocsr()
    le = np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1)
    we = 1.0 / np.maximum(le, 1e-9 * max(float(le.max(initial=0.0)), 1e-300)) ** edge_power
    Wm = sp.coo_matrix((np.r_[we, we], ij), shape=(V, V)).tocsr()
    L = (sp.diags(np.asarray(Wm.sum(axis=1)).reshape(-1)) - Wm).tocsr()
    for k in range(len(out)):
        for _ in range(n_iter):
            st = edge_stretch(P, P + out[k], faces, limit)
            bad = st.ratio > limit
            if mask is not None:
                bad &= mask[e[:, 0]] & mask[e[:, 1]]
            if reference is not None and bad.any():
                bad &= st.ratio > reference_factor * edge_stretch(reference, reference + out[k], faces).ratio
            if not bad.any():
                break
            sel = np.zeros(V, bool)
            sel[e[bad].reshape(-1)] = True
            for _r in range(rings):
                sel |= (A @ sel.astype(np.float64)) > 0
            S, R_ = np.flatnonzero(sel), np.flatnonzero(~sel)
            if len(R_) == 0:
                break
            Lss = L[S][:, S].tocsc()
            rhs = -(L[S][:, R_] @ out[k][R_])
            try:
                out[k][S] = spla.splu(Lss).solve(rhs)
            except RuntimeError:  # a component without fixed vertices
                break
    return out


def _lip_mask(fit: NeutralFit, faces: np.ndarray | None = None, rings: int = 2) -> np.ndarray | None:
    """(V,) bool: the mesh's lip vertices (labels of the mouth's two sides, grown by ``rings``
    rings over ``faces`` so the free vertices at the corners count); None without labels.
    ICT's scanned lips unroll their inner surface (funnel, pucker), which stretches a mesh
    whose inner lip strip is narrow; eyelids close by design and keep their stretch."""
    if fit.labels is None:
        return None
    m = np.isin(fit.labels, OPENING_LABELS["mouth"])
    if not m.any():
        return None
    if faces is not None:
        for _ in range(rings):
            m = m | np.bincount(faces[m[faces].any(axis=1)].reshape(-1), minlength=len(m)).astype(bool)
    return m


def noise_floor(deltas: np.ndarray, floor: float) -> np.ndarray:
    """Displacements (..., V, 3) with every vertex's length shrunk by ``floor`` (units, e.g. cm;
    shorter ones become 0): removes the sub-millimetre motion ICT's scanned expressions carry
    over the whole face, where an artist's target is exactly still."""
    d = np.asarray(deltas, np.float64)
    if floor <= 0:
        return d.copy()
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return d * (np.maximum(n - floor, 0.0) / np.maximum(n, 1e-300))


def _relax_lips(fit: NeutralFit, P, F, deltas, limit):
    mask = _lip_mask(fit, F)
    return deltas if limit is None or mask is None else relax_stretch(P, F, deltas, limit, mask=mask)


def blendshape_deltas(fit: NeutralFit, rig, vertices: np.ndarray, faces: np.ndarray, method: str = "barycentric",
                      near: float = 0.3, far: float = 1.5, anchor: float = 0.05,
                      expression_ids=None, stretch_limit: float | None = 2.5) -> np.ndarray:
    """The ICT expression displacements (53, V, 3) carried onto the input mesh (mesh frame/units).

    ``method``: ``"barycentric"`` copies the (scaled, rotated) template displacements at
    each vertex's closest fitted-template point; ``"poisson"`` carries each expression's
    per-triangle deformation Jacobians on the fitted template to the mesh's triangles and
    Poisson-solves on the mesh; ``"blend"`` (default) is the Poisson solve softly anchored
    to the barycentric copy (``anchor`` = anchor weight relative to the gradient term).
    Vertices farther than ``near`` .. ``far`` (cm) from the fitted template fade to no motion.
    ``stretch_limit``: afterwards smooth the displacements where they stretch lip edges beyond
    this factor (:func:`relax_stretch` on the mouth's side-labelled vertices; None = off).
    On the ARKit face mesh this takes mouthFunnel from 14 edges stretched over 3x to 3 (the
    artist's own: 2); ICT's lips unroll their inner surface, which a narrow lip strip cannot.
    """
    P, F = _check_mesh(vertices, faces)
    if len(P) != len(fit.triangle):
        raise UsageError(f"the fit has {len(fit.triangle)} mesh vertices, got {len(P)}")
    E = rig.expression if expression_ids is None else rig.expression[np.asarray(expression_ids)]
    Et = fit.to_mesh_frame(E)  # (K, Vt, 3)
    wv = _falloff(fit.distance, near, far)
    bary = fit.transfer(Et) * wv[None, :, None]  # (K, V, 3)
    Xt = fit.vertices
    if method == "barycentric":
        return _relax_lips(fit, P, F, bary, stretch_limit)
    if method not in ("poisson", "blend"):
        raise UsageError(f"unknown method {method!r} (barycentric, poisson, blend)")
    # template Jacobian differences (J - I) via the gradient operator: G_t @ delta
    Gt = gradient_operator(Xt, fit.faces)  # (3Ft, Vt)
    K = len(Et)
    dJt = np.stack([(Gt @ Et[k]).reshape(-1, 3, 3) for k in range(K)])  # (K, Ft, 3(axis), 3(coord))
    # mesh triangles -> template triangles via their centroids
    cen = P[F].mean(axis=1)
    cc = _query_sided(_Surface(Xt, fit.faces), cen, _face_labels(fit.labels, F), fit.template_labels)
    wf = _falloff(cc.distance, near, far)
    # rotate the template face gradient into the mesh face's plane (project away the normal part)
    G = gradient_operator(P, F)
    nF = face_normals(P, F)
    dJ = dJt[:, cc.triangle] * wf[None, :, None, None]  # (K, F, 3, 3): rows = spatial axis
    Pn = np.eye(3)[None] - nF[:, :, None] * nF[:, None, :]
    dJ = np.einsum("fab,kfbc->kfac", Pn, dJ)
    areas = face_areas(P, F)
    Wg = sp.diags(np.repeat(areas, 3))
    GtW = (G.T @ Wg).tocsr()
    Lg = (GtW @ G).tocsr()
    V = len(P)
    scale = areas.sum() / V  # per-vertex gradient weight scale (~cm^2)
    mu = np.full(V, anchor * scale)
    mu += 10.0 * scale * (1.0 - wv)  # far vertices pinned to no motion
    if method == "poisson":
        mu = np.maximum(mu * 1e-3, 1e-9 * scale)
        mu[wv < 1] += 10.0 * scale * (1.0 - wv[wv < 1])
    A = (Lg + sp.diags(mu)).tocsc()
    lu = spla.splu(A)
    rhs = np.stack([GtW @ dJ[k].reshape(-1, 3) + mu[:, None] * bary[k] for k in range(K)], axis=1)  # (V, K, 3)
    out = lu.solve(rhs.reshape(V, -1)).reshape(V, K, 3)
    out = np.moveaxis(out, 1, 0)
    if method == "poisson":  # keep the barycentric mean translation
        out += (bary.mean(axis=1) - out.mean(axis=1))[:, None, :]
    return _relax_lips(fit, P, F, out, stretch_limit)


# --------------------------------------------------------------------------- expressions

@dataclass
class ExpressionFit:
    """Result of :func:`fit_expressions`.

    weights (N, 53) in [0, 1]; identity (100,); scale, rotation (3,3), translation (3,)
    as in :class:`NeutralFit` (shared by all frames); residual (N,): per-frame median
    distance (mesh units, cm) between the frame's vertices and their tracked points on the
    rig at its estimate (closest-point distance with ``tracked=False``).
    """

    weights: np.ndarray
    identity: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    residual: np.ndarray

    def __iter__(self):  # (weights, identity, residual) unpacking
        return iter((self.weights, self.identity, self.residual))


def _embed_trajectories(traj: np.ndarray, X: np.ndarray, tf: np.ndarray, t_bmask: np.ndarray, k: int = 8):
    """Material correspondence of mesh vertices on the template, shared by all frames.

    traj (Ns, V, 3): mesh vertex positions in Ns frames; X (Ns, Vt, 3): the posed template
    in the same frames (same frame/units). For every mesh vertex the template triangle and
    barycentric coordinates whose point follows the vertex best, i.e. the closest point
    in the stacked 3*Ns-dimensional trajectory space (the point-triangle test only needs
    dot products). Returns a :class:`Correspondence` whose ``distance`` is the RMS over
    frames (units) and whose ``point`` is unused (stacked coordinates).
    """
    ns = len(traj)
    T = np.ascontiguousarray(np.transpose(X, (1, 0, 2)).reshape(X.shape[1], 3 * ns))
    Q = np.ascontiguousarray(np.transpose(traj, (1, 0, 2)).reshape(traj.shape[1], 3 * ns))
    c = _Surface(T, tf, t_bmask).query(Q, k=k)
    c.distance = c.distance / np.sqrt(ns)
    return c


def _interp(B: np.ndarray, idx: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex fields B (K, Vt, 3) at points (idx (v, 3) vertex
    ids, bary (v, 3)): (K, v, 3)."""
    out = B[:, idx[:, 0]] * bary[None, :, 0, None]
    out += B[:, idx[:, 1]] * bary[None, :, 1, None]
    out += B[:, idx[:, 2]] * bary[None, :, 2, None]
    return out


def _fit_tracked(Fr: np.ndarray, faces: np.ndarray, rig, s, R, t, wid, W, *, fit_identity: bool,
                 fit_pose: bool, sub: np.ndarray, n_iter: int, lam_identity: float, lam_expression: float,
                 lam_sparse: float, max_points: int | None, robust: float, min_sigma: float,
                 slide: bool = True, lam_relative: float = 3e-4, sparse_relative: float = 0.0):
    """Inverse rig with vertex-consistent correspondences (see :func:`fit_expressions`).

    Fr (N, V, 3) frames sharing one topology (mesh frame/units); s, R, t, wid (100,),
    W (N, 53): the starting estimate. Each iteration: (1) the shared embedding of the mesh
    vertices on the template (:func:`_embed_trajectories` over the frames ``sub``); (2) one
    bounded Gauss-Newton step for [similarity (7, linearised) if ``fit_pose``, identity (100)
    if ``fit_identity``, weights of the frames ``sub`` (53 each)] on the squared distances
    between each vertex and its embedded template point in every frame. The data rows of
    identity/expression are the same for every frame (fixed embedding), so their Gram
    matrix is built once per iteration. With ``slide`` the step is variable-projected: the
    Hessian accounts for every embedding sliding along its template triangle with the
    step (removes the zig-zag between embedding and coefficients). Data term: area-weighted
    squared distances in cm (mesh units), Cauchy-reweighted per vertex by its RMS residual
    over frames (scale ``robust`` x median, at least ``min_sigma`` cm). Priors scale with the
    weighted mean squared residual msr (cm^2), as a MAP estimate with noise variance ~msr
    would: expression ridge ``min(lam_expression, lam_relative * msr)`` and L1 weight
    ``lam_sparse + sparse_relative * msr``. Exact data thus gets (almost) no bias (a fixed
    1e-5 ridge cost ~0.05 per weight on the cross-topology benchmark), while data the rig
    cannot explain (other faces, noise) prefers sparse weights over a constant offset that
    mimics the identity. The last iteration
    also solves every frame's weights with the embedding, identity and pose fixed.
    Returns (s, R, t, wid, W, residual (N,) median tracked distance).
    """
    N, V = Fr.shape[:2]
    tf = rig.faces
    t_bmask = _boundary_edge_mask(tf)
    Kid, Kex = rig.identity.shape[0], rig.expression.shape[0]
    Ball = np.concatenate([rig.identity, rig.expression])  # (K, Vt, 3)
    vi = np.arange(V) if max_points is None or V <= max_points else _subsample(V, max_points, 1)
    area = vertex_areas(Fr[0], faces)[vi]
    area = area / max(area.sum(), 1e-300)
    P = Fr[:, vi]  # (N, v, 3)
    nvx = len(vi)
    W = W.copy()
    ns = len(sub)
    lo_ex, hi_ex = np.zeros(Kex), np.ones(Kex)
    npo = 7 if (fit_pose and fit_identity) else 0
    nid = Kid if fit_identity else 0
    I0, W0 = npo, npo + nid
    nv = W0 + ns * Kex
    emb = None

    def model(Wrows):
        return rig.neutral[None] + np.tensordot(wid, rig.identity, 1)[None] + np.tensordot(Wrows, rig.expression, 1)

    def linearise(Ysub):
        """Track the subset frames' vertices on the rig at ``Ysub`` (ns, Vt, 3) and build the
        robustly weighted normal equations of all frames about the current pose."""
        emb = _embed_trajectories(P[sub], s * Ysub @ R.T + t, tf, t_bmask)
        r = emb.distance
        sigma = max(robust * float(np.median(r)), min_sigma)
        wv = area / (1.0 + (r / sigma) ** 2)
        wv = wv / max(wv.sum(), 1e-300)
        idx = tf[emb.triangle]
        sw = s * np.sqrt(wv)  # residuals in mesh units, weighted
        J = np.transpose(_interp(Ball, idx, emb.bary), (1, 2, 0))  # (v, 3, K) rig frame
        base = np.einsum("vk,vkd->vd", emb.bary, rig.neutral[idx])
        Jw = (J * sw[:, None, None]).reshape(-1, J.shape[2])
        Hfull = Jw.T @ Jw
        G = (P - t) @ R / s - base[None]  # (N, v, 3): rig-frame targets minus the neutral
        gall = (G * (sw * sw)[None, :, None]).reshape(N, -1) @ J.reshape(-1, J.shape[2])  # (N, K)
        msr = float(wv @ (r * r))
        lam_ex = min(lam_expression, lam_relative * msr)
        lam_sp = lam_sparse + sparse_relative * msr
        Hie, Hee = Hfull[:Kid, Kid:], Hfull[Kid:, Kid:] + lam_ex * np.eye(Kex)
        return emb, idx, sw, J, Hfull, G, gall, lam_sp, Hie, Hee

    for _ in range(n_iter):
        Ysub = model(W[sub])  # (ns, Vt, 3) rig frame
        emb, idx, sw, J, Hfull, G, gall, lam_sp, Hie, Hee = linearise(Ysub)
        # --- joint system over [pose | identity | W_sub]
        H = np.zeros((nv, nv))
        g = np.zeros(nv)
        x0 = np.concatenate([np.zeros(npo), wid[:nid], W[sub].reshape(-1)])
        for j, i in enumerate(sub):
            sl = slice(W0 + j * Kex, W0 + (j + 1) * Kex)
            H[sl, sl] = Hee
            g[sl] = gall[i, Kid:] - lam_sp
            if fit_identity:
                H[I0:W0, sl] = Hie
                H[sl, I0:W0] = Hie.T
            else:
                g[sl] -= Hie.T @ wid
        if fit_identity:
            H[I0:W0, I0:W0] = ns * (Hfull[:Kid, :Kid] + lam_identity * np.eye(Kid))
            g[I0:W0] = gall[sub, :Kid].sum(0)
        Jp = []
        if npo:  # linearised shared similarity about the mean model (Gauss-Newton)
            c0 = Ysub.mean(axis=(0, 1))
            for j, i in enumerate(sub):
                Jpj = np.transpose(_interp(_pose_basis(Ysub[j], c0), idx, emb.bary), (1, 2, 0))  # (v, 3, 7)
                Jp.append(Jpj)
                Jpw = (Jpj * sw[:, None, None]).reshape(-1, 7)
                Hp = Jpw.T @ (np.concatenate([Jpj, J], 2) * sw[:, None, None]).reshape(len(Jpw), -1)  # (7, 7+K)
                H[:7, :7] += Hp[:, :7]
                H[:7, I0:W0] += Hp[:, 7:7 + Kid]
                sl = slice(W0 + j * Kex, W0 + (j + 1) * Kex)
                H[:7, sl] = Hp[:, 7 + Kid:]
                g[:7] += (G[i] * sw[:, None]).reshape(-1) @ Jpw
            H[7:, :7] = H[:7, 7:].T
            H[:7, :7] += 1e-9 * np.eye(7)
        if slide:
            # variable projection: every embedding may slide (2 dof) with the step
            Tt = []
            for j in range(ns):
                Yi = Ysub[j][idx]  # (v, 3, 3) triangle corners
                Tt.append(np.stack([Yi[:, 1] - Yi[:, 0], Yi[:, 2] - Yi[:, 0]], 2) * sw[:, None, None])  # (v, 3, 2)
            M = sum(np.matmul(np.transpose(T, (0, 2, 1)), T) for T in Tt)
            M = M + 1e-9 * np.trace(M, axis1=1, axis2=2).mean() * np.eye(2)
            lam_, vec = np.linalg.eigh(M)
            L = vec / np.sqrt(np.maximum(lam_, 1e-300))[:, None, :]  # L L^T = M^-1
            TL = [np.matmul(T, L) for T in Tt]  # (v, 3, 2)
            E = np.zeros((nv, 2 * nvx))
            Jex = J[:, :, Kid:]
            u = np.zeros((nvx, 2))
            for j, i in enumerate(sub):
                E[W0 + j * Kex:W0 + (j + 1) * Kex] = np.matmul(np.transpose(Jex * sw[:, None, None], (0, 2, 1)),
                                                               TL[j]).transpose(1, 0, 2).reshape(Kex, -1)
                r0 = (G[i] - np.einsum("vdk,k->vd", J, np.concatenate([wid, W[i]]))) * sw[:, None]
                u += np.einsum("vdk,vd->vk", TL[j], r0)
                if npo:
                    E[:7] += np.matmul(np.transpose(Jp[j] * sw[:, None, None], (0, 2, 1)),
                                       TL[j]).transpose(1, 0, 2).reshape(7, -1)
            if fit_identity:
                E[I0:W0] = np.matmul(np.transpose(J[:, :, :Kid] * sw[:, None, None], (0, 2, 1)),
                                     sum(TL)).transpose(1, 0, 2).reshape(Kid, -1)
            EE = E @ E.T
            g = g - EE @ x0 - E @ u.reshape(-1)
            H = H - EE
            H = H + 1e-10 * np.eye(nv)
        lo = np.concatenate([np.full(W0, -np.inf), np.zeros(ns * Kex)])
        hi = np.concatenate([np.full(W0, np.inf), np.ones(ns * Kex)])
        x = _bounded_solve(H, g, lo, hi, x0)
        if fit_identity:
            wid = x[I0:W0]
        W[sub] = x[W0:].reshape(ns, Kex)
        if npo:
            s, R, t = _apply_pose_step(s, R, t, x[:7], c0)
    # every frame's weights with embedding, identity and pose fixed
    emb, idx, _, _, _, _, gall, lam_sp, Hie, Hee = linearise(model(W[sub]))
    ge = gall[:, Kid:] - (Hie.T @ wid)[None] - lam_sp
    for i in range(N):
        W[i] = _bounded_solve(Hee, ge[i], lo_ex, hi_ex, W[i])
    # per-frame residual: median distance of each vertex to its tracked template point
    Xe = s * np.einsum("vk,nvkd->nvd", emb.bary, model(W)[:, idx]) @ R.T + t
    d = np.linalg.norm(Xe - P, axis=-1)
    return s, R, t, wid, W, np.median(d, axis=1)


def fit_expressions(frames: np.ndarray, faces: np.ndarray, rig, neutral_fit: NeutralFit | None = None, *,
                    n_outer: int = 3, n_inner: int = 3, max_id_frames: int = 12, lam_identity: float = 1e-6,
                    lam_expression: float = 1e-5, max_points: int | None = 4000, normal_cos: float = 0.5,
                    fit_identity: bool = True, init_lam_expression: float = 1e-2,
                    lam_sparse: float = 0.0, tracked: bool = True, n_track: int = 6, warmup_outer: int = 0,
                    warmup_inner: int = 3, robust: float = 3.0, min_sigma: float = 0.1,
                    sparse_relative: float = 2e-2) -> ExpressionFit:
    """Inverse rig: frames (N, V, 3) float cm of one topology (faces (F, 3)), canonical frame.

    No neutral is needed: identity (100,) and the similarity pose are shared by all frames
    and estimated jointly with the per-frame expression weights (bounded to [0, 1]) on up
    to ``max_id_frames`` evenly spaced frames; every frame then gets its own weights with
    the identity fixed. Start: :func:`fit_neutral` on the mean frame (or ``neutral_fit``),
    then ``warmup_inner`` rounds of per-frame two-way closest-point fits.

    ``tracked`` (default): the frames' vertices are material points, so every mesh vertex
    gets one embedding on the template shared by all frames (closest point of its
    trajectory to the template's trajectories), and the rig is fitted to those tracked
    pairs by ``n_track`` variable-projected Gauss-Newton steps (pose linearised, embedding
    sliding accounted for; see :func:`_fit_tracked`). Plain closest points cannot see
    motion along the surface, which biased the weights. ``lam_identity``,
    ``lam_expression``: ridge weights relative to the area-weighted mean squared residual
    (cm^2) per frame; ``sparse_relative``: L1 weight per unit mean squared residual (cm^2),
    so it only acts where the rig does not explain the frames; ``robust``/``min_sigma``
    (cm): Cauchy scale of the per-vertex reweighting. ``tracked=False``: the old closest-point fit (``n_outer``/``n_inner``
    rounds). ``neutral_fit`` (optional) gives the identity and pose to start from (and,
    with ``fit_identity=False``, keeps them). ``residual`` (N,): median distance (cm) of
    each frame's vertices to their tracked template points (closest-point distance when
    not tracked).
    Returns an :class:`ExpressionFit` (unpacks as ``weights, identity, residual``).
    """
    Fr = np.asarray(frames, np.float64)
    if Fr.ndim == 2:
        Fr = Fr[None]
    faces = np.asarray(faces, np.int64)
    N = len(Fr)
    for i in (0, N - 1):
        _check_mesh(Fr[i], faces, f"frame {i}")
    tf = rig.faces
    t_bmask = _boundary_edge_mask(tf)
    Kid, Kex = rig.identity.shape[0], rig.expression.shape[0]
    Bid, Bex = rig.identity, rig.expression
    Ball = np.concatenate([Bid, Bex])
    if neutral_fit is None:
        nf = fit_neutral(Fr.mean(axis=0), faces, rig, n_iter=10, refine=False, lam_expression=init_lam_expression,
                         max_points=max_points, normal_cos=normal_cos)
    else:
        nf = neutral_fit
    s, R, t = nf.scale, nf.rotation, nf.translation
    wid = nf.identity.copy()
    W = np.tile(nf.expression, (N, 1))
    sub = np.unique(np.linspace(0, N - 1, min(N, max_id_frames)).round().astype(int))
    m_sub = _subsample(Fr.shape[1], max_points, 1)
    t_sub = _subsample(len(rig.neutral), max_points, 2)
    vn_cache: dict[int, np.ndarray] = {}

    def frame_pairs(i, thr):
        X = s * (rig.neutral + np.tensordot(wid, Bid, 1) + np.tensordot(W[i], Bex, 1)) @ R.T + t
        mesh = _Surface(Fr[i], faces)
        if i not in vn_cache:
            vn_cache[i] = vertex_normals(Fr[i], faces)
        return _pairs(X, tf, mesh, vn_cache[i], thr, normal_cos, t_bmask, m_sub, t_sub), X

    thr = {i: 1.5 for i in range(N)}
    lo_ex, hi_ex = np.zeros(Kex), np.ones(Kex)
    if tracked:
        n_outer, n_inner = warmup_outer, warmup_inner
    # --- joint identity + expressions (+ pose) on the subset
    if fit_identity:
        for _ in range(n_outer):
            ns = len(sub)
            nv = Kid + ns * Kex
            H = np.zeros((nv, nv))
            g = np.zeros(nv)
            prs = []
            srcs, dsts, ws = [], [], []
            for i in sub:
                pr, X = frame_pairs(i, thr[i])
                thr[i] = float(np.clip(4 * pr.median, 0.3, 1.5))
                a, b, w = _pair_points(pr, X)
                prs.append(pr), srcs.append(a), dsts.append(b), ws.append(w)
            # shared pose first (from all subset pairs), then the coefficients under it
            ds, dR, dt = similarity_transform(np.concatenate(srcs), np.concatenate(dsts), np.concatenate(ws))
            s, R, t = ds * s, dR @ R, ds * dR @ t + dt
            for j, pr in enumerate(prs):
                Hj, gj = _normal_eq(Ball, rig.neutral, pr, s, R, t)
                sl = slice(Kid + j * Kex, Kid + (j + 1) * Kex)
                H[:Kid, :Kid] += Hj[:Kid, :Kid]
                H[:Kid, sl] += Hj[:Kid, Kid:]
                H[sl, :Kid] += Hj[Kid:, :Kid]
                H[sl, sl] += Hj[Kid:, Kid:]
                g[:Kid] += gj[:Kid]
                g[sl] += gj[Kid:] - lam_sparse
            H[:Kid, :Kid] += ns * lam_identity * np.eye(Kid)
            H[Kid:, Kid:] += lam_expression * np.eye(ns * Kex)
            lo = np.concatenate([np.full(Kid, -np.inf), np.zeros(ns * Kex)])
            hi = np.concatenate([np.full(Kid, np.inf), np.ones(ns * Kex)])
            x = _bounded_solve(H, g, lo, hi)
            wid = x[:Kid]
            W[sub] = x[Kid:].reshape(ns, Kex)
    # --- per-frame expressions, identity fixed
    base = rig.neutral + np.tensordot(wid, Bid, 1)
    resid = np.zeros(N)
    order = list(range(N))
    for it in range(n_inner):
        for i in order:
            pr, X = frame_pairs(i, thr[i])
            thr[i] = float(np.clip(4 * pr.median, 0.3, 1.5))
            H, g = _normal_eq(Bex, base, pr, s, R, t)
            H = H + lam_expression * np.eye(Kex)
            W[i] = _bounded_solve(H, g - lam_sparse, lo_ex, hi_ex)
            if it == n_inner - 1 and not tracked:
                pr2, _ = frame_pairs(i, thr[i])
                resid[i] = pr2.median
    if tracked:
        s, R, t, wid, W, resid = _fit_tracked(
            Fr, faces, rig, s, R, t, wid, W, fit_identity=fit_identity, fit_pose=fit_identity, sub=sub,
            n_iter=n_track, lam_identity=lam_identity, lam_expression=lam_expression, lam_sparse=lam_sparse,
            max_points=max_points, robust=robust, min_sigma=min_sigma, sparse_relative=sparse_relative)
    return ExpressionFit(W, wid, float(s), R, t, resid)


# --------------------------------------------------------------------------- retargeting

def retarget_with_rig(src_frames: np.ndarray, src_faces: np.ndarray, tgt_vertices: np.ndarray,
                      tgt_faces: np.ndarray, rig, *, method: str = "barycentric", return_details: bool = False,
                      **kw):
    """Linear-rig retargeting: (N, Vs, 3) source frames -> (N, Vt, 3) target frames.

    Source expression weights from :func:`fit_expressions`; target rig from
    :func:`fit_neutral` + :func:`blendshape_deltas`; output = target + weights @ deltas.
    Both meshes in the canonical ICT frame (cm). ``return_details`` also returns
    (ExpressionFit, NeutralFit, deltas).
    """
    ef = fit_expressions(src_frames, src_faces, rig, **kw)
    tv, tfc = _check_mesh(tgt_vertices, tgt_faces, "target")
    nf = fit_neutral(tv, tfc, rig)
    D = blendshape_deltas(nf, rig, tv, tfc, method=method)
    out = tv[None] + np.tensordot(ef.weights, D, axes=1)
    return (out, ef, nf, D) if return_details else out
