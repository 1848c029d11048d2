"""Remeshing on arrays: decimation that keeps vertex ids, flip repair and sliver improvement.

Used to build the ICT ``low`` template (:mod:`nfrtool.ict`) but free of any rig: every function
takes vertices (V, 3) float and faces (F, 3) int and returns new faces over the same vertices
(``decimate_keep_ids`` returns which of the input vertices survive).
"""
from __future__ import annotations

import numpy as np

from nfrtool.core.errors import NfrError
from nfrtool.geometry.mesh import boundary_loops, face_cross


def decimate_keep_ids(points: np.ndarray, tris: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """fast-simplification on (points, tris); returns (kept original vertex ids, faces in kept order)."""
    import fast_simplification

    try:
        pts, faces, collapses = fast_simplification.simplify(
            points, tris, target_count=target_faces, return_collapses=True, preserve_border=True)
    except TypeError:  # fast-simplification < 0.2 has no preserve_border
        pts, faces, collapses = fast_simplification.simplify(
            points, tris, target_count=target_faces, return_collapses=True)
    removed = np.unique(np.asarray(collapses)[:, 1]) if len(collapses) else np.zeros(0, np.int64)
    kept = np.setdiff1d(np.arange(len(points)), removed)
    if len(kept) == len(pts) + 1:
        # now and then a survivor loses all its faces and is dropped from the output unrecorded; the
        # output keeps the survivors' order, so find the one dropped by aligning the (slightly moved)
        # output positions with the survivors before and after each candidate gap
        pts = np.asarray(pts, np.float64)
        d0 = np.linalg.norm(pts - points[kept[:-1]], axis=1)
        d1 = np.linalg.norm(pts - points[kept[1:]], axis=1)
        cost = np.concatenate([[0.0], np.cumsum(d0)]) + np.concatenate([np.cumsum(d1[::-1])[::-1], [0.0]])
        kept = np.delete(kept, int(np.argmin(cost)))
    if len(kept) != len(pts):
        raise NfrError(f"decimation bookkeeping failed ({len(kept)} surviving vertices, {len(pts)} output)")
    return np.asarray(kept, np.int64), np.asarray(faces, np.int64)


def decimate_survivors(points: np.ndarray, tris: np.ndarray, target_faces: int) -> np.ndarray:
    """fast-simplification's decimation of (points, tris) to about ``target_faces`` triangles, in one pass,
    as faces over the surviving input vertices (F', 3) int64 (their original positions and ids: every
    collapse's removed vertex follows its chain of collapses to the survivor it ended in; faces that
    collapse are dropped). A proxy for work that needs the shape, not every triangle."""
    import fast_simplification

    n = len(points)
    _, _, collapses = fast_simplification.simplify(np.asarray(points, np.float32), np.asarray(tris, np.int32),
                                                   target_count=int(target_faces), return_collapses=True)
    root = np.arange(n, dtype=np.int64)
    c = np.asarray(collapses, np.int64).reshape(-1, 2)
    if len(c):
        root[c[:, 1]] = c[:, 0]
        while True:  # pointer jumping: log(chain length) rounds
            nxt = root[root]
            if np.array_equal(nxt, root):
                break
            root = nxt
    f = root[np.asarray(tris, np.int64)]
    return f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]


