"""rigfit.params."""
from __future__ import annotations

from dataclasses import dataclass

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
    eyelids or lips were not kept apart). ``eye_corner_off_tol``: ``corner_off_tol`` for the eyes,
    whose loops are whole holes (no part-cut slit to tell from them) and whose corners a stylised
    head puts well off a human template's (the sloth's: 0.36-0.64 of the width; its eyes were not
    matched, so its blinks did not close them).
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
    eye_corner_off_tol: float = 1.0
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
