"""Tracking expressions with the ICT rig: per-frame weights, identity and pose (fit_expressions, retarget_with_rig)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfrtool.geometry.align import similarity_transform
from nfrtool.geometry.mesh import check_arrays, vertex_areas, vertex_normals
from nfrtool.geometry.proximity import Surface, boundary_edge_mask, embed_trajectories
from nfrtool.rigfit.blendshapes import blendshape_deltas
from nfrtool.rigfit.neutral import NeutralFit, fit_neutral
from nfrtool.rigfit.solve import (
    apply_pose_step,
    bounded_solve,
    find_pairs,
    normal_eq,
    pair_points,
    pose_basis,
    subsample,
)

__all__ = ['ExpressionFit', 'FrameSolver', 'bounded_solve_many', 'fit_expressions', 'retarget_with_rig']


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
    solver: FrameSolver | None = None

    def __iter__(self):  # (weights, identity, residual) unpacking
        return iter((self.weights, self.identity, self.residual))


@dataclass
class FrameSolver:
    """What a tracked fit fixed, kept to read more frames of the same subject (same topology) with one
    bounded least squares each: the tracked mesh vertices ``vi`` (v,), the pose (s, R (3, 3), t (3,)), each
    tracked point's rig-frame neutral + identity ``base`` (v, 3) and the expression bases there
    ``Jex`` (v*3, 53), the squared robust weights ``sw2`` (v,), the Gram matrix ``Hee`` (53, 53) and the
    constant part of the gradient ``offset`` (53,) (the L1 weight)."""

    vi: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    base: np.ndarray
    Jex: np.ndarray
    sw2: np.ndarray
    Hee: np.ndarray
    offset: np.ndarray

    def solve(self, frames: np.ndarray, start: np.ndarray | None = None, chunk: int = 256
              ) -> tuple[np.ndarray, np.ndarray]:
        """Frames (N, V, 3) cm canonical -> (weights (N, 53) in [0, 1], residual (N,): median distance (cm)
        of the tracked vertices to their tracked points), ``chunk`` frames at a time (memory); ``start``
        (N, 53): warm starts of the frames that meet a bound (the answer does not depend on them)."""
        s, R, t = self.scale, self.rotation, self.translation
        P = np.asarray(frames, np.float64)[:, self.vi]
        Gq = (P - t) @ R / s - self.base[None]  # (N, v, 3) rig frame, less the tracked neutral + identity
        ge = (Gq * self.sw2[None, :, None]).reshape(len(P), -1) @ self.Jex - self.offset[None]
        W = bounded_solve_many(self.Hee, ge, 0.0, 1.0, np.zeros_like(ge) if start is None else start)
        d = np.empty((len(P), len(self.vi)))
        for a in range(0, len(P), chunk):
            Xe = s * (self.base[None] + (W[a:a + chunk] @ self.Jex.T).reshape(-1, *self.base.shape)) @ R.T + t
            d[a:a + chunk] = np.linalg.norm(Xe - P[a:a + chunk], axis=-1)
        return W, np.median(d, axis=1)


def _interp(B: np.ndarray, idx: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex fields B (K, Vt, 3) at points (idx (v, 3) vertex
    ids, bary (v, 3)): (K, v, 3)."""
    out = B[:, idx[:, 0]] * bary[None, :, 0, None]
    out += B[:, idx[:, 1]] * bary[None, :, 1, None]
    out += B[:, idx[:, 2]] * bary[None, :, 2, None]
    return out


@dataclass
class _TrackOptions:
    """The tunables of :func:`_fit_tracked` (see there and :func:`fit_expressions`); ``sub``: the
    frames whose weights are fitted jointly with the identity and pose."""

    fit_identity: bool
    fit_pose: bool
    sub: np.ndarray
    n_iter: int
    lam_identity: float
    lam_expression: float
    lam_sparse: float
    max_points: int | None
    robust: float
    min_sigma: float
    slide: bool = True
    lam_relative: float = 3e-4
    sparse_relative: float = 0.0


@dataclass
class _TrackProblem:
    """The fixed data of one :func:`_fit_tracked`: the rig, its triangles ``tf`` and boundary
    ``t_bmask``, all its bases ``Ball`` (K, Vt, 3); the used mesh vertices' positions P (N, v, 3)
    and normalised areas (v,); the unknowns' layout [pose (npo) | identity (I0:W0) | weights of
    the ``ns`` subset frames (W0:nv)]."""

    rig: object
    tf: np.ndarray
    t_bmask: np.ndarray
    Ball: np.ndarray
    P: np.ndarray
    area: np.ndarray
    Kid: int
    Kex: int
    npo: int
    nid: int
    I0: int
    W0: int
    nv: int
    ns: int
    vi: np.ndarray | None = None


