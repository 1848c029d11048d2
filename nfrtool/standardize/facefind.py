"""Finding the face for standardization: its landmarks give the pose search its start, and the
fit's landmark residual and the detector's score its confidence.

Without the landmark runtime (``ai-edge-litert``), or with ``NFRTOOL_LANDMARKS=off`` in the
environment, the search over the 24 axis conventions and its own confidence remain
(:mod:`nfrtool.standardize.pose`), and the report says so.
"""
from __future__ import annotations

import math
import os

import numpy as np

from nfrtool.core.errors import MeshError
from nfrtool.core.progress import info
from nfrtool.standardize.landmarks import (
    FaceLandmarks,
    LandmarkError,
    LandmarkModelError,
    LandmarkParams,
    detect_face_landmarks,
    runtime_available,
)
from nfrtool.standardize.params import FACE_FIND, FaceFindParams
from nfrtool.standardize.template import StdTemplate


def _ramp(x: float, zero: float, full: float) -> float:
    """0 at ``zero``, 1 at ``full``, linear between (either order)."""
    return float(np.clip((x - zero) / (full - zero), 0.0, 1.0))


def _angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))))


def find_face(v: np.ndarray, f: np.ndarray, tpl: StdTemplate, k_units: float, given: tuple, path: str | None,
              params: FaceFindParams | None = None, *, whole: tuple | None = None
              ) -> tuple[FaceLandmarks | None, list | None, dict]:
    """(landmarks or None, the pose search's initial poses or None, the report's ``landmarks`` entry).

    v (V, 3) in the input's frame and units, f (F, 3); ``whole``: the input's (vertices, faces) before
    hidden parts (eyeballs, teeth) were set aside, same frame: the landmarks' second look renders it
    (:func:`detect_face_landmarks`); ``k_units``: cm per input unit; ``given``: the
    user's (front, up) axes or Nones; when given they are used as given, and the landmark step only
    checks them (:func:`_check_given_axes`). A face
    that no view shows raises :class:`MeshError` naming --front/--up; a missing or corrupt model
    file raises its own one-line error naming the file.
    """
    params = FACE_FIND if params is None else params
    fixed = any(a is not None for a in given)
    if not params.landmarks or os.environ.get("NFRTOOL_LANDMARKS", "").lower() in ("0", "off", "no"):
        return None, None, {"source": "heuristic", "reason": "landmarks off"}
    if not runtime_available():
        return None, None, {"source": "heuristic", "reason": "ai-edge-litert is not installed (pip install ai-edge-litert)"}
    if fixed:
        return None, None, _check_given_axes(v, f, given, path, params)
    try:
        lm = detect_face_landmarks(v, f, name=path or "mesh", whole=whole)
    except LandmarkModelError:
        raise
    except LandmarkError as exc:
        what = str(exc) if exc.path is None else str(exc).split(": ", 1)[-1]
        raise MeshError(f"does not look like a face: {what}; nothing written: if it is one, give its front/up axes",
                        path) from None
    if tpl.landmarks is None:
        return None, None, {"source": lm.source, "score": round(lm.score, 3), "reason": "template without landmarks"}
    tpl68 = np.where((tpl.landmarks >= 0)[:, None], tpl.vertices[np.maximum(tpl.landmarks, 0)], np.nan)
    key = None if lm.keypoints is None else lm.keypoints[:4] * k_units
    init = landmark_init(lm, lm.as_68() * k_units, tpl68, key)
    t = lm.timings_ms
    info(f"{path or 'mesh'}: face found by {lm.source} (score {lm.score:.2f}; render {t.get('render', 0):.0f} ms, "
         f"models {t.get('detect', 0) + t.get('landmark', 0):.0f} ms)")
    entry = {"source": lm.source, "score": round(lm.score, 3), "face_flag": round(lm.face_flag, 3),
             "evidence": round(lm.evidence, 3),
             "timings_ms": {k: round(x, 1) for k, x in t.items()}}
    return lm, [init], entry


