"""standardize.params."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CutParams:
    """Tunables of the part filter and of the eye/mouth cut (template frame, cm). The cut's
    thresholds must agree with each other: they are all here."""

    opening_front_depth: float = 0.4  #: template openings: loops in the front part of the depth range...
    opening_max_width: float = 0.5  #: ...narrower than this fraction of the template's width...
    opening_min_loop: int = 6  #: ...with at least this many vertices
    core_percentile: float = 60.0  #: a custom template's face core: vertices in front of this depth percentile
    ao_hidden: float = 0.03  #: hidden-vertex threshold on ambient occlusion normalised to [0, 1]
    ao_visible_premerge: float = 0.15  #: before merging: a vertex this visible counts as seen
    min_component_area: float = 0.1  #: parts with less area than this fraction of the largest are dropped
    min_visible_fraction: float = 0.5  #: parts with fewer visible vertices than this are interior
    glued_shared_max: float = 0.9  #: small parts sharing less of their border than this are glued on
    post_cut_min_area: float = 0.2  #: after the cut: fragments below this fraction of the largest go
    margin: float = 0.08  #: the opening polygon grown by this fraction for the cut
    eye_depth_cm: float = 3.5  #: how deep behind an opening's rim faces are cut
    mouth_depth_cm: float = 4.5
    front_window_cm: float = 4.0  #: how far in front of an opening's rim faces are cut
    existing_grow: float = 1.5  #: an input hole whose centre lies in the opening grown this much...
    existing_front_cm: float = 3.0  #: ...at most this far in front of the rim...
    existing_max_size: float = 4.0  #: ...at most this many opening sizes wide, is the opening itself
    existing_min_loop: int = 4
    #: an opening's loop is placed by the face landmarks' corners (48/54, 36/39, 42/45) instead of the
    #: template's, where the two centres disagree by more than this share of its width (measured on the
    #: dev heads, template against landmarks: mouths 0.01-0.05 except Rocketbox 0.26 and the sloth 0.19,
    #: whose template fits are poor). Eyes: off (inf). Their landmark corners sit 5-8 mm low on untextured
    #: renders; on Rocketbox (template eyes 0.78-0.84 of a width off) the eye cuts placed by them took its
    #: blinks from 0.42/0.38 to 1.33/1.15 against the artist's
    landmark_override_mouth: float = 0.15
    landmark_override_eye: float = float("inf")
    hidden_grow: float = 1.8  #: hidden faces (mouth bag, sockets) removed within this grown polygon
    nudge_radius: float = 1.8  #: local ICP patch: opening radius times this (at least nudge_min_cm)
    nudge_min_cm: float = 1.5
    nudge_near: float = 2.0  #: input points within this times the patch radius
    nudge_min_points: int = 30
    nudge_iters: int = 15
    nudge_quantile: float = 0.8
    nudge_scale: tuple = (0.75, 1.3)
    nudge_max_shift: float = 0.8  #: of the patch radius; more, or a larger rotation: keep the rigid placement
    nudge_max_angle_deg: float = 25.0
    loop_count_grow: float = 2.0  #: an output loop counts as a facial opening within this grown polygon
    loop_count_depth_cm: float = 5.0


CUT = CutParams()


@dataclass(frozen=True)
class FaceSize:
    """How big a face is (cm): the one table of size checks in standardization."""

    typical_extent_cm: float = 24.0  #: largest extent of a face with some head
    search_extent_cm: tuple = (12.0, 45.0)  #: outside (guessed units): the search tries rescaled starts
    output_extent_cm: tuple = (13.0, 60.0)  #: outside after standardization: a warning
    #: with explicit --units, a mesh whose largest extent falls outside this is refused naming --units
    explicit_extent_cm: tuple = (5.0, 100.0)
    #: with explicit --units, a fitted scale outside this range says the units are probably wrong
    explicit_units_scale: tuple = (0.5, 2.0)


FACE_SIZE = FaceSize()


# --------------------------------------------------------------------------- alignment


@dataclass(frozen=True)
class AlignParams:
    """Tunables of the pose search: a staged similarity ICP of the input onto the template from
    many initial poses, then a choice among the distinct poses found (distances in cm)."""

    n_samples: int = 6000  #: input surface samples used by the ICP
    fwd_quantile: float = 0.85  #: ICP pairs kept, input -> template (closest fraction)
    rev_quantile: float = 0.7  #: ICP pairs kept, template face core -> input
    rev_weight: float = 1.0  #: weight of the reverse pairs
    score_fwd_quantile: float = 0.9  #: trimmed-mean score, input -> template
    score_rev_quantile: float = 0.8  #: trimmed-mean score, template core -> input
    scale_step: float = 2.0  #: the scale may change by at most this factor per ICP step
    #: the ICP stops once one step changes the scale (relative), rotation and translation (cm) by less
    icp_tol: tuple[float, float, float] = (1e-5, 1e-5, 1e-4)
    core_points: int = 1500  #: template core points of the cheap stages
    core_fine_points: int = 4000  #: template core points of the final fit and of the coverage
    #: (input points, core points, ICP iterations, distinct poses kept) per pruning stage
    stages: tuple = ((250, 250, 3, 12), (700, 600, 8, 4))
    final_iters: int = 30
    final_stride: int = 3  #: every n-th input sample in the final fit
    distinct_angle_deg: float = 30.0  #: poses closer than this (and distinct_shift) are one pose
    distinct_shift_cm: float = 4.0
    distinct_scale_ratio: float = 1.25
    coverage_quantile: float = 0.9  #: trimmed mean of the coverage (template core -> input)
    bust_scale: float = 2.0  #: a bust spans ~2x a head: extra initial scale when units are guessed
    scale_guess_min_ratio: float = 1.4  #: add an initial scale only if it differs by more than this
    crop_trigger_cm: float = 0.5  #: median fit above which the top-crop search (busts) runs
    crop_trigger_relief: float = 0.5  #: ...or face relief below which it runs
    crop_keep: int = 2  #: distinct poses of each crop judged
    final_keep: int = 3  #: distinct poses (besides the whole search's best) refined at the end
    crop_fraction: float = 0.55  #: the kept top part of the extent along the candidate up axis
    crop_min_points: int = 500
    crop_max_kept: float = 0.9  #: skip crops that keep more than this fraction
    crop_up_cos: float = 0.8  #: initial rotations whose up is within this cosine of the crop axis
    face_refine_iters: int = 20  #: final ICP on the input inside the template face core's box (0: off)
    face_box_margin_cm: float = 1.0
    face_refine_tolerance: float = 0.05  #: keep the face refinement unless it worsens the score more
    neck_margin_cm: float = 1.0  #: input below the template's neck bottom by more than this is not fitted
    fit_weight: float = 0.5  #: weight of the median fit in the score (it favours shrinking busts)
    stage_relief_stride: int = 4  #: every n-th relief sample in the pruning stages
    relief_weight: float = 2.0  #: cm of score per unit of missing face relief (1 - correlation)
    confidence_warn: float = 0.5  #: below this confidence a warning names the --front/--up fix
    confidence_relief: tuple = (0.3, 0.6)  #: face relief mapped to confidence 0..1
    confidence_margin: float = 0.5  #: score margin over the best other orientation for confidence 1
    other_pose_deg: float = 45.0  #: a candidate this far in rotation is another orientation
    poor_fit_cm: float = 1.0  #: median fit above which a warning is given
    #: face evidence = relief correlation (best over proportions) - coverage / 1 cm; below this the mesh is
    #: not a face (measured: wild heads 0.37..0.68, a 35 % wider avatar 0.34; box -0.11, sphere -0.4, hand -0.56)
    face_min_evidence: float = 0.1
    face_max_fit_cm: float = 2.0  #: a median fit above this is not a face either


@dataclass(frozen=True)
class ReliefParams:
    """The face's depth relief: front-most depth on an xy grid over the template's face core, with
    a quadratic trend removed (a sphere or box has none; nose, eye sockets and mouth do)."""

    cell_cm: float = 0.8
    n_samples: int = 40000  #: input surface samples for the depth map
    margin_cm: float = -0.5  #: grow (+) or shrink (-) the core's xy box
    min_cells: int = 40  #: fewer filled cells: no evidence (correlation 0)
    scales_x: tuple = (0.8, 0.9, 1.0, 1.12, 1.25)  #: face proportions tried for the is-it-a-face evidence
    scales_y: tuple = (0.9, 1.0, 1.12)


ALIGN = AlignParams()
RELIEF = ReliefParams()


@dataclass(frozen=True)
class FaceFindParams:
    """How the face landmarks (:mod:`nfrtool.standardize.landmarks`) find the pose, and how sure
    standardization must be before it writes anything (distances in cm, angles in degrees).

    confidence = min(detector evidence, landmark residual, agreement) terms, each mapped to 0..1:
    the models' evidence (:attr:`~nfrtool.standardize.landmarks.FaceLandmarks.evidence`: the
    detector's score joined with the landmark model's face flag) from ``score_zero`` (0) to
    ``score_full`` (1); the mean distance of the
    fitted landmarks to the template's from ``residual_full`` (1) to ``residual_zero`` (0); the angle
    between the landmarks' rotation and the fitted one from ``agree_full`` (1) to ``agree_zero`` (0).
    Below ``refuse_below`` a command that standardizes stops (exit 1) and names ``--front/--up``.
    """

    landmarks: bool = True        #: find the face by its landmarks when the runtime is installed
    score_zero: float = 0.6
    score_full: float = 0.8
    residual_full: float = 1.0
    residual_zero: float = 3.0
    agree_full: float = 10.0
    agree_zero: float = 30.0
    detector_only_factor: float = 0.6  #: a pose from the detector's keypoints alone is worth this share
    given_axes_deg: float = 45.0  #: given --front/--up farther than this from the landmarks' are warned about
    refuse_below: float = 0.5
    #: the landmarks also place geometry (the lip split, the cut where the template misses, the ICT fit's
    #: constraints) only when the landmark model's face flag reaches this: every human dev head 1.000, the
    #: stylised sloth 0.787, whose landmarks are a human face laid over it (eyes on its brow, mouth under
    #: its nose) although they give its pose right
    trust_flag: float = 0.95
    #: where the surface shows an eye opening from the front (a see-through region between the lids on a
    #: z-buffer of ``snap_window`` x the landmark corner distance w around the eye, ``snap_pixels`` pixels
    #: per w, surface within ``snap_depth`` x w behind the corners counted), the eye corner and lid
    #: landmarks are moved onto its edge (:func:`~nfrtool.standardize.facefind.snap_to_openings`): when its
    #: centre lies within ``snap_centre`` x w of the corners' midpoint and its extent along the corner line
    #: is between ``snap_span`` x w. The landmark model reads an untextured eye poorly (the ARKit face
    #: mesh: corners 4.9-8.3 mm off its opening's ends, the lid line on the lower lid)
    snap_openings: bool = True
    snap_window: tuple = (1.0, 0.6)
    snap_pixels: float = 100.0
    snap_depth: float = 0.6
    snap_centre: float = 0.5
    snap_span: tuple = (0.5, 1.6)


FACE_FIND = FaceFindParams()
