"""Finding the pose of a face: the rotation search over the 24 axis conventions and its confidence."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from nfrtool.geometry.align import icp
from nfrtool.standardize.axes import CUBE_ROTATIONS, Pose
from nfrtool.standardize.params import ALIGN, FACE_SIZE, RELIEF, AlignParams, FaceSize, ReliefParams
from nfrtool.standardize.repair import sample_surface
from nfrtool.standardize.template import StdTemplate


class _Fitter:
    """Symmetric similarity ICP of input points onto the template."""

    def __init__(self, tpl: StdTemplate, pts: np.ndarray, params: AlignParams = ALIGN):
        self.tpl = tpl
        self.pts = pts
        self.p = params
        self.tree_in = cKDTree(pts)
        core = tpl.vertices[tpl.core]
        self.core = core[:: max(1, len(core) // params.core_points)]
        self.core_fine = core[:: max(1, len(core) // params.core_fine_points)]

    def score(self, s, R, t, pts=None, core=None) -> float:
        pts = self.pts if pts is None else pts
        core = self.core if core is None else core
        d1, _ = self.tpl.tree.query(s * pts @ R.T + t)
        back = ((core - t) @ R) / s
        d2, _ = self.tree_in.query(back)
        d2 = d2 * s
        q1, q2 = np.quantile(d1, self.p.score_fwd_quantile), np.quantile(d2, self.p.score_rev_quantile)
        return float(d1[d1 <= q1].mean() + self.p.rev_weight * d2[d2 <= q2].mean())

    def coverage(self, s, R, t) -> float:
        """Trimmed mean distance (cm) from the template's face core to the whole input."""
        back = ((self.core_fine - t) @ R) / s
        d, _ = self.tree_in.query(back)
        d = d * s
        return float(d[d <= np.quantile(d, self.p.coverage_quantile)].mean())

    def icp(self, s, R, t, iters=20, pts=None, core=None):
        """Two-way trimmed similarity ICP (:func:`~nfrtool.geometry.align.icp`) from (s, R, t)."""
        pts = self.pts if pts is None else pts
        core = self.core if core is None else core
        tv = self.tpl.vertices
        p = self.p

        def pairs(it, s, R, t):
            y = s * pts @ R.T + t
            d1, j1 = self.tpl.tree.query(y)
            back = ((core - t) @ R) / s
            d2, j2 = self.tree_in.query(back)
            d2 = d2 * s
            m1 = d1 <= max(np.quantile(d1, p.fwd_quantile), 1e-9)
            m2 = d2 <= max(np.quantile(d2, p.rev_quantile), 1e-9)
            src = np.concatenate([pts[m1], self.pts[j2[m2]]])
            dst = np.concatenate([tv[j1[m1]], core[m2]])
            w = np.concatenate([np.ones(int(m1.sum())), np.full(int(m2.sum()), p.rev_weight)])
            return src, dst, w

        return icp(pairs, s, R, t, iters=iters, scale_range=lambda s: (s / p.scale_step, s * p.scale_step),
                   tol=p.icp_tol)


def _rot_angle(R1: np.ndarray, R2: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))))


def _distinct(res: list, n: int, params: AlignParams) -> list:
    """The n best of (score, s, R, t) sorted by score, skipping near-duplicates of better ones."""
    out: list = []
    for r in sorted(res, key=lambda q: q[0]):
        dup = any(_rot_angle(r[2], o[2]) < params.distinct_angle_deg
                  and abs(math.log(r[1] / o[1])) < math.log(params.distinct_scale_ratio)
                  and float(np.linalg.norm(r[3] - o[3])) < params.distinct_shift_cm for o in out)
        if not dup:
            out.append(r)
        if len(out) >= n:
            break
    return out