def landmark_confidence(lm: FaceLandmarks, entry: dict, tpl: StdTemplate, scale: float, R: np.ndarray,
                        t: np.ndarray, R0: np.ndarray, params: FaceFindParams | None = None) -> float:
    """Confidence in [0, 1] of a pose found from landmarks, with the fitted similarity (``scale`` =
    fit scale x cm per unit, R, t) and the landmarks' own rotation R0. Fills ``entry`` with the
    landmark residual (cm) and the fitted landmarks in the canonical frame."""
    params = FACE_FIND if params is None else params
    c_score = _ramp(lm.evidence, params.score_zero, params.score_full)
    c_agree = _ramp(_angle_deg(R0, R), params.agree_zero, params.agree_full)
    entry["agreement_deg"] = round(_angle_deg(R0, R), 2)
    if lm.source == "landmarks" and tpl.landmarks is not None:
        P = scale * lm.as_68() @ R.T + t
        ok = np.all(np.isfinite(P), axis=1) & (tpl.landmarks >= 0)
        d = np.linalg.norm(P[ok] - tpl.vertices[tpl.landmarks[ok]], axis=1)
        residual = float(d.mean()) if len(d) else float("inf")
        entry["residual_cm"] = round(residual, 3)
        P = scale * lm.as_68(lines=True) @ R.T + t  # the report carries the lid and lip lines too
        entry["points_68"] = points_entry(P)
        c_resid = _ramp(residual, params.residual_zero, params.residual_full)
        conf = min(c_score, c_agree, c_resid)
    else:
        conf = params.detector_only_factor * min(c_score, c_agree)
    entry["confidence_terms"] = {"score": round(c_score, 3), "agreement": round(c_agree, 3),
                                 **({"residual": round(c_resid, 3)} if lm.source == "landmarks" else {})}
    return round(conf, 3)


def trusted_landmarks(entry: dict | None, params: FaceFindParams | None = None) -> np.ndarray | None:
    """(68, 3) canonical landmarks (NaN rows: none) of a report's ``landmarks`` entry, when the landmark
    model was sure enough of the face for them to place geometry (``FaceFindParams.trust_flag``); else None."""
    params = FACE_FIND if params is None else params
    entry = entry or {}
    pts = entry.get("points_68")
    if not pts or len(pts) != 68 or float(entry.get("face_flag", 0.0)) < params.trust_flag:
        return None
    return entry_points(pts)


def entry_points(pts: list) -> np.ndarray:
    """A report's ``points_68`` list (None: no point) as a (68, 3) array (NaN rows)."""
    return np.array([[np.nan] * 3 if p is None else p for p in pts], np.float64)


def points_entry(P: np.ndarray) -> list:
    """(68, 3) points (NaN rows) as a report's ``points_68`` list (None: no point; 1e-4 rounded)."""
    return [None if not np.all(np.isfinite(p)) else np.round(p, 4).tolist() for p in P]


#: Multi-PIE 68 rows of each eye opening: (name, corner a, corner b, the upper lid points, the lower ones).
#: Not the mouth: what a mouth opening shows from the front runs on into the lips' inner side, behind
#: the visible corners
OPENING_ROWS = (("eye_right", 36, 39, (37, 38), (40, 41)), ("eye_left", 42, 45, (43, 44), (46, 47)))


def _aperture(X: np.ndarray, F: np.ndarray, mid: np.ndarray, w: float, prm: FaceFindParams):
    """What the surface shows through an eye opening from the front (along -z): (the see-through
    pixels' centres (k, 2), the z-buffer (ny, nx), its origin, the pixel size), or None when no
    see-through region lies at the eye (a closed or sealed eye)."""
    from scipy import ndimage

    from nfrtool.geometry.raster import zbuffer

    px = w / prm.snap_pixels
    half = np.array([prm.snap_window[0] * w, prm.snap_window[1] * w])
    origin = mid[:2] - half
    shape = (int(round(2 * half[1] / px)), int(round(2 * half[0] / px)))
    near = np.all(np.abs(X[F][:, :, :2] - mid[:2]).max(axis=1) < 2 * half, axis=1)
    Z = zbuffer(X, F[near], origin, px, shape, depth_range=(mid[2] - prm.snap_depth * w, np.inf))
    lab, n = ndimage.label(np.isnan(Z))
    if n == 0:
        return None
    border = set(np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))) - {0}
    best = None
    for k in range(1, n + 1):
        if k in border:  # the mesh's outside, not an opening
            continue
        ii, jj = np.nonzero(lab == k)
        C = origin + (np.stack([jj, ii], axis=1) + 0.5) * px
        d = float(np.linalg.norm(C.mean(0) - mid[:2]))
        if d < prm.snap_centre * w and (best is None or d < best[0]):
            best = (d, C)
    return None if best is None else (best[1], Z, origin, px)