@dataclass
class _Linearised:
    """The tracked linearisation of :func:`_track_linearise`: embedding ``emb`` and its triangles'
    vertex ids ``idx``, weights ``sw`` (v,), rig Jacobian J (v, 3, K), its Gram matrix ``Hfull``,
    rig-frame targets minus the neutral G (N, v, 3), gradients ``gall`` (N, K), the L1 weight
    ``lam_sp`` and the identity-expression / expression-expression blocks ``Hie``, ``Hee``."""

    emb: object
    idx: np.ndarray
    sw: np.ndarray
    J: np.ndarray
    Hfull: np.ndarray
    G: np.ndarray
    gall: np.ndarray
    lam_sp: float
    Hie: np.ndarray
    Hee: np.ndarray


def _track_problem(Fr: np.ndarray, faces: np.ndarray, rig, opt: _TrackOptions) -> _TrackProblem:
    """The fixed data and unknowns' layout of a tracked fit of the frames Fr (N, V, 3)."""
    V = Fr.shape[1]
    tf = rig.faces
    Kid, Kex = rig.identity.shape[0], rig.expression.shape[0]
    Ball = np.concatenate([rig.identity, rig.expression])  # (K, Vt, 3)
    vi = np.arange(V) if opt.max_points is None or V <= opt.max_points else subsample(V, opt.max_points, 1)
    area = vertex_areas(Fr[0], faces)[vi]
    area = area / max(area.sum(), 1e-300)
    ns = len(opt.sub)
    npo = 7 if (opt.fit_pose and opt.fit_identity) else 0
    nid = Kid if opt.fit_identity else 0
    I0, W0 = npo, npo + nid
    return _TrackProblem(rig, tf, boundary_edge_mask(tf), Ball, Fr[:, vi], area, Kid, Kex, npo, nid, I0, W0,
                         W0 + ns * Kex, ns, vi=vi)


def _rig_shapes(rig, wid: np.ndarray, Wrows: np.ndarray) -> np.ndarray:
    """The rig (rig frame) at identity wid (100,) and expression weights Wrows (n, 53): (n, Vt, 3)."""
    return rig.neutral[None] + np.tensordot(wid, rig.identity, 1)[None] + np.tensordot(Wrows, rig.expression, 1)


def _track_linearise(pb: _TrackProblem, opt: _TrackOptions, Ysub: np.ndarray, s, R, t,
                     rows: np.ndarray | None = None) -> _Linearised:
    """Track the subset frames' vertices on the rig at ``Ysub`` (ns, Vt, 3) and build the
    robustly weighted normal equations about the current pose of the frames ``rows`` (default all;
    the other frames' rows of G and ``gall`` stay zero: the Gauss-Newton steps read the subset's only)."""
    rig, P, Kid, Kex = pb.rig, pb.P, pb.Kid, pb.Kex
    N = len(P)
    rows = np.arange(N) if rows is None else np.asarray(rows, dtype=np.int64)
    emb = embed_trajectories(P[opt.sub], s * Ysub @ R.T + t, pb.tf, pb.t_bmask, method="exact")
    r = emb.distance
    sigma = max(opt.robust * float(np.median(r)), opt.min_sigma)
    wv = pb.area / (1.0 + (r / sigma) ** 2)
    wv = wv / max(wv.sum(), 1e-300)
    idx = pb.tf[emb.triangle]
    sw = s * np.sqrt(wv)  # residuals in mesh units, weighted
    J = np.transpose(_interp(pb.Ball, idx, emb.bary), (1, 2, 0))  # (v, 3, K) rig frame
    base = np.einsum("vk,vkd->vd", emb.bary, rig.neutral[idx])
    Jw = (J * sw[:, None, None]).reshape(-1, J.shape[2])
    Hfull = Jw.T @ Jw
    G = np.zeros(P.shape)  # (N, v, 3): rig-frame targets minus the neutral
    G[rows] = (P[rows] - t) @ R / s - base[None]
    gall = np.zeros((N, J.shape[2]))  # (N, K)
    if len(rows):
        gall[rows] = (G[rows] * (sw * sw)[None, :, None]).reshape(len(rows), -1) @ J.reshape(-1, J.shape[2])
    msr = float(wv @ (r * r))
    lam_ex = min(opt.lam_expression, opt.lam_relative * msr)
    lam_sp = opt.lam_sparse + opt.sparse_relative * msr
    Hie, Hee = Hfull[:Kid, Kid:], Hfull[Kid:, Kid:] + lam_ex * np.eye(Kex)
    return _Linearised(emb, idx, sw, J, Hfull, G, gall, lam_sp, Hie, Hee)


