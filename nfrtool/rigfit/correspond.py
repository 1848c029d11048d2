"""Dense correspondence between two neutral faces of any topology (for deformation transfer).

Both meshes are in the canonical frame (cm, looking +z, up +y; what standardization gives),
so they start roughly aligned. :func:`register` deforms the *source* neutral onto the
*target* surface: a similarity ICP, then a non-rigid ICP (Laplacian-smooth displacements,
stiffness decreasing step by step, two-way closest points, point-to-plane with a little
point-to-point, distance / normal / boundary rejection). An optional start (``init``, e.g.
both meshes fitted to the ICT template and the two fits composed, :func:`compose_fits`)
replaces the similarity ICP for faces that differ a lot.

:func:`correspond` turns the registration into the maps deformation transfer needs:
``face_map`` (Ft, Fs) — each target triangle's Jacobian as a mixture of source triangles'
(sampled at 4 points per target triangle), ``vertex_map`` (Vt, Vs) — each target vertex as a
barycentric point of the source, and ``rotation`` — the rigid part between the two frames
(source Jacobians are conjugated by it).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from nfrtool.geometry.align import icp, similarity_transform
from nfrtool.geometry.mesh import face_normals, vertex_normals

__all__ = ["RegistrationParams", "DenseCorrespondence", "register", "correspond", "compose_fits",
           "similarity_icp"]


@dataclass(frozen=True)
class RegistrationParams:
    """Tunables of :func:`register` (lengths in cm, the canonical frame's unit).

    stiffness: Laplacian weights of the non-rigid steps (relative to the data term, per vertex);
    iters_per_step: closest-point rounds per stiffness; rigid_iters: similarity-ICP rounds;
    max_dist: initial rejection distance, shrinking to ``dist_factor`` x the median residual
    (not below ``min_dist``); normal_cos: minimum cosine between paired normals;
    plane_weight / point_weight: point-to-plane and point-to-point parts of the data term;
    reverse_weight: weight of the target -> source pairs (coverage of the target);
    boundary_weight: weight of the boundary pairs (each side's boundary vertices to the other's
    boundary polylines — the rims of cut eyes and mouth and the outline pin the sliding);
    boundary_samples: points per boundary edge for those closest-point queries;
    max_points: subsample of each side's vertices used as pairs (None: all).
    """

    stiffness: tuple[float, ...] = (100.0, 30.0, 10.0, 3.0)
    iters_per_step: int = 2
    rigid_iters: int = 8
    max_dist: float = 2.0
    min_dist: float = 0.2
    dist_factor: float = 4.0
    normal_cos: float = 0.5
    plane_weight: float = 1.0
    point_weight: float = 0.1
    reverse_weight: float = 0.5
    boundary_weight: float = 0.3
    boundary_samples: int = 4
    max_points: int | None = 6000


@dataclass
class DenseCorrespondence:
    """Target <- source maps from :func:`correspond`.

    registered (Vs, 3): the source neutral deformed onto the target surface (target frame, cm);
    face_map (Ft, Fs) sparse, rows sum to 1; vertex_map (Vt, Vs) sparse barycentric rows;
    rotation (3, 3): source frame -> target frame (rigid part of the registration);
    residual: median distance (cm) of registered source vertices to the target surface.
    """

    registered: np.ndarray
    face_map: sp.csr_matrix
    vertex_map: sp.csr_matrix
    rotation: np.ndarray
    residual: float
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers



def _arrays(sv, sf, tv, tf) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Source/target vertices as float64 and faces as int64."""
    return (np.asarray(sv, np.float64), np.asarray(sf, np.int64), np.asarray(tv, np.float64),
            np.asarray(tf, np.int64))

def _closest(vertices, faces, points):
    from nfrtool.geometry.proximity import closest_points

    return closest_points(vertices, faces, points)


def _bary_matrix(faces: np.ndarray, tri: np.ndarray, bary: np.ndarray, n: int) -> sp.csr_matrix:
    """(Q, n) sparse rows: the barycentric point ``bary`` on face ``tri`` of a mesh with ``n`` vertices."""
    q = len(tri)
    return sp.csr_matrix((bary.reshape(-1), (np.repeat(np.arange(q), 3), faces[tri].reshape(-1))), shape=(q, n))


def _laplacian(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Uniform graph Laplacian I - D^-1 A (n, n)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    deg = np.asarray(A.sum(axis=1)).reshape(-1)
    return (sp.identity(n) - sp.diags(1.0 / np.maximum(deg, 1.0)) @ A).tocsr()


def _subsample(n: int, m: int | None, seed: int) -> np.ndarray:
    if m is None or n <= m:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, m, replace=False))