def _search(tpl: StdTemplate, pts: np.ndarray, fit: _Fitter, rots: list, units_auto: bool,
            params: AlignParams = ALIGN, sizes: FaceSize | None = None, evidence=None, inits=None) -> list:
    """Staged similarity-ICP search over initial rotations and scales (or the given initial poses
    ``inits``: [(s, R, t)]) -> distinct (score, s, R, t) poses, best first (the last stage's number)."""
    sizes = FACE_SIZE if sizes is None else sizes
    c0 = pts.mean(axis=0)
    scales = [1.0]
    ext = float(np.max(np.ptp(pts, axis=0)))
    lo, hi = sizes.search_extent_cm
    if units_auto and not lo < ext < hi:  # implausible head size: units are a guess
        s_ext = sizes.typical_extent_cm / max(ext, 1e-12)
        for k in (1.0, params.bust_scale):  # a face or head fills the extent; a bust is ~2x a head
            if abs(math.log(k * s_ext)) > math.log(params.scale_guess_min_ratio):
                scales.append(k * s_ext)
    tc_all = tpl.vertices.mean(axis=0)
    tc_core = tpl.vertices[tpl.core].mean(axis=0)
    pool = [(s, R, tc - s * R @ c0) for R in rots for s in scales for tc in (tc_all, tc_core)]
    if inits is not None:
        pool = [(float(s), np.asarray(R, np.float64), np.asarray(t, np.float64)) for s, R, t in inits]
    rng2 = np.random.default_rng(2)
    res: list = []
    for npts, ncore, iters, keep_n in params.stages:
        P = pts[rng2.choice(len(pts), size=min(npts, len(pts)), replace=False)]
        Cc = fit.core[:: max(1, len(fit.core) // ncore)]
        res = []
        for s, R, t in pool:
            s, R, t = fit.icp(s, R, t, iters=iters, pts=P, core=Cc)
            sc = fit.score(s, R, t, P, Cc) + (0.0 if evidence is None else evidence(s, R, t))
            res.append((sc, s, R, t))
        res = _distinct(res, keep_n, params)
        pool = [(s, R, t) for _, s, R, t in res]
    return res


def _relief(pts: np.ndarray, box: tuple, params: ReliefParams = RELIEF) -> np.ndarray:
    """Detrended front-most depth (cm) per xy cell of ``box`` (x0, x1, y0, y1); NaN where empty."""
    x0, x1, y0, y1 = box
    c = params.cell_cm
    nx, ny = max(2, int(round((x1 - x0) / c))), max(2, int(round((y1 - y0) / c)))
    ix = np.floor((pts[:, 0] - x0) / c).astype(np.int64)
    iy = np.floor((pts[:, 1] - y0) / c).astype(np.int64)
    ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    D = np.full(nx * ny, -np.inf)
    np.maximum.at(D, iy[ok] * nx + ix[ok], pts[ok, 2])
    gx, gy = np.meshgrid(x0 + c * (np.arange(nx) + 0.5), y0 + c * (np.arange(ny) + 0.5))
    gx, gy = gx.ravel(), gy.ravel()
    fin = np.isfinite(D)
    if fin.sum() < params.min_cells:
        return np.full(nx * ny, np.nan)
    A = np.stack([np.ones_like(gx), gx, gy, gx * gx, gy * gy, gx * gy], axis=1)
    coef, *_ = np.linalg.lstsq(A[fin], D[fin], rcond=None)
    out = np.full(nx * ny, np.nan)
    out[fin] = D[fin] - A[fin] @ coef
    return out


def _relief_box(tpl: StdTemplate, params: ReliefParams = RELIEF) -> tuple:
    core = tpl.vertices[tpl.core]
    m = params.margin_cm
    return (float(core[:, 0].min() - m), float(core[:, 0].max() + m),
            float(core[:, 1].min() - m), float(core[:, 1].max() + m))


def _relief_match(tpl_relief: np.ndarray, pts_canon: np.ndarray, box: tuple,
                  params: ReliefParams = RELIEF) -> tuple[float, float]:
    """(correlation, amplitude ratio) of the input's face relief against the template's."""
    r = _relief(pts_canon, box, params)
    ok = np.isfinite(r) & np.isfinite(tpl_relief)
    if ok.sum() < params.min_cells:
        return 0.0, 0.0
    a = tpl_relief[ok] - tpl_relief[ok].mean()
    b = r[ok] - r[ok].mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    if den <= 1e-12:
        return 0.0, 0.0
    return float(a @ b) / den, float(np.std(b) / max(np.std(a), 1e-12))


@dataclass
class _Pose:
    s: float
    R: np.ndarray
    t: np.ndarray
    fit_cm: float = 0.0  #: median distance input -> template
    coverage_cm: float = 0.0  #: trimmed mean distance template face core -> input
    relief: float = 0.0  #: face relief correlation with the template's
    relief_amp: float = 0.0
    score: float = 0.0  #: what the choice minimises
    relief_scaled: float = 0.0  #: the best relief correlation over face proportions (RELIEF.scales_*)
    evidence: float = 0.0  #: relief_scaled - coverage (cm): below AlignParams.face_min_evidence, not a face
    source: str = "whole"
    fitter: _Fitter | None = None  #: the fitter (input points) that found the pose

    def summary(self) -> dict:
        fr = _axis_name(self.R.T @ np.array([0.0, 0.0, 1.0]))
        up = _axis_name(self.R.T @ np.array([0.0, 1.0, 0.0]))
        return {"front": fr, "up": up, "fit_cm": round(self.fit_cm, 3), "coverage_cm": round(self.coverage_cm, 3),
                "relief": round(self.relief, 3), "score": round(self.score, 3), "search": self.source}


def pose_confidence(best: _Pose, cands: list[_Pose], params: AlignParams = ALIGN) -> tuple[float, _Pose | None]:
    """Confidence in [0, 1] that ``best`` is the face's pose, and the best other orientation.

    The weaker of two pieces of evidence: the face relief found (nose, eye sockets, mouth) and
    the score margin over the best candidate facing or pointing up elsewhere."""
    lo, hi = params.confidence_relief
    c_relief = float(np.clip((best.relief - lo) / (hi - lo), 0.0, 1.0))
    others = [c for c in cands if c is not best and _rot_angle(c.R, best.R) > params.other_pose_deg]
    if not others:
        return round(c_relief, 3), None
    other = min(others, key=lambda c: c.score)
    c_margin = float(np.clip((other.score - best.score) / params.confidence_margin, 0.0, 1.0))
    return round(min(c_relief, c_margin), 3), other


def _axis_name(v: np.ndarray) -> str:
    """Nearest axis name ('+x', '-z', ...) of a direction in the input frame."""
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] >= 0 else "-") + "xyz"[k]