def _track_joint_system(pb: _TrackProblem, opt: _TrackOptions, lin: _Linearised, wid, W):
    """The identity and subset-weight blocks of the joint system over [pose | identity | W_sub]:
    (H (nv, nv), g (nv,), the current estimate x0 (nv,)); the pose block is still zero."""
    Kid, Kex, I0, W0, nv = pb.Kid, pb.Kex, pb.I0, pb.W0, pb.nv
    H = np.zeros((nv, nv))
    g = np.zeros(nv)
    x0 = np.concatenate([np.zeros(pb.npo), wid[:pb.nid], W[opt.sub].reshape(-1)])
    for j, i in enumerate(opt.sub):
        sl = slice(W0 + j * Kex, W0 + (j + 1) * Kex)
        H[sl, sl] = lin.Hee
        g[sl] = lin.gall[i, Kid:] - lin.lam_sp
        if opt.fit_identity:
            H[I0:W0, sl] = lin.Hie
            H[sl, I0:W0] = lin.Hie.T
        else:
            g[sl] -= lin.Hie.T @ wid
    if opt.fit_identity:
        H[I0:W0, I0:W0] = pb.ns * (lin.Hfull[:Kid, :Kid] + opt.lam_identity * np.eye(Kid))
        g[I0:W0] = lin.gall[opt.sub, :Kid].sum(0)
    return H, g, x0


def _track_pose_block(pb: _TrackProblem, opt: _TrackOptions, lin: _Linearised, Ysub, H, g):
    """Add the linearised shared similarity about the mean model (Gauss-Newton) to H and g in
    place; returns (per subset frame the pose Jacobian (v, 3, 7), the centre c0 (3,))."""
    Kid, Kex, I0, W0 = pb.Kid, pb.Kex, pb.I0, pb.W0
    sw, J = lin.sw, lin.J
    Jp = []
    c0 = Ysub.mean(axis=(0, 1))
    for j, i in enumerate(opt.sub):
        Jpj = np.transpose(_interp(pose_basis(Ysub[j], c0), lin.idx, lin.emb.bary), (1, 2, 0))  # (v, 3, 7)
        Jp.append(Jpj)
        Jpw = (Jpj * sw[:, None, None]).reshape(-1, 7)
        Hp = Jpw.T @ (np.concatenate([Jpj, J], 2) * sw[:, None, None]).reshape(len(Jpw), -1)  # (7, 7+K)
        H[:7, :7] += Hp[:, :7]
        H[:7, I0:W0] += Hp[:, 7:7 + Kid]
        sl = slice(W0 + j * Kex, W0 + (j + 1) * Kex)
        H[:7, sl] = Hp[:, 7 + Kid:]
        g[:7] += (lin.G[i] * sw[:, None]).reshape(-1) @ Jpw
    H[7:, :7] = H[:7, 7:].T
    H[:7, :7] += 1e-9 * np.eye(7)
    return Jp, c0


def _slide_directions(Ysub: np.ndarray, idx: np.ndarray, sw: np.ndarray) -> list[np.ndarray]:
    """Per subset frame the weighted directions (v, 3, 2) in which every embedding may slide along
    its template triangle, whitened by the frames' summed metric (``TL TL^T`` sums to identity)."""
    Tt = []
    for j in range(len(Ysub)):
        Yi = Ysub[j][idx]  # (v, 3, 3) triangle corners
        Tt.append(np.stack([Yi[:, 1] - Yi[:, 0], Yi[:, 2] - Yi[:, 0]], 2) * sw[:, None, None])  # (v, 3, 2)
    M = sum(np.matmul(np.transpose(T, (0, 2, 1)), T) for T in Tt)
    M = M + 1e-9 * np.trace(M, axis1=1, axis2=2).mean() * np.eye(2)
    lam_, vec = np.linalg.eigh(M)
    L = vec / np.sqrt(np.maximum(lam_, 1e-300))[:, None, :]  # L L^T = M^-1
    return [np.matmul(T, L) for T in Tt]  # (v, 3, 2)