def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) edges used by exactly one face."""
    from nfrtool.geometry.mesh import edges_with_counts

    e, c = edges_with_counts(faces)
    return e[c == 1]


class _Boundary:
    """Points sampled along a mesh's boundary edges: (edge a, edge b, t) per sample."""

    def __init__(self, faces: np.ndarray, n: int):
        self.edges = _boundary_edges(faces)
        self.verts = np.unique(self.edges)
        t = (np.arange(n) + 0.5) / n
        self.a = np.repeat(self.edges[:, 0], n)
        self.b = np.repeat(self.edges[:, 1], n)
        self.t = np.tile(t, len(self.edges))
        self.a = np.concatenate([self.a, self.verts])
        self.b = np.concatenate([self.b, self.verts])
        self.t = np.concatenate([self.t, np.zeros(len(self.verts))])

    def points(self, V: np.ndarray) -> np.ndarray:
        return (1 - self.t)[:, None] * V[self.a] + self.t[:, None] * V[self.b]


class _Pairs:
    """Two-way closest-point pairs between the moving source Y and the fixed target."""

    def __init__(self, Y, sf, tv, tf, tn, thr, p: RegistrationParams, s_sub, t_sub, bounds=(None, None)):
        yn = vertex_normals(Y, sf)
        # source vertex -> target surface
        c = _closest(tv, tf, Y[s_sub])
        n_at = tn[c.triangle]
        ok = (c.distance < thr) & ~c.on_boundary & ((yn[s_sub] * n_at).sum(1) > p.normal_cos)
        self.fwd = (s_sub[ok], c.point[ok], n_at[ok])
        # target vertex -> moving source surface
        c2 = _closest(Y, sf, tv[t_sub])
        fn = face_normals(Y, sf)[c2.triangle]
        tvn = vertex_normals(tv, tf)[t_sub]
        ok2 = (c2.distance < thr) & ~c2.on_boundary & ((tvn * fn).sum(1) > p.normal_cos)
        self.rev = (c2.triangle[ok2], c2.bary[ok2], tv[t_sub][ok2], tvn[ok2])
        d = np.concatenate([c.distance[ok], c2.distance[ok2]])
        self.median = float(np.median(d)) if len(d) else float("inf")
        self.count = int(ok.sum() + ok2.sum())
        # boundary <-> boundary (point-to-point): source boundary vertices to the target's
        # boundary polylines, target boundary vertices to the source's
        self.bnd = None
        sb, tb = bounds
        if sb is not None and len(sb.verts) and len(tb.verts):
            from scipy.spatial import cKDTree

            tq = tb.points(tv)
            dd, j = cKDTree(tq).query(Y[sb.verts])
            okb = dd < 2 * thr
            sq = sb.points(Y)
            dd2, j2 = cKDTree(sq).query(tv[tb.verts])
            okb2 = dd2 < 2 * thr
            self.bnd = (sb.verts[okb], tq[j[okb]], sb.a[j2[okb2]], sb.b[j2[okb2]], sb.t[j2[okb2]],
                        tv[tb.verts[okb2]])


def _tn(tv, tf):
    return face_normals(tv, tf)


# --------------------------------------------------------------------------- registration


