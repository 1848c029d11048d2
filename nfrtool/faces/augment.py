"""Training-data augmentation (NFR paper, "Data Augmentation and Standardization").

(i) random shift off centre and independent x/y/z scale, and front-facial masks that
remove parts of the face (keep a random ellipse or box in front view, cut the neck or
the back of the head); (ii) random holes (faces within Euclidean balls around random
vertices). Everything is decided on the first shape (the neutral) and applied identically
to every shape given (same faces removed, same affine), so per-triangle Jacobians between
the augmented neutral and expression still match. Deterministic under a seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from nfrtool.core.errors import MeshError
from nfrtool.geometry.mesh import connected_components, edges_with_counts, face_areas, face_centroids

MASKS = ("none", "ellipse", "box", "cut_back", "cut_neck")


@dataclass
class Augmentation:
    """Augmented shapes sharing ``faces``.

    shapes (S, V', 3); faces (F', 3) into them; kept_vertices (V',) and kept_faces (F',)
    index the input; ``params`` (JSON-able) says what was drawn.
    """

    shapes: np.ndarray
    faces: np.ndarray
    kept_vertices: np.ndarray
    kept_faces: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def vertices(self) -> np.ndarray:
        """The first (neutral) shape."""
        return self.shapes[0]


class Augmenter:
    """``Augmenter(seed)(shapes, faces)`` -> :class:`Augmentation`.

    shapes: (V,3), a sequence of (V,3) or (S,V,3) in the canonical frame (cm, centred,
    +z front, +y up). ``index`` makes a draw reproducible independently of call order.
    """

    def __init__(self, seed: int = 0, shift: float = 2.0, scale: tuple[float, float] = (0.85, 1.15),
                 mask_prob: float = 0.6, holes: tuple[int, int] = (0, 4), hole_radius: tuple[float, float] = (0.4, 1.5),
                 min_keep: float = 0.3):
        self.seed = int(seed)
        self.shift, self.scale = float(shift), tuple(scale)
        self.mask_prob, self.holes, self.hole_radius = float(mask_prob), tuple(holes), tuple(hole_radius)
        self.min_keep = float(min_keep)
        self._rng = np.random.default_rng(self.seed)

    def __call__(self, shapes, faces: np.ndarray, index: int | None = None) -> Augmentation:
        S = np.asarray(shapes, np.float64)
        if S.ndim == 2:
            S = S[None]
        if S.ndim != 3 or S.shape[2] != 3:
            raise MeshError(f"shapes must be (V,3) or (S,V,3), got {S.shape}")
        f = np.asarray(faces, np.int64)
        rng = self._rng if index is None else np.random.default_rng((self.seed, int(index)))
        x = S[0]
        cen = face_centroids(x, f)
        lo, hi = x[np.unique(f)].min(0), x[np.unique(f)].max(0)
        ext = hi - lo
        keep = np.ones(len(f), bool)
        params: dict = {"mask": "none"}
        if rng.random() < self.mask_prob:
            kind = MASKS[1 + int(rng.integers(len(MASKS) - 1))]
            params["mask"] = kind
            c = (lo + hi) / 2
            if kind == "ellipse":
                ctr = c[:2] + rng.uniform(-0.1, 0.1, 2) * ext[:2]
                rad = rng.uniform(0.3, 0.55, 2) * ext[:2]
                keep = np.sum(((cen[:, :2] - ctr) / rad) ** 2, axis=1) <= 1.0
                params.update(center=ctr.tolist(), radii=rad.tolist())
            elif kind == "box":
                ctr = c[:2] + rng.uniform(-0.1, 0.1, 2) * ext[:2]
                half = rng.uniform(0.25, 0.5, 2) * ext[:2]
                keep = np.all(np.abs(cen[:, :2] - ctr) <= half, axis=1)
                params.update(center=ctr.tolist(), half=half.tolist())
            elif kind == "cut_back":
                zc = lo[2] + rng.uniform(0.2, 0.6) * ext[2]
                keep = cen[:, 2] >= zc
                params.update(z=float(zc))
            else:
                yc = lo[1] + rng.uniform(0.1, 0.35) * ext[1]
                keep = cen[:, 1] >= yc
                params.update(y=float(yc))
        nh = int(rng.integers(self.holes[0], self.holes[1] + 1))
        centres, radii = [], []
        cand = np.unique(f[keep]) if keep.any() else np.unique(f)
        for _ in range(nh):
            v = int(cand[rng.integers(len(cand))])
            r = float(rng.uniform(*self.hole_radius))
            keep &= np.linalg.norm(cen - x[v], axis=1) > r
            centres.append(v)
            radii.append(r)
        params.update(holes=centres, hole_radii=radii)
        # only the largest remaining piece (no floating islands)
        keep = _largest_component(x, f, keep)
        a = face_areas(x, f)
        if a[keep].sum() < self.min_keep * a.sum():  # too little left: drop the mask, keep holes
            keep = np.ones(len(f), bool)
            for v, r in zip(centres, radii):
                keep &= np.linalg.norm(cen - x[v], axis=1) > r
            keep = _largest_component(x, f, keep)
            params["mask"] = "none (too small)"
        scale = rng.uniform(*self.scale, size=3)
        shift = rng.uniform(-self.shift, self.shift, size=3)
        params.update(scale=scale.tolist(), shift=shift.tolist())
        kf = np.flatnonzero(keep)
        fk = f[kf]
        kv = np.unique(fk)
        remap = np.full(S.shape[1], -1, np.int64)
        remap[kv] = np.arange(len(kv))
        centre = x[kv].mean(axis=0)
        out = (S[:, kv] - centre) * scale + centre + shift
        return Augmentation(out, remap[fk], kv, kf, params)

    def pair(self, neutral: np.ndarray, expression: np.ndarray, faces: np.ndarray, index: int | None = None):
        """Augment a (neutral, expression) pair consistently -> (neutral', expression', Augmentation)."""
        aug = self(np.stack([neutral, expression]), faces, index=index)
        return aug.shapes[0], aug.shapes[1], aug


def _largest_component(x: np.ndarray, f: np.ndarray, keep: np.ndarray) -> np.ndarray:
    if not keep.any():
        return keep
    sub = f[keep]
    n, lab = connected_components(sub, len(x))
    if n <= 1:
        return keep
    area = np.bincount(lab[sub[:, 0]], weights=face_areas(x, sub), minlength=n)
    out = keep.copy()
    out[np.flatnonzero(keep)] = lab[sub[:, 0]] == int(np.argmax(area))
    return out


@dataclass
class Retriangulation:
    """The same surfaces on another triangulation.

    shapes (S, V', 3); faces (F', 3) into them; ``weights`` (V', V) sparse: each new vertex as a
    fixed (barycentric) combination of input vertices, so ``weights @ x`` carries any per-vertex
    quantity of the input (positions of any shape, template points) onto the new vertices.
    """

    shapes: np.ndarray
    faces: np.ndarray
    weights: sp.csr_matrix
    params: dict = field(default_factory=dict)


def midpoint_subdivision(n_vertices: int, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Linear 1-to-4 subdivision: ((V + E, V) sparse vertex map, (4F, 3) faces). The surface is unchanged."""
    f = np.asarray(faces, np.int64)
    edges, _ = edges_with_counts(f)  # (E, 2) sorted pairs
    E = len(edges)
    key = edges[:, 0] * n_vertices + edges[:, 1]
    order = np.argsort(key)
    skey = key[order]

    def mid(a, b):
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return n_vertices + order[np.searchsorted(skey, lo * n_vertices + hi)]

    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
    sub = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                          np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    rows = np.concatenate([np.arange(n_vertices), np.repeat(n_vertices + np.arange(E), 2)])
    cols = np.concatenate([np.arange(n_vertices), edges.reshape(-1)])
    vals = np.concatenate([np.ones(n_vertices), np.full(2 * E, 0.5)])
    W = sp.csr_matrix((vals, (rows, cols)), shape=(n_vertices + E, n_vertices))
    return W, sub


def retriangulate(shapes, faces: np.ndarray, ratio: float = 1.5, min_angle_deg: float = 12.0) -> Retriangulation:
    """A new triangulation of the first shape's surface with about ``ratio`` x its faces
    (0 < ratio < 4): linear 1-to-4 subdivision (exact surface), then quadric decimation that keeps
    vertex ids, so every new vertex is an input vertex or an edge midpoint and all shapes follow
    exactly. Boundaries (holes, eye and mouth openings) are kept; flipped faces are repaired and
    slivers below ``min_angle_deg`` improved by edge flips (:mod:`nfrtool.remesh`). Deterministic.
    """
    from nfrtool.geometry.mesh import vertex_normals
    from nfrtool.geometry.remesh import decimate_keep_ids, improve_slivers, repair_flips

    S = np.asarray(shapes, np.float64)
    if S.ndim == 2:
        S = S[None]
    if S.ndim != 3 or S.shape[2] != 3:
        raise MeshError(f"shapes must be (V,3) or (S,V,3), got {S.shape}")
    if not 0.0 < ratio < 4.0:
        raise MeshError(f"retriangulation ratio must be in (0, 4), got {ratio}")
    f = np.asarray(faces, np.int64)
    W, sub = midpoint_subdivision(S.shape[1], f)
    pts = np.asarray(W @ S[0])
    kept, nf = decimate_keep_ids(pts, sub, max(4, int(round(ratio * len(f)))))
    v, ref = pts[kept], vertex_normals(pts, sub)[kept]
    nf = improve_slivers(v, repair_flips(v, nf, ref), ref, min_angle_deg=min_angle_deg)
    used = np.unique(nf)  # drop vertices no face references any more
    remap = np.full(len(kept), -1, np.int64)
    remap[used] = np.arange(len(used))
    nf, kept = remap[nf], kept[used]
    Wk = W[kept].tocsr()
    out = np.stack([np.asarray(Wk @ s) for s in S])
    return Retriangulation(out, nf, Wk, {"ratio": float(ratio), "faces": int(len(nf)), "vertices": int(len(kept))})


def augment_many(shapes, faces, n: int, seed: int = 0, **kw) -> list[Augmentation]:
    """``n`` reproducible augmentations (draw ``i`` depends only on ``seed`` and ``i``)."""
    aug = Augmenter(seed, **kw)
    return [aug(shapes, faces, index=i) for i in range(n)]