def _track_slide(pb: _TrackProblem, opt: _TrackOptions, lin: _Linearised, Ysub, Jp, wid, W, H, g, x0):
    """Variable projection: every embedding may slide (2 dof) with the step; returns the
    projected (H, g)."""
    Kid, Kex, I0, W0, sw, J = pb.Kid, pb.Kex, pb.I0, pb.W0, lin.sw, lin.J
    TL = _slide_directions(Ysub, lin.idx, sw)
    nvx = len(sw)
    E = np.zeros((pb.nv, 2 * nvx))
    Jex = J[:, :, Kid:]
    u = np.zeros((nvx, 2))
    for j, i in enumerate(opt.sub):
        E[W0 + j * Kex:W0 + (j + 1) * Kex] = np.matmul(np.transpose(Jex * sw[:, None, None], (0, 2, 1)),
                                                       TL[j]).transpose(1, 0, 2).reshape(Kex, -1)
        r0 = (lin.G[i] - np.einsum("vdk,k->vd", J, np.concatenate([wid, W[i]]))) * sw[:, None]
        u += np.einsum("vdk,vd->vk", TL[j], r0)
        if pb.npo:
            E[:7] += np.matmul(np.transpose(Jp[j] * sw[:, None, None], (0, 2, 1)),
                               TL[j]).transpose(1, 0, 2).reshape(7, -1)
    if opt.fit_identity:
        E[I0:W0] = np.matmul(np.transpose(J[:, :, :Kid] * sw[:, None, None], (0, 2, 1)),
                             sum(TL)).transpose(1, 0, 2).reshape(Kid, -1)
    EE = E @ E.T
    g = g - EE @ x0 - E @ u.reshape(-1)
    H = H - EE
    H = H + 1e-10 * np.eye(pb.nv)
    return H, g


def _track_all_frames(pb: _TrackProblem, opt: _TrackOptions, s, R, t, wid, W) -> FrameSolver:
    """Every frame's weights (W updated in place) with embedding, identity and pose fixed: one bounded
    least squares per frame with one factor (:class:`FrameSolver`, returned for more frames)."""
    lin = _track_linearise(pb, opt, _rig_shapes(pb.rig, wid, W[opt.sub]), s, R, t, rows=[])
    base = np.einsum("vk,vkd->vd", lin.emb.bary, pb.rig.neutral[lin.idx]) + lin.J[:, :, :pb.Kid] @ wid
    fs = FrameSolver(pb.vi, float(s), np.asarray(R), np.asarray(t), base,
                     np.ascontiguousarray(lin.J[:, :, pb.Kid:].reshape(-1, pb.Kex)), lin.sw * lin.sw, lin.Hee,
                     np.full(pb.Kex, lin.lam_sp))
    return fs


def bounded_solve_many(H: np.ndarray, G: np.ndarray, lo: float, hi: float, X0: np.ndarray) -> np.ndarray:
    """Every row of G (N, K) solved as ``min 1/2 x^T H x - g^T x`` subject to lo <= x <= hi, one matrix H
    (K, K) SPD for all: H is factored once and all frames' unconstrained minimisers come from one
    back-substitution; the frames whose minimiser lies inside the bounds are done (it is the bounded
    minimiser), the others run :func:`bounded_solve` from ``X0`` (N, K) (their warm start). (N, K)."""
    import scipy.linalg as sla

    Hs = 0.5 * (H + H.T)
    X = sla.cho_solve(sla.cho_factor(Hs), G.T).T  # (N, K)
    out = (X >= lo) & (X <= hi)
    lo_v, hi_v = np.full(H.shape[0], lo), np.full(H.shape[0], hi)
    for i in np.flatnonzero(~out.all(axis=1)):
        X[i] = bounded_solve(Hs, G[i], lo_v, hi_v, X0[i])
    return X