def similarity_icp(sv, sf, tv, tf, params: RegistrationParams = RegistrationParams(), scale: bool = True):
    """(s, R, t) aligning the source vertices (Vs, 3) onto the target surface (two-way ICP)."""
    tn = _tn(tv, tf)
    s_sub = _subsample(len(sv), params.max_points, 1)
    t_sub = _subsample(len(tv), params.max_points, 2)
    thr = [params.max_dist * 2]

    def pairs(it, s, R, t):
        Y = s * sv @ R.T + t
        pr = _Pairs(Y, sf, tv, tf, tn, thr[0], params, s_sub, t_sub)
        i, q, _ = pr.fwd
        tri, b, tp, _ = pr.rev
        thr[0] = float(np.clip(params.dist_factor * pr.median * 2, params.min_dist * 2, params.max_dist * 2))
        return np.concatenate([sv[i], np.einsum("qk,qkd->qd", b, sv[sf[tri]])]), np.concatenate([q, tp]), None

    return icp(pairs, iters=params.rigid_iters, scale=lambda it: scale and it >= 1, min_pairs=10)


def register(src_vertices: np.ndarray, src_faces: np.ndarray, tgt_vertices: np.ndarray, tgt_faces: np.ndarray,
             init: np.ndarray | None = None, params: RegistrationParams = RegistrationParams()) -> tuple[np.ndarray, dict]:
    """The source neutral (Vs, 3) deformed onto the target surface (Vt, 3): returns (Y (Vs, 3), info).

    ``init`` (Vs, 3): a starting deformation (e.g. :func:`compose_fits`); without it a
    similarity ICP aligns the source first. Displacements from the start are kept
    Laplacian-smooth (stiffness ``params.stiffness``, decreasing).
    """
    sv, sf, tv, tf = _arrays(src_vertices, src_faces, tgt_vertices, tgt_faces)
    info: dict = {}
    if init is None:
        s, R, t = similarity_icp(sv, sf, tv, tf, params)
        Y0 = s * sv @ R.T + t
        info["similarity"] = {"scale": s, "rotation": R.tolist(), "translation": t.tolist()}
    else:
        Y0 = np.asarray(init, np.float64).copy()
    Vs = len(sv)
    tn = _tn(tv, tf)
    L = _laplacian(sf, Vs)
    LtL = (L.T @ L).tocsr()
    LtL3 = sp.kron(LtL, sp.identity(3)).tocsr()
    s_sub = _subsample(Vs, params.max_points, 1)
    t_sub = _subsample(len(tv), params.max_points, 2)
    # data weights per pair, normalised so that stiffness is relative to "one vertex"
    wn = len(s_sub) / Vs
    bounds = (_Boundary(sf, params.boundary_samples), _Boundary(tf, params.boundary_samples)) \
        if params.boundary_weight > 0 else (None, None)
    Y = Y0.copy()
    thr = params.max_dist
    I3 = np.eye(3)
    hist = []
    for alpha in params.stiffness:
        for _ in range(params.iters_per_step):
            pr = _Pairs(Y, sf, tv, tf, tn, thr, params, s_sub, t_sub, bounds)
            hist.append(pr.median)
            thr = float(np.clip(params.dist_factor * pr.median, params.min_dist, params.max_dist))
            i, q, n = pr.fwd
            tri, b, tp, tvn = pr.rev
            # blocks W = w (plane n n^T + point I)
            Wf = params.plane_weight * n[:, :, None] * n[:, None, :] + params.point_weight * I3
            Wr = params.reverse_weight * (params.plane_weight * tvn[:, :, None] * tvn[:, None, :]
                                          + params.point_weight * I3)
            # forward: rows for vertex i (selection)
            S = sp.csr_matrix((np.ones(len(i)), (np.arange(len(i)), i)), shape=(len(i), Vs))
            B = _bary_matrix(sf, tri, b, Vs)
            blocks, Wl, dsts = [S, B], [Wf, Wr], [q, tp]
            if pr.bnd is not None:
                bi, bq, ba, bb, bt, btp = pr.bnd
                wb = params.boundary_weight * (len(s_sub) / max(len(i), 1))
                blocks.append(sp.csr_matrix((np.ones(len(bi)), (np.arange(len(bi)), bi)), shape=(len(bi), Vs)))
                r = np.arange(len(ba))
                blocks.append(sp.csr_matrix((np.concatenate([1 - bt, bt]), (np.concatenate([r, r]),
                                            np.concatenate([ba, bb]))), shape=(len(ba), Vs)))
                Wl += [np.broadcast_to(wb * I3, (len(bi), 3, 3)), np.broadcast_to(wb * I3, (len(ba), 3, 3))]
                dsts += [bq, btp]
            A = sp.vstack(blocks).tocsr()
            Wblk = np.concatenate(Wl)  # (P, 3, 3)
            Wsp = _block_diag(Wblk)
            A3 = sp.kron(A, sp.identity(3)).tocsr()
            H = (A3.T @ Wsp @ A3).tocsr()
            dst = np.concatenate(dsts)  # (P, 3)
            g = A3.T @ (Wsp @ dst.reshape(-1))
            # unknown: Y; regulariser on D = Y - Y0
            a = alpha * wn
            M = (H + a * LtL3).tocsc()
            rhs = g + a * (LtL3 @ Y0.reshape(-1))
            M = M + sp.identity(3 * Vs, format="csc") * 1e-8
            Y = spla.splu(M).solve(rhs).reshape(Vs, 3)
    pr = _Pairs(Y, sf, tv, tf, tn, params.min_dist * 2, params, s_sub, t_sub)
    info["median_history"] = [round(h, 4) for h in hist]
    info["residual"] = pr.median
    return Y, info


