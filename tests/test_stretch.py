"""Lips and eyelids kept apart by the rig fit, and the edge-stretch (spike) check.

Unit tests on procedural faces; the gate on the ARKit face mesh (``../shared/data/wild``) against
its artist's own targets: in jawOpen, mouthFunnel, mouthPucker and eyeBlink no more edges stretched
beyond 3x their rest length than 1.5 x the artist's count + 2.
"""
from __future__ import annotations

import zipfile

import numpy as np
import pytest

from nfrtool.faces.procedural import grid_face
from nfrtool.geometry.mesh import edge_stretch
from nfrtool.geometry.proximity import Surface
from nfrtool.rigfit.blendshapes import noise_floor, relax_stretch
from nfrtool.rigfit.openings import (
    OPENING_LABELS,
    find_openings,
    openings_of_template,
    query_sided,
    rim_correspondence,
    side_labels,
)


def test_edge_stretch_counts_and_worst():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    p = v.copy()
    p[3] = [5, 5, 0]  # edges 1-3 and 2-3 become hypot(4, 5) = 6.4 long (rest 1)
    st = edge_stretch(v, np.stack([v, p]), f)
    assert st.edges.shape == (5, 2)  # each undirected edge once
    assert st.count.tolist() == [0, 2]
    assert np.isclose(st.worst[0], 1.0) and np.isclose(st.worst[1], np.hypot(4, 5))
    assert edge_stretch(v, p, f, threshold=6.5).count == 0


@pytest.fixture(scope="module")
def face():
    v, f = grid_face(n=48)
    return v, f


def test_openings_split_at_corners(face):
    v, f = face
    tops = openings_of_template(v, f)
    assert sorted(o.name for o in tops) == ["eye_neg_x", "eye_pos_x", "mouth"]
    for o in tops:
        # both sides run from the -x corner to the +x corner; the upper side lies higher
        assert o.upper[0] == o.lower[0] and o.upper[-1] == o.lower[-1]
        assert v[o.upper[0], 0] < v[o.upper[-1], 0]
        assert v[o.upper[1:-1], 1].mean() > v[o.lower[1:-1], 1].mean()
        assert len(o.upper) + len(o.lower) == len(o.loop) + 2
    # the same mesh, moved a little, finds the same loops
    found = find_openings(v + [0.1, 0.0, 0.0], f, v, tops, np.eye(3))
    assert [o.name for o in found] == [o.name for o in tops]
    assert all(np.array_equal(a.loop, b.loop) for a, b in zip(found, tops))