def _fit_tracked(Fr: np.ndarray, faces: np.ndarray, rig, s, R, t, wid, W, opt: _TrackOptions):
    """Inverse rig with vertex-consistent correspondences (see :func:`fit_expressions`).

    Fr (N, V, 3) frames sharing one topology (mesh frame/units); s, R, t, wid (100,),
    W (N, 53): the starting estimate; ``opt``: the tunables. Each iteration: (1) the shared
    embedding of the mesh vertices on the template (:func:`nfrtool.geometry.proximity.embed_trajectories` over the frames
    ``sub``); (2) one bounded Gauss-Newton step for [similarity (7, linearised) if ``fit_pose``,
    identity (100) if ``fit_identity``, weights of the frames ``sub`` (53 each)] on the squared
    distances between each vertex and its embedded template point in every frame. The data rows of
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
    Returns (s, R, t, wid, W, residual (N,) median tracked distance, the :class:`FrameSolver`).
    """
    pb = _track_problem(Fr, faces, rig, opt)
    W = W.copy()
    sub, W0, Kex, ns = opt.sub, pb.W0, pb.Kex, pb.ns
    for _ in range(opt.n_iter):
        Ysub = _rig_shapes(rig, wid, W[sub])  # (ns, Vt, 3) rig frame
        lin = _track_linearise(pb, opt, Ysub, s, R, t, rows=sub)  # the steps read the subset's rows only
        H, g, x0 = _track_joint_system(pb, opt, lin, wid, W)
        Jp, c0 = _track_pose_block(pb, opt, lin, Ysub, H, g) if pb.npo else ([], None)
        if opt.slide:
            H, g = _track_slide(pb, opt, lin, Ysub, Jp, wid, W, H, g, x0)
        lo = np.concatenate([np.full(W0, -np.inf), np.zeros(ns * Kex)])
        hi = np.concatenate([np.full(W0, np.inf), np.ones(ns * Kex)])
        x = bounded_solve(H, g, lo, hi, x0)
        if opt.fit_identity:
            wid = x[pb.I0:W0]
        W[sub] = x[W0:].reshape(ns, Kex)
        if pb.npo:
            s, R, t = apply_pose_step(s, R, t, x[:7], c0)
    fs = _track_all_frames(pb, opt, s, R, t, wid, W)
    W[:], resid = fs.solve(Fr, start=W)
    return s, R, t, wid, W, resid, fs


@dataclass
class _FramePairs:
    """Two-way closest-point pairs between the rig and frame ``i`` of Fr (N, V, 3) (faces (F, 3)),
    each frame's vertex normals computed once (``vn_cache``)."""

    Fr: np.ndarray
    faces: np.ndarray
    rig: object
    t_bmask: np.ndarray
    m_sub: np.ndarray | None
    t_sub: np.ndarray | None
    normal_cos: float
    vn_cache: dict

    def __call__(self, i: int, thr: float, s, R, t, wid, w):
        """(pairs, the posed rig X (Vt, 3)) of frame i with the rig at (s, R, t, wid, weights w)."""
        rig = self.rig
        X = s * (rig.neutral + np.tensordot(wid, rig.identity, 1) + np.tensordot(w, rig.expression, 1)) @ R.T + t
        mesh = Surface(self.Fr[i], self.faces)
        if i not in self.vn_cache:
            self.vn_cache[i] = vertex_normals(self.Fr[i], self.faces)
        return find_pairs(X, rig.faces, mesh, self.vn_cache[i], thr, self.normal_cos, self.t_bmask, self.m_sub,
                          self.t_sub), X


@dataclass
class _FrameSubset:
    """:class:`_FramePairs` of the frames ``sub`` only, numbered 0..len(sub)-1."""

    fp: _FramePairs
    sub: np.ndarray

    @property
    def rig(self):
        return self.fp.rig

    def __call__(self, j: int, thr: float, s, R, t, wid, w):
        return self.fp(int(self.sub[j]), thr, s, R, t, wid, w)


def _joint_identity_round(fp: _FramePairs, sub, thr: dict, s, R, t, wid, W, lam_identity: float,
                          lam_expression: float, lam_sparse: float):
    """One closest-point round of the joint identity + expressions (+ pose) fit on the frames
    ``sub``: the shared pose first (from all subset pairs), then the coefficients under it.
    Updates ``thr`` and W[sub] in place; returns (s, R, t, wid)."""
    rig = fp.rig
    Kid, Kex = rig.identity.shape[0], rig.expression.shape[0]
    Ball = np.concatenate([rig.identity, rig.expression])
    ns = len(sub)
    nv = Kid + ns * Kex
    H = np.zeros((nv, nv))
    g = np.zeros(nv)
    prs = []
    srcs, dsts, ws = [], [], []
    for i in sub:
        pr, X = fp(i, thr[i], s, R, t, wid, W[i])
        thr[i] = float(np.clip(4 * pr.median, 0.3, 1.5))
        a, b, w = pair_points(pr, X)
        prs.append(pr), srcs.append(a), dsts.append(b), ws.append(w)
    ds, dR, dt = similarity_transform(np.concatenate(srcs), np.concatenate(dsts), np.concatenate(ws))
    s, R, t = ds * s, dR @ R, ds * dR @ t + dt
    for j, pr in enumerate(prs):
        Hj, gj = normal_eq(Ball, rig.neutral, pr, s, R, t)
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
    x = bounded_solve(H, g, lo, hi)
    W[sub] = x[Kid:].reshape(ns, Kex)
    return s, R, t, x[:Kid]


