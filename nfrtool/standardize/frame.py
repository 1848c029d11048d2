"""The canonical frame: one map between a user's mesh and the frame every back end works in.

Canonical = centimetres, centred, looking +z, up +y, with the parts standardization set aside
(eyeballs, teeth, inner mouth, eyelashes) removed and eyes and mouth cut. :class:`CanonicalFrame`
holds the similarity, the kept vertices and the rule by which set-aside parts follow the kept
surface; :func:`prepare` builds one (standardizing unless told not to).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfrtool.core.progress import info
from nfrtool.exchange.mesh import Mesh, check_surface
from nfrtool.exchange.units import check_face_size, units_scale
from nfrtool.faces.facekit import FaceKit
from nfrtool.geometry.align import (
    apply_matrix,
    apply_matrix_inverse,
    apply_rigid,
    rigid_fit_batched,
    similarity_matrix,
    weighted_rigid,
)
from nfrtool.standardize.axes import Pose


@dataclass
class CanonicalFrame:
    """A user mesh moved into the canonical frame, and the way back.

    vertices (V', 3) float64 cm canonical; faces (F', 3); ``kept`` (V',) indices into the
    user's vertices; ``matrix`` 4x4 user -> canonical (similarity).
    """

    user: Mesh
    vertices: np.ndarray
    faces: np.ndarray
    kept: np.ndarray
    matrix: np.ndarray
    report: dict = field(default_factory=dict)
    _follow: tuple | None = None
    _spread: tuple | None = None
    _body_list: list | None = None
    _inside_edges: tuple | None = None

    def summary(self) -> dict:
        """What the reports of the commands that standardize carry about it: whether it ran, the pose
        found (front/up in the user's axes), its confidence, the units, and how the face was found
        (landmark source, detector score, landmark residual in cm); JSON-able."""
        r = self.report
        if not r.get("standardized"):
            return {"standardized": False}
        lm = r.get("landmarks") or {}
        return {"standardized": True, "pose": {k: r.get("pose", {}).get(k) for k in ("front", "up")},
                "confidence": r.get("confidence"), "units": r.get("units"),
                "landmarks": {k: lm[k] for k in ("source", "score", "residual_cm", "agrees") if k in lm},
                "lips_split": bool((r.get("lips_split") or {}).get("split", False))}

    def landmarks(self) -> np.ndarray | None:
        """(68, 3) the face's Multi-PIE landmarks found on it, canonical frame cm (NaN rows where none
        was placed), or None when standardization found none or the landmark model was not sure of the
        face (:func:`~nfrtool.standardize.facefind.trusted_landmarks`): the lip split, the ICT fit's
        constraints and the mouth's teeth read them."""
        from nfrtool.standardize.facefind import trusted_landmarks

        return trusted_landmarks(self.report.get("landmarks"))

    def eyeballs(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """[(side +1 left / -1 right, user vertex ids, centre (3,) canonical cm)] of the eyeballs
        (:func:`_eye_parts`; centre: the sphere through the largest part of each), or []."""
        if len(self.kept) >= self.user.n_vertices:
            return []
        rest = self._nearest()[0]
        X = apply_matrix(self.matrix, self.user.vertices)
        out = []
        for side, kind in ((1, "eye_L"), (-1, "eye_R")):
            parts = [rest[b.part] for b in self._bodies() if b.kind == kind]
            if parts:
                out.append((side, np.concatenate(parts), _sphere_centre(X[max(parts, key=len)])))
        return out

    def shape_deltas(self, canonical: np.ndarray, names=None, eyes: bool = True) -> np.ndarray:
        """Blendshape displacements (K, V', 3) canonical -> (K, V, 3) in the user's frame and topology
        (:meth:`to_user`); with ``eyes`` the eyeLook* slots (ICT ``names``, default the 53) turn the
        eyeballs about their centres (:data:`EYE_LOOK`) instead of leaving them with the skull."""
        from nfrtool.exchange.names import AU_NAMES

        d = self.to_user(self.vertices[None] + np.asarray(canonical, np.float64)) - self.user.vertices
        names = list(AU_NAMES if names is None else names)
        if not eyes:
            return d
        balls = self.eyeballs()
        if not balls:
            return d
        U = self.user.vertices
        X = apply_matrix(self.matrix, U)
        for name, (side, R) in eye_look_rotations().items():
            if name not in names:
                continue
            k = names.index(name)
            for s_, ids, c in balls:
                if s_ == side:
                    d[k, ids] = apply_matrix_inverse(self.matrix, (X[ids] - c) @ R.T + c) - U[ids]
        return d

    def to_canonical(self, frames_user: np.ndarray) -> np.ndarray:
        """User-topology frames (…, V, 3) -> canonical (…, V', 3)."""
        return apply_matrix(self.matrix, np.asarray(frames_user, np.float64)[..., self.kept, :])

    def to_user(self, canonical: np.ndarray) -> np.ndarray:
        """Canonical frames (…, V', 3) -> full user-topology frames (…, V, 3).

        Vertices not kept (parts standardization set aside: eyeballs, teeth, lashes…) follow
        the kept surface (:class:`FollowParams`):

        * a detached solid (a closed shell, or an open one whose smallest extent is at least
          ``FollowParams.solid_ratio`` of its largest: an eyeball cap) moves rigidly with the skull --
          the rigid motion of the most rigid share of the kept surface (least trimmed squares), so a
          blink, whose lids are the eyeball's nearest kept vertices, leaves the eyeball where it is --
          unless its nearest kept vertices (``FollowParams.ring_neighbours`` per point) move rigidly
          together in a way the skull does not explain: then it follows them (blended in between);
        * inside the mouth (placed by the landmarks) the solids are the teeth, gums and tongue: split at
          the widest gap between the teeth's heights (the occlusal gap; a part straddling it is split
          there vertex by vertex) into one upper body, which moves with the skull, and one lower body,
          which moves as one with its nearest skin where that moves rigidly (the jaw) and with the
          skull elsewhere -- not tooth by tooth;
        * another detached shell of 4+ vertices (eyelashes, a lacrimal strip) moves rigidly by
          the rotation + translation that best fits its vertices' nearest kept vertices;
        * other vertices (loose ones, the rims and insides of cut openings) take their nearest kept
          vertex's displacement; with ``FollowParams.spread_cut_insides`` the set-aside parts joined
          to the kept surface (a cut mouth's inside) take the harmonic interpolation of the kept
          surface's displacements instead (uniform graph Laplacian, the kept vertices as boundary).
        """
        c = np.asarray(canonical, np.float64)
        back = apply_matrix_inverse(self.matrix, c)
        out = np.broadcast_to(self.user.vertices, (*c.shape[:-2], *self.user.vertices.shape)).copy()
        out[..., self.kept, :] = back
        if len(self.kept) < self.user.n_vertices:
            rest_idx, near, _parts, _closed = self._nearest()
            U = self.user.vertices
            disp = back[..., near, :] - U[self.kept[near]]
            harmonic = self._harmonic() if FOLLOW.spread_cut_insides else None
            if harmonic is not None:  # the cut openings' insides: the rim's motion spread smoothly
                local, solve = harmonic
                disp[..., local, :] = solve(back - U[self.kept])
            out[..., rest_idx, :] = U[rest_idx] + disp
            skull = None
            for body in self._bodies():
                pts = U[rest_idx[body.part]]
                if body.kind == "strip":  # lashes, a lacrimal strip: the rigid motion of their nearest skin
                    out[..., rest_idx[body.part], :] = rigid_fit_batched(pts, pts + disp[..., body.part, :])
                    continue
                if skull is None:
                    skull = _skull_motion(U[self.kept], back, FOLLOW)
                if body.kind == "upper":  # upper teeth and gums: the skull
                    out[..., rest_idx[body.part], :] = apply_rigid(skull, pts)
                    continue
                out[..., rest_idx[body.part], :] = _solid_follow(pts, U[self.kept[body.ring]],
                                                                 back[..., body.ring, :], skull, FOLLOW)
            if harmonic is None and FOLLOW.mend_stretch > 0:
                out = self._mend_torn(out)
        return out

    def _mend_torn(self, frames: np.ndarray) -> np.ndarray:
        """Frames (…, V, 3) whose set-aside vertices joined to the kept surface (a cut opening's inside),
        where an edge of theirs stretched beyond ``FollowParams.mend_stretch`` x its rest length, take
        the harmonic interpolation of the motion around them instead (uniform graph Laplacian over those
        vertices and one ring more, everything else held): each copies its nearest kept vertex's motion,
        and two neighbours whose nearest kept vertices lie on the two lips tear apart when the jaw
        opens (Rocketbox: 0.4 mm apart, 0.1 and 2.1 cm of motion). Elsewhere unchanged."""
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        if self._inside_edges is None:
            n = self.user.n_vertices
            rest = self._nearest()[0]
            fu = np.asarray(self.user.faces, np.int64)
            e = np.unique(np.sort(np.concatenate([fu[:, [0, 1]], fu[:, [1, 2]], fu[:, [2, 0]]]), axis=1), axis=0)
            inside = np.zeros(n, bool)
            inside[rest] = True
            for b in self._bodies():  # bodies move as one; only the cut insides are mended
                inside[rest[b.part]] = False
            e = e[inside[e].any(axis=1)]
            A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                              shape=(n, n)).tocsr()
            rest_len = np.linalg.norm(self.user.vertices[e[:, 0]] - self.user.vertices[e[:, 1]], axis=1)
            self._inside_edges = (e, rest_len, inside, A)
        e, rest_len, inside, A = self._inside_edges
        if not len(e):
            return frames
        U = self.user.vertices
        out = np.array(frames, np.float64, copy=True)
        flat = out.reshape(-1, *out.shape[-2:])
        for X in flat:
            for _ in range(FOLLOW.mend_iters):
                torn = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1) > FOLLOW.mend_stretch * np.maximum(rest_len, 1e-12)
                if not torn.any():
                    break
                free = np.zeros(len(U), bool)
                free[e[torn].ravel()] = True
                free |= (A @ free.astype(np.float64)) > 0  # one ring more
                free &= inside
                f = np.flatnonzero(free)
                if not len(f):
                    break
                Af = A[f]
                deg = np.asarray(Af.sum(axis=1)).ravel()
                L = sp.diags(deg) - Af[:, f]
                D = X - U
                rhs = Af @ (D * ~free[:, None])  # the held neighbours' motion
                try:
                    X[f] = U[f] + spla.splu(L.tocsc()).solve(np.asarray(rhs))
                except RuntimeError:  # a free patch without a held neighbour: leave it
                    break
        return out

    def _bodies(self) -> list[_Body]:
        """The detached set-aside parts as bodies that move as one (see :meth:`to_user`): strips
        (lashes), the eyeballs (``eye_L``/``eye_R``: :func:`_eye_parts`, found first), other solids (teeth,
        closed shells), and -- where the landmarks place the mouth --
        the mouth interior's solids split at the teeth's occlusal gap into one ``upper`` body (moves with
        the skull) and one ``lower`` body (moves rigidly with the nearest skin where that moves rigidly:
        the jaw). Each body's ``ring``: the kept vertices nearest its points (indices into ``kept``)."""
        if self._body_list is None:
            from scipy.spatial import cKDTree

            rest, _near, parts, closed = self._nearest()
            U = self.user.vertices
            tree = cKDTree(U[self.kept])
            canon = apply_matrix(self.matrix, U[rest])
            bodies: list[_Body] = []
            solids = []
            for part, shut in zip(parts, closed):
                ext = np.ptp(U[rest[part]], axis=0)
                if shut or ext.min() >= FOLLOW.solid_ratio * max(ext.max(), 1e-300):
                    solids.append(part)
                else:
                    bodies.append(_Body(part, "strip", np.zeros(0, np.int64)))
            eyes = _eye_parts(canon, solids, EYE_LOOK)  # the eyeballs first: never teeth
            taken = {i for _side, idx in eyes for i in idx}
            for side, idx in eyes:
                for i in idx:
                    bodies.append(_Body(solids[i], "eye_L" if side > 0 else "eye_R",
                                        _ring(tree, U[rest[solids[i]]], len(self.kept))))
            solids = [p for i, p in enumerate(solids) if i not in taken]
            mouth = _mouth_of(self.report)
            groups = _mouth_groups(canon, solids, mouth, FOLLOW) if mouth is not None else None
            if groups is not None:
                solids = groups[2]
                chin = _chin_ring(apply_matrix(self.matrix, U[self.kept]), mouth, FOLLOW)
                for kind, part in (("upper", groups[0]), ("lower", groups[1])):
                    if len(part):
                        ring = chin if len(chin) >= 3 else _ring(tree, U[rest[part]], len(self.kept))
                        bodies.append(_Body(part, kind, ring))
            for part in solids:
                bodies.append(_Body(part, "solid", _ring(tree, U[rest[part]], len(self.kept))))
            self._body_list = bodies
        return self._body_list

    def _harmonic(self):
        """(positions in the set-aside list, solve(kept displacements (…, V', 3)) -> (…, A, 3)) for the
        set-aside vertices connected through faces to the kept surface, or None when there are none."""
        if self._spread is None:
            import scipy.sparse as sp
            import scipy.sparse.linalg as spla

            n = self.user.n_vertices
            rest = self._nearest()[0]
            fu = np.asarray(self.user.faces, np.int64)
            e = np.concatenate([fu[:, [0, 1]], fu[:, [1, 2]], fu[:, [2, 0]]])
            A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
            A = ((A + A.T) > 0).astype(np.float64)
            is_kept = np.zeros(n, bool)
            is_kept[self.kept] = True
            # the set-aside vertices reached from the kept surface through set-aside ones
            from scipy.sparse.csgraph import connected_components

            sub = A[rest][:, rest]
            _, lab = connected_components(sub, directed=False)
            touches = np.asarray(A[rest][:, self.kept].sum(axis=1)).ravel() > 0
            joined = np.isin(lab, np.unique(lab[touches]))
            if not joined.any():
                self._spread = (None,)
                return None
            inner = rest[joined]
            L = sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A
            lu = spla.splu(L[inner][:, inner].tocsc())
            B = -L[inner][:, self.kept]
            kept_pos = np.full(n, -1, np.int64)
            kept_pos[self.kept] = np.arange(len(self.kept))

            def solve(d_kept: np.ndarray) -> np.ndarray:
                d = np.asarray(d_kept, np.float64)
                flat = np.moveaxis(d, -2, 0).reshape(d.shape[-2], -1)  # (V', …*3)
                x = lu.solve(np.asarray(B @ flat))
                return np.moveaxis(x.reshape(len(inner), *d.shape[:-2], 3), 0, -2)

            self._spread = (np.flatnonzero(joined), solve)
        return None if self._spread[0] is None else self._spread

    def _nearest(self):
        if self._follow is None:
            from scipy.sparse.csgraph import connected_components
            from scipy.spatial import cKDTree

            n = self.user.n_vertices
            rest = np.setdiff1d(np.arange(n), self.kept)
            _, near = cKDTree(self.user.vertices[self.kept]).query(self.user.vertices[rest])
            # connected set-aside parts (edges of faces whose corners are all set aside)
            local = np.full(n, -1, np.int64)
            local[rest] = np.arange(len(rest))
            fu = np.asarray(self.user.faces, np.int64)
            inside = local[fu] >= 0
            f = local[fu[inside.all(axis=1)]]
            parts: list[np.ndarray] = []
            if len(f):
                import scipy.sparse as sp

                e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
                g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(rest), len(rest)))
                _, lab = connected_components(g, directed=False)
                # parts sharing a triangle with the kept surface (the rims of cut eye/mouth
                # openings) deform with it vertex by vertex; only detached shells move rigidly
                mixed = fu[inside.any(axis=1) & ~inside.all(axis=1)]
                attached = np.unique(lab[local[mixed[local[mixed] >= 0]]]) if len(mixed) else np.zeros(0, np.int64)
                order = np.argsort(lab, kind="stable")
                cuts = np.flatnonzero(np.diff(lab[order])) + 1
                parts = [p for p in np.split(order, cuts) if len(p) >= 4 and not np.isin(lab[p[0]], attached)]
            # closed shells (every edge shared by two of its triangles): solid bodies
            closed = []
            for p in parts:
                fp = f[np.isin(f, p).all(axis=1)]
                ep = np.sort(np.concatenate([fp[:, [0, 1]], fp[:, [1, 2]], fp[:, [2, 0]]]), axis=1)
                _, cnt = np.unique(ep, axis=0, return_counts=True)
                closed.append(bool(len(fp)) and bool(np.all(cnt == 2)))
            self._follow = (rest, near, parts, closed)
        return self._follow