def _seen(Z: np.ndarray, origin: np.ndarray, px: float, xy: np.ndarray, away: np.ndarray) -> np.ndarray:
    """The surface point (3,) seen just past the see-through pixel centre ``xy`` (2,), stepping along
    ``away`` (2,) unit until the z-buffer covers the pixel."""
    for s in range(1, 8):
        q = xy + s * px * away
        j, i = (np.floor((q - origin) / px)).astype(int)
        if 0 <= i < Z.shape[0] and 0 <= j < Z.shape[1] and np.isfinite(Z[i, j]):
            return np.array([q[0], q[1], Z[i, j]])
    return np.array([xy[0], xy[1], np.nan])


def _end(C: np.ndarray, t: np.ndarray, h: np.ndarray, px: float, sign: float) -> np.ndarray:
    """The see-through pixel (2,) at one end (``sign`` -1: least ``t``, +1: most) of the region ``C``
    (k, 2) along the corner line, at the middle height ``h`` of that end's pixel column."""
    col = np.flatnonzero(sign * t >= float((sign * t).max()) - px)
    return C[col[np.argmin(np.abs(h[col] - np.median(h[col])))]]


def snap_to_openings(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                     params: FaceFindParams | None = None) -> tuple[np.ndarray, dict[str, float]]:
    """(68, 3) canonical landmarks (NaN rows: none) moved onto the lid margins the surface itself shows
    where it has an eye opening (``FaceFindParams.snap_*``): seen from the front, the region one sees
    through (between the lids) is found on a z-buffer of the surface; the two corners go to its ends
    along the corner line and each upper (lower) lid point to its upper (lower) edge at the same place
    along that line, each onto the surface just outside it. The margin that is seen is the one that
    counts: where the lids overhang a larger hole (ICT's template) the hole's own rim is not it.
    vertices (V, 3), faces (F, 3): the surface, canonical frame (front +z, up +y). Returns (points,
    {eye snapped: how far its two corners moved, mean, in the points' units})."""
    from nfrtool.geometry.proximity import Surface

    prm = FACE_FIND if params is None else params
    P = np.array(points, np.float64)
    X = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    done: dict[str, float] = {}
    surf = None
    for name, a, b, upper, lower in OPENING_ROWS:
        if not np.all(np.isfinite(P[[a, b]])):
            continue
        mid = 0.5 * (P[a] + P[b])
        w = float(np.linalg.norm((P[b] - P[a])[:2]))
        if w <= 0:
            continue
        ap = _aperture(X, F, mid, w, prm)
        if ap is None:
            continue
        C, Z, origin, px = ap
        u = (P[b] - P[a])[:2] / w
        nu = np.array([-u[1], u[0]]) * (1.0 if u[0] >= 0 else -1.0)  # up in the image (+y)
        t = (C - mid[:2]) @ u
        if not prm.snap_span[0] * w < float(np.ptp(t)) < prm.snap_span[1] * w:
            continue
        h = (C - mid[:2]) @ nu
        new = {a: _seen(Z, origin, px, _end(C, t, h, px, -1.0), -u),
               b: _seen(Z, origin, px, _end(C, t, h, px, 1.0), u)}
        for ks, sign in ((upper, 1.0), (lower, -1.0)):
            for k in ks:
                if not np.all(np.isfinite(P[k])):
                    continue
                col = np.abs(t - float((P[k] - mid)[:2] @ u)) <= px
                if col.any():
                    i = np.flatnonzero(col)[np.argmax(sign * h[col])]
                    new[k] = _seen(Z, origin, px, C[i], sign * nu)
        if not all(np.isfinite(q).all() for q in (new[a], new[b])):
            continue
        surf = Surface(X, F) if surf is None else surf
        ks = [k for k, q in new.items() if np.isfinite(q).all()]
        Q = surf.query(np.array([new[k] for k in ks])).point
        shift = 0.5 * float(np.linalg.norm(Q[ks.index(a)] - P[a]) + np.linalg.norm(Q[ks.index(b)] - P[b]))
        for k, q in zip(ks, Q):
            P[k] = q
        done[name] = round(shift, 4)
    return P, done