def _per_frame_rounds(fp: _FramePairs, thr: dict, s, R, t, wid, W, n_inner: int, lam_expression: float,
                      lam_sparse: float, residual: bool) -> np.ndarray:
    """``n_inner`` closest-point rounds of every frame's expression weights with identity and pose
    fixed (W and ``thr`` updated in place); with ``residual`` returns each frame's median pair
    distance after the last round (zeros otherwise)."""
    rig = fp.rig
    Kex = rig.expression.shape[0]
    lo_ex, hi_ex = np.zeros(Kex), np.ones(Kex)
    base = rig.neutral + np.tensordot(wid, rig.identity, 1)
    resid = np.zeros(len(W))
    for it in range(n_inner):
        for i in range(len(W)):
            pr, X = fp(i, thr[i], s, R, t, wid, W[i])
            thr[i] = float(np.clip(4 * pr.median, 0.3, 1.5))
            H, g = normal_eq(rig.expression, base, pr, s, R, t)
            H = H + lam_expression * np.eye(Kex)
            W[i] = bounded_solve(H, g - lam_sparse, lo_ex, hi_ex)
            if it == n_inner - 1 and residual:
                pr2, _ = fp(i, thr[i], s, R, t, wid, W[i])
                resid[i] = pr2.median
    return resid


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
        check_arrays(Fr[i], faces, f"frame {i}")
    if neutral_fit is None:
        nf = fit_neutral(Fr.mean(axis=0), faces, rig, n_iter=10, refine=False, lam_expression=init_lam_expression,
                         max_points=max_points, normal_cos=normal_cos)
    else:
        nf = neutral_fit
    s, R, t = nf.scale, nf.rotation, nf.translation
    wid = nf.identity.copy()
    W = np.tile(nf.expression, (N, 1))
    sub = np.unique(np.linspace(0, N - 1, min(N, max_id_frames)).round().astype(int))
    fp = _FramePairs(Fr, faces, rig, boundary_edge_mask(rig.faces), subsample(Fr.shape[1], max_points, 1),
                     subsample(len(rig.neutral), max_points, 2), normal_cos, {})
    thr = {i: 1.5 for i in range(N)}
    if tracked:
        n_outer, n_inner = warmup_outer, warmup_inner
    # --- joint identity + expressions (+ pose) on the subset
    if fit_identity:
        for _ in range(n_outer):
            s, R, t, wid = _joint_identity_round(fp, sub, thr, s, R, t, wid, W, lam_identity, lam_expression,
                                                 lam_sparse)
    # --- per-frame expressions, identity fixed; tracked, only the subset's start matters (every other
    # frame's weights are one bounded least squares on the tracked points at the end, :func:`_track_all_frames`)
    if tracked:
        Ws = W[sub]
        _per_frame_rounds(_FrameSubset(fp, sub), {j: thr[i] for j, i in enumerate(sub)}, s, R, t, wid, Ws, n_inner,
                          lam_expression, lam_sparse, False)
        W[sub] = Ws
        resid = np.zeros(N)
    else:
        resid = _per_frame_rounds(fp, thr, s, R, t, wid, W, n_inner, lam_expression, lam_sparse, True)
    if tracked:
        opt = _TrackOptions(fit_identity=fit_identity, fit_pose=fit_identity, sub=sub, n_iter=n_track,
                            lam_identity=lam_identity, lam_expression=lam_expression, lam_sparse=lam_sparse,
                            max_points=max_points, robust=robust, min_sigma=min_sigma,
                            sparse_relative=sparse_relative)
        s, R, t, wid, W, resid, fs = _fit_tracked(Fr, faces, rig, s, R, t, wid, W, opt)
        return ExpressionFit(W, wid, float(s), R, t, resid, fs)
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
    tv, tfc = check_arrays(tgt_vertices, tgt_faces, "target")
    nf = fit_neutral(tv, tfc, rig)
    D = blendshape_deltas(nf, rig, tv, tfc, method=method)
    out = tv[None] + np.tensordot(ef.weights, D, axes=1)
    return (out, ef, nf, D) if return_details else out
