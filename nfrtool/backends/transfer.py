"""The ``transfer`` back end: dense correspondence + classical deformation transfer.

Carries *any* motion (not only what a rig's 53 shapes can express): the source neutral is
registered onto the target neutral (:mod:`nfrtool.correspond`, both meshes of any topology),
then every source frame's per-triangle deformation gradients (relative to the source
neutral, Sumner & Popovic 2004) are carried to the target's triangles and one Poisson
least-squares solve per frame (factorised once, frames batched) gives the target frame.

The source neutral is the one given (``retarget --source-neutral``) or estimated from the
frames (:func:`nfrtool.backends.common.estimate_neutral`, an ICT-rig fit). ``encode`` (``--codes``)
and ``target().deform`` / ``blendshapes`` (rig / animate / blendshapes) are the ICT-rig fit's
(:func:`~nfrtool.backends.common.rig_codes`, :class:`~nfrtool.backends.common.RigTarget`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfrtool.backends.base import CODE_SIZE
from nfrtool.backends.common import (
    NeutralParams,
    RigTarget,
    estimate_neutral,
    neutral_from_rest,
    project_to_hull,
    rig_codes,
)
from nfrtool.core.progress import info, progress_bar
from nfrtool.faces.facekit import FaceKit
from nfrtool.geometry.operators import JacobianOperator
from nfrtool.geometry.poisson import EdgeSolver, PoissonSolver
from nfrtool.rigfit.correspond import DenseCorrespondence, RegistrationParams, correspond

__all__ = ["TransferParams", "TransferBackend", "TransferTarget", "EdgeSolver", "transfer_frames", "estimate_neutral",
           "neutral_from_rest", "project_to_hull"]


@dataclass(frozen=True)
class TransferParams(NeutralParams):
    """Tunables of the transfer back end (and, inherited from :class:`NeutralParams`, of the estimate
    of a missing source neutral; its ``rig_explains_cm`` also decides :meth:`TransferBackend.rig_explains`).

    registration: :class:`nfrtool.correspond.RegistrationParams`; batch: frames per Poisson
    solve (their right-hand sides built at once, back-substituted one frame's columns at a time);
    subspace (off by default), chunk, subspace_min_frames, subspace_tol, frame_tol, max_rank_fraction: the
    subspace solve of long sequences (see :func:`transfer_frames`; relative Frobenius norms). Off since
    the batched solve got cheaper: on 120 real-speech frames onto 10k triangles (2-core sandbox) the
    exact batched solve takes 4.7 ms per frame, the subspace path 12.9 ms (its eigen-decomposition, then
    its rank test sends the frames to the exact solve anyway), and only the exact solve gives every
    frame's own answer to rounding;
    solver: ``edges`` (:class:`EdgeSolver`, Sumner & Popovic's form) or ``gradients``
    (:class:`nfrtool.geometry.PoissonSolver`).
    """

    registration: RegistrationParams = field(default_factory=RegistrationParams)
    batch: int = 32
    subspace: bool = False
    chunk: int = 512
    subspace_min_frames: int = 48
    subspace_tol: float = 1e-4
    frame_tol: float = 1e-3
    max_rank_fraction: float = 0.5
    solver: str = "edges"


class TransferTarget:
    """A neutral target prepared once: vertices (V, 3) cm canonical, faces, Poisson factor.

    ``deform`` / ``blendshapes`` (weights -> shapes) are the ICT-rig fit's (built on first use).
    """

    def __init__(self, backend: TransferBackend, vertices: np.ndarray, faces: np.ndarray,
                 landmarks: np.ndarray | None = None):
        self.backend = backend
        self.landmarks = landmarks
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
            self._rig_target = RigTarget(self.backend.ict_rig(), self.vertices, self.faces, landmarks=self.landmarks)
        return self._rig_target

    def deform(self, codes: np.ndarray, batch: int = 0) -> np.ndarray:
        """Codes (N, CODE_SIZE) or AU weights (N, 53) -> vertices (N, V, 3), by the ICT-rig fit's deltas."""
        return self._rig().deform(codes, batch)

    def blendshapes(self) -> np.ndarray:
        """(53, V, 3) displacements at weight 1: the ICT-rig fit's (:meth:`RigTarget.blendshapes`)."""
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

    The transfer is linear in the Jacobians, so with ``params.subspace`` a long sequence is solved in its own subspace:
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

    chunk = max(int(prm.chunk if prm.subspace else batch), 1)  # without the subspace: one batch's Jacobians at a time
    rng = range(0, N, chunk)
    it = progress_bar(rng, desc="transfer", total=len(rng)) if progress and len(rng) > 1 else rng
    base = np.asarray(tgt_vertices, np.float64)[solver.referenced].mean(axis=0)
    for s in it:
        P = Fr[s:s + chunk]
        n = len(P)
        J = _conjugated_jacobians(P, R, jop.faces, Einv, jop.ok)
        X = _subspace_transfer(J, prm, exact) if prm.subspace and n >= prm.subspace_min_frames else None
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
        t = time.perf_counter()
        if hasattr(solver, "solve_faces_major"):  # the edge form takes (Ft, B, 3, 3) as the mixing gives it
            res[a:a + B] = solver.solve_faces_major(Jt.reshape(Ft, B, 3, 3))
        else:
            res[a:a + B] = solver.solve(np.moveaxis(Jt.reshape(Ft, B, 3, 3), 1, 0))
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


class TransferBackend:
    """Dense correspondence + deformation transfer (see the module docstring)."""

    name = "transfer"
    carries_motion = True

    def __init__(self, facekit: FaceKit | str | Path | None = None, params: TransferParams = TransferParams()):
        self.facekit = FaceKit.of(facekit)
        self.params = params
        self._ict_rig = None
        self.last_estimate: dict = {}

    def ict_rig(self):
        """The ICT rig (:class:`nfrtool.faces.ict.ICTRig`, loaded once) for ``--codes``, neutral
        estimation and weights -> shapes."""
        if self._ict_rig is None:
            self._ict_rig = self.facekit.fit_rig(
                reason="the transfer back end needs the ICT FaceKit (the FaceKit folder / $NFRTOOL_FACEKIT) for "
                       "the codes file, for weights -> shapes and to estimate a source neutral; "
                       "or give the source neutral")
        return self._ict_rig

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16,
               neutral: np.ndarray | None = None) -> np.ndarray:
        """The rig fit's codes (N, 128) (53 named weights, zeros after)."""
        return rig_codes(self.ict_rig(), frames, faces, neutral=neutral)

    def target(self, vertices: np.ndarray, faces: np.ndarray, landmarks: np.ndarray | None = None) -> TransferTarget:
        """A neutral target (V, 3), (F, 3) prepared once (Poisson factor; correspondences per source;
        ``landmarks`` (68, 3): constraints of its ICT-rig fit)."""
        return TransferTarget(self, vertices, faces, landmarks=landmarks)

    def estimate_neutral(self, frames: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """See :func:`estimate_neutral` (needs the ICT FaceKit); what it found is in ``last_estimate``."""
        est, self.last_estimate = estimate_neutral(frames, faces, self.ict_rig(), self.params)
        return est

    def neutral_report(self) -> dict | None:
        """The last neutral estimate for a ``--json`` report (None when none was made): its own
        uncertainty (:func:`nfrtool.rigfit.sequence_neutral.neutral_report`: ``uncertainty_mm``,
        ``posterior_sd_mm``, ``motion_mm``, ``relative_uncertainty``, ``warned``: whether the
        ``--source-neutral`` warning was given), the frames it read and the rig fit's residual (mm)."""
        e = self.last_estimate
        if not e or e.get("uncertainty") is None:
            return None
        out = {k: (round(float(v), 4) if isinstance(v, float) else v) for k, v in e["uncertainty"].items()}
        out.update(frames=int(e.get("frames", 0)), rig_residual_mm=round(10 * float(e.get("rig_residual_cm", 0.0)), 4),
                   rig_explains=bool(self.rig_explains()))
        return out

    def estimate_codes(self, n_frames: int, frames: np.ndarray | None = None) -> np.ndarray | None:
        """The last estimate's rig codes (n_frames, 128): its weights when it used every one of ``n_frames``
        frames, else, given the ``frames`` (n_frames, V, 3) it was estimated from, every frame read by its
        fit's :class:`~nfrtool.rigfit.expressions.FrameSolver` (identity, pose and tracking fixed: one bounded
        least squares per frame, no refit); None otherwise."""
        e = self.last_estimate
        if e.get("weights") is None:
            return None
        if len(e.get("frame_ids", [])) == n_frames:
            W = np.asarray(e["weights"])
        elif frames is not None and e.get("solver") is not None and len(frames) == n_frames:
            W, _ = e["solver"].solve(frames)
        else:
            return None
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
