"""Mesh repair and decimation for standardization (pymeshlab, fast-simplification), ambient occlusion."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from nfrtool.geometry.mesh import face_areas


def sample_surface(v: np.ndarray, f: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = face_areas(v, f)
    tot = a.sum()
    if tot <= 0:
        return v[np.unique(f)]
    idx = rng.choice(len(f), size=n, p=a / tot)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, v[f[idx]])


# --------------------------------------------------------------------------- pymeshlab stages

def _pml_mesh(v: np.ndarray, f: np.ndarray, vid: np.ndarray, fid: np.ndarray):
    import pymeshlab as ml  # noqa: PLC0415

    m = ml.Mesh(vertex_matrix=np.ascontiguousarray(v, np.float64), face_matrix=np.ascontiguousarray(f, np.int32))
    m.add_vertex_custom_scalar_attribute(np.asarray(vid, np.float64), "orig")
    m.add_face_custom_scalar_attribute(np.asarray(fid, np.float64), "orig")
    ms = ml.MeshSet()
    ms.add_mesh(m)
    return ms


def _pml_get(ms) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    m = ms.current_mesh()
    v = np.asarray(m.vertex_matrix(), np.float64)
    f = np.asarray(m.face_matrix(), np.int64)
    vid = np.rint(m.vertex_custom_scalar_attribute_array("orig")).astype(np.int64)
    fid = np.rint(m.face_custom_scalar_attribute_array("orig")).astype(np.int64)
    return v, f, vid, fid


def _span(v: np.ndarray) -> float:
    return float(np.max(np.ptp(v, axis=0))) or 1.0


def repair_mesh(v, f, vid, fid, v_in) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """pymeshlab repair; ``v_in`` are the input positions that ``vid`` indexes."""
    _repair_source = v_in
    ms = _pml_mesh(v, f, vid, fid)
    nv0, nf0 = len(v), len(f)
    rep = {}
    ms.meshing_remove_duplicate_vertices()
    rep["merged_vertices"] = nv0 - ms.current_mesh().vertex_number()
    n = ms.current_mesh().face_number()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    rep["removed_null_or_duplicate_faces"] = n - ms.current_mesh().face_number()
    n = ms.current_mesh().face_number()
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    rep["removed_non_manifold_faces"] = n - ms.current_mesh().face_number()
    n = ms.current_mesh().vertex_number()
    ms.meshing_repair_non_manifold_vertices()
    rep["split_non_manifold_vertices"] = ms.current_mesh().vertex_number() - n
    ms.meshing_remove_unreferenced_vertices()
    try:
        ms.meshing_re_orient_faces_coherently()
    except Exception as exc:  # pymeshlab refuses on residual non-manifoldness
        rep["orientation_warning"] = str(exc).splitlines()[0][:80]
    ms.meshing_remove_unreferenced_vertices()
    out = list(_pml_get(ms))
    # vertices created by a filter (split non-manifold vertices) may carry no attribute:
    # re-identify any output vertex whose position differs from its claimed input vertex
    v_in = _repair_source
    bad = np.flatnonzero((out[2] < 0) | (out[2] >= len(v_in)) |
                         (np.abs(v_in[np.clip(out[2], 0, len(v_in) - 1)] - out[0]).max(axis=1) > 1e-9 * _span(v_in)))
    if len(bad):
        d, j = cKDTree(v_in).query(out[0][bad])
        out[2][bad] = j
        rep["reidentified_vertices"] = int(len(bad))
    out = tuple(out)
    rep["vertices"] = len(out[0])
    rep["faces"] = len(out[1])
    rep["unreferenced_vertices_removed"] = int(nv0 - len(np.unique(f)))
    del nf0
    return (*out, rep)


def ambient_occlusion(v: np.ndarray, f: np.ndarray, rays: int = 64) -> np.ndarray:
    """Per-vertex ambient occlusion normalised to [0, 1] (1 = fully visible), pymeshlab CPU."""
    import pymeshlab as ml  # noqa: PLC0415

    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=np.ascontiguousarray(v), face_matrix=np.ascontiguousarray(f, np.int32)))
    ms.compute_scalar_ambient_occlusion(rays=int(rays))  # CPU only: the _gpu variant aborts headless
    ao = np.asarray(ms.current_mesh().vertex_scalar_array(), np.float64)
    if len(ao) != len(v):  # should not happen (no vertex changes), be safe
        return np.ones(len(v))
    mx = ao.max()
    return ao / mx if mx > 0 else np.ones(len(v))


def decimate(v: np.ndarray, f: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Decimate to about max_faces; returns (faces in input vertex indices of survivors, survivors)."""
    import fast_simplification  # noqa: PLC0415

    ratio = 1.0 - max_faces / len(f)
    _, _, collapses = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32),
                                                   target_reduction=ratio, return_collapses=True)
    _, f2, mapping = fast_simplification.replay_simplification(v.astype(np.float32), f.astype(np.int32), collapses)
    mapping = np.asarray(mapping, np.int64)
    f2 = np.asarray(f2, np.int64)
    removed = np.zeros(len(v), bool)
    removed[np.asarray(collapses, np.int64)[:, 1]] = True
    surv = np.flatnonzero(~removed)
    orig = np.full(f2.max() + 1 if len(f2) else 0, -1, np.int64)
    orig[mapping[surv]] = surv
    if (orig < 0).any():  # a mapping without a survivor: fall back to any preimage
        miss = np.flatnonzero(orig < 0)
        for k in miss:
            orig[k] = int(np.flatnonzero(mapping == k)[0])
    return orig[f2], orig
