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

from .io import Mesh, check_face_size, check_surface, units_scale
from .progress import info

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

    def to_canonical(self, frames_user: np.ndarray) -> np.ndarray:
        """User-topology frames (…, V, 3) -> canonical (…, V', 3)."""
        v = np.asarray(frames_user, np.float64)[..., self.kept, :]
        return v @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def to_user(self, canonical: np.ndarray) -> np.ndarray:
        """Canonical frames (…, V', 3) -> full user-topology frames (…, V, 3).

        Vertices not kept (parts standardization set aside: eyeballs, teeth, lashes…) follow
        the kept surface: each detached set-aside shell of 4+ vertices moves *rigidly*, by
        the rotation + translation that best fits the displacements of its vertices' nearest
        kept vertices (so an eyeball turns and shifts with the lids but is never crushed);
        other vertices (loose ones, the rims of cut openings) take their nearest kept vertex's
        displacement.
        """
        c = np.asarray(canonical, np.float64)
        A = self.matrix[:3, :3]
        back = (c - self.matrix[:3, 3]) @ np.linalg.inv(A).T
        out = np.broadcast_to(self.user.vertices, (*c.shape[:-2], *self.user.vertices.shape)).copy()
        out[..., self.kept, :] = back
        if len(self.kept) < self.user.n_vertices:
            rest_idx, near, parts = self._nearest()
            disp = back[..., near, :] - self.user.vertices[self.kept[near]]
            out[..., rest_idx, :] = self.user.vertices[rest_idx] + disp
            for part in parts:  # indices into rest_idx
                out[..., rest_idx[part], :] = _rigid_follow(self.user.vertices[rest_idx[part]], disp[..., part, :])
        return out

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
            self._follow = (rest, near, parts)
        return self._follow


def _rigid_follow(rest: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """Rest points (P, 3) moved by the rigid motion closest to displacements (…, P, 3) (Kabsch)."""
    target = rest + disp
    c0 = rest.mean(axis=0)
    c1 = target.mean(axis=-2, keepdims=True)
    H = np.einsum("pi,...pj->...ij", rest - c0, target - c1)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("...ij,...jk->...ik", U, Vt)))
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = d
    R = np.einsum("...ji,...jk,...kl->...il", Vt, D, np.swapaxes(U, -1, -2))  # (…, 3, 3)
    return np.einsum("...ij,pj->...pi", R, rest - c0) + c1


def prepare(mesh: Mesh, standardize: bool = True, units: str = "auto", facekit: str | Path | None = None, *,
            front: str | None = None, up: str | None = None) -> CanonicalFrame:
    """Move a user mesh into the canonical frame (see module docstring). ``front``/``up``: the face's
    axes in the mesh ('+z', '-y', ...) when standardization should not search for them."""
    check_surface(mesh)
    if not standardize:
        k, unit = units_scale(units, mesh.vertices)
        M = np.eye(4)
        M[:3, :3] *= k
        M[:3, 3] = -k * mesh.vertices.mean(axis=0)
        v = mesh.vertices @ M[:3, :3].T + M[:3, 3]
        check_face_size(v, unit, mesh.path)
        return CanonicalFrame(mesh, v, mesh.faces, np.arange(mesh.n_vertices), M, {"units": unit, "standardized": False})
    from .standardize import ict_template

    tpl = ict_template(facekit)
    from .fitcache import standardize_cached

    std, rep = standardize_cached(mesh, template=tpl, units=units, front=front, up=up,
                                  quiet=True)  # standardize_mesh, never redone; warnings below
    info(f"{Path(mesh.path).name if mesh.path else 'mesh'}: standardized (units {rep.units}"
         f"{' guessed' if units == 'auto' else ''}, {len(rep.kept_vertices)}/{mesh.n_vertices} vertices kept)")
    if rep.warnings:
        from .progress import warn

        for w in rep.warnings:
            warn(f"{mesh.path or 'mesh'}: standardization: {w}")
    return CanonicalFrame(mesh, std.vertices, std.faces, np.asarray(rep.kept_vertices, np.int64), rep.M,
                    {"standardized": True, **rep.as_dict()})


def prepare_sequence(first: Mesh, frames: np.ndarray, standardize: bool, units: str,
                     facekit, *, front: str | None = None, up: str | None = None) -> tuple[CanonicalFrame, np.ndarray]:
    """The same transform and cut for every frame: computed on the first frame."""
    p = prepare(first, standardize, units, facekit, front=front, up=up)
    return p, p.to_canonical(frames)




#: the old name of :class:`CanonicalFrame`
Prepared = CanonicalFrame