def _block_diag(W: np.ndarray) -> sp.csr_matrix:
    """(P, 3, 3) blocks -> sparse (3P, 3P)."""
    P = len(W)
    r = np.repeat(np.arange(3 * P).reshape(P, 3), 3, axis=1).reshape(-1)
    c = np.tile(np.arange(3 * P).reshape(P, 3), (1, 3)).reshape(-1)
    return sp.csr_matrix((W.reshape(-1), (r, c)), shape=(3 * P, 3 * P))


def compose_fits(src_fit, tgt_fit) -> np.ndarray:
    """Start for :func:`register` from two ICT fits (:class:`nfrtool.fit.NeutralFit`, same template):
    each source vertex's point on its fitted template, taken at the same template point of the
    target's fitted template (Vs, 3), target frame."""
    idx = src_fit.faces[src_fit.triangle]
    return np.einsum("vk,vkd->vd", src_fit.bary, np.asarray(tgt_fit.vertices)[idx])


# --------------------------------------------------------------------------- maps

_FACE_SAMPLES = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])


def correspond(src_vertices: np.ndarray, src_faces: np.ndarray, tgt_vertices: np.ndarray, tgt_faces: np.ndarray,
               init: np.ndarray | None = None, params: RegistrationParams = RegistrationParams(),
               registered: np.ndarray | None = None) -> DenseCorrespondence:
    """Register the source neutral onto the target (:func:`register`, unless ``registered`` is
    given) and build the target <- source maps (see :class:`DenseCorrespondence`)."""
    sv, sf, tv, tf = _arrays(src_vertices, src_faces, tgt_vertices, tgt_faces)
    info: dict = {}
    if registered is None:
        Y, info = register(sv, sf, tv, tf, init=init, params=params)
    else:
        Y = np.asarray(registered, np.float64)
    Vs, Fs, Ft = len(sv), len(sf), len(tf)
    ns = len(_FACE_SAMPLES)
    pts = np.einsum("sk,fkd->fsd", _FACE_SAMPLES, tv[tf]).reshape(-1, 3)
    c = _closest(Y, sf, pts)
    face_map = sp.csr_matrix((np.full(Ft * ns, 1.0 / ns), (np.repeat(np.arange(Ft), ns), c.triangle)),
                             shape=(Ft, Fs))
    cv = _closest(Y, sf, tv)
    vertex_map = _bary_matrix(sf, cv.triangle, cv.bary, Vs)
    _, R, _ = similarity_transform(sv, Y)
    info["target_distance_median"] = float(np.median(cv.distance))
    info["target_distance_p95"] = float(np.percentile(cv.distance, 95))
    return DenseCorrespondence(Y, face_map, vertex_map, R, float(info.get("residual", np.median(cv.distance))), info)