def align_pose(v: np.ndarray, f: np.ndarray, tpl: StdTemplate, k_units: float, units_auto: bool,
               axes: Pose = Pose(), params: AlignParams = ALIGN, inits: list | None = None) -> tuple[_Pose, list[_Pose]]:
    """Similarity (s, R, t) mapping user-frame (cm-converted) points onto the template.

    Returns the chosen pose and every distinct candidate (best first). Each candidate is scored
    by its coverage of the template's face core, its median fit and its face relief (nose, eye
    sockets, mouth: independent of the ICP's own objective); the lowest score wins.
    ``inits``: the initial poses [(s, R, t)] to refine (e.g. the one the face landmarks give, which
    also skips the search over axis conventions and crops); None: every axis convention (or those
    the given ``axes`` allow).
    """
    search = _PoseSearch(v * k_units, f, tpl, params)
    return search.run(units_auto, _initial_rotations(search.pts, axes, inits), inits)


def _initial_rotations(pts: np.ndarray, axes: Pose, inits) -> list[np.ndarray]:
    """The rotations the search starts from: the given poses', those the user's axes allow, or every
    axis convention in the input's own axes and in the principal axes of its samples ``pts``."""
    if inits is not None:
        return [np.asarray(R, np.float64) for _, R, _ in inits]
    if axes.fixed:
        return axes.rotations()  # (never empty: a Pose's axes differ)
    C = np.cov((pts - pts.mean(axis=0)).T)
    _, E = np.linalg.eigh(C)
    E = E[:, ::-1]
    if np.linalg.det(E) < 0:
        E[:, 2] *= -1
    return [Q @ B for B in (np.eye(3), E.T) for Q in CUBE_ROTATIONS]


