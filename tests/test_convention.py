"""ARKit conventions learned from artist rigs (nfrtool.rigfit.convention)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from nfrtool.exchange.names import AU_NAMES
from nfrtool.rigfit.convention import (
    Convention,
    ConventionParams,
    RigExample,
    learn_convention,
    rig_checksum,
    template_operator,
)
from nfrtool.rigfit.neutral import NeutralFit


def _grid(n=12):
    x, y = np.meshgrid(np.linspace(-5, 5, n), np.linspace(-5, 5, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return V, np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def _identity_fit(V, F):
    """A fit whose mesh is the template itself: each vertex on a triangle corner."""
    tri = np.array([np.flatnonzero((F == v).any(axis=1))[0] for v in range(len(V))])
    bary = (F[tri] == np.arange(len(V))[:, None]).astype(np.float64)
    return NeutralFit(1.0, np.eye(3), np.zeros(3), np.zeros(100), np.zeros(53), V, V, F, tri, bary,
                      np.zeros(len(V)))


@pytest.fixture(scope="module")
def toy():
    V, F = _grid()
    rng = np.random.default_rng(0)
    E = rng.normal(0, 0.3, (53, len(V), 3))  # ICT: motion everywhere
    rig = SimpleNamespace(neutral=V, faces=F, expression=E)
    local = np.zeros((len(V), 3))
    near = np.linalg.norm(V[:, :2] - [2.0, 1.0], axis=1) < 2.5
    local[near, 2] = 0.5  # the artists' jawOpen: one patch, pushed out
    return V, F, rig, local, near


def test_operator_reproduces_template_fields(toy):
    V, F, rig, local, _ = toy
    T = template_operator(_identity_fit(V, F))
    assert np.allclose(T @ local, local)


def test_consensus_of_artists_is_learned_where_they_agree(toy):
    """Two artist rigs agree on a local jawOpen (one patch, still elsewhere); ICT moves everywhere: the
    L1 consensus keeps the artists' patch and is still where they are (known answer), not ICT's shape."""
    V, F, rig, local, near = toy
    fit = _identity_fit(V, F)
    ex = [RigExample(fit, {"jawOpen": local}, "a"), RigExample(fit, {"JawOpen": local * 1.0}, "b")]
    conv = learn_convention(ex, rig, ConventionParams(iters=25, smooth=0.01, post_smooth=0.0), progress=False)
    k = AU_NAMES.index("jawOpen")
    C = conv.fields[k]
    assert conv.learned[k] and conv.learned.sum() == 1
    assert np.abs(C[~near]).max() < 0.05  # still where the artists are still (ICT: ~0.3 rms there)
    assert np.abs(C[near, 2] - 0.5).mean() < 0.05
    other = AU_NAMES.index("mouthSmile_L")
    assert np.array_equal(conv.fields[other], rig.expression[other].astype(np.float32))  # no data: ICT's


def test_doing_nothing_as_a_voter_takes_the_smaller_amount(toy):
    """Three rigs disagree on the patch's amount (0.5, 0.5, 0.4): the consensus takes 0.5; with doing
    nothing as a heavy enough voter (``still_weight``) the smaller, 0.4; still where they are still."""
    V, F, rig, local, near = toy
    fit = _identity_fit(V, F)
    ex = [RigExample(fit, {"jawOpen": local}, "a"), RigExample(fit, {"jawOpen": local}, "b"),
          RigExample(fit, {"jawOpen": 0.8 * local}, "c")]
    k = AU_NAMES.index("jawOpen")
    prm = dict(iters=25, smooth=0.01, post_smooth=0.0)
    plain = learn_convention(ex, rig, ConventionParams(**prm), progress=False).fields[k]
    still = learn_convention(ex, rig, ConventionParams(**prm, still_weight=10.0), progress=False).fields[k]
    assert np.abs(plain[near, 2] - 0.5).mean() < 0.03
    assert np.abs(still[near, 2] - 0.4).mean() < 0.03
    assert np.abs(still[~near]).max() < 0.05


def test_pairs_split_by_ict_shares(toy):
    """browInnerUp (one ARKit name, two ICT slots) is learned whole; the halves sum to it."""
    V, F, rig, local, _ = toy
    fit = _identity_fit(V, F)
    conv = learn_convention([RigExample(fit, {"browInnerUp": local})], rig, ConventionParams(iters=5),
                            progress=False)
    L, R = AU_NAMES.index("browInnerUp_L"), AU_NAMES.index("browInnerUp_R")
    assert conv.learned[L] and conv.learned[R]
    whole = learn_convention([RigExample(fit, {"browInnerUp": local})], rig, ConventionParams(iters=5),
                             progress=False).fields[L] + conv.fields[R]
    assert np.allclose(conv.fields[L] + conv.fields[R], whole, atol=1e-5)


def test_save_load_round_trip_and_checksum(toy, tmp_path):
    V, F, rig, local, _ = toy
    conv = Convention(rig.expression.astype(np.float32), np.zeros(53, bool), ["x"], rig_checksum(rig))
    back = Convention.load(conv.save(tmp_path / "c.npz"))
    assert back.fields.dtype == np.float32  # stored as float16: 1e-3 relative
    assert np.allclose(back.fields, conv.fields, rtol=1e-3, atol=1e-4) and back.sources == ["x"] and back.matches(rig)
    other = SimpleNamespace(neutral=V + 1.0, faces=F, expression=rig.expression)
    assert not back.matches(other)


def test_broken_convention_file_names_it(tmp_path):
    from nfrtool.core.errors import NfrError

    p = tmp_path / "bad.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(NfrError, match="bad.npz"):
        Convention.load(p)


def _median_error(tp, deltas, targets):
    from nfrtool.exchange.names import shapes_for_names

    n = len(next(iter(targets.values())))
    user = tp.shape_deltas(deltas)[:, :n]  # as exported; the input's own vertices (sealed lips split after)
    arr, names = shapes_for_names(user, "arkit", warn_tongue=False)
    ours = {n.lower(): a for n, a in zip(names, arr)}
    err = [np.linalg.norm(ours[k.lower()] - g, axis=1).sum() / np.linalg.norm(g, axis=1).sum()
           for k, g in targets.items() if k.lower() in ours and np.abs(g).sum() > 0]
    return float(np.median(err)), int((np.array(err) < 1).sum())


@pytest.mark.slow
@pytest.mark.facekit
@pytest.mark.parametrize("head, axes", [("unity_sloth", {}), ("rocketbox_f002_head", {})])
def test_packaged_convention_beats_icts_shapes(facekit_dir, wild_dir, head, axes):
    """The exported shapes follow the packaged convention, not ICT's shapes one-to-one: on the sloth
    (held out of the package) and the Rocketbox head its artist's targets are matched better
    (measured: sloth 1.59 -> 1.24, Rocketbox 2.33 -> 0.73 in-sample; benchmarks/conventions.py)."""
    from nfrtool.backends.common import RigTarget
    from nfrtool.exchange.mesh import read_mesh, read_target_deltas
    from nfrtool.faces.facekit import FaceKit
    from nfrtool.rigfit.convention import default_convention
    from nfrtool.standardize.frame import prepare

    fk = FaceKit.of(facekit_dir)
    rig = fk.fit_rig()
    conv = default_convention(rig)
    assert conv is not None and conv.learned.sum() >= 51 and "sloth" not in conv.sources
    mesh = read_mesh(wild_dir / "rigged" / f"{head}_neutral.obj")
    targets = {k: v for k, v in read_target_deltas(wild_dir / "rigged" / f"{head}_blendshapes.npz",
                                                   mesh.vertices).items() if k.lower() != "tongueout"}
    tp = prepare(mesh, True, "auto", fk, split_lips=True, **axes)  # as the CLI prepares a head to rig
    learned = RigTarget(rig, tp.vertices, tp.faces, landmarks=tp.landmarks())
    one_to_one = RigTarget(rig, tp.vertices, tp.faces, convention=None, landmarks=tp.landmarks())
    m_l, better_l = _median_error(tp, learned.blendshapes(), targets)
    m_i, better_i = _median_error(tp, one_to_one.blendshapes(), targets)
    assert m_l < 0.85 * m_i, (m_l, m_i)
    assert better_l >= better_i
    assert np.array_equal(learned.deform(np.eye(53)[:2]), one_to_one.deform(np.eye(53)[:2]))  # frames: ICT's


@pytest.mark.slow
@pytest.mark.facekit
def test_shapes_move_as_far_as_the_head_s_own_proportions(facekit_dir, wild_dir, monkeypatch):
    """The stylised sloth's features are smaller than ICT's generic face's (its fitted identity 0.67-0.86
    of it locally): ICT's shapes scaled by its proportions match its artist better than as far as on
    ICT's face (measured: median 1.592 -> 1.420); deform keeps ICT's exact deltas."""
    import dataclasses

    import nfrtool.rigfit.convention as conv_mod
    from nfrtool.backends.common import RigTarget
    from nfrtool.exchange.mesh import read_mesh, read_target_deltas
    from nfrtool.faces.facekit import FaceKit
    from nfrtool.standardize.frame import prepare

    fk = FaceKit.of(facekit_dir)
    rig = fk.fit_rig()
    mesh = read_mesh(wild_dir / "rigged" / "unity_sloth_neutral.obj")
    targets = {k: v for k, v in read_target_deltas(wild_dir / "rigged" / "unity_sloth_blendshapes.npz",
                                                   mesh.vertices).items() if k.lower() != "tongueout"}
    tp = prepare(mesh, True, "auto", fk, split_lips=True)
    scaled = RigTarget(rig, tp.vertices, tp.faces, convention=None, landmarks=tp.landmarks())
    s = conv_mod.proportion_scale(scaled.fit, rig)
    assert np.percentile(s, 10) < 0.8
    m_s, _ = _median_error(tp, scaled.blendshapes(), targets)
    monkeypatch.setattr(conv_mod, "PROPORTIONS", dataclasses.replace(conv_mod.PROPORTIONS, on=False))
    plain = RigTarget(rig, tp.vertices, tp.faces, convention=None, landmarks=tp.landmarks())
    m_p, _ = _median_error(tp, plain.blendshapes(), targets)
    assert m_s < m_p - 0.05, (m_s, m_p)
    assert np.array_equal(scaled.deform(np.eye(53)[:3]), plain.deform(np.eye(53)[:3]))


def _fit_at(V, F, model_vertices, scale=1.0):
    fit = _identity_fit(V, F)
    return NeutralFit(scale, np.eye(3), np.zeros(3), np.zeros(100), np.zeros(53), np.asarray(model_vertices, float),
                      fit.vertices, F, fit.triangle, fit.bary, fit.distance)


def test_proportion_scale_reads_the_identity_s_local_size(toy):
    """1 on ICT's generic face at any overall scale; where the fitted identity is locally half as
    large (a smaller feature), about 0.5 there and 1 far from it; off: 1 everywhere."""
    from nfrtool.rigfit.convention import ProportionParams, proportion_scale

    V, F, rig, _, _ = toy
    np.testing.assert_allclose(proportion_scale(_fit_at(V, F, 2.0 * V, scale=2.0), rig), 1.0, atol=1e-9)
    small = V.copy()
    near = np.linalg.norm(V[:, :2], axis=1) < 2.2
    small[near, :2] *= 0.5  # a feature at half size (its surroundings stretched to meet it)
    s = proportion_scale(_fit_at(V, F, small), rig, ProportionParams(smooth=0.5))
    centre = np.linalg.norm(V[:, :2], axis=1) < 1.0
    far = np.linalg.norm(V[:, :2], axis=1) > 5.5
    assert 0.4 < s[centre].mean() < 0.65 and np.abs(s[far] - 1).max() < 0.1
    assert np.all(proportion_scale(_fit_at(V, F, small), rig, ProportionParams(on=False)) == 1.0)
