"""Classical ICT rig fitting (nfrtool.fit) on the ICT rig's own output, re-triangulated."""
from __future__ import annotations

import numpy as np
import pytest

from nfrtool.faces.ict import REGIONS, load_rig, make_template
from nfrtool.geometry.proximity import closest_points
from nfrtool.rigfit.blendshapes import blendshape_deltas, relax_stretch
from nfrtool.rigfit.expressions import fit_expressions, retarget_with_rig
from nfrtool.rigfit.neutral import fit_neutral
from nfrtool.rigfit.openings import find_openings, openings_of_template


@pytest.fixture(scope="module")
def rigs(facekit_dir):
    full = load_rig(facekit_dir, progress=False)
    low = full.restrict(make_template(full, "low"))
    high = full.restrict(make_template(full, "high"))
    return full, low, high


def _resample(high, n_faces: int, seed: int = 0):
    """A new triangulation of the high template (quadric decimation) and its barycentric
    embedding, so any rig pose can be carried onto it exactly."""
    pymeshlab = pytest.importorskip("pymeshlab")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(high.neutral, high.faces))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(n_faces), preserveboundary=True,
                                                preservenormal=True)
    m = ms.current_mesh()
    v, f = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
    c = closest_points(high.neutral, high.faces, v)
    return f, high.faces[c.triangle], c.bary


def _apply(posed, idx, bary):
    return np.einsum("nk,...nkd->...nd", bary, posed[..., idx, :])


def _identity(seed: int, sigma: float = 0.8) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(100) * sigma


def test_closest_points_exact():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2]])
    c = closest_points(v, f, np.array([[0.2, 0.2, 1.0], [2.0, -1.0, 0.0]]))
    assert np.allclose(c.point, [[0.2, 0.2, 0], [1, 0, 0]])
    assert np.allclose(c.distance, [1.0, np.sqrt(2)])
    assert c.on_boundary.tolist() == [False, True]


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_fit_neutral_recovers_identity(rigs):
    full, low, high = rigs
    wid = _identity(1)
    f, idx, bary = _resample(high, 9000, 0)
    P = _apply(high.evaluate(wid), idx, bary)
    P = P + np.array([0.3, -0.4, 0.2])  # a small offset the similarity has to find
    nf = fit_neutral(P, f, low)
    gt = low.evaluate(wid) + np.array([0.3, -0.4, 0.2])
    face = low.vertex_ids < REGIONS["face"][1]
    err_mm = 10 * np.linalg.norm(nf.model_vertices - gt, axis=1)
    assert err_mm[face].mean() < 0.5, err_mm[face].mean()  # ~0.32
    assert abs(nf.scale - 1) < 0.01
    # the refined template lies on the surface and every input vertex finds it
    assert 10 * np.median(closest_points(P, f, nf.vertices).distance) < 0.1
    assert 10 * np.median(nf.distance) < 0.1
    assert nf.triangle.shape == (len(P),) and np.allclose(nf.bary.sum(1), 1)
    # transfer of a per-template quantity (positions) reproduces the input
    assert 10 * np.median(np.linalg.norm(nf.transfer(nf.vertices) - P, axis=1)) < 0.1


@pytest.mark.slow  # > 10 s on 2 cores (quick tier: pytest -m 'not slow')
def test_blendshape_deltas_on_template_itself(rigs):
    full, low, high = rigs
    nf = fit_neutral(low.neutral, low.faces, low, n_iter=6)
    D = blendshape_deltas(nf, low, low.neutral, low.faces)
    assert D.shape == low.expression.shape
    rel = np.abs(D - low.expression).sum() / np.abs(low.expression).sum()
    assert rel < 0.1, rel
    Db = blendshape_deltas(nf, low, low.neutral, low.faces, method="blend")
    relb = np.linalg.norm(Db - low.expression, axis=-1).sum() / np.linalg.norm(low.expression, axis=-1).sum()
    assert relb < 0.35, relb