@dataclass(frozen=True)
class FollowParams:
    """How closed set-aside shells (eyeballs, teeth) follow the kept surface.

    skull_fraction: share of the kept vertices whose best rigid fit is the skull's motion (least
    trimmed squares; the rest are the moving parts of the expression); skull_iters: its C-steps;
    skull_max_points: kept vertices used at most (evenly strided); local_threshold: a shell follows
    its nearest kept vertices' own rigid motion only when that fits them better than the skull's
    by more than this share of the skull's residual (fully at 100 %, linearly in between).
    """

    skull_fraction: float = 0.3
    skull_iters: int = 12
    skull_max_points: int = 20000
    local_threshold: float = 0.7
    #: off by default: on the Rocketbox head it halves the torn rim of an opening jaw (13 -> 2 edges over
    #: 3x), but on crosstopo's ICT targets the cut-away vertices land farther from the truth (mean 1.73 ->
    #: 1.96 mm, max 22.4 -> 7.0 mm) and, centred with them, the median error doubles (0.0044 -> 0.011 mm)
    spread_cut_insides: bool = False
    #: where the nearest-vertex copy tears a cut inside's edge beyond this factor of its rest length, those
    #: vertices take the harmonic motion of their surroundings (CanonicalFrame._mend_torn; 0 = off), at most
    #: mend_iters times per frame
    mend_stretch: float = 2.5
    mend_iters: int = 3
    #: a set-aside part's driving skin: this many nearest kept vertices per point (a rigid fit needs a patch)
    ring_neighbours: int = 4
    #: an open detached part whose smallest extent is at least this share of its largest is a solid
    #: (an eyeball cap, a tooth): it moves as a body, not with its nearest skin (lashes are strips)
    solid_ratio: float = 0.3
    #: the mouth interior, in mouth widths from the landmark mouth centre: |x|, |y|, and how far in
    #: front of it (z) a part's centre may be
    mouth_box: tuple = (0.9, 0.9, 0.3)
    #: the chin skin that carries the lower teeth, in mouth widths from the mouth centre: |x|, y below
    #: (from, to), and how far behind the centre (z)
    chin_box: tuple = (0.45, (0.3, 1.0), 0.3)
    #: a mouth part at least this many mouth widths across (gums, a mouth bag; not a tooth) that
    #: straddles the occlusal gap is split there vertex by vertex
    span_split: float = 0.5


