"""The canonical frame's set-aside parts (nfrtool.standardize.frame): teeth as two rigid sets, eyeballs still."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from nfrtool.standardize.frame import FOLLOW, _mouth_groups


def _box(centre, size, n=30, seed=0):
    rng = np.random.default_rng(seed)
    return np.asarray(centre) + (rng.random((n, 3)) - 0.5) * np.asarray(size)


def test_mouth_groups_split_teeth_whole_and_gums_by_vertex():
    """Teeth go whole to the side of their centre (even an incisor reaching across the occlusal gap);
    a part spanning the mouth that straddles the gap (gums) is split there vertex by vertex."""
    mouth = (np.zeros(3), 5.0)
    parts_pts = [_box((x, 1.0, -1.0), (0.8, 1.6, 0.8), seed=i) for i, x in enumerate((-1.5, -0.5, 0.5, 1.5))]
    parts_pts += [_box((x, -1.2, -1.0), (0.8, 1.4, 0.8), seed=9 + i) for i, x in enumerate((-1.5, -0.5, 0.5, 1.5))]
    parts_pts.append(_box((0.0, 0.4, -0.5), (0.9, 2.6, 0.8), seed=20))  # a long upper incisor (centre above)
    parts_pts.append(_box((0.0, -0.1, -2.0), (4.0, 3.0, 1.0), n=200, seed=21))  # gums across the mouth
    parts_pts.append(_box((0.0, 6.0, -2.0), (1.0, 1.0, 1.0), seed=22))  # far above: not the mouth
    canon = np.concatenate(parts_pts)
    offs = np.cumsum([0] + [len(p) for p in parts_pts])
    parts = [np.arange(offs[i], offs[i + 1]) for i in range(len(parts_pts))]
    upper, lower, others = _mouth_groups(canon, parts, mouth, FOLLOW)
    for i in range(4):
        assert set(parts[i]) <= set(upper)
        assert set(parts[4 + i]) <= set(lower)
    assert set(parts[8]) <= set(upper)  # whole, although its lower quarter lies below the gap
    gums = parts[9]
    assert 0 < np.isin(gums, upper).sum() < len(gums)  # split
    assert np.all(canon[np.intersect1d(gums, upper), 1] > canon[np.intersect1d(gums, lower), 1].max() - 1e-9)
    assert len(others) == 1 and np.array_equal(others[0], parts[10])


def _components(faces: np.ndarray, n: int) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return connected_components(sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)),
                                directed=False)[1]


@pytest.mark.slow
def test_ict_head_teeth_move_as_two_rigid_sets_and_eyes_stay(facekit_dir):
    """ICT's full head (teeth, gums, tongue and eyeballs are separate parts), rigged through the canonical
    frame: within each teeth set no vertex deviates more than 0.5 mm from one rigid motion in any shape;
    the upper set stays with the skull, the lower drops with jawOpen; eyeballs move <= 0.1 mm on blinks."""
    from nfrtool.backends.common import RigTarget
    from nfrtool.exchange.mesh import read_mesh
    from nfrtool.exchange.names import AU_NAMES
    from nfrtool.faces.facekit import FaceKit
    from nfrtool.geometry.align import rigid_fit_batched
    from nfrtool.standardize.frame import prepare

    fk = FaceKit.of(facekit_dir)
    m = read_mesh(fk.require() / "generic_neutral_mesh.obj")
    lab = _components(m.faces, m.n_vertices)
    # ICT's parts by position: teeth are the small parts between the lips (README of the FaceKit)
    sizes = np.bincount(lab)
    cent = np.stack([m.vertices[lab == c].mean(axis=0) for c in range(len(sizes))])
    teeth = [c for c in range(len(sizes)) if 50 <= sizes[c] <= 300 and abs(cent[c, 0]) < 3.2 and cent[c, 1] < -1.5]
    upper = np.flatnonzero(np.isin(lab, [c for c in teeth if cent[c, 1] > -3.0]))
    lower = np.flatnonzero(np.isin(lab, [c for c in teeth if cent[c, 1] <= -3.0]))
    eyes = np.flatnonzero(np.isin(lab, [c for c in range(len(sizes)) if 700 <= sizes[c] <= 900 and cent[c, 1] > 2]))
    assert len(upper) > 1000 and len(lower) > 1000 and len(eyes) > 2000
    tp = prepare(m, facekit=fk)
    t = RigTarget(fk.fit_rig(), tp.vertices, tp.faces, convention=None)  # ICT's shapes: its jaw drops 2.9 cm
    X = tp.to_user(tp.vertices[None] + t.blendshapes())  # (53, V, 3)
    for ids in (upper, lower):
        dev = np.linalg.norm(rigid_fit_batched(m.vertices[ids], X[:, ids]) - X[:, ids], axis=-1).max(axis=1)
        assert dev.max() <= 0.05, AU_NAMES[int(np.argmax(dev))]
    jaw = AU_NAMES.index("jawOpen")
    assert np.abs(X[:, upper] - m.vertices[upper]).max() < 1e-6
    assert np.linalg.norm(X[jaw, lower] - m.vertices[lower], axis=1).min() > 1.0  # the whole set drops
    for blink in ("eyeBlink_L", "eyeBlink_R"):
        assert np.linalg.norm(X[AU_NAMES.index(blink), eyes] - m.vertices[eyes], axis=1).max() <= 0.01


@pytest.mark.slow
def test_ict_head_eye_look_turns_each_eyeball_about_its_centre(facekit_dir):
    """eyeLook* shapes exported through the canonical frame turn the eyeballs rigidly about their own
    centres by :data:`EYE_LOOK`'s angles (the eye of the shape's side only); with eyes=False they stay."""
    from nfrtool.backends.common import RigTarget
    from nfrtool.exchange.mesh import read_mesh
    from nfrtool.exchange.names import AU_NAMES
    from nfrtool.faces.facekit import FaceKit
    from nfrtool.geometry.align import apply_matrix, similarity_transform
    from nfrtool.standardize.frame import EYE_LOOK, prepare

    fk = FaceKit.of(facekit_dir)
    m = read_mesh(fk.require() / "generic_neutral_mesh.obj")
    tp = prepare(m, facekit=fk)
    balls = {side: (ids, c) for side, ids, c in tp.eyeballs()}
    assert set(balls) == {1, -1}
    left, right = balls[1][0], balls[-1][0]
    X = apply_matrix(tp.matrix, m.vertices)
    assert X[left, 0].mean() > 2 and X[right, 0].mean() < -2 and len(left) > 500 and len(right) > 500
    d = tp.shape_deltas(RigTarget(fk.fit_rig(), tp.vertices, tp.faces, convention=None).blendshapes())
    k = AU_NAMES.index("eyeLookOut_L")
    moved = apply_matrix(tp.matrix, m.vertices + d[k])
    s, R, _t = similarity_transform(X[left], moved[left], np.ones(len(left)))
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert abs(s - 1) < 1e-6 and abs(angle - EYE_LOOK.outward) < 0.1
    assert R[0, 2] > 0  # the front (+z) turns towards +x: out, for the left eye
    assert np.abs(d[k, right]).max() < 1e-9  # the other eye stays
    # the centre stays put: it is the eyeball's own
    c = balls[1][1]
    assert np.linalg.norm((c - X[left].mean(0))[:2]) < 0.5
    still = tp.shape_deltas(RigTarget(fk.fit_rig(), tp.vertices, tp.faces, convention=None).blendshapes(), eyes=False)
    assert np.linalg.norm(still[k, left], axis=1).max() < 0.05  # with the skull (0.2 mm: the lids nearby)


def test_torn_cut_inside_is_mended():
    """A cut opening's inside copies its nearest kept vertex's motion; where two neighbours copy the two
    lips of an opening jaw the strip tears. Those vertices take their surroundings' harmonic motion: the
    strip stretches about evenly (its 0.8 cm between the kept rows become 2.3: 2.9x at best), the kept
    surface is unchanged, and an inside that does not tear keeps the nearest-vertex copy exactly."""
    from nfrtool.exchange.mesh import Mesh
    from nfrtool.standardize.frame import CanonicalFrame

    n = 21
    x, y = np.meshgrid(np.linspace(-2, 2, n), np.linspace(-2, 2, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    inside = (np.abs(V[:, 1]) < 0.3) & (np.abs(V[:, 0]) < 1.0)  # the mouth's inside, set aside
    kept = np.flatnonzero(~inside)
    pos = np.full(len(V), -1)
    pos[kept] = np.arange(len(kept))
    Fk = pos[F[(~inside[F]).all(axis=1)]]
    fr = CanonicalFrame(Mesh(V, F), V[kept].copy(), Fk, kept, np.eye(4), {"standardized": True})
    low = V[kept, 1] < 0
    frame = V[kept].copy()
    frame[low, 1] -= 1.5 * np.clip(1.0 - np.abs(V[kept][low, 0]) / 2.0, 0, None)  # the jaw opens
    out = fr.to_user(frame)
    e = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    e = e[inside[e].any(axis=1)]
    ratio = np.linalg.norm(out[e[:, 0]] - out[e[:, 1]], axis=1) / np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    assert ratio.max() <= 1.25 * 2.3 / 0.8  # measured 3.44
    assert np.allclose(out[kept], frame)
    # without the mend the nearest-vertex copy tears the strip
    copy = out.copy()
    fr2 = CanonicalFrame(Mesh(V, F), V[kept].copy(), Fk, kept, np.eye(4), {"standardized": True})
    from dataclasses import replace

    import nfrtool.standardize.frame as frame_mod
    old = frame_mod.FOLLOW
    frame_mod.FOLLOW = replace(old, mend_stretch=0.0)
    try:
        torn = fr2.to_user(frame)
    finally:
        frame_mod.FOLLOW = old
    r2 = np.linalg.norm(torn[e[:, 0]] - torn[e[:, 1]], axis=1) / np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    assert r2.max() > 2 * ratio.max() and not np.allclose(copy, torn)
    # a small motion tears nothing: the copy stays exact
    small = V[kept].copy()
    small[:, 2] += 0.01
    assert np.allclose(fr.to_user(small)[inside, 2], 0.01)
