"""What the back ends share, so that none imports another: the ICT-rig fit's codes and targets,
the blendshape noise floor, and the estimate of a missing source neutral.

* :func:`rig_codes` / :class:`RigTarget`: the ``rig`` back end's inverse rig and weights -> shapes,
  which the ``transfer`` back end also uses for ``--codes``, rig / animate / blendshapes;
* :data:`BLENDSHAPE_FLOOR_CM`: below it, exported blendshape motion is noise (``rig`` and ``nfr``);
* :func:`estimate_neutral` (:class:`NeutralParams`): a source neutral from expression frames, by an
  ICT-rig fit (``transfer`` without ``--source-neutral``; ``nfr``'s code fit without a neutral): the ICT
  rig fitted jointly to the frames ranks them by stillness per vertex and is fitted again to the
  stillest; each vertex mixes its stillest frames as they are with those frames minus the refit's
  displacement, and the result keeps only what lies in the frames' affine hull, where the neutral of
  linear blendshape motion lies.

All arrays canonical frame, cm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfrtool.backends.base import CODE_SIZE
from nfrtool.core.progress import info
from nfrtool.exchange.names import N_AU
from nfrtool.geometry.proximity import embed_trajectories

__all__ = ["BLENDSHAPE_FLOOR_CM", "NeutralParams", "RigTarget", "estimate_neutral", "neutral_from_rest",
           "project_to_hull", "rig_codes"]

#: cm: displacements shorter than this are ICT's scan noise and skin sliding, not the expression
BLENDSHAPE_FLOOR_CM = 0.03


@dataclass(frozen=True)
class FitLandmarkParams:
    """How a target's landmarks (found by standardization) constrain its ICT-rig fit.

    weight: their total weight in the rigid, coefficient and non-rigid fits, against the dense
    closest-point pairs' ~2 (:func:`nfrtool.rigfit.neutral.fit_neutral` ``landmark_weight``); 0 leaves
    them out. Measured on Rocketbox, the one dev head refitted (``benchmarks/blendshapes.py``, ICT's
    shapes one-to-one, sealed lips split, weight 0 -> 0.3): median 3.163 -> 2.438; its ICT mouth, 1 cm up
    on its philtrum without them, lands on its lips. (Pulling every head's fit: the ARKit face mesh
    0.606 -> 0.612, the sloth 1.620 -> 1.552, before its landmarks were found untrusted.)"""

    weight: float = 0.3
    #: cm: the landmarks correct a fit only where it lies farther than this from them (mean over the mouth's
    #: ``misfit_points``: corners, lip midlines, the surest); they are noisy, so a fit that already agrees
    #: stays exact. Landmark-free fits on the dev heads: 1.6-4.2 mm (ARKit face mesh, Walt, Lee Perry-Smith,
    #: COMA, MeshTalk), Rocketbox 11.4 mm (its ICT mouth on its philtrum); pulling every fit to them took
    #: the ICT cross-topology retarget from 0.03 to 0.19 mm
    misfit_cm: float = 0.6
    misfit_points: tuple = (48, 51, 54, 57, 62, 66)
    #: the Multi-PIE 68 landmarks used: nose (27-35), lips (48-67) and chin (8); not the eyes, whose
    #: detected corners sit 5-8 mm low on untextured renders (``benchmarks/landmark_corners.py``)
    use: tuple = (8, *range(27, 36), *range(48, 68))


FIT_LANDMARKS = FitLandmarkParams()


def rig_codes(rig, frames: np.ndarray, faces: np.ndarray, neutral: np.ndarray | None = None) -> np.ndarray:
    """Codes (N, CODE_SIZE) (53 weights, zeros after) of canonical frames (N, V, 3) by fitting the
    ICT ``rig`` (:class:`nfrtool.faces.ict.ICTRig`). With the subject's ``neutral`` (V, 3) identity and
    pose come from it (far more reliable for one or a few frames); without, they are estimated
    jointly from all frames (one subject)."""
    from nfrtool.rigfit.expressions import fit_expressions
    from nfrtool.rigfit.neutral import fit_neutral

    info(f"fitting the ICT rig to {len(frames)} frame(s) (inverse rig)")
    if neutral is not None:
        nf = fit_neutral(np.asarray(neutral, np.float64), faces, rig)
        weights = fit_expressions(frames, faces, rig, neutral_fit=nf, fit_identity=False).weights
    else:
        weights = fit_expressions(frames, faces, rig).weights
    return np.concatenate([weights, np.zeros((len(weights), CODE_SIZE - N_AU))], axis=1)


class RigTarget:
    """A neutral target (V, 3) fitted once with the ICT ``rig``: its (53, V, 3) blendshape displacements.

    ``convention``: the ARKit convention its exported shapes follow (:meth:`blendshapes`):
    ``"default"`` the packaged one learned from artist rigs (:func:`nfrtool.rigfit.convention.default_convention`;
    ICT's own shapes when it does not belong to this rig), None ICT's shapes one-to-one, or a
    :class:`~nfrtool.rigfit.convention.Convention`. ``landmarks`` (68, 3) cm, NaN rows ignored: the
    face's landmarks found by standardization, constraints of the fit (:data:`FIT_LANDMARKS`)."""

    def __init__(self, rig, vertices: np.ndarray, faces: np.ndarray, convention="default",
                 landmarks: np.ndarray | None = None):
        from nfrtool.rigfit.convention import default_convention
        from nfrtool.rigfit.fitcache import blendshape_deltas_cached, fit_neutral_cached

        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        self.rig = rig
        info(f"fitting the ICT rig to the target ({len(self.vertices)} vertices)")
        lm = None
        if landmarks is not None and FIT_LANDMARKS.weight > 0:
            lm = np.full((68, 3), np.nan)
            use = list(FIT_LANDMARKS.use)
            lm[use] = np.asarray(landmarks, np.float64)[use]
        self.fit = fit_neutral_cached(self.vertices, faces, rig)  # fit_neutral, never redone
        self.landmarks_used = False
        if lm is not None:
            from nfrtool.rigfit.solve import landmark_rows

            rows = landmark_rows(rig)
            m = np.asarray(FIT_LANDMARKS.misfit_points)
            m = m[np.isfinite(lm[m]).all(axis=1) & (rows[m] >= 0)]
            off = float(np.mean(np.linalg.norm(self.fit.vertices[rows[m]] - lm[m], axis=1))) if len(m) else 0.0
            if off > FIT_LANDMARKS.misfit_cm:  # the dense fit missed the face: the landmarks correct it
                info(f"the ICT fit lies {10 * off:.1f} mm off the face's landmarks (mean): fitted again with them")
                self.fit = fit_neutral_cached(self.vertices, faces, rig, landmarks=lm,
                                              landmark_weight=FIT_LANDMARKS.weight)
                self.landmarks_used = True
        self.deltas = blendshape_deltas_cached(self.fit, rig, self.vertices, faces)  # (53, V, 3)
        self.convention = default_convention(rig) if isinstance(convention, str) else convention
        self._exported: np.ndarray | None = None

    def deform(self, codes: np.ndarray, batch: int = 0) -> np.ndarray:
        """Codes (N, CODE_SIZE) or AU weights (N, 53) -> vertices (N, V, 3): the neutral plus the
        weighted exact ICT deltas (``batch`` unused): what the ICT inverse rig's codes mean."""
        w = np.atleast_2d(np.asarray(codes, np.float64))[:, :N_AU]
        return self.vertices + np.einsum("nk,kvd->nvd", w, self.deltas)

    def blendshapes(self) -> np.ndarray:
        """(53, V, 3) exported blendshapes: the convention's shapes carried like ICT's (leave-one-out
        over the dev artist rigs: ``benchmarks/conventions.py``), less the sub-millimetre far-field
        motion (:func:`nfrtool.rigfit.blendshapes.noise_floor`, ``BLENDSHAPE_FLOOR_CM``; ARKit face
        mesh vs its artist's targets with ICT's shapes: median 0.685 -> 0.604). ``deform`` keeps ICT's
        exact deltas (a floor costs the ICT cross-topology retarget 0.03 -> 0.33 mm). Blinks close the
        head's own lid aperture (:func:`nfrtool.rigfit.blendshapes.close_lids`: the eye holes the fit
        matched), after the floor, which would open the closed lids again by twice its length (ARKit
        face mesh: gap 0.05 -> 0.11 of the open gap)."""
        from nfrtool.rigfit.blendshapes import close_lids, noise_floor
        from nfrtool.rigfit.convention import proportion_scale
        from nfrtool.rigfit.fitcache import blendshape_deltas_cached

        if self._exported is None:
            fields = np.asarray(self.rig.expression if self.convention is None else self.convention.fields)
            s = proportion_scale(self.fit, self.rig)  # as far as this head's own proportions move
            d = blendshape_deltas_cached(self.fit, self.rig, self.vertices, self.faces,
                                         shapes=(fields * s[None, :, None]).astype(np.float32))
            d = noise_floor(d, BLENDSHAPE_FLOOR_CM)
            self._exported = close_lids(self.vertices, self.faces, self.fit, d)
        return self._exported


@dataclass(frozen=True)
class NeutralParams:
    """Tunables of :func:`estimate_neutral` (the transfer back end's :class:`TransferParams` extends them).

    rig_explains_cm: motion the ICT rig fits to within this median residual (cm) is ICT-made: the
    neutral is then exact (each frame minus its rig displacement), and the transfer back end carries
    it by the rig's weights (:meth:`nfrtool.backends.transfer.TransferBackend.rig_explains`); neutral_frames: at most this many
    frames (evenly spaced) estimate a missing source neutral; rest_scale (cm), rest_power: in that
    estimate each vertex weighs the frames by 1 / (rest_scale^2 + |rig displacement there|^2)^rest_power
    (frames where it rests count most); still_frames: the rig is fitted again to this many stillest
    frames (least rig displacement), whose identity is less bent by strong expressions (starting from
    the first fit's identity and pose, ``still_track`` tracked Gauss-Newton steps); rest_shrink_cm: of
    that refit's displacement d a vertex subtracts |d|^2 / (|d|^2 + rest_shrink_cm^2) (small,
    unreliable displacements are not subtracted); rig_error_cm: the error assumed of the refit's
    estimate when each vertex mixes it with its stillest frames as they are (error: the rig's
    displacement there) by inverse variance; hull_min_frames: with at least this many frames the
    estimate is projected onto the frames' affine hull (what the frames never move along goes);
    hull_weighted: that projection weighs each vertex by the per-vertex estimate's precision (its
    assumed error variance's inverse, :func:`nfrtool.rigfit.sequence_neutral.project_to_hull_weighted`)
    instead of orthogonally. Off, as measured (real-motion benchmarks without a neutral, orthogonal ->
    weighted: ``../shared/tools/realmotion.py`` 0.248 -> 0.243, worst frame 0.529 -> 0.512;
    ``benchmarks/realmotion.py`` 0.374 -> 0.354, but by recording ROM -0.01, happy speech -0.12, angry
    speech +0.01, fearful speech +0.09 with a frame at 1.03, worse than doing nothing: where no frame
    rests, the vertices it is surest of are the wrong ones).
    """

    rig_explains_cm: float = 0.01
    neutral_frames: int = 24
    rest_scale: float = 0.05
    rest_power: float = 2.0
    still_frames: int = 4
    still_track: int = 3
    rest_shrink_cm: float = 0.05
    rig_error_cm: float = 0.15
    hull_min_frames: int = 8
    hull_weighted: bool = False


def _rig_displacements(ef, frames: np.ndarray, rig) -> np.ndarray:
    """The rig's expression displacement (n, V, 3) at each vertex's tracked template point, for
    a joint fit ``ef`` (:class:`nfrtool.fit.ExpressionFit`) of ``frames`` (n, V, 3) (canonical, cm)."""
    W = np.asarray(ef.weights)
    s, R, t = ef.scale, np.asarray(ef.rotation), np.asarray(ef.translation)
    base = rig.neutral + np.tensordot(ef.identity, rig.identity, 1)  # (Vt, 3) rig space
    posed = s * (base[None] + np.tensordot(W, rig.expression, 1)) @ R.T + t  # (n, Vt, 3)
    neutral_t = s * base @ R.T + t
    emb = embed_trajectories(frames, posed, rig.faces, method="fast")  # each vertex's fixed template point
    idx = rig.faces[emb.triangle]
    return np.einsum("vk,nvkd->nvd", emb.bary, posed[:, idx] - neutral_t[idx])


def _rest_weights(disp: np.ndarray, params: NeutralParams) -> np.ndarray:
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
                      params: NeutralParams = NeutralParams()) -> np.ndarray:
    """A neutral (V, 3) from frames (n, V, 3) and a rig's displacements ``disp`` (n, V, 3) there,
    plus ``still`` (m, V, 3): the stillest frames with their own fit's displacements ``still_disp``.

    Per vertex, two estimates mixed by inverse variance: its stillest frames as they are (error
    variance: the rig's squared displacement in them) and the still frames minus their (shrunk)
    displacement (error ``params.rig_error_cm``); then, with at least ``params.hull_min_frames``
    frames, projected onto the frames' affine hull (:func:`project_to_hull`). All cm.
    """
    est, var = _rest_estimate(frames, disp, still, still_disp, params)
    return _to_hull(est, var, np.asarray(frames, np.float64), params)


