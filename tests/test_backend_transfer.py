"""The ``transfer`` back end on a small case of the realmotion kind, and the fit cache."""
from __future__ import annotations

import time

import numpy as np
import pytest
from click.testing import CliRunner
from test_correspond import dela, grid, warp

from nfrtool.backends import REGISTRY, make_backend
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.faces.procedural import IDENTITIES, expression_offsets
from nfrtool.geometry.poisson import deformation_transfer
from nfrtool.geometry.proximity import closest_points
from nfrtool.jobs.retarget import retarget_arrays


def motion(rest: np.ndarray, n: int = 6, seed: int = 0) -> np.ndarray:
    """Frames (n, V, 3) of 'real' motion: the procedural rig's shapes plus a smooth non-rig field
    (a lopsided lip/cheek movement no blendshape set contains)."""
    from nfrtool.exchange.names import AU_INDEX, N_AU

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        w = np.zeros(N_AU)
        for name in ("jawOpen", "mouthSmile_L", "eyeBlink_R", "browInnerUp_L"):
            w[AU_INDEX[name]] = rng.random()
        x, y = rest[:, 0], rest[:, 1]
        extra = np.zeros_like(rest)
        extra[:, 0] = 0.3 * rng.random() * np.exp(-((x - 2) / 2) ** 2 - ((y + 4) / 2) ** 2)
        extra[:, 2] = 0.2 * rng.random() * np.exp(-((x + 3) / 2) ** 2 - ((y + 1) / 2) ** 2)
        out.append(rest + expression_offsets(rest, w, IDENTITIES["ada"]) + extra)
    return np.stack(out)


@pytest.fixture(scope="module")
def case():
    """Source: grid face + motion; target: re-proportioned, retriangulated; reference: deformation
    transfer with the known correspondence (on the source's triangles) carried by barycentrics."""
    sv, sf = grid()
    dv, df = dela()
    frames = motion(sv)
    ref_grid = deformation_transfer(sv, sf, frames, warp(sv), sf)  # (N, Vs, 3)
    c = closest_points(sv, sf, dv)
    ref = np.einsum("qk,nqkd->nqd", c.bary, ref_grid[:, sf[c.triangle]])
    return sv, sf, frames, warp(dv), df, ref


def rel_error(out, ref, tgt):
    return np.array([np.linalg.norm(o - r, axis=1).sum() / np.linalg.norm(r - tgt, axis=1).sum()
                     for o, r in zip(out, ref)])


def test_registered():
    assert "transfer" in REGISTRY
    be = make_backend("transfer")
    assert be.name == "transfer" and be.carries_motion


def test_transfer_matches_reference_deformation_transfer(case):
    """Measured: relative error mean 0.079, worst 0.087 (doing nothing = 1)."""
    sv, sf, frames, tv, tf, ref = case
    out, codes = retarget_arrays(frames, sf, tv, tf, method="transfer", source_neutral=sv, standardize=False,
                                 units="cm")
    rel = rel_error(out, ref, tv)
    assert out.shape == ref.shape and codes.shape == (len(frames), 128)
    assert rel.mean() < 0.15 and rel.max() < 0.17, rel


def test_cli_retarget_transfer(case, tmp_path):
    from nfrtool.cli import cli as main

    sv, sf, frames, tv, tf, ref = case
    for k, f in enumerate(frames[:3]):
        write_mesh(tmp_path / "src" / f"f{k}.obj", Mesh(f, sf))
    write_mesh(tmp_path / "neutral.obj", Mesh(sv, sf))
    write_mesh(tmp_path / "target.obj", Mesh(tv, tf))
    r = CliRunner().invoke(main, ["-q", "retarget", str(tmp_path / "src"), str(tmp_path / "target.obj"), "-o",
                                  str(tmp_path / "out"), "--method", "transfer", "--no-standardize", "--units", "cm",
                                  "--source-neutral", str(tmp_path / "neutral.obj")])
    assert r.exit_code == 0, r.output
    out = np.stack([read_mesh(tmp_path / "out" / f"f{k}.obj").vertices for k in range(3)])
    assert rel_error(out, ref[:3], tv).max() < 0.2


# --------------------------------------------------------------------------- fit cache


def test_memo_roundtrip_and_keys(tmp_path, monkeypatch):
    from nfrtool.core import cache as fitcache

    monkeypatch.setenv("NFRTOOL_CACHE", str(tmp_path))
    a = np.arange(12.0).reshape(4, 3)
    k1 = fitcache.cache_key("x", [a], {"n": 1})
    assert k1 == fitcache.cache_key("x", [a.copy()], {"n": 1})
    assert k1 != fitcache.cache_key("x", [a], {"n": 2}) != fitcache.cache_key("x", [a + 1e-12], {"n": 1})
    calls = []
    fitcache.memo("x", k1, lambda: calls.append(1) or {"v": a, "s": 2.5, "names": ["p"]})
    again = fitcache.memo("x", k1, lambda: calls.append(1) or {})
    assert calls == [1] and np.array_equal(again["v"], a) and again["s"] == 2.5 and again["names"] == ["p"]
    assert not list(tmp_path.rglob("*.tmp*"))  # atomic writes left no temp files
    (tmp_path / "fits" / "x" / f"{k1}.json").write_text("{broken")  # unreadable -> recomputed
    assert fitcache.memo("x", k1, lambda: {"v": a + 1})["v"][0, 0] == 1.0