def normal_agreement(v: np.ndarray, f: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Cosine between each face's normal and the summed reference normals of its corners (-1 if degenerate)."""
    n = face_cross(v, f)
    r = ref[f].sum(axis=1)
    den = np.linalg.norm(n, axis=1) * np.linalg.norm(r, axis=1)
    scale = float(np.ptp(v, axis=0).max()) or 1.0
    ok = np.linalg.norm(n, axis=1) > 1e-10 * scale * scale
    return np.where(ok, np.einsum("ij,ij->i", n, r) / np.maximum(den, 1e-300), -1.0)


def _edge_map(f: np.ndarray) -> dict[tuple[int, int], int]:
    return {(int(t[k]), int(t[(k + 1) % 3])): i for i, t in enumerate(f) for k in range(3)}


def repair_flips(v: np.ndarray, f: np.ndarray, ref: np.ndarray, max_iter: int = 30) -> np.ndarray:
    """Fix faces that are flipped/degenerate at the surviving vertices' positions.

    Edge flips that raise the worse normal agreement of the two faces come first; a face no
    flip fixes gets one of its interior vertices collapsed onto a neighbour (the vertex set
    stays a subset; boundary vertices are never moved). Unreferenced vertices are left for
    the caller to drop.
    """
    f = f.copy()
    boundary = set(int(x) for loop in boundary_loops(f) for x in loop)
    for _ in range(max_iter):
        q = normal_agreement(v, f, ref)
        bad = np.nonzero(q <= 0)[0]
        if len(bad) == 0:
            break
        def score(ti, tj, nf, q=q):
            nq = float(normal_agreement(v, nf, ref).min())
            return nq if nq > min(q[ti], q[tj]) else None

        if _flip_pass(f, bad[np.argsort(q[bad], kind="stable")], score):
            continue
        # no flip helps: collapse an interior vertex of the worst face onto a neighbour
        ti = int(bad[np.argmin(q[bad])])
        best = None
        for a in (int(x) for x in f[ti]):
            if a in boundary:
                continue
            ring = np.nonzero(np.any(f == a, axis=1))[0]
            nbrs = set(int(x) for x in f[ring].reshape(-1)) - {a}
            for b in sorted(nbrs):
                shared = [r for r in ring if b in f[r]]
                nb_b = set(int(x) for x in f[np.any(f == b, axis=1)].reshape(-1)) - {b}
                if len(shared) != 2 or len(nbrs & nb_b) != 2:  # link condition (manifold collapse)
                    continue
                keep = np.array([r for r in ring if r not in shared])
                nf = f[keep].copy()
                nf[nf == a] = b
                nq = float(normal_agreement(v, nf, ref).min()) if len(nf) else 1.0
                if best is None or nq > best[0]:
                    best = (nq, a, b, shared)
        if best is None or best[0] <= 0:
            break
        _, a, b, shared = best
        f[f == a] = b
        f = np.delete(f, shared, axis=0)
    return f


def _flip_pass(f: np.ndarray, order: np.ndarray, score) -> int:
    """One pass of edge flips over faces ``order`` (worst first), in place on ``f`` (F, 3).

    For each face not yet touched, every edge shared with an untouched neighbour ``tj`` is a
    candidate flip giving faces ``nf`` (2, 3); ``score(ti, tj, nf)`` returns a value to maximise,
    or None when the flip is not allowed. The best allowed flip is applied. Returns the count.
    """
    emap = _edge_map(f)
    touched: set[int] = set()
    changed = 0
    for ti in order:
        if ti in touched:
            continue
        t = [int(x) for x in f[ti]]
        best = None
        for k in range(3):
            a, b, c = t[k], t[(k + 1) % 3], t[(k + 2) % 3]
            tj = emap.get((b, a))
            if tj is None or tj in touched:
                continue
            d = next(int(x) for x in f[tj] if x != a and x != b)
            if d == c or (c, d) in emap or (d, c) in emap:
                continue
            nf = np.array([[a, d, c], [d, b, c]])
            val = score(ti, tj, nf)
            if val is not None and (best is None or val > best[0]):
                best = (val, tj, nf)
        if best is not None:
            _, tj, nf = best
            f[ti], f[tj] = nf
            touched.update((ti, tj))
            changed += 1
    return changed


def _min_angles(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Smallest corner angle (radians) of each face."""
    out = np.full(len(f), np.pi)
    for k in range(3):
        u = v[f[:, (k + 1) % 3]] - v[f[:, k]]
        w = v[f[:, (k + 2) % 3]] - v[f[:, k]]
        den = np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1)
        c = np.einsum("ij,ij->i", u, w) / np.maximum(den, 1e-300)
        out = np.minimum(out, np.arccos(np.clip(c, -1.0, 1.0)))
    return out


def improve_slivers(v: np.ndarray, f: np.ndarray, ref: np.ndarray, min_angle_deg: float = 12.0,
                     max_dihedral_deg: float = 15.0, max_iter: int = 10) -> np.ndarray:
    """Flip edges of sliver faces where that raises the pair's smallest angle, the two faces are
    nearly coplanar (so the surface barely changes) and no face gets flipped."""
    f = f.copy()
    lim = np.radians(min_angle_deg)
    cos_dih = np.cos(np.radians(max_dihedral_deg))
    for _ in range(max_iter):
        ang = _min_angles(v, f)
        bad = np.nonzero(ang < lim)[0]
        if len(bad) == 0:
            break
        n = face_cross(v, f)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

        def score(ti, tj, nf, n=n, ang=ang):
            if float(n[ti] @ n[tj]) < cos_dih or normal_agreement(v, nf, ref).min() <= 0.2:
                return None
            na = float(_min_angles(v, nf).min())
            return na if na > min(ang[ti], ang[tj]) + 1e-9 else None

        if not _flip_pass(f, bad[np.argsort(ang[bad], kind="stable")], score):
            break
    return f
