"""The nfr back end's solve on a target: the stillness anchor (NFRParams) against the zero-mean solve."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from nfrtool.backends.nfr import NFRBackend, NFRParams
from nfrtool.faces.procedural import IDENTITIES, grid_face
from nfrtool.nn.checkpoint import save_checkpoint
from nfrtool.nn.model import NFR, preset


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("model") / "tiny.pt"
    save_checkpoint(p, NFR(preset("tiny", use_image=False)), step=0, meta={"note": "untrained"})
    return p


@pytest.fixture(scope="module")
def face():
    return grid_face(IDENTITIES["ada"], n=16)


def _backend(model, params, still=None):
    be = NFRBackend(model, device="cpu", params=params)
    be._rig_or_none = lambda: None  # as without the FaceKit, whatever this machine has
    if still is not None:  # stand-in for the dense ICT fit: the top rows never move in any expression
        be.ict_motion = lambda v, f: np.where(still, 0.0, 1.0)
    return be


def test_anchor_holds_the_still_region_and_zero_codes_give_the_neutral(tiny_model, face):
    v, f = face
    still = v[:, 1] > np.percentile(v[:, 1], 75)
    z = np.random.default_rng(0).uniform(0, 1, (3, 53))
    anchored = _backend(tiny_model, NFRParams(anchor=100.0), still).target(v, f)
    assert anchored.screen is not None
    np.testing.assert_allclose(anchored.deform(np.zeros((1, 53)))[0], v, atol=1e-9)
    free = _backend(tiny_model, NFRParams(anchor=0.0)).target(v, f)
    assert free.screen is None
    a, b = anchored.deform(z) - v, free.deform(z) - v
    np.testing.assert_allclose(b.mean(axis=1), 0.0, atol=1e-6)  # the paper's solve keeps the mean
    move = lambda d, m: np.linalg.norm(d[:, m], axis=-1).mean()  # noqa: E731
    assert move(a, still) < 0.05 * move(a, ~still)  # the still region stays put ...
    assert move(b, still) > 5 * move(a, still)  # ... where the zero-mean solve moves it
    # the same deformation up to what the anchor fixes: relative motion inside the moving part agrees
    da = a[:, ~still] - a[:, ~still].mean(axis=1, keepdims=True)
    db = b[:, ~still] - b[:, ~still].mean(axis=1, keepdims=True)
    assert np.linalg.norm(da - db) < 0.5 * np.linalg.norm(db)


def test_without_the_facekit_the_anchor_only_fixes_translation(tiny_model, face):
    v, f = face
    t = _backend(tiny_model, NFRParams()).target(v, f)  # no FaceKit: ict_motion is None
    z = np.random.default_rng(1).uniform(0, 1, (2, 53))
    d = t.deform(z) - v
    assert np.isfinite(d).all()
    from nfrtool.geometry.mesh import vertex_areas

    w = vertex_areas(v, f)
    np.testing.assert_allclose((w[:, None] * d).sum(axis=1), 0.0, atol=1e-6 * np.abs(d).max() * w.sum())


def test_code_weights_are_areas_without_the_facekit_and_follow_the_template_density_with_it(tiny_model, face):
    from types import SimpleNamespace

    from nfrtool.geometry.mesh import vertex_areas

    v, f = face
    be = _backend(tiny_model, NFRParams())
    np.testing.assert_allclose(be.code_weights(v, f), vertex_areas(v, f))  # no FaceKit: plain areas
    # stand-in dense fit onto a 'template' that is 4x as dense on the left half of the face
    left = v[:, 0] < np.median(v[:, 0])
    dens = np.where(left, 4.0, 1.0)
    rig = SimpleNamespace(neutral=v, faces=f)
    be._rig = rig
    be._dense_fit = lambda vv, ff: SimpleNamespace(transfer=lambda x: x / dens[:, None])
    be._rig_or_none = lambda: rig
    w = be.code_weights(v, f)
    a = vertex_areas(v, f)  # the template's areas at each vertex: a / dens; the weight: a / sqrt(a / dens)
    np.testing.assert_allclose(w, np.sqrt(a * dens), rtol=1e-9)
    assert w[left].sum() / w[~left].sum() > 1.8 * a[left].sum() / a[~left].sum()  # the dense half counts ~2x


def test_a_static_encoder_is_said_when_its_codes_are_read(tmp_path, face, capsys):
    """Without a neutral (and without the FaceKit) the codes come from DN_e: a model whose training
    measured them static says so on stderr; one that did not stays quiet."""
    v, f = face
    torch.manual_seed(0)
    frames = np.stack([v, v + 0.01])
    for static in (True, False):
        p = tmp_path / f"m{static}.pt"
        save_checkpoint(p, NFR(preset("tiny", use_image=False)), step=0,
                        meta={"metrics": {"codes_static": static, "code_motion_ratio": 0.005}})
        z = _backend(p, NFRParams()).encode(frames, f)
        assert z.shape == (2, 128)
        err = capsys.readouterr().err
        assert ("DN_e" in err and "--source-neutral" in err and "0.5 %" in err) is static, err
