"""Mouth and eye openings of a mesh against the ICT template's: finding them, side labels, rim correspondence."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from nfrtool.geometry.mesh import edges_with_counts
from nfrtool.geometry.proximity import Correspondence, Surface
from nfrtool.rigfit.params import DEFAULT_PARAMS, FitParams

__all__ = ['Opening', 'find_openings', 'side_labels', 'contour_pairs', 'rim_correspondence']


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


def openings_of_template(X: np.ndarray, faces: np.ndarray) -> list[Opening]:
    """Mouth and eye openings of the ICT template at positions X (rig frame: +x left-right,
    +y up): the outer boundary (largest loop) is skipped; the mouth is the widest loop near
    the midline, each eye the widest loop on its side above the mouth."""
    from nfrtool.geometry.mesh import boundary_loops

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
    template_openings: :func:`openings_of_template` of the template; rotation (3, 3): rig ->
    mesh rotation (its columns give the face's left-right and up axes in the mesh frame).
    A template opening without a mesh loop of similar place and width (a closed mouth, a mesh
    without eye holes) has no match and is left out.
    """
    from nfrtool.geometry.mesh import boundary_loops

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
        off_tol = params.corner_off_tol if to.name == "mouth" else params.eye_corner_off_tol
        if inward.max() > params.corner_tol * tw or off.max() > off_tol * tw:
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


def face_labels(labels: np.ndarray | None, faces: np.ndarray) -> np.ndarray | None:
    """(F,) side label of each face: its vertices' one non-zero label (0 when none or mixed)."""
    if labels is None:
        return None
    fl = np.asarray(labels)[faces]
    mx, mn = fl.max(axis=1), np.where(fl > 0, fl, 127).min(axis=1)
    return np.where((mx > 0) & (mx == mn), mx, 0).astype(np.int8)


def rim_gaps(template_X: np.ndarray, template_openings, vertices: np.ndarray, openings) -> dict:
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


def query_sided(surf: Surface, p: np.ndarray, qlab: np.ndarray | None, slab: np.ndarray | None,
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