FOLLOW = FollowParams()


@dataclass(frozen=True)
class EyeLookParams:
    """How exported eyeLook* shapes turn the eyeballs (:meth:`CanonicalFrame.shape_deltas`), degrees at
    weight 1. The median over the rigs that turn them: ICT FaceKit (down 25, in 7, out 6.5, up 11), the
    Rocketbox avatar (10, 19, 22, 8) and the sloth (43, 38, 45, 47), each eyeball rigidly about its centre.
    Eyeballs (:meth:`CanonicalFrame.eyeballs`): set-aside solids above ``above_cm`` (canonical y: the ICT
    template's nose tip is at about -0.5, its eyes at +3), ``lateral_cm`` (min, max) from the midline;
    their parts within ``reach`` times the largest one's radius; a pair whose sizes (vertices) differ by at
    most ``pair_ratio``."""

    down: float = 25.0
    inward: float = 19.0
    outward: float = 22.0
    up: float = 11.0
    above_cm: float = -0.5
    lateral_cm: tuple = (1.0, 7.0)
    reach: float = 1.2
    pair_ratio: float = 2.0


EYE_LOOK = EyeLookParams()


def _eye_parts(canon: np.ndarray, solids: list, params: EyeLookParams) -> list[tuple[int, list[int]]]:
    """[(side +1 left / -1 right, indices into ``solids``)] of the eyeballs among the set-aside solids
    (canonical points ``canon``): on each side of the midline, the largest solid above ``params.above_cm``
    within ``params.lateral_cm``, with the solids whose centroids lie within ``params.reach`` times its
    radius (iris, cornea); a pair whose sizes differ by at most ``params.pair_ratio``, else none."""
    out = []
    for side in (1, -1):
        cand = [i for i, p in enumerate(solids) if canon[p, 1].mean() > params.above_cm
                and params.lateral_cm[0] < side * canon[p, 0].mean() < params.lateral_cm[1]]
        if not cand:
            return []
        big = max(cand, key=lambda i: len(solids[i]))
        c = _sphere_centre(canon[solids[big]])
        r = float(np.linalg.norm(canon[solids[big]] - c, axis=1).max())
        out.append((side, [i for i in cand if np.linalg.norm(canon[solids[i]].mean(0) - c) <= params.reach * r],
                    len(solids[big])))
    if max(out[0][2], out[1][2]) > params.pair_ratio * min(out[0][2], out[1][2]):
        return []
    return [o[:2] for o in out]