@pytest.fixture(scope="module")
def sequence(rigs):
    """6 frames of an ICT identity with known sparse weights, on a foreign triangulation."""
    full, low, high = rigs
    rng = np.random.default_rng(5)
    W = np.zeros((6, 53))
    for i in range(6):
        on = rng.choice(53, 5, replace=False)
        W[i, on] = rng.uniform(0.2, 1.0, 5)
    wid = _identity(2)
    f, idx, bary = _resample(high, 8000, 1)
    frames = _apply(high.evaluate(np.tile(wid, (6, 1)), W), idx, bary)
    return frames, f, W, wid, idx, bary


@pytest.fixture(scope="module")
def retargeted(rigs, sequence):
    """``retarget_with_rig`` of the sequence onto identity 3 on an 11k-face triangulation, with its
    details: its ExpressionFit is ``fit_expressions(frames, f, low)`` with no options (the call
    test_fit_expressions_recovers_weights checks), so the two tests share that fit instead of running it twice."""
    full, low, high = rigs
    frames, f, W, _, _, _ = sequence
    wid_b = _identity(3)
    f2, idx2, bary2 = _resample(high, 11000, 2)
    tgt = _apply(high.evaluate(wid_b), idx2, bary2)
    gt = _apply(high.evaluate(np.tile(wid_b, (len(W), 1)), W), idx2, bary2)
    out, ef, nf, D = retarget_with_rig(frames, f, tgt, f2, low, return_details=True)
    return out, ef, tgt, gt


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_fit_expressions_recovers_weights(rigs, sequence, retargeted):
    full, low, high = rigs
    frames, f, W, wid, _, _ = sequence
    ef = retargeted[1]  # = fit_expressions(frames, f, low), run inside retarget_with_rig
    weights, identity, residual = ef
    assert weights.shape == (6, 53) and weights.min() >= 0 and weights.max() <= 1
    # no neutral given: identity, pose and weights from the frames alone (vertex-tracked)
    mae = np.abs(weights - W).mean()
    assert mae < 0.007, mae  # measured 0.0034 (02:30 UTC)
    assert 10 * residual.max() < 0.2  # measured 0.107 mm (low template vs high-resolution data)
    est = low.evaluate(np.tile(identity, (len(W), 1)), weights)
    gt = low.evaluate(np.tile(wid, (len(W), 1)), W)
    moved = 10 * np.linalg.norm((gt - gt.mean(1, keepdims=True)) - (est - est.mean(1, keepdims=True)), axis=-1)
    assert np.median(moved) < 0.42, np.median(moved)  # measured 0.212 mm
    # the fit's FrameSolver (tracking, identity and pose fixed) reads its own frames back, and a new
    # frame of the subject (a mix of two) with one bounded least squares: no refit
    W2, r2 = ef.solver.solve(frames)
    assert np.abs(W2 - weights).max() < 1e-9 and np.allclose(r2, residual)
    mix, _ = ef.solver.solve(0.5 * (frames[:1] + frames[1:2]))
    assert np.abs(mix[0] - 0.5 * (W[0] + W[1])).mean() < 0.01


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_fit_expressions_with_known_neutral(rigs, sequence):
    full, low, high = rigs
    frames, f, W, wid, idx, bary = sequence
    nf = fit_neutral(_apply(high.evaluate(wid), idx, bary), f, low)  # the neutral on the frames' triangulation
    ef = fit_expressions(frames, f, low, neutral_fit=nf, fit_identity=False)
    mae = np.abs(ef.weights - W).mean()
    assert mae < 0.013, mae  # measured 0.0065


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_retarget_between_identities(retargeted):
    out, _, tgt, gt = retargeted
    assert out.shape == gt.shape
    err = np.linalg.norm(out - gt, axis=-1).mean()
    nothing = np.linalg.norm(tgt[None] - gt, axis=-1).mean()
    assert 10 * err < 0.10, 10 * err  # measured 0.049 mm mean (README crosstopo: 0.031 mm)
    assert err < 0.085 * nothing, (err, nothing)  # measured 0.042 of doing nothing (1.17 mm)


