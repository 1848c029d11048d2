"""The ``transfer`` back end: dense correspondence + classical deformation transfer.

Carries *any* motion (not only what a rig's 53 shapes can express): the source neutral is
registered onto the target neutral (:mod:`nfrtool.correspond`, both meshes of any topology),
then every source frame's per-triangle deformation gradients (relative to the source
neutral, Sumner & Popovic 2004) are carried to the target's triangles and one Poisson
least-squares solve per frame (factorised once, frames batched) gives the target frame.

The source neutral is the one given (``retarget --source-neutral``) or estimated from the
frames (:func:`estimate_neutral`: the ICT rig fitted jointly to the frames ranks them by
stillness per vertex and is fitted again to the stillest; each vertex mixes its stillest frames
as they are with those frames minus the refit's displacement, and the result keeps only what lies
in the frames' affine hull, where the neutral of linear blendshape motion lies). ``encode`` (``--codes``)
and ``target().deform`` / ``blendshapes`` (rig / animate / blendshapes) are the ICT-rig fit's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from nfrtool.backends.base import CODE_SIZE
from nfrtool.core.progress import info, progress_bar
from nfrtool.geometry.operators import JacobianOperator
from nfrtool.geometry.poisson import EdgeSolver, PoissonSolver
from nfrtool.rigfit.correspond import DenseCorrespondence, RegistrationParams, correspond

__all__ = ["TransferParams", "TransferBackend", "TransferTarget", "EdgeSolver", "transfer_frames", "estimate_neutral",
           "neutral_from_rest", "project_to_hull"]


@dataclass(frozen=True)
class TransferParams:
    """Tunables of the transfer back end.

    registration: :class:`nfrtool.correspond.RegistrationParams`; batch: frames per Poisson
    solve; chunk, subspace_min_frames, subspace_tol, frame_tol, max_rank_fraction: the
    subspace solve of long sequences (see :func:`transfer_frames`; relative Frobenius norms);
    solver: ``edges`` (:class:`EdgeSolver`, Sumner & Popovic's form) or ``gradients``
    (:class:`nfrtool.geometry.PoissonSolver`); rig_explains_cm: with no source neutral, motion the ICT rig fits to within this median
    residual (cm) is carried by the rig's weights instead (:meth:`TransferBackend.rig_explains`); neutral_frames: at most this many frames (evenly spaced) estimate a missing source
    neutral (:func:`estimate_neutral`); rest_scale (cm), rest_power: in that estimate each vertex
    weighs the frames by 1 / (rest_scale^2 + |rig displacement there|^2)^rest_power (frames where
    it rests count most); still_frames: the rig is fitted again to this many stillest frames (least
    rig displacement), whose identity is less bent by strong expressions (starting from the first
    fit's identity and pose, ``still_track`` tracked Gauss-Newton steps); rest_shrink_cm: of
    that refit's displacement d a vertex subtracts |d|^2 / (|d|^2 + rest_shrink_cm^2) (small,
    unreliable displacements are not subtracted); rig_error_cm: the error assumed of the refit's
    estimate when each vertex mixes it with its stillest frames as they are (error: the rig's
    displacement there) by inverse variance; hull_min_frames: with at least this many frames the
    estimate is projected onto the frames' affine hull (what the frames never move along goes).
    """

    registration: RegistrationParams = field(default_factory=RegistrationParams)
    batch: int = 32
    chunk: int = 512
    subspace_min_frames: int = 48
    subspace_tol: float = 1e-4
    frame_tol: float = 1e-3
    max_rank_fraction: float = 0.5
    rig_explains_cm: float = 0.01
    solver: str = "edges"
    neutral_frames: int = 24
    rest_scale: float = 0.05
    rest_power: float = 2.0
    still_frames: int = 4
    still_track: int = 3
    rest_shrink_cm: float = 0.05
    rig_error_cm: float = 0.15
    hull_min_frames: int = 8


class TransferTarget:
    """A neutral target prepared once: vertices (V, 3) cm canonical, faces, Poisson factor.

    ``deform`` / ``blendshapes`` (weights -> shapes) are the ICT-rig fit's (built on first use).
    """

    def __init__(self, backend: TransferBackend, vertices: np.ndarray, faces: np.ndarray):
        self.backend = backend
        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        t = time.perf_counter()
        self.solver = EdgeSolver(self.vertices, self.faces) if backend.params.solver == "edges" \
            else PoissonSolver(self.vertices, self.faces)
        self.timings = {"factorize_s": time.perf_counter() - t}
        self._rig_target = None
        self._corr: dict[bytes, DenseCorrespondence] = {}

    def _rig(self):
        if self._rig_target is None:
            self._rig_target = self.backend.rig_backend().target(self.vertices, self.faces)
        return self._rig_target

    def deform(self, codes: np.ndarray, batch: int = 0) -> np.ndarray:
        return self._rig().deform(codes, batch)

    def blendshapes(self) -> np.ndarray:
        return self._rig().blendshapes()

    def correspondence(self, src_neutral: np.ndarray, src_faces: np.ndarray) -> DenseCorrespondence:
        """The source -> this target correspondence (computed once per source neutral)."""
        import hashlib

        key = hashlib.sha1(np.ascontiguousarray(src_neutral, np.float64).tobytes()
                           + np.ascontiguousarray(src_faces, np.int64).tobytes()).digest()
        if key not in self._corr:
            import dataclasses

            from nfrtool.core import cache as fitcache
            from nfrtool.rigfit.correspond import register

            t = time.perf_counter()
            prm = self.backend.params.registration
            sv = np.ascontiguousarray(src_neutral, np.float64)
            sf = np.ascontiguousarray(src_faces, np.int64)
            ck = fitcache.cache_key("register", [sv, sf, self.vertices, self.faces], dataclasses.asdict(prm),
                                    modules=("nfrtool.rigfit.correspond", "nfrtool.geometry"))
            doc = fitcache.memo("register", ck, lambda: dict(zip(("registered", "info"),
                                                                 register(sv, sf, self.vertices, self.faces,
                                                                          params=prm))))
            self._corr[key] = correspond(sv, sf, self.vertices, self.faces, params=prm,
                                         registered=np.asarray(doc["registered"]))
            self._corr[key].info.update(doc.get("info", {}))
            self.timings["correspondence_s"] = time.perf_counter() - t
            c = self._corr[key]
            info(f"dense correspondence: median distance {10 * c.info['target_distance_median']:.2f} mm "
                 f"({time.perf_counter() - t:.1f} s)")
        return self._corr[key]


def transfer_frames(src_neutral: np.ndarray, src_frames: np.ndarray, src_faces: np.ndarray,
                    corr: DenseCorrespondence, solver: PoissonSolver, tgt_vertices: np.ndarray,
                    batch: int = 32, progress: bool = True, timings: dict | None = None,
                    params: TransferParams | None = None) -> np.ndarray:
    """Deformation transfer of frames (N, Vs, 3) relative to ``src_neutral`` (Vs, 3) onto the
    target neutral ``tgt_vertices`` (Vt, 3) through ``corr``: returns (N, Vt, 3), cm.

    Per frame: source Jacobians (Fs, 3, 3), conjugated by the frames' rotation, mixed onto the
    target triangles (``corr.face_map``), one pre-factored Poisson solve; the translation is
    the source's mean displacement at the corresponded points.

    The transfer is linear in the Jacobians, so a long sequence is solved in its own subspace:
    per chunk of ``params.chunk`` frames, the Jacobians' mean and principal directions (up to
    relative residual ``params.subspace_tol``) are solved once and every frame is their
    combination; a frame the subspace does not hold (residual above ``params.frame_tol``) is
    solved directly. Same result as solving every frame (to ``frame_tol``), far fewer solves.
    """
    prm = params or TransferParams()
    sv = np.asarray(src_neutral, np.float64)
    Fr = np.asarray(src_frames, np.float64)
    N = len(Fr)
    Vt, Ft = len(tgt_vertices), corr.face_map.shape[0]
    jop = JacobianOperator(sv, src_faces)
    Fs = len(jop.faces)
    R = corr.rotation
    # R J R^T = sum_k (R col_k) (x) (R row_k of E^-1): rotate the frames and the rest inverse once
    Einv = np.einsum("ij,fkj->fki", R, jop.rest_inverse)  # (Fs, 3 (k), 3), rows rotated
    fm = corr.face_map.tocsr()
    vm_mean = np.asarray(corr.vertex_map.mean(axis=0)).reshape(-1)  # (Vs,) weights of the mean
    out = np.empty((N, Vt, 3))
    clock = {"poisson_s": 0.0, "solves": 0}

    def exact(Jc: np.ndarray) -> np.ndarray:
        """(B, Fs*9) conjugated source Jacobians -> zero-mean target vertices (B, Vt, 3)."""
        return _solve_jacobians(Jc, fm, solver, (Fs, Ft, Vt), batch, clock)

    chunk = max(int(prm.chunk), 1)
    rng = range(0, N, chunk)
    it = progress_bar(rng, desc="transfer", total=len(rng)) if progress and len(rng) > 1 else rng
    base = np.asarray(tgt_vertices, np.float64)[solver.referenced].mean(axis=0)
    for s in it:
        P = Fr[s:s + chunk]
        n = len(P)
        J = _conjugated_jacobians(P, R, jop.faces, Einv, jop.ok)
        X = _subspace_transfer(J, prm, exact) if n >= prm.subspace_min_frames else None
        if X is None:
            X = exact(J)
        shift = np.einsum("v,bvd->bd", vm_mean, P - sv) @ R.T
        out[s:s + n] = X + (base + shift)[:, None, :]
    if timings is not None:
        timings["poisson_s"] = timings.get("poisson_s", 0.0) + clock["poisson_s"]
        timings["solves"] = timings.get("solves", 0) + clock["solves"]
    return out


def _conjugated_jacobians(P: np.ndarray, R: np.ndarray, faces: np.ndarray, Einv: np.ndarray,
                          okf: np.ndarray) -> np.ndarray:
    """Frames (n, Vs, 3) -> conjugated Jacobians (n, Fs*9) (rows = output axis); ``Einv`` the rest
    inverses with rotated rows, ``okf`` the non-degenerate triangles (the others get identity)."""
    f0, f1, f2 = faces.T
    Fs = len(faces)
    Q = P @ R.T
    a = Q[:, f0]
    e1, e2 = Q[:, f1] - a, Q[:, f2] - a
    c = np.empty_like(e1)
    c[..., 0] = e1[..., 1] * e2[..., 2] - e1[..., 2] * e2[..., 1]
    c[..., 1] = e1[..., 2] * e2[..., 0] - e1[..., 0] * e2[..., 2]
    c[..., 2] = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    c /= np.sqrt(np.maximum(np.sqrt((c * c).sum(-1, keepdims=True)), 1e-20))
    J = e1[..., :, None] * Einv[None, :, 0, None, :]
    J += e2[..., :, None] * Einv[None, :, 1, None, :]
    J += c[..., :, None] * Einv[None, :, 2, None, :]
    if not okf.all():
        J[:, ~okf] = np.eye(3)
    return J.reshape(len(P), Fs * 9)


def _solve_jacobians(Jc: np.ndarray, fm, solver, sizes: tuple[int, int, int], batch: int,
                     clock: dict) -> np.ndarray:
    """(B, Fs*9) conjugated source Jacobians mixed onto the target triangles by ``fm`` and solved
    ``batch`` at a time: zero-mean target vertices (B, Vt, 3); ``sizes`` = (Fs, Ft, Vt); the solve
    time and count are added to ``clock``."""
    Fs, Ft, Vt = sizes
    res = np.empty((len(Jc), Vt, 3))
    for a in range(0, len(Jc), batch):
        Jb = Jc[a:a + batch]
        B = len(Jb)
        Jt = fm @ Jb.reshape(B, Fs, 9).transpose(1, 0, 2).reshape(Fs, 9 * B)  # (Ft, 9B)
        Jt = np.moveaxis(Jt.reshape(Ft, B, 3, 3), 1, 0)
        t = time.perf_counter()
        res[a:a + B] = solver.solve(Jt)
        clock["poisson_s"] += time.perf_counter() - t
        clock["solves"] += B
    return res


def _subspace_transfer(J: np.ndarray, prm: TransferParams, exact) -> np.ndarray | None:
    """A chunk's Jacobians (n, Fs*9) solved in their own subspace (mean + principal directions to
    ``prm.subspace_tol``; frames it does not hold to ``prm.frame_tol`` solved directly by ``exact``);
    None when the subspace's rank is above ``prm.max_rank_fraction`` of the frames."""
    n = len(J)
    mean = J.mean(axis=0)
    D = J - mean
    w, V = np.linalg.eigh(D @ D.T)
    w, V = np.clip(w[::-1], 0, None), V[:, ::-1]
    tail = np.concatenate([np.cumsum(w[::-1])[::-1][1:], [0.0]])  # energy left after k+1 terms
    k = int(np.searchsorted(-tail, -(prm.subspace_tol ** 2) * max(w.sum(), 1e-300))) + 1
    if not k <= prm.max_rank_fraction * n:  # (a NaN fraction: no subspace either)
        return None
    U = D.T @ (V[:, :k] / np.sqrt(np.maximum(w[:k], 1e-300)))  # (Fs*9, k) orthonormal
    C = D @ U  # (n, k)
    Xb = exact(np.concatenate([mean[None], U.T]))
    X = Xb[0][None] + np.einsum("nk,kvd->nvd", C, Xb[1:])
    r2 = np.maximum((D ** 2).sum(1) - (C ** 2).sum(1), 0.0)
    bad = np.flatnonzero(r2 > prm.frame_tol ** 2 * np.maximum((D ** 2).sum(1), 1e-300))
    if len(bad):
        X[bad] = exact(J[bad])
    return X