@pytest.mark.slow
@pytest.mark.facekit
def test_second_rig_fit_is_cached(facekit_dir, tmp_path, monkeypatch):
    """blendshapes on a target fitted before: seconds instead of the fit, identical output."""
    from nfrtool.jobs.retarget import blendshapes

    monkeypatch.setenv("NFRTOOL_CACHE", str(tmp_path / "cache"))
    sv, sf = grid(30)
    write_mesh(tmp_path / "face.obj", Mesh(sv, sf))
    t = []
    for k in range(2):
        t0 = time.perf_counter()
        blendshapes(tmp_path / "face.obj", tmp_path / f"bs{k}", method="rig", facekit=facekit_dir,
                    standardize=False, units="cm", glb=False)
        t.append(time.perf_counter() - t0)
    assert (tmp_path / "bs0" / "jawOpen.obj").read_bytes() == (tmp_path / "bs1" / "jawOpen.obj").read_bytes()
    assert t[1] < 0.3 * t[0], t


def _artist_motion(n_frames: int = 16, n_shapes: int = 8, seed: int = 0):
    """A grid face (cm), n_shapes smooth local non-ICT blendshapes (3-8 mm peak, random
    directions) and sparse non-negative weights (n_frames, n_shapes); shape 0 never at rest."""
    from test_correspond import grid

    rng = np.random.default_rng(seed)
    v, f = grid(24)
    ext = v.max(0) - v.min(0)
    D = np.zeros((n_shapes, len(v), 3))
    for k in range(n_shapes):
        c, r = v[rng.integers(len(v))], (0.1 + 0.15 * rng.random()) * ext[:2].max()
        d = rng.normal(size=3)
        D[k] = np.exp(-((v - c) ** 2).sum(1) / r ** 2)[:, None] * d * (0.3 + 0.5 * rng.random()) / np.linalg.norm(d)
    W = rng.random((n_frames, n_shapes)) * (rng.random((n_frames, n_shapes)) < 0.5)
    W[:, 0] = np.maximum(W[:, 0], 0.2)
    return v, f, v[None] + np.einsum("nk,kvd->nvd", W, D)


def test_hull_projection_removes_what_the_frames_never_move_along():
    from nfrtool.backends.transfer import project_to_hull

    v, _, F = _artist_motion()
    e = v + 0.05 * np.random.default_rng(1).normal(size=v.shape)  # 0.8 mm of noise
    mm = 10 * np.linalg.norm(project_to_hull(e, F) - v, axis=1).mean()
    assert mm < 0.12  # measured 0.056 mm (the neutral of linear motion lies in the frames' hull)


@pytest.mark.parametrize("amplitude", [1.0, 1.3])
def test_neutral_from_rest_recovers_artist_neutral(amplitude):
    """Known answer: frames of non-ICT blendshapes with non-negative weights, and a 'rig' whose
    displacements carry a constant offset in every frame (an identity it cannot fit, as the ICT
    rig on an artist's mesh) and amplitude errors: the estimate recovers the neutral, the old one
    (frame minus rig displacement at rest) keeps the offset."""
    from nfrtool.backends.common import _rest_weights
    from nfrtool.backends.transfer import TransferParams, neutral_from_rest

    v, _, F = _artist_motion()
    rng = np.random.default_rng(1)
    c = v[rng.integers(len(v))]
    bias = 0.15 * np.exp(-((v - c) ** 2).sum(1) / 16.0)[:, None] * np.array([0.0, -0.6, -0.8])
    disp = (F - v) * amplitude + bias[None] + 0.005 * rng.normal(size=F.shape)
    still = np.argsort(np.sqrt((disp ** 2).sum(-1)).mean(1))[:4]
    est = neutral_from_rest(F, disp, F[still], disp[still])
    old = np.einsum("nv,nvd->vd", _rest_weights(disp, TransferParams()), F - disp)
    err, err_old = (10 * np.linalg.norm(x - v, axis=1).mean() for x in (est, old))
    assert err < 0.3  # measured 0.157 / 0.126 mm (old: 0.251 / 0.311 mm)
    assert err < 0.7 * err_old


@pytest.mark.parametrize("exact", [True, False])
def test_estimate_neutral_known_answer(exact):
    """estimate_neutral on a synthetic take with a given rig fit (no ICT FaceKit): a grid neutral
    plus sparse non-negative blendshape offsets per frame, every frame expressive (shape 0 >= 0.2).
    A fit that explains the motion exactly (residual under rig_explains_cm) gives the neutral
    exactly; a fit with 20 % amplitude error and a large residual (the rest-frame mix) still lands
    far closer to the neutral than the first frame or the mean frame."""
    from types import SimpleNamespace

    from test_sequence_neutral import take

    from nfrtool.backends.transfer import TransferParams, estimate_neutral

    v, f, D, W, F = take(12, 4)
    rig = SimpleNamespace(neutral=v, identity=np.zeros((1, len(v), 3)), expression=D, faces=f)
    fit = SimpleNamespace(weights=W if exact else 1.2 * W, scale=1.0, rotation=np.eye(3), translation=np.zeros(3),
                          identity=np.zeros(1), residual=np.full(12, 0.001 if exact else 0.5))
    params = TransferParams(still_frames=12)  # no second fit (it would need the ICT rig)
    est, info = estimate_neutral(F, f, rig, params, fit=fit)
    err = np.linalg.norm(est - v, axis=1).mean()
    err_first = np.linalg.norm(F[0] - v, axis=1).mean()
    err_mean = np.linalg.norm(F.mean(0) - v, axis=1).mean()
    assert info["frames"] == 12 and list(info["frame_ids"]) == list(range(12))
    if exact:
        np.testing.assert_allclose(est, v, atol=1e-9)
    assert err < 0.2 * err_first and err < 0.2 * err_mean, (err, err_first, err_mean)
