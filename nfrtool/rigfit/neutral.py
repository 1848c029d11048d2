"""Fitting the ICT rig's identity to a neutral mesh (rigid, identity and non-rigid ICP)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from nfrtool.geometry.align import icp, similarity_transform
from nfrtool.geometry.mesh import check_arrays, vertex_normals
from nfrtool.geometry.proximity import Surface, boundary_edge_mask
from nfrtool.rigfit.openings import (
    contour_pairs,
    find_openings,
    openings_of_template,
    query_sided,
    rim_correspondence,
    rim_gaps,
    side_labels,
)
from nfrtool.rigfit.params import DEFAULT_PARAMS, FitParams
from nfrtool.rigfit.solve import (
    RigModel,
    bary_matrix,
    find_pairs,
    landmark_rows,
    pair_points,
    solve_coeffs,
    subsample,
    uniform_laplacian,
)

__all__ = ['NeutralFit', 'fit_neutral', 'mesh_to_template']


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


@dataclass
class _NeutralPairs:
    """What every correspondence search of one :func:`fit_neutral` shares: the mesh and its normals,
    the template's triangles and boundary, the subsamples and the landmark pairs (template rows
    ``lm_t``, mesh-frame targets ``lm_p``, total weight ``lm_w``; None when there are none)."""

    mesh: Surface
    mesh_vn: np.ndarray
    tf: np.ndarray
    t_bmask: np.ndarray
    m_sub: np.ndarray | None
    t_sub: np.ndarray | None
    lm_t: np.ndarray | None
    lm_p: np.ndarray | None
    lm_w: float

    def find(self, X, thr, cos_min, sides=None):
        """Two-way closest-point pairs of the template at X (:func:`find_pairs`)."""
        return find_pairs(X, self.tf, self.mesh, self.mesh_vn, thr, cos_min, self.t_bmask, self.m_sub, self.t_sub,
                          sides)

    def points(self, pr, X):
        """(template points, mesh points, weights) of the pairs ``pr`` at X, landmarks appended."""
        src, dst, w = pair_points(pr, X)
        if self.lm_t is not None:
            src = np.concatenate([src, X[self.lm_t]])
            dst = np.concatenate([dst, self.lm_p])
            w = np.concatenate([w, np.full(len(self.lm_t), self.lm_w / len(self.lm_t))])
        return src, dst, w


def _landmark_pairs(landmarks, rig, P: np.ndarray):
    """(template rows, mesh-frame targets) of the usable landmarks: (68, 3) positions (NaN rows
    ignored) or (68,) mesh vertex indices (-1 ignored); (None, None) without landmarks."""
    if landmarks is None:
        return None, None
    lm = np.asarray(landmarks)
    rows = landmark_rows(rig)
    if lm.ndim == 1:
        lmi = lm.astype(np.int64)
        good = (lmi >= 0) & (rows >= 0)
        return rows[good], P[lmi[good]]
    lm = lm.astype(np.float64)
    good = np.all(np.isfinite(lm), axis=1) & (rows >= 0)
    return rows[good], lm[good]


def _rigid_start(Y: np.ndarray, P: np.ndarray, rig, cp: _NeutralPairs, max_dist: float, normal_cos: float,
                 prm: FitParams):
    """The rigid initialisation: similarity-ICP of the rig shape Y from each candidate translation;
    returns the (s, R, t) with the best score (many, close correspondences)."""
    def rigid_pairs(it, s, R, t):
        X = s * Y @ R.T + t
        wide = it < prm.rigid_wide_iters
        thr = max_dist * (prm.rigid_wide if wide else 1.0)
        return cp.points(cp.find(X, thr, 0.0 if wide else normal_cos), X)

    best = None
    for t0 in _initial_translations(P, rig):
        s, R, t = icp(rigid_pairs, 1.0, np.eye(3), t0.copy(), iters=prm.rigid_iters, scale=lambda it: it >= 1,
                      incremental=True, min_pairs=10)
        X = s * Y @ R.T + t
        pr = cp.find(X, max_dist, normal_cos)
        n_ok = len(pr.t_idx) + len(pr.m_idx)
        score = pr.median / max(n_ok, 1) ** 0.5  # prefer many, close correspondences
        if best is None or score < best[0]:
            best = (score, s, R, t)
    return best[1:]


def _alternate(model: RigModel, c, s, R, t, cp: _NeutralPairs, n_iter: int, max_dist: float, normal_cos: float,
               bounds, joint_pose: bool, prm: FitParams):
    """``n_iter`` rounds of correspondences, similarity (Umeyama) and coefficients (``bounds`` =
    (reg, lo, hi); with ``joint_pose`` the similarity is also solved with them); returns c, s, R, t."""
    reg, lo, hi = bounds
    thr = max_dist
    for _ in range(n_iter):
        Y = model.shape(c)
        X = s * Y @ R.T + t
        pr = cp.find(X, thr, normal_cos)
        thr = float(np.clip(prm.thr_factor * pr.median, prm.thr_min, max_dist))
        src, dst, w = cp.points(pr, X)
        ds, dR, dt = similarity_transform(src, dst, w)
        s, R, t = ds * s, dR @ R, ds * dR @ t + dt
        c, s, R, t = solve_coeffs(model, pr, s, R, t, c, reg, lo, hi, cp.lm_t, cp.lm_p, cp.lm_w, pose=joint_pose)
    return c, s, R, t


def _sided_openings(P, F, Xm, R, rig, tf, t_bmask, prm: FitParams):
    """Lips and eyelids: the openings whose fitted-model rims miss the mesh's are kept apart.

    Returns (sides (template labels, mesh labels) or None, the mesh's kept openings, the template's
    matching openings, rim gaps by name, median rim distance to the model by name, every matched
    opening's rims by name)."""
    sides, m_open, t_use = None, [], []
    gaps: dict = {}
    on_model: dict = {}
    rims: dict = {}
    t_open = openings_of_template(rig.neutral, tf) if prm.sided else []
    if t_open:
        m_open = find_openings(P, F, Xm, t_open, R, prm)
        rims = {o.name: {"upper": o.upper.tolist(), "lower": o.lower.tolist(), "width": float(o.width)}
                for o in m_open}
        gaps = rim_gaps(Xm, t_open, P, m_open)
        xs = Surface(Xm, tf, t_bmask)
        on_model = {o.name: float(np.median(xs.query(P[o.loop]).distance)) for o in m_open}
        m_open = [o for o in m_open if gaps[o.name] > prm.rim_tol * o.width and on_model[o.name] > prm.rim_fit_tol]
        if m_open:
            names = {o.name for o in m_open}
            t_lab = side_labels(rig.neutral, tf, t_open, prm)
            t_lab = np.where(np.isin(t_lab, [lab for o in t_open if o.name in names for lab in o.labels]), t_lab, 0)
            sides = (t_lab.astype(np.int8), side_labels(P, F, m_open, prm))
            t_use = [o for o in t_open if o.name in names]
    return sides, m_open, t_use, gaps, on_model, rims


def _mesh_on_template(X, tf, t_bmask, P, sides, t_use, m_open, prm: FitParams):
    """Closest fitted-template point of every mesh vertex (side-aware), with the rims of the
    openings in ``prm.exact_rims`` matched exactly (:func:`rim_correspondence`)."""
    tsurf = Surface(X, tf, t_bmask)
    corr = query_sided(tsurf, P, None if sides is None else sides[1], None if sides is None else sides[0])
    t_exact = [o for o in t_use if o.name in prm.exact_rims]
    if t_exact:
        rv, rt, rb = rim_correspondence(X, tf, t_exact, P, m_open, prm.rim_mode)
        corr.triangle[rv], corr.bary[rv] = rt, rb
        corr.point[rv] = np.einsum("nk,nkd->nd", rb, X[tf[rt]])
        corr.distance[rv] = np.linalg.norm(corr.point[rv] - P[rv], axis=1)
    return corr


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
    :attr:`NeutralFit.labels`. ``info["rims"]``: every matched opening's rim vertices
    ({name: {upper, lower (ordered corner to corner), width}}), kept apart or not (the eyelids'
    closure of :func:`nfrtool.rigfit.blendshapes.close_lids` reads them).
    """
    prm = DEFAULT_PARAMS if params is None else params
    P, F = check_arrays(vertices, faces)
    mesh = Surface(P, F)
    mesh_vn = vertex_normals(P, F)
    tf = rig.faces
    t_bmask = boundary_edge_mask(tf)
    model = RigModel(rig, True, expression)
    K = model.B.shape[0]
    c = np.zeros(K)
    is_id = model.kinds == "id"
    lo = np.where(is_id, -np.inf, 0.0)
    hi = np.where(is_id, np.inf, 1.0)
    reg = np.where(is_id, lam_identity, lam_expression)
    m_sub = subsample(len(P), max_points, 1)
    t_sub = subsample(len(rig.neutral), max_points, 2)
    lm_t, lm_p = _landmark_pairs(landmarks, rig, P)
    cp = _NeutralPairs(mesh, mesh_vn, tf, t_bmask, m_sub, t_sub, lm_t, lm_p, landmark_weight)

    # --- rigid initialisation, then alternate: correspondences, similarity, coefficients
    s, R, t = _rigid_start(model.shape(c), P, rig, cp, max_dist, normal_cos, prm)
    c, s, R, t = _alternate(model, c, s, R, t, cp, n_iter, max_dist, normal_cos, (reg, lo, hi), joint_pose, prm)

    Y = model.shape(c)
    Xm = s * Y @ R.T + t
    # --- lips and eyelids: where the fitted model's rims miss the mesh's, keep the sides apart
    sides, m_open, t_use, gaps, on_model, rims = _sided_openings(P, F, Xm, R, rig, tf, t_bmask, prm)
    contours = (lambda X_: contour_pairs(X_, t_use, P, m_open, prm.rim_mode)) \
        if t_use and prm.contour_weight > 0 else None
    X = _refine(Xm, tf, mesh, mesh_vn, t_bmask, normal_cos, refine_steps, m_sub, t_sub, sides=sides,
                contours=contours, params=prm,
                landmarks=None if lm_t is None or landmark_weight <= 0 else (lm_t, lm_p, landmark_weight)) \
        if refine else Xm
    corr = _mesh_on_template(X, tf, t_bmask, P, sides, t_use, m_open, prm)
    pr = cp.find(X, prm.final_thr, normal_cos, sides)
    wid = c[is_id]
    wex = c[~is_id] if expression else np.zeros(rig.expression.shape[0])
    info = {"model_median": float(np.median(Surface(Xm, tf, t_bmask).query(P).distance)),
            "openings": [o.name for o in m_open], "rim_gaps": gaps,
            "rim_on_model": on_model, "rims": rims}
    return NeutralFit(float(s), R, t, wid, wex, Xm, X, tf.copy(), corr.triangle, corr.bary, corr.distance,
                      pr.median, info=info, labels=None if sides is None else sides[1],
                      template_labels=None if sides is None else sides[0])


def _refine(X0, tf, mesh, mesh_vn, t_bmask, normal_cos, steps, m_sub, t_sub, per_step: int = 2, *,
            sides=None, contours=None, params: FitParams = DEFAULT_PARAMS, landmarks=None):
    """Non-rigid refinement: offsets D minimising two-way closest-point distances +
    alpha |L D|^2 + eps |D|^2, for decreasing alpha (uniform Laplacian, point-to-point).
    ``sides``: side labels for :func:`find_pairs`; ``contours``: X -> (template ids, mesh-frame
    targets) rim-to-rim pairs with total weight ``params.contour_weight``; ``landmarks``: (template
    ids, mesh-frame targets, total weight) pulling the template's landmark vertices onto the face's."""
    V = len(X0)
    L = uniform_laplacian(tf, V)
    LtL = (L.T @ L).tocsr()
    D = np.zeros_like(X0)
    thr = params.refine_thr_max
    for alpha in steps:
        for _ in range(per_step):
            X = X0 + D
            pr = find_pairs(X, tf, mesh, mesh_vn, thr, normal_cos, t_bmask, None, None, sides)
            thr = float(np.clip(params.refine_thr_factor * pr.median, params.refine_thr_min, params.refine_thr_max))
            n1, n2 = len(pr.t_idx), len(pr.m_idx)
            S1 = sp.csr_matrix((np.ones(n1), (np.arange(n1), pr.t_idx)), shape=(n1, V))
            S2 = bary_matrix(np.arange(n2), pr.m_bary, pr.m_idx, V)
            W1, W2 = sp.diags(pr.t_w), sp.diags(pr.m_w)
            # unit scale: data weights sum to ~2; Laplacian weighted per vertex
            A = (S1.T @ W1 @ S1 + S2.T @ W2 @ S2) + (alpha / V) * LtL + (params.refine_eps / V) * sp.eye(V)
            rhs = S1.T @ (W1 @ (pr.t_target - S1 @ X0)) + S2.T @ (W2 @ (pr.m_target - S2 @ X0))
            if landmarks is not None:
                lt, lp, lw = landmarks
                S4 = sp.csr_matrix((np.ones(len(lt)), (np.arange(len(lt)), lt)), shape=(len(lt), V))
                W4 = sp.diags(np.full(len(lt), lw / len(lt)))
                A = A + S4.T @ W4 @ S4
                rhs = rhs + S4.T @ (W4 @ (lp - S4 @ X0))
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
    c = query_sided(Surface(fit.vertices, fit.faces), np.asarray(vertices, np.float64), labels, tl)
    return c.triangle, c.bary, c.distance