def _check_given_axes(v: np.ndarray, f: np.ndarray, given: tuple, path: str | None, params: FaceFindParams) -> dict:
    """The report entry for axes the user gave: the landmarks' own score and whether they agree
    (within ``params.given_axes_deg``) with the given front/up; a warning when they do not."""
    front, up = given
    try:
        lm = detect_face_landmarks(v, f, name=path or "mesh")
    except LandmarkModelError:
        raise
    except LandmarkError:
        return {"source": "given axes", "score": 0.0, "agrees": False,
                "warning": "no view shows a face to the landmark detector: are the given --front/--up a face's?"}
    ok = all(a is None or _deg(a, b) <= params.given_axes_deg for a, b in ((front, lm.front), (up, lm.up)))
    entry = {"source": "given axes", "score": round(lm.score, 3), "agrees": bool(ok),
             "landmark_front": np.round(lm.front, 3).tolist(), "landmark_up": np.round(lm.up, 3).tolist()}
    if not ok:
        entry["warning"] = (f"the face landmarks (score {lm.score:.2f}) find the face looking "
                            f"{_axis_label(lm.front)}, up {_axis_label(lm.up)}, not as given")
    return entry


def _deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(np.asarray(a, float) @ np.asarray(b, float)
                                                / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


def _axis_label(v: np.ndarray) -> str:
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] >= 0 else "-") + "xyz"[k]


# ----------------------------------------------------------------------------- initial pose and scale

def landmark_init(lm: FaceLandmarks, points_cm: np.ndarray, template_68: np.ndarray,
                  key_cm: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """The initial similarity (s, R, t) of the pose search: R from the landmarks' front/up, and
    the scale and shift that put the landmarks (``points_cm`` (68, 3) in the mesh frame, cm-converted,
    NaN where unknown) on the template's (``template_68`` (68, 3)) with R fixed. Without placed
    landmarks (a detector-only result) the detector's eye, nose and mouth keypoints ``key_cm`` (4, 3)
    set the scale (eye distance) and the shift (their centroid)."""
    R = lm.rotation()
    ok = np.all(np.isfinite(points_cm), axis=1) & np.all(np.isfinite(template_68), axis=1)
    if ok.sum() >= 3:
        a = points_cm[ok] @ R.T
        b = template_68[ok]
        ac, bc = a - a.mean(0), b - b.mean(0)
        s = float(np.sum(ac * bc) / max(float(np.sum(ac * ac)), 1e-30))
        return s, R, b.mean(0) - s * a.mean(0)
    # detector only: eye, eye, nose, mouth keypoints against the template's eye centres, nose tip, mouth
    k = key_cm @ R.T
    eyes_t = [0.5 * (template_68[36] + template_68[39]), 0.5 * (template_68[42] + template_68[45])]
    b = np.stack([*eyes_t, template_68[30], 0.5 * (template_68[51] + template_68[57])])
    s = float(np.linalg.norm(eyes_t[1] - eyes_t[0]) / max(float(np.linalg.norm(k[1] - k[0])), 1e-30))
    return s, R, b.mean(0) - s * k.mean(0)


# ----------------------------------------------------------------------------- scale

#: unit name -> centimetres per unit
UNIT_CM = {"mm": 0.1, "cm": 1.0, "inch": 2.54, "dm": 10.0, "m": 100.0}


def estimate_scale_cm(lm: FaceLandmarks, params: LandmarkParams = LandmarkParams()) -> float:
    """Continuous factor (cm per mesh unit) from the outer-eye-corner distance (33-263).

    Reference: biocular width ex-ex, adult mean ~9 cm (Farkas, Anthropometry of the Head and
    Face, 2nd ed. 1994: North American Caucasian adults, ex-ex about 9.1 cm men / 8.7 cm women).
    MediaPipe's 33/263 sit near the exocanthia; stylised heads can be far off (a guess only).
    """
    d = float(np.linalg.norm(lm.points[263] - lm.points[33]))
    if d <= 0:
        raise LandmarkError("degenerate landmarks: outer eye corners coincide")
    return params.scale_reference_cm / d


def estimate_unit(lm: FaceLandmarks, params: LandmarkParams = LandmarkParams()) -> str:
    """Nearest (in log scale) of :data:`UNIT_CM` to :func:`estimate_scale_cm`."""
    s = estimate_scale_cm(lm, params)
    return min(UNIT_CM, key=lambda u: abs(math.log(UNIT_CM[u] / s)))