def _sphere_centre(P: np.ndarray) -> np.ndarray:
    """Least-squares sphere centre (3,) of points P (N, 3): |p|^2 = 2 c.p + k."""
    A = np.hstack([2 * P, np.ones((len(P), 1))])
    sol, *_ = np.linalg.lstsq(A, (P ** 2).sum(1), rcond=None)
    return sol[:3]


def _rot(axis: int, deg: float) -> np.ndarray:
    """(3, 3) rotation by ``deg`` about canonical axis 0 (x) or 1 (y)."""
    a = np.radians(deg)
    c, s_ = np.cos(a), np.sin(a)
    if axis == 0:
        return np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
    return np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])


def eye_look_rotations(params: EyeLookParams = EYE_LOOK) -> dict[str, tuple[int, np.ndarray]]:
    """{ICT eyeLook slot name: (side +1 left / -1 right, (3, 3) canonical rotation)}: up turns the front
    (+z) towards +y, out towards the eye's own side (+x is the subject's left)."""
    out = {}
    for side, sfx in ((1, "_L"), (-1, "_R")):
        out["eyeLookUp" + sfx] = (side, _rot(0, -params.up))
        out["eyeLookDown" + sfx] = (side, _rot(0, params.down))
        out["eyeLookOut" + sfx] = (side, _rot(1, side * params.outward))
        out["eyeLookIn" + sfx] = (side, _rot(1, -side * params.inward))
    return out


