"""A source neutral from a sequence's frames: the precision-weighted hull projection and the
estimate's own uncertainty (:func:`nfrtool.backends.common.estimate_neutral` calls these).

* :func:`hull_basis` / :func:`project_to_hull_weighted`: a per-vertex estimate (V, 3) moved into the
  frames' affine hull (mean frame + span of the frames' differences, where the neutral of linear
  blendshape motion nearly lies), by least squares weighted with each vertex's precision: vertices
  whose estimate is sure (they rest in some frame) fix the hull coordinates, the others follow.
* :func:`neutral_report`: how sure the estimate is against the motion it is measured from:
  ``uncertainty_mm`` (the per-vertex estimate's disagreement with the frames' own motion, i.e. what the
  hull projection had to remove, combined with the per-vertex posterior spread), ``motion_mm`` (mean
  distance of the frames from the estimate) and their ratio ``relative_uncertainty``.
* :func:`warn_uncertain`: one warning on stderr naming ``--source-neutral`` when that ratio is above
  :data:`UNCERTAIN_RATIO`.

All arrays canonical frame, cm (reports in mm).
"""
from __future__ import annotations

import numpy as np

from nfrtool.core.progress import warn

__all__ = ["UNCERTAIN_RATIO", "hull_basis", "neutral_report", "project_to_hull_weighted", "warn_uncertain"]

#: above this ``uncertainty_mm / motion_mm`` the estimate's error is a visible constant expression in
#: every output frame (on the real-motion benchmarks a neutral error of 0.2 x the motion costs about 0.2
#: of doing nothing's error), so the user is told to give the neutral
UNCERTAIN_RATIO = 0.15


def hull_basis(frames: np.ndarray, rel_tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """The affine hull of ``frames`` (n, V, 3): (mean frame (V, 3), orthonormal rows (k, V*3) spanning
    the frames' differences; singular values under ``rel_tol`` x the largest dropped)."""
    F = np.asarray(frames, np.float64)
    mu = F.mean(axis=0)
    X = (F - mu).reshape(len(F), -1)
    _, S, Vt = np.linalg.svd(X, full_matrices=False)
    return mu, (Vt[S > S[0] * rel_tol] if len(S) and S[0] > 0 else Vt[:0])


def project_to_hull_weighted(estimate: np.ndarray, frames: np.ndarray,
                             precision: np.ndarray | None = None) -> np.ndarray:
    """``estimate`` (V, 3) moved into the affine hull of ``frames`` (n, V, 3): the hull point minimising
    sum_v precision_v |x_v - estimate_v|^2 (``precision`` (V,) >= 0; None: the orthogonal projection)."""
    mu, U = hull_basis(frames)
    e = np.asarray(estimate, np.float64) - mu
    if not len(U):
        return mu.copy()
    if precision is None:
        return mu + (U.T @ (U @ e.reshape(-1))).reshape(mu.shape)
    p = np.repeat(np.maximum(np.asarray(precision, np.float64), 0.0), 3)  # per coordinate
    H = (U * p) @ U.T
    g = (U * p) @ e.reshape(-1)
    a = np.linalg.solve(H + 1e-12 * max(np.trace(H), 1e-300) * np.eye(len(U)), g)
    return mu + (U.T @ a).reshape(mu.shape)


def neutral_report(frames: np.ndarray, per_vertex: np.ndarray, estimate: np.ndarray,
                   variance: np.ndarray | None = None) -> dict:
    """The estimate's own uncertainty: ``frames`` (n, V, 3), the per-vertex estimate before the hull
    projection ``per_vertex`` (V, 3), the final ``estimate`` (V, 3), the per-vertex estimate's assumed
    error variance ``variance`` (V,) cm^2 (or None).

    ``uncertainty_mm``: mean over vertices of |per_vertex - estimate|, what the frames' own motion
    contradicts in the per-vertex estimate (it is not a motion any frame shows); on the real-motion
    benchmarks' cases it was 0.6-1.0 x the estimate's true mean error, so a floor, not a bound.
    ``posterior_sd_mm``: mean over vertices of sqrt(variance) (the per-vertex mix's own error model; it
    was 1.3-2 x the true error there). ``motion_mm``: mean distance of the frames' vertices from the
    estimate; ``relative_uncertainty``: uncertainty_mm / motion_mm."""
    F = np.asarray(frames, np.float64)
    est = np.asarray(estimate, np.float64)
    unc = float(np.linalg.norm(np.asarray(per_vertex, np.float64) - est, axis=-1).mean())
    motion = float(np.linalg.norm(F - est, axis=-1).mean())
    out = {"uncertainty_mm": 10.0 * unc, "motion_mm": 10.0 * motion,
           "relative_uncertainty": unc / max(motion, 1e-12), "warned": False}
    if variance is not None:
        out["posterior_sd_mm"] = 10.0 * float(np.sqrt(np.maximum(np.asarray(variance, np.float64), 0.0)).mean())
    return out


def warn_uncertain(report: dict, ratio: float = UNCERTAIN_RATIO) -> bool:
    """Warn once on stderr (naming ``--source-neutral``) when ``report['relative_uncertainty']`` is above
    ``ratio``; sets and returns ``report['warned']``."""
    if report.get("warned"):
        return True
    if report.get("relative_uncertainty", 0.0) > ratio:
        warn(f"the estimated source neutral is uncertain: about {report['uncertainty_mm']:.2f} mm against "
             f"{report['motion_mm']:.2f} mm of motion ({100 * report['relative_uncertainty']:.0f} %); that error "
             "is a constant wrong expression in every output frame: give the source's neutral "
             "(retarget --source-neutral NEUTRAL, encode --neutral NEUTRAL)")
        report["warned"] = True
    return bool(report.get("warned"))