def _trajectory_embedding(frames: np.ndarray, posed: np.ndarray, tfaces: np.ndarray):
    """Each mesh vertex's fixed template point: trajectories frames (N, V, 3) against the rig's
    posed template (N, Vt, 3). Returns (triangle (V,), bary (V, 3)) minimising the summed squared
    distance over the frames (nearest template vertex by trajectory, best incident triangle)."""
    from scipy.spatial import cKDTree

    N, V, _ = frames.shape
    a = np.moveaxis(frames, 0, 1).reshape(V, 3 * N)
    b = np.moveaxis(posed, 0, 1).reshape(-1, 3 * N)
    _, near = cKDTree(b).query(a)
    # incident triangles of each template vertex (padded list)
    Ft = len(tfaces)
    vf = sp.csr_matrix((np.ones(3 * Ft), (tfaces.reshape(-1), np.repeat(np.arange(Ft), 3))), shape=(len(b), Ft))
    best_t = np.zeros(V, np.int64)
    best_b = np.zeros((V, 3))
    best_d = np.full(V, np.inf)
    rows = vf[near]
    counts = np.diff(rows.indptr)
    for k in range(int(counts.max()) if len(counts) else 0):
        has = counts > k
        vi = np.flatnonzero(has)
        t = rows.indices[rows.indptr[vi] + k]
        c0, c1, c2 = (b[tfaces[t, j]] for j in range(3))
        e1, e2, d = c1 - c0, c2 - c0, a[vi] - c0
        # 2x2 least squares for (u, w): point = c0 + u e1 + w e2, then clamp to the triangle
        A11, A12, A22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
        b1, b2 = (e1 * d).sum(1), (e2 * d).sum(1)
        det = np.maximum(A11 * A22 - A12 ** 2, 1e-30)
        u = np.clip((A22 * b1 - A12 * b2) / det, 0, 1)
        w = np.clip((A11 * b2 - A12 * b1) / det, 0, 1)
        ssum = u + w
        over = ssum > 1
        u[over], w[over] = u[over] / ssum[over], w[over] / ssum[over]
        bb = np.stack([1 - u - w, u, w], 1)
        dist = (((c0 + u[:, None] * e1 + w[:, None] * e2) - a[vi]) ** 2).sum(1)
        m = dist < best_d[vi]
        best_d[vi[m]], best_t[vi[m]], best_b[vi[m]] = dist[m], t[m], bb[m]
    return best_t, best_b