def _skull_motion(rest: np.ndarray, moved: np.ndarray, params: FollowParams = FOLLOW):
    """The rigid motion of the most rigid ``skull_fraction`` of the surface rest (V, 3) -> moved
    (…, V, 3) (least trimmed squares by C-steps): what an expression leaves still (forehead, nose
    bridge, skull) tells where the head went."""
    if len(rest) > params.skull_max_points:
        idx = np.linspace(0, len(rest) - 1, params.skull_max_points).astype(np.int64)
        rest, moved = rest[idx], moved[..., idx, :]
    w = np.ones(moved.shape[:-1])
    for _ in range(params.skull_iters):
        motion = weighted_rigid(rest, moved, w)
        r = np.linalg.norm(apply_rigid(motion, rest) - moved, axis=-1)
        w = (r <= np.quantile(r, params.skull_fraction, axis=-1, keepdims=True)).astype(np.float64)
    return weighted_rigid(rest, moved, w)


def _solid_follow(points: np.ndarray, ring_rest: np.ndarray, ring_moved: np.ndarray, skull,
                  params: FollowParams = FOLLOW) -> np.ndarray:
    """A closed shell's points (P, 3) moved with the skull, or with its nearest kept vertices
    ring_rest (Q, 3) -> ring_moved (…, Q, 3) where those move rigidly on their own (see
    :class:`FollowParams`): (…, P, 3)."""
    local = weighted_rigid(ring_rest, ring_moved, np.ones(ring_moved.shape[:-1]))

    def rms(motion):
        return np.sqrt(np.mean(np.sum((apply_rigid(motion, ring_rest) - ring_moved) ** 2, axis=-1), axis=-1))

    gain = 1.0 - rms(local) / np.maximum(rms(skull), 1e-300)
    a = np.clip((gain - params.local_threshold) / (1.0 - params.local_threshold), 0.0, 1.0)[..., None, None]
    return a * apply_rigid(local, points) + (1.0 - a) * apply_rigid(skull, points)