def test_side_labels_and_sided_queries(face):
    v, f = face
    tops = openings_of_template(v, f)
    lab = side_labels(v, f, tops)
    mouth = next(o for o in tops if o.name == "mouth")
    up, lo = OPENING_LABELS["mouth"]
    assert (lab[mouth.upper[2:-2]] == up).all() and (lab[mouth.lower[2:-2]] == lo).all()
    assert (lab == up).sum() > len(mouth.upper) and (lab == lo).sum() > len(mouth.lower)
    # a point of the upper rim pushed below the slit still lands on the upper lip
    i = mouth.upper[len(mouth.upper) // 2]
    j = mouth.lower[len(mouth.lower) // 2]
    q = v[j][None] + [0.0, -0.05, 0.0]
    surf = Surface(v, f)
    free = query_sided(surf, q, np.array([0]), lab)
    sided = query_sided(surf, q, np.array([up]), lab)
    assert (lab[f[free.triangle[0]]] == lo).any()
    assert not (lab[f[sided.triangle[0]]] == lo).any()
    assert np.linalg.norm(sided.point[0] - v[i]) < np.linalg.norm(sided.point[0] - v[j]) + 1.0
    # rims onto themselves: every rim vertex lands on itself
    rv, rt, rb = rim_correspondence(v, f, tops, v, tops)
    assert len(np.unique(rv)) == sum(len(o.loop) for o in tops)  # corners come once per side
    pts = np.einsum("nk,nkd->nd", rb, v[f[rt]])
    assert np.abs(pts - v[rv]).max() < 1e-9


def test_relax_stretch_only_inside_mask(face):
    v, f = face
    D = np.zeros((1, len(v), 3))
    k = np.argmin(np.linalg.norm(v - v.mean(0), axis=1))
    D[0, k] = [0, 0, 3.0]  # one spike
    far = np.ones(len(v), bool)
    out = relax_stretch(v, f, D, limit=2.5, mask=far)
    assert edge_stretch(v, v + out[0], f).count == 0
    none = relax_stretch(v, f, D, limit=2.5, mask=np.zeros(len(v), bool))
    assert np.array_equal(none, D)


_GATED = ("jawOpen", "mouthFunnel", "mouthPucker", "eyeBlinkLeft", "eyeBlinkRight")


@pytest.mark.slow
@pytest.mark.facekit
def test_arkit_face_mesh_no_spikes(facekit_dir, wild_dir):
    """Our rig's blendshapes on the ARKit face mesh against the artist's: no spikes."""
    from nfrtool.backends.rig import RigBackend
    from nfrtool.exchange.mesh import read_mesh
    from nfrtool.exchange.names import arkit_to_ict_names
    from nfrtool.standardize.frame import prepare

    neutral = wild_dir / "arkit_reference_neutral.obj"
    targets = wild_dir / "arkit_reference_blendshapes.zip"
    mesh = read_mesh(neutral)
    tp = prepare(mesh, True, "auto", facekit_dir)
    backend = RigBackend(facekit_dir)
    deltas = backend.target(tp.vertices, tp.faces, landmarks=tp.landmarks()).blendshapes()
    shapes = tp.to_user(tp.vertices[None] + deltas)
    from nfrtool.exchange.names import AU_NAMES

    col = {n: i for i, n in enumerate(AU_NAMES)}
    z = zipfile.ZipFile(targets)
    nv = mesh.vertices
    for name in _GATED:
        txt = z.read(f"ARKit_blendshapes/{name}.obj").decode()
        art = np.array([[float(x) for x in ln.split()[1:4]] for ln in txt.splitlines() if ln.startswith("v ")])
        ours = nv + sum(shapes[col[n]] - nv for n in arkit_to_ict_names(name))
        a, o = edge_stretch(nv, art, mesh.faces), edge_stretch(nv, ours, mesh.faces)
        # measured 05:50 UTC: jawOpen 0 (artist 16), funnel 0 (2), pucker 0 (0), blinks 0, 0 (6, 6)
        assert o.count <= 1.5 * a.count + 2, (name, int(o.count), int(a.count), float(o.worst))


def test_noise_floor_shrinks_lengths():
    d = np.array([[[0.0, 0.0, 0.01], [0.0, 0.3, 0.4], [0.0, 0.0, 0.0]]])
    out = noise_floor(d, 0.03)
    assert np.allclose(out[0, 0], 0.0) and np.allclose(out[0, 2], 0.0)
    assert np.isclose(np.linalg.norm(out[0, 1]), 0.47) and np.allclose(out[0, 1] / 0.47, d[0, 1] / 0.5)
    assert np.array_equal(noise_floor(d, 0.0), d)


def _eye_plane(n=41):
    """A plane (cm) with one lens-shaped eye hole: (vertices, faces, upper rim, lower rim), rims ordered
    from the -x corner to the +x corner, corners in both."""
    from nfrtool.geometry.mesh import boundary_loops

    x, y = np.meshgrid(np.linspace(-3, 3, n), np.linspace(-3, 3, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    cen = V[F].mean(axis=1)
    hole = (np.abs(cen[:, 0]) < 1.2) & (np.abs(cen[:, 1]) < 0.45 * (1 - (cen[:, 0] / 1.2) ** 2))
    F = F[~hole]
    loop = max(boundary_loops(F), key=lambda L: np.abs(V[L, :2]).max() < 2.5 and len(L))
    i0, i1 = int(np.argmin(V[loop, 0])), int(np.argmax(V[loop, 0]))
    m = len(loop)
    fwd = loop[np.arange(i0, i0 + ((i1 - i0) % m) + 1) % m]
    bwd = loop[np.arange(i1, i1 + ((i0 - i1) % m) + 1) % m][::-1]
    upper, lower = (fwd, bwd) if V[fwd, 1].mean() > V[bwd, 1].mean() else (bwd, fwd)
    return V, F, upper, lower


def test_blink_closes_the_heads_own_aperture():
    """A blink that stops halfway is closed to the residual gap (<= 10 % of the open gap), the upper lid
    comes down as a smooth sheet (no crossing: every upper rim vertex stays above the lower rim), the
    lower rim and everything beyond the lid's reach stay as the shape had them."""
    from types import SimpleNamespace

    from nfrtool.exchange.names import AU_INDEX
    from nfrtool.rigfit.blendshapes import LIDS, close_lids, lid_gaps

    V, F, upper, lower = _eye_plane()
    width = float(np.ptp(V[upper, 0]))
    fit = SimpleNamespace(info={"rims": {"eye_pos_x": {"upper": upper.tolist(), "lower": lower.tolist(),
                                                       "width": width}}})
    d = np.zeros((53, len(V), 3))
    k = AU_INDEX["eyeBlink_L"]
    lid = (V[:, 1] > 0) & (np.abs(V[:, 0]) < 1.6) & (V[:, 1] < 1.2)
    d[k, lid, 1] = -0.5 * np.clip(0.45 * (1 - (V[lid, 0] / 1.2) ** 2), 0, None)  # halfway down
    assert lid_gaps(V, d, fit)["eyeBlink_L"] > 0.4
    out = close_lids(V, F, fit, d)
    gap = lid_gaps(V, out, fit)["eyeBlink_L"]
    assert gap <= 0.1 and abs(gap - LIDS.residual) < 0.02
    inner = upper[1:-1]
    assert np.all((V + out[k])[inner, 1] >= (V + out[k])[lower, 1].min() - 1e-9)
    far = np.linalg.norm(V[:, :2], axis=1) > LIDS.reach * width + 1.3
    assert np.abs(out[k][far] - d[k][far]).max() < 1e-9
    assert np.abs(out[k][lower] - d[k][lower]).max() < 1e-9
    assert np.array_equal(out[AU_INDEX["eyeBlink_R"]], d[AU_INDEX["eyeBlink_R"]])  # no right eye: unchanged


def test_eye_loops_matched_well_off_a_human_templates_corners(face):
    """A stylised head's eye holes sit up to half an eye width off the fitted human template's: matched
    (their blinks close them); a mouth-style corner tolerance would leave them out."""
    from dataclasses import replace

    from nfrtool.rigfit.params import DEFAULT_PARAMS

    v, f = face
    tops = openings_of_template(v, f)
    eye = next(o for o in tops if o.name == "eye_pos_x")
    shift = np.array([0.0, 0.42 * float(np.ptp(v[eye.loop, 0])), 0.0])  # the template's eyes up by 0.42 widths
    found = {o.name for o in find_openings(v, f, v + shift, tops, np.eye(3))}
    assert {"eye_pos_x", "eye_neg_x"} <= found
    strict = replace(DEFAULT_PARAMS, eye_corner_off_tol=DEFAULT_PARAMS.corner_off_tol)
    assert not {"eye_pos_x", "eye_neg_x"} & {o.name for o in find_openings(v, f, v + shift, tops, np.eye(3), strict)}