_LAST_FIT = [None]


def _rig_displacements(ef, frames: np.ndarray, rig) -> np.ndarray:
    """The rig's expression displacement (n, V, 3) at each vertex's tracked template point, for
    a joint fit ``ef`` (:class:`nfrtool.fit.ExpressionFit`) of ``frames`` (n, V, 3) (canonical, cm)."""
    W = np.asarray(ef.weights)
    s, R, t = ef.scale, np.asarray(ef.rotation), np.asarray(ef.translation)
    base = rig.neutral + np.tensordot(ef.identity, rig.identity, 1)  # (Vt, 3) rig space
    posed = s * (base[None] + np.tensordot(W, rig.expression, 1)) @ R.T + t  # (n, Vt, 3)
    neutral_t = s * base @ R.T + t
    tri, bary = _trajectory_embedding(frames, posed, rig.faces)
    idx = rig.faces[tri]
    return np.einsum("vk,nvkd->nvd", bary, posed[:, idx] - neutral_t[idx])


def _rest_weights(disp: np.ndarray, params: TransferParams) -> np.ndarray:
    """Per vertex, the frames' weights (n, V) (sum 1 over frames) favouring those where the rig
    displacement ``disp`` (n, V, 3) cm is small."""
    w = 1.0 / (params.rest_scale ** 2 + (disp ** 2).sum(-1)) ** params.rest_power
    return w / w.sum(axis=0)