@dataclass
class _Body:
    """A set-aside part that moves as one: ``part`` (indices into the set-aside list), ``kind`` (strip,
    solid, upper, lower), ``ring`` (the kept vertices, as indices into ``kept``, that drive it)."""

    part: np.ndarray
    kind: str
    ring: np.ndarray


def _ring(tree, points: np.ndarray, n_kept: int) -> np.ndarray:
    """The kept vertices nearest ``points`` (P, 3): the union of each point's ``ring_neighbours``."""
    k = min(FOLLOW.ring_neighbours, n_kept)
    _, idx = tree.query(points, k=k)
    return np.unique(np.asarray(idx).reshape(-1))


def _mouth_of(report: dict) -> tuple[np.ndarray, float] | None:
    """(mouth centre (3,), mouth width) in the canonical frame from the report's landmarks (Multi-PIE
    48..67), or None without them."""
    from nfrtool.standardize.facefind import trusted_landmarks

    L = trusted_landmarks(report.get("landmarks"))
    if L is None:
        return None
    P = L[48:60:3]  # corners, midlines
    if not np.isfinite(P[[0, 2]]).all():
        return None
    return np.nanmean(P, axis=0), float(np.linalg.norm(P[2] - P[0]))


def _chin_ring(kept_canon: np.ndarray, mouth, params: FollowParams) -> np.ndarray:
    """The kept vertices (indices into ``kept``) of the chin below the mouth ``(centre, width)``
    (canonical): the skin that moves with the jaw, which drives the lower teeth."""
    centre, width = mouth
    d = (kept_canon - centre) / np.maximum(width, 1e-9)
    x, y, z = params.chin_box
    return np.flatnonzero((np.abs(d[:, 0]) <= x) & (d[:, 1] <= -y[0]) & (d[:, 1] >= -y[1]) & (d[:, 2] >= -z))