def _scaled_loop(v, opening, factor):
    """Vertices with one opening's rim scaled along x about its centre (a wider or narrower eye/mouth)."""
    out = v.copy()
    c = v[opening.loop, 0].mean()
    out[opening.loop, 0] = c + factor * (v[opening.loop, 0] - c)
    return out


def test_find_openings_wider_accepted_partial_rejected():
    """An opening wider than the template's (corners outside its corners) is still that opening; a
    narrower one (a slit cut part-way along closed lips: corners inside) is not."""
    from nfrtool.faces.procedural import grid_face

    v, f = grid_face(n=48)
    tops = openings_of_template(v, f)
    for o in tops:
        wide = find_openings(_scaled_loop(v, o, 1.4), f, v, tops, np.eye(3))  # corners 0.2 x width outside
        assert o.name in [x.name for x in wide], o.name
        narrow = find_openings(_scaled_loop(v, o, 0.6), f, v, tops, np.eye(3))  # corners 0.2 x width inside
        assert o.name not in [x.name for x in narrow], o.name
        others = sorted(x.name for x in narrow)
        assert others == sorted(t.name for t in tops if t.name != o.name)


def test_relax_stretch_weighs_edges_by_length():
    """A step in the displacements across a band of tiny triangles (as at a mouth corner): the
    length-weighted relaxation removes every stretched edge; uniform weights spread the far
    neighbours' motion over the tiny edges and stretch them more."""
    from nfrtool.faces.procedural import grid_face
    from nfrtool.geometry.mesh import edge_stretch

    v, f = grid_face(n=48)
    x = v[:, 0] / np.abs(v[:, 0]).max()
    w = v.copy()
    w[:, 0] = np.sign(x) * np.abs(x) ** 3 * np.abs(v[:, 0]).max()  # edges shrink towards x = 0
    D = np.zeros((1, len(v), 3))
    D[0, x > 0, 2] = 0.3
    mask = np.ones(len(v), bool)
    before = edge_stretch(w, w + D[0], f).count
    uniform = relax_stretch(w, f, D, limit=2.5, mask=mask, edge_power=0.0)
    weighted = relax_stretch(w, f, D, limit=2.5, mask=mask)
    assert before > 20  # measured 69
    assert edge_stretch(w, w + uniform[0], f).count > before  # measured 120 (worst 415x)
    st = edge_stretch(w, w + weighted[0], f)
    assert st.count == 0 and st.worst < 2.6, (st.count, st.worst)  # measured 0, worst 2.49
    assert np.abs(weighted[0][np.abs(x) > 0.5] - D[0][np.abs(x) > 0.5]).max() < 1e-12  # far away: untouched


@pytest.mark.slow  # > 10 s on 2 cores
def test_landmarks_pull_the_refined_template(rigs):
    """Landmark constraints reach the non-rigid refinement: with the mouth-corner landmarks moved 3 mm
    along the surface outward, the refined template's corner vertices follow them (they stay put without)."""
    from nfrtool.rigfit.solve import landmark_rows

    full, low, high = rigs
    rows = landmark_rows(low)
    L = np.full((68, 3), np.nan)
    L[[48, 54]] = low.neutral[rows[[48, 54]]] + np.array([[-0.3, 0, 0], [0.3, 0, 0]])
    plain = fit_neutral(low.neutral, low.faces, low, n_iter=4)
    pulled = fit_neutral(low.neutral, low.faces, low, n_iter=4, landmarks=L, landmark_weight=0.5)
    d0 = np.linalg.norm(plain.vertices[rows[[48, 54]]] - L[[48, 54]], axis=1)
    d1 = np.linalg.norm(pulled.vertices[rows[[48, 54]]] - L[[48, 54]], axis=1)
    assert d0.min() > 0.2 and d1.max() < 0.5 * d0.min(), (d0, d1)