def project_to_hull(estimate: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """``estimate`` (V, 3) projected orthogonally onto the affine hull of ``frames`` (n, V, 3):
    mean frame + span of the frames' differences (the motion the frames show). A neutral of
    linear blendshape motion lies (nearly) in that hull; error along directions no frame moves
    in is removed."""
    F = np.asarray(frames, np.float64)
    mu = F.mean(axis=0)
    X = (F - mu).reshape(len(F), -1)
    _, S, Vt = np.linalg.svd(X, full_matrices=False)
    P = Vt[S > S[0] * 1e-9] if len(S) and S[0] > 0 else Vt[:0]
    e = (np.asarray(estimate, np.float64) - mu).reshape(-1)
    return mu + (P.T @ (P @ e)).reshape(mu.shape)


def neutral_from_rest(frames: np.ndarray, disp: np.ndarray, still: np.ndarray, still_disp: np.ndarray,
                      params: TransferParams = TransferParams()) -> np.ndarray:
    """A neutral (V, 3) from frames (n, V, 3) and a rig's displacements ``disp`` (n, V, 3) there,
    plus ``still`` (m, V, 3): the stillest frames with their own fit's displacements ``still_disp``.

    Per vertex, two estimates mixed by inverse variance: its stillest frames as they are (error
    variance: the rig's squared displacement in them) and the still frames minus their (shrunk)
    displacement (error ``params.rig_error_cm``); then, with at least ``params.hull_min_frames``
    frames, projected onto the frames' affine hull (:func:`project_to_hull`). All cm.
    """
    F = np.asarray(frames, np.float64)
    w = _rest_weights(disp, params)
    raw = np.einsum("nv,nvd->vd", w, F)
    raw_var = (w * (disp ** 2).sum(-1)).sum(axis=0)  # (V,) cm^2
    w2 = _rest_weights(still_disp, params)
    m2 = (still_disp ** 2).sum(-1)
    keep = m2 / (m2 + params.rest_shrink_cm ** 2)
    rig_est = np.einsum("nv,nvd->vd", w2, still - keep[..., None] * still_disp)
    a = params.rig_error_cm ** 2 / (params.rig_error_cm ** 2 + raw_var)  # share of the frames as they are
    est = a[:, None] * raw + (1.0 - a[:, None]) * rig_est
    if len(F) >= params.hull_min_frames:
        est = project_to_hull(est, F)
    return est


def estimate_neutral(frames: np.ndarray, faces: np.ndarray, rig, params: TransferParams = TransferParams(),
                     fit=None) -> tuple[np.ndarray, dict]:
    """A source neutral (V, 3) from expression frames (N, V, 3) of one subject (canonical, cm).

    The ICT rig is fitted jointly to (at most ``params.neutral_frames`` of) the frames (shared
    identity and pose, per-frame weights; each vertex gets one template point, its trajectory
    against the posed rig's); the rig's displacements there rank the frames by stillness and the
    rig is fitted again to the ``params.still_frames`` stillest (an identity less bent by strong
    expressions, whose shapes are not the artist's). :func:`neutral_from_rest` mixes, per vertex,
    the frames where it rests as they are with those frames minus the refit's displacement, then
    keeps only what lies in the frames' affine hull. Motion the rig fits to within
    ``params.rig_explains_cm`` (ICT-made) is exact: each frame minus its rig displacement.
    ``fit``: an :class:`nfrtool.fit.ExpressionFit` of those frames already made. Returns
    (neutral, info); info's ``weights`` and ``rig_residual_cm`` are the first fit's.
    """
    from nfrtool.rigfit.expressions import fit_expressions
    from nfrtool.rigfit.neutral import NeutralFit

    Fr = np.asarray(frames, np.float64)
    sub = np.unique(np.linspace(0, len(Fr) - 1, min(len(Fr), params.neutral_frames)).round().astype(int))
    Fs = Fr[sub]
    info(f"estimating the source neutral from {len(sub)} frame(s) (ICT rig fit; give the neutral to skip: retarget --source-neutral, encode --neutral)")
    ef = fit if fit is not None else fit_expressions(Fs, faces, rig)
    _LAST_FIT[0] = ef
    W = np.asarray(ef.weights)
    disp = _rig_displacements(ef, Fs, rig)  # (n, V, 3)
    motion = np.sqrt((disp ** 2).sum(-1)).mean(axis=1)  # (n,) cm
    still = np.sort(np.argsort(motion, kind="stable")[:max(int(params.still_frames), 1)])
    if np.median(ef.residual) <= params.rig_explains_cm:  # rig-made motion: its displacements are exact
        est = np.einsum("nv,nvd->vd", _rest_weights(disp, params), Fs - disp)
    else:
        still_disp = disp[still]
        if len(still) < len(sub):
            start = NeutralFit(ef.scale, np.asarray(ef.rotation), np.asarray(ef.translation), np.asarray(ef.identity),
                               np.zeros(rig.expression.shape[0]), None, None, None, None, None, None)
            ef2 = fit_expressions(Fs[still], faces, rig, neutral_fit=start, n_track=params.still_track)
            still_disp = _rig_displacements(ef2, Fs[still], rig)
        est = neutral_from_rest(Fs, disp, Fs[still], still_disp, params)
    return est, {"frames": len(sub), "weights_sum_mean": float(W.sum(axis=1).mean()),
                 "rig_residual_cm": float(np.median(ef.residual)), "frame_ids": sub, "weights": W,
                 "still_frames": sub[still]}


class TransferBackend:
    """Dense correspondence + deformation transfer (see the module docstring)."""

    name = "transfer"
    carries_motion = True

    def __init__(self, facekit: str | Path | None = None, params: TransferParams = TransferParams()):
        self.facekit = facekit
        self.params = params
        self._rig_backend = None
        self.last_estimate: dict = {}

    def rig_backend(self):
        """The ICT-rig back end (``--codes``, neutral estimation, weights -> shapes)."""
        if self._rig_backend is None:
            from nfrtool.backends.rig import RigBackend
            from nfrtool.core.errors import UsageError

            try:
                self._rig_backend = RigBackend(self.facekit)
            except UsageError:
                raise UsageError("--method transfer needs the ICT FaceKit (--facekit / $NFRTOOL_FACEKIT) for "
                                 "--codes, for weights -> shapes and to estimate a source neutral; "
                                 "or pass --source-neutral") from None
        return self._rig_backend

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16,
               neutral: np.ndarray | None = None) -> np.ndarray:
        """The rig fit's codes (N, 128) (53 named weights, zeros after)."""
        return self.rig_backend().encode(frames, faces, batch=batch, neutral=neutral)

    def target(self, vertices: np.ndarray, faces: np.ndarray) -> TransferTarget:
        return TransferTarget(self, vertices, faces)

    def estimate_neutral(self, frames: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """See :func:`estimate_neutral` (needs the ICT FaceKit); what it found is in ``last_estimate``."""
        est, self.last_estimate = estimate_neutral(frames, faces, self.rig_backend().rig, self.params)
        return est

    def estimate_codes(self, n_frames: int) -> np.ndarray | None:
        """The last estimate's rig codes (n_frames, 128) when it used every one of ``n_frames`` frames."""
        e = self.last_estimate
        if e.get("weights") is None or len(e.get("frame_ids", [])) != n_frames:
            return None
        W = np.asarray(e["weights"])
        return np.concatenate([W, np.zeros((len(W), CODE_SIZE - W.shape[1]))], axis=1)

    def rig_explains(self) -> bool:
        """Did the last neutral estimate find motion the ICT rig reproduces (tracked-fit residual at
        most ``params.rig_explains_cm``)? Then the rig's own weights -> shapes carry it better than
        a transfer relative to an estimated neutral (the ICT-made cross-topology benchmark)."""
        return self.last_estimate.get("rig_residual_cm", np.inf) <= self.params.rig_explains_cm

    def transfer(self, src_neutral: np.ndarray | None, src_frames: np.ndarray, src_faces: np.ndarray,
                 target: TransferTarget, progress: bool = True) -> np.ndarray:
        """Frames (N, Vs, 3) of the source (canonical, cm) onto ``target``: (N, Vt, 3).

        ``src_neutral`` (Vs, 3) or None (estimated from the frames)."""
        if src_neutral is None:
            t = time.perf_counter()
            src_neutral = self.estimate_neutral(src_frames, src_faces)
            target.timings["neutral_estimate_s"] = time.perf_counter() - t
        corr = target.correspondence(src_neutral, src_faces)
        t = time.perf_counter()
        out = transfer_frames(src_neutral, src_frames, src_faces, corr, target.solver, target.vertices,
                              batch=self.params.batch, progress=progress, timings=target.timings,
                              params=self.params)
        target.timings["transfer_s"] = target.timings.get("transfer_s", 0.0) + time.perf_counter() - t
        return out