class _PoseSearch:
    """The state of one pose search: the input's samples (cm-converted), the template, its relief."""

    def __init__(self, x: np.ndarray, f: np.ndarray, tpl: StdTemplate, params: AlignParams):
        self.tpl, self.p = tpl, params
        self.pts = sample_surface(x, f, params.n_samples, seed=0)
        self.dense = sample_surface(x, f, RELIEF.n_samples, seed=1)
        self.fit = _Fitter(tpl, self.pts, params)
        self.box = _relief_box(tpl)
        self.tpl_relief = _relief(sample_surface(tpl.vertices, tpl.faces, RELIEF.n_samples, seed=1), self.box)
        self.y_floor = float(tpl.vertices[:, 1].min()) - params.neck_margin_cm
        self.coarse = self.dense[:: params.stage_relief_stride]
        core = tpl.vertices[tpl.core]
        self.lo, self.hi = core.min(axis=0) - params.face_box_margin_cm, core.max(axis=0) + params.face_box_margin_cm

    def missing_relief(self, s, R, t) -> float:
        """The pruning stages rank poses by their ICP score plus the face relief they lack, so
        a face that the similarity fit matches badly (stylized proportions) is not pruned."""
        return self.p.relief_weight * (1.0 - _relief_match(self.tpl_relief, s * self.coarse @ R.T + t, self.box)[0])

    def judge(self, p: _Pose) -> _Pose:
        """Score a pose on the whole input: coverage of the face core, median fit, face relief."""
        s, R, t = p.s, p.R, p.t
        y = s * self.pts @ R.T + t
        head = y[:, 1] > self.y_floor  # shoulders below the template's neck are no part of the fit
        p.fit_cm = float(np.median(self.tpl.tree.query(y[head] if head.sum() >= self.p.crop_min_points else y)[0]))
        p.coverage_cm = self.fit.coverage(s, R, t)
        p.relief, p.relief_amp = _relief_match(self.tpl_relief, s * self.dense @ R.T + t, self.box)
        p.score = p.coverage_cm + self.p.fit_weight * p.fit_cm + self.p.relief_weight * (1.0 - p.relief)
        return p

    def refine(self, p: _Pose) -> _Pose:
        """Final ICP on the points that found the pose (a crop stays a crop), judged again."""
        fitter = p.fitter
        s, R, t = fitter.icp(p.s, p.R, p.t, iters=self.p.final_iters, pts=fitter.pts[:: self.p.final_stride],
                             core=fitter.core_fine)
        return self.judge(_Pose(s, R, t, source=p.source))

    def face_refine(self, p: _Pose) -> _Pose:
        """The chosen pose refined on the input's face only (inside the face core's box): necks,
        shoulders and hair no longer pull the eyes and mouth off the template's."""
        y = p.s * self.pts @ p.R.T + p.t
        inside = np.all((y > self.lo) & (y < self.hi), axis=1)
        if inside.sum() < self.p.crop_min_points:
            return p
        face = _Fitter(self.tpl, self.pts[inside], self.p)
        s, R, t = face.icp(p.s, p.R, p.t, iters=self.p.face_refine_iters, pts=face.pts, core=face.core_fine)
        q = self.judge(_Pose(s, R, t, source=p.source + " + face"))
        return q if q.score <= p.score + self.p.face_refine_tolerance else p

    def distinct(self, poses: list[_Pose]) -> list[_Pose]:
        """The poses best first, without near copies (angle and shift below the distinct limits)."""
        uniq: list[_Pose] = []
        for p in sorted(poses, key=lambda q: q.score):
            if not any(_rot_angle(p.R, o.R) < self.p.distinct_angle_deg
                       and float(np.linalg.norm(p.t - o.t)) < self.p.distinct_shift_cm for o in uniq):
                uniq.append(p)
        return uniq

    def crops(self, rots: list[np.ndarray]) -> list[_Pose]:
        """Closed busts: shoulders can pull the whole-mesh fit to a wrong pose; the top part along
        each axis (head + neck), searched with the rotations that keep that axis up."""
        found = []
        for ax in np.concatenate([np.eye(3), -np.eye(3)]):
            proj = self.pts @ ax
            keep = proj > proj.max() - self.p.crop_fraction * np.ptp(proj)
            if keep.sum() < self.p.crop_min_points or keep.mean() > self.p.crop_max_kept:
                continue
            r_up = [R for R in rots if float((R @ ax)[1]) > self.p.crop_up_cos]
            if not r_up:
                continue
            sub = _Fitter(self.tpl, self.pts[keep], self.p)
            found += [self.judge(_Pose(s, R, t, source="top-crop " + _axis_name(ax), fitter=sub))
                      for _, s, R, t in _search(self.tpl, sub.pts, sub, r_up, True, self.p,
                                                evidence=self.missing_relief)[: self.p.crop_keep]]
        return found

    def run(self, units_auto: bool, rots: list[np.ndarray], inits) -> tuple[_Pose, list[_Pose]]:
        """The search: stages, crops when the whole-mesh fit is poor, the final ranking and face check."""
        p = self.p
        found = [self.judge(_Pose(s, R, t, source="whole", fitter=self.fit))
                 for _, s, R, t in _search(self.tpl, self.pts, self.fit, rots, units_auto, p,
                                           evidence=self.missing_relief, inits=inits)]
        first = min(found, key=lambda q: q.score)
        best = self.refine(first)
        if inits is None and (best.fit_cm > p.crop_trigger_cm or best.relief < p.crop_trigger_relief):
            found += self.crops(rots)
        # the stage poses are judged as found; the few best distinct ones are refined and judged again
        final = self.distinct([best] + [self.refine(q) for q in self.distinct(found)[: p.final_keep] if q is not first])
        rest = [q for q in self.distinct(found) if all(_rot_angle(q.R, o.R) > p.distinct_angle_deg for o in final)]
        uniq = final + rest
        if p.face_refine_iters:
            uniq[0] = self.face_refine(uniq[0])
        # is it a face at all? the relief again, allowing other proportions (artists' heads), against coverage
        b = uniq[0]
        canon = b.s * self.dense @ b.R.T + b.t
        b.relief_scaled = max(_relief_match(self.tpl_relief, canon * [1.0 / sx, 1.0 / sy, 1.0], self.box)[0]
                              for sx in RELIEF.scales_x for sy in RELIEF.scales_y)
        b.evidence = b.relief_scaled - b.coverage_cm
        return b, uniq