def _to_hull(est: np.ndarray, var: np.ndarray | None, frames: np.ndarray, params: NeutralParams) -> np.ndarray:
    """The per-vertex estimate (V, 3) into the frames' affine hull, with at least ``params.hull_min_frames``
    frames: orthogonally, or weighted by 1 / ``var`` with ``params.hull_weighted``."""
    if len(frames) < params.hull_min_frames:
        return est
    if params.hull_weighted and var is not None:
        from nfrtool.rigfit.sequence_neutral import project_to_hull_weighted

        return project_to_hull_weighted(est, frames, 1.0 / np.maximum(var, 1e-12))
    return project_to_hull(est, frames)


def _rest_estimate(frames: np.ndarray, disp: np.ndarray, still: np.ndarray, still_disp: np.ndarray,
                   params: NeutralParams) -> tuple[np.ndarray, np.ndarray]:
    """:func:`neutral_from_rest` before the hull projection: the per-vertex estimate (V, 3) and its
    error variance (V,) cm^2 (the two estimates' variances combined)."""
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
    var = 1.0 / (1.0 / np.maximum(raw_var, 1e-12) + 1.0 / params.rig_error_cm ** 2)
    return est, var


def estimate_neutral(frames: np.ndarray, faces: np.ndarray, rig, params: NeutralParams = NeutralParams(),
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
    (neutral, info); info's ``weights`` and ``rig_residual_cm`` are the first fit's, its ``solver`` that
    fit's :class:`~nfrtool.rigfit.expressions.FrameSolver` (the weights of any frame of the subject), its
    ``uncertainty`` the estimate's own (:func:`nfrtool.rigfit.sequence_neutral.neutral_report`: what the
    hull projection removed, against the motion); when that is large against the motion (ratio above
    :data:`~nfrtool.rigfit.sequence_neutral.UNCERTAIN_RATIO`) one warning on stderr names
    ``--source-neutral`` (not for ICT-made motion, which the rig's weights carry).
    """
    from nfrtool.rigfit.expressions import fit_expressions
    from nfrtool.rigfit.neutral import NeutralFit
    from nfrtool.rigfit.sequence_neutral import neutral_report, warn_uncertain

    Fr = np.asarray(frames, np.float64)
    sub = np.unique(np.linspace(0, len(Fr) - 1, min(len(Fr), params.neutral_frames)).round().astype(int))
    Fs = Fr[sub]
    info(f"estimating the source neutral from {len(sub)} frame(s) (ICT rig fit; give the neutral to skip: retarget --source-neutral, encode --neutral)")
    ef = fit if fit is not None else fit_expressions(Fs, faces, rig)
    W = np.asarray(ef.weights)
    disp = _rig_displacements(ef, Fs, rig)  # (n, V, 3)
    motion = np.sqrt((disp ** 2).sum(-1)).mean(axis=1)  # (n,) cm
    still = np.sort(np.argsort(motion, kind="stable")[:max(int(params.still_frames), 1)])
    explains = np.median(ef.residual) <= params.rig_explains_cm
    if explains:  # rig-made motion: its displacements are exact
        est = np.einsum("nv,nvd->vd", _rest_weights(disp, params), Fs - disp)
        per_vertex, var = est, None
    else:
        still_disp = disp[still]
        if len(still) < len(sub):
            start = NeutralFit(ef.scale, np.asarray(ef.rotation), np.asarray(ef.translation), np.asarray(ef.identity),
                               np.zeros(rig.expression.shape[0]), None, None, None, None, None, None)
            ef2 = fit_expressions(Fs[still], faces, rig, neutral_fit=start, n_track=params.still_track)
            still_disp = _rig_displacements(ef2, Fs[still], rig)
        per_vertex, var = _rest_estimate(Fs, disp, Fs[still], still_disp, params)
        est = _to_hull(per_vertex, var, Fs, params)
    report = neutral_report(Fs, per_vertex, est, var)
    if not explains:  # (ICT-made motion is carried by the rig's weights, not relative to this estimate)
        warn_uncertain(report)
    return est, {"frames": len(sub), "weights_sum_mean": float(W.sum(axis=1).mean()),
                 "rig_residual_cm": float(np.median(ef.residual)), "frame_ids": sub, "weights": W,
                 "still_frames": sub[still], "solver": getattr(ef, "solver", None), "uncertainty": report}