def _mouth_groups(canon: np.ndarray, solids: list, mouth, params: FollowParams):
    """(upper, lower, other solids) of the solids (index arrays into the set-aside list, canonical
    points ``canon``) inside the mouth box around ``mouth`` = (centre, width): split at the widest gap
    between the parts' centre heights (each part whole by its centre, vertex by vertex for a part
    spanning the mouth -- gums, a mouth bag -- whose middle half straddles the gap); None when fewer than two parts are inside."""
    centre, width = mouth
    inside, others = [], []
    for part in solids:
        c = canon[part].mean(axis=0)
        d = np.abs(c - centre) / np.maximum(width, 1e-9)
        (inside if d[0] <= params.mouth_box[0] and d[1] <= params.mouth_box[1] and
         c[2] <= centre[2] + params.mouth_box[2] * width else others).append(part)
    if len(inside) < 2:
        return None
    ys = np.sort([canon[p, 1].mean() for p in inside])
    gap = int(np.argmax(np.diff(ys)))
    split = 0.5 * (ys[gap] + ys[gap + 1])
    upper, lower = [], []
    for part in inside:  # whole by its centre; a part reaching well across the gap (gums) vertex by vertex
        y = canon[part, 1]
        lo_q, hi_q = np.quantile(y, [0.25, 0.75])
        if lo_q < split < hi_q and np.ptp(canon[part, 0]) >= params.span_split * width:
            upper.append(part[y >= split])
            lower.append(part[y < split])
        else:
            (upper if y.mean() >= split else lower).append(part)
    return np.concatenate(upper), np.concatenate(lower), others


