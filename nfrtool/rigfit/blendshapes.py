"""ICT blendshape deltas carried onto a fitted mesh (barycentric transfer, stretch relaxation, noise floor)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from nfrtool.core.errors import UsageError
from nfrtool.geometry.mesh import check_arrays, edges_with_counts, face_areas, face_normals
from nfrtool.geometry.operators import gradient_operator
from nfrtool.geometry.proximity import Surface
from nfrtool.rigfit.neutral import NeutralFit
from nfrtool.rigfit.openings import OPENING_LABELS, face_labels, query_sided
from nfrtool.rigfit.solve import falloff_weights

__all__ = ['LidParams', 'blendshape_deltas', 'close_lids', 'lid_gaps', 'relax_stretch', 'noise_floor']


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
    from nfrtool.geometry.mesh import edge_stretch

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


# --------------------------------------------------------------------------- eyelids


@dataclass(frozen=True)
class LidParams:
    """How a blink closes the head's own lid aperture (:func:`close_lids`).

    residual: share of the open gap left at weight 1 (the lids meet, not cross); reach: the closure's
    correction fades out within this many eye widths of the upper rim; shapes: (opening name of
    :data:`nfrtool.rigfit.openings.OPENING_LABELS`, ICT blink slot) pairs (+x is the character's left)."""

    residual: float = 0.05
    reach: float = 0.6
    shapes: tuple = (("eye_pos_x", "eyeBlink_L"), ("eye_neg_x", "eyeBlink_R"))


LIDS = LidParams()


def _on_polyline(points: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points of ``points`` (n, 3) on the polyline ``poly`` (m, 3): (segment (n,), parameter
    t in [0, 1] (n,), distance (n,))."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.einsum("nsd,sd->ns", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-300)
    t = np.clip(t, 0.0, 1.0)
    q = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(points[:, None] - q, axis=2)
    seg = np.argmin(d, axis=1)
    rows = np.arange(len(points))
    return seg, t[rows, seg], d[rows, seg]


def _at(poly: np.ndarray, seg: np.ndarray, t: np.ndarray) -> np.ndarray:
    return poly[seg] * (1.0 - t)[:, None] + poly[seg + 1] * t[:, None]


def lid_gaps(vertices: np.ndarray, deltas: np.ndarray, fit: NeutralFit, params: LidParams = LIDS) -> dict:
    """{blink slot: median gap between the lids at weight 1 / the open gap} for each eye opening the
    fit matched (``fit.info["rims"]``); gaps measured from the upper rim's inner vertices to the lower
    rim (polyline), each at the point its rest position faces. vertices (V, 3), deltas (53, V, 3)."""
    from nfrtool.exchange.names import AU_INDEX

    P = np.asarray(vertices, np.float64)
    rims = fit.info.get("rims") or {}
    out = {}
    for name, slot in params.shapes:
        r = rims.get(name)
        if not r or len(r["upper"]) < 3:
            continue
        up, lo = np.asarray(r["upper"])[1:-1], np.asarray(r["lower"])
        seg, t, rest = _on_polyline(P[up], P[lo])
        d = deltas[AU_INDEX[slot]]
        moved = np.linalg.norm(P[up] + d[up] - _at(P[lo] + d[lo], seg, t), axis=1)
        out[slot] = float(np.median(moved) / max(float(np.median(rest)), 1e-300))
    return out


def _harmonic_spread(P: np.ndarray, F: np.ndarray, fixed: np.ndarray, values: np.ndarray,
                     free: np.ndarray) -> np.ndarray:
    """(len(free), 3): the harmonic interpolation (edge weights 1 / rest length^2) at the ``free``
    vertices of ``values`` (len(fixed), 3) held at the ``fixed`` ones (the rest of the mesh fixed at 0)."""
    e, _ = edges_with_counts(F)
    le = np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1)
    w = 1.0 / np.maximum(le, 1e-9 * max(float(le.max(initial=0.0)), 1e-300)) ** 2
    V = len(P)
    W = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(V, V)).tocsr()
    L = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
    x = np.zeros((V, 3))
    x[fixed] = values
    rhs = -(L[free] @ x)
    try:
        return spla.splu(L[free][:, free].tocsc()).solve(rhs)
    except RuntimeError:  # a free component without a fixed vertex: leave it
        return np.zeros((len(free), 3))


def close_lids(vertices: np.ndarray, faces: np.ndarray, fit: NeutralFit, deltas: np.ndarray,
               params: LidParams = LIDS) -> np.ndarray:
    """Blinks that close this head's own lid aperture: deltas (53, V, 3) with each blink slot's upper
    rim moved onto the lower rim as that shape leaves it (``residual`` of the open gap kept, each rim
    vertex to the point it faces at rest), the correction spread harmonically over the upper lid
    (within ``reach`` eye widths of the rim; the lower lid and the rest held). Eye openings as the fit
    matched them (``fit.info["rims"]``); a head without eye openings is returned unchanged. ARKit face
    mesh: the gap at eyeBlink 1.0 goes from (ICT's shape carried) to the residual."""
    from nfrtool.exchange.names import AU_INDEX

    P, F = check_arrays(vertices, faces)
    out = np.array(deltas, np.float64, copy=True)
    rims = fit.info.get("rims") or {}
    for name, slot in params.shapes:
        r = rims.get(name)
        if not r or len(r["upper"]) < 3:
            continue
        up, lo = np.asarray(r["upper"])[1:-1], np.asarray(r["lower"])
        k = AU_INDEX[slot]
        d = out[k]
        seg, t, _ = _on_polyline(P[up], P[lo])
        target = _at(P[lo] + d[lo], seg, t) + params.residual * (P[up] - _at(P[lo], seg, t))
        corr = target - (P[up] + d[up])
        du = _on_polyline(P, P[np.asarray(r["upper"])])[2]
        dl = _on_polyline(P, P[lo])[2]
        near = du < params.reach * r["width"]
        free = np.flatnonzero(near & (du < dl))
        free = np.setdiff1d(free, np.r_[up, lo])
        fixed = up
        d[free] += _harmonic_spread(P, F, fixed, corr, free) if len(free) else 0.0
        d[up] += corr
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
                      expression_ids=None, stretch_limit: float | None = 2.5,
                      shapes: np.ndarray | None = None) -> np.ndarray:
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
    ``shapes`` (53, Vt, 3) rig-space fields carried instead of ICT's expressions (a learned
    :class:`nfrtool.rigfit.convention.Convention`'s ``fields``).
    """
    P, F = check_arrays(vertices, faces)
    if len(P) != len(fit.triangle):
        raise UsageError(f"the fit has {len(fit.triangle)} mesh vertices, got {len(P)}")
    src = rig.expression if shapes is None else np.asarray(shapes, np.float64)
    E = src if expression_ids is None else src[np.asarray(expression_ids)]
    Et = fit.to_mesh_frame(E)  # (K, Vt, 3)
    wv = falloff_weights(fit.distance, near, far)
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
    cc = query_sided(Surface(Xt, fit.faces), cen, face_labels(fit.labels, F), fit.template_labels)
    wf = falloff_weights(cc.distance, near, far)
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