def prepare(mesh: Mesh, standardize: bool = True, units: str = "auto", facekit: FaceKit | str | Path | None = None, *,
            front: str | None = None, up: str | None = None, pose: Pose | None = None,
            split_lips: bool = False) -> CanonicalFrame:
    """Move a user mesh into the canonical frame (see module docstring). ``front``/``up`` (or one
    ``pose``): the face's axes in the mesh ('+z', '-y', ...) when standardization should not search for them.

    ``split_lips`` (a head about to be rigged): when its surface has no mouth opening (sealed lips),
    it is split along the landmarks' lip line (:func:`nfrtool.standardize.lips.split_sealed_lips`) and
    the split mesh, with its new vertices after the input's, is standardized instead: the frame's
    ``user`` is then that mesh, and its report says ``lips_split``."""
    tp = _prepare(mesh, standardize, units, facekit, front=front, up=up, pose=pose)
    if not (split_lips and tp.report.get("standardized")):
        return tp
    if (tp.report.get("openings") or {}).get("mouth") != "cut" or tp.landmarks() is None:
        return tp  # an opening of its own (or none to be found): nothing to split
    from nfrtool.standardize.lips import split_sealed_lips

    split, how = split_sealed_lips(mesh, tp.matrix, tp.landmarks())
    if split is None:
        from nfrtool.core.progress import warn

        warn(f"{mesh.path or 'mesh'}: the mouth has no opening and was not split ({how['reason']}): "
             "jawOpen will stretch the lips")
        tp.report["lips_split"] = how
        return tp
    info(f"{Path(mesh.path).name if mesh.path else 'mesh'}: sealed lips split along the landmarks' lip line "
         f"({how['path_edges']} edges, {how['added_vertices']} vertices added after the input's)")
    tp2 = _prepare(split, standardize, units, facekit, front=front, up=up, pose=pose)
    tp2.report["lips_split"] = {k: v for k, v in how.items() if k != "duplicated"} | {
        "duplicated_vertices": how["duplicated"]}
    return tp2


def _prepare(mesh: Mesh, standardize: bool, units: str, facekit, *, front: str | None, up: str | None,
             pose: Pose | None) -> CanonicalFrame:
    """:func:`prepare` without the lip split."""
    check_surface(mesh)
    if not standardize:
        k, unit = units_scale(units, mesh.vertices)
        M = similarity_matrix(k, np.eye(3), -k * mesh.vertices.mean(axis=0))
        v = apply_matrix(M, mesh.vertices)
        check_face_size(v, unit, mesh.path)
        return CanonicalFrame(mesh, v, mesh.faces, np.arange(mesh.n_vertices), M, {"units": unit, "standardized": False})
    from nfrtool.standardize.template import ict_template

    tpl = ict_template(facekit)
    from nfrtool.standardize.cached import standardize_cached

    std, rep = standardize_cached(mesh, template=tpl, units=units, pose=Pose.of(pose, front=front, up=up),
                                  quiet=True)  # standardize_mesh, never redone; warnings below
    info(f"{Path(mesh.path).name if mesh.path else 'mesh'}: standardized (units {rep.units}"
         f"{' guessed' if units == 'auto' else ''}, {len(rep.kept_vertices)}/{mesh.n_vertices} vertices kept)")
    if rep.warnings:
        from nfrtool.core.progress import warn

        for w in rep.warnings:
            warn(f"{mesh.path or 'mesh'}: standardization: {w}")
    return CanonicalFrame(mesh, std.vertices, std.faces, np.asarray(rep.kept_vertices, np.int64), rep.M,
                    {"standardized": True, **rep.as_dict()})


def prepare_sequence(first: Mesh, frames: np.ndarray, standardize: bool, units: str,
                     facekit, *, front: str | None = None, up: str | None = None,
                     pose: Pose | None = None) -> tuple[CanonicalFrame, np.ndarray]:
    """The same transform and cut for every frame: computed on the first frame."""
    p = prepare(first, standardize, units, facekit, front=front, up=up, pose=pose)
    return p, p.to_canonical(frames)




#: the old name of :class:`CanonicalFrame`
Prepared = CanonicalFrame
