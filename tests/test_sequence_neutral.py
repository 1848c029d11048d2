"""The source-neutral estimate of a sequence (nfrtool.rigfit.sequence_neutral): the precision-weighted
hull projection, the estimate's own uncertainty, the warning naming --source-neutral and the report
the transfer back end gives ``--json``. Fixtures built in code: a grid neutral plus sparse non-negative
blendshape offsets (a rig-made take whose true neutral is known), no ICT FaceKit."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
from test_correspond import grid

from nfrtool.backends.common import NeutralParams, estimate_neutral, project_to_hull
from nfrtool.rigfit.sequence_neutral import (
    UNCERTAIN_RATIO,
    hull_basis,
    neutral_report,
    project_to_hull_weighted,
    warn_uncertain,
)


def take(n: int = 12, seed: int = 4, rest_frame: bool = False):
    """(neutral (V, 3), faces, shapes D (6, V, 3), weights W (n, 6), frames (n, V, 3)): a grid neutral
    plus sparse non-negative offsets of 6 smooth local shapes; every frame shows shape 0 at >= 0.2
    unless ``rest_frame`` (then frame 0 is the neutral itself)."""
    rng = np.random.default_rng(seed)
    v, f = grid(24)
    ext = np.ptp(v, axis=0)[:2].max()
    D = np.zeros((6, len(v), 3))
    for k in range(6):
        c, r, d = v[rng.integers(len(v))], (0.1 + 0.15 * rng.random()) * ext, rng.normal(size=3)
        D[k] = np.exp(-((v - c) ** 2).sum(1) / r ** 2)[:, None] * d * (0.3 + 0.5 * rng.random()) / np.linalg.norm(d)
    W = rng.random((n, 6)) * (rng.random((n, 6)) < 0.5)
    W[:, 0] = np.maximum(W[:, 0], 0.2)
    if rest_frame:
        W[0] = 0.0
    return v, f, D, W, v[None] + np.einsum("nk,kvd->nvd", W, D)


def test_hull_basis_spans_the_differences():
    v, _, _, W, F = take()
    mu, U = hull_basis(F)
    np.testing.assert_allclose(mu, F.mean(0))
    assert len(U) == np.linalg.matrix_rank(W - W.mean(0))  # 6 shapes, 12 frames: rank <= 6
    np.testing.assert_allclose(U @ U.T, np.eye(len(U)), atol=1e-10)
    X = (F - mu).reshape(len(F), -1)
    np.testing.assert_allclose(X - (X @ U.T) @ U, 0.0, atol=1e-10)


def test_weighted_hull_projection():
    """With a rest frame the neutral lies in the frames' hull. An estimate exact where it is sure and
    off by 1 (units) elsewhere: the orthogonal projection spreads that error over the face, the
    precision-weighted one puts the hull coordinates where the estimate is sure and recovers the
    neutral everywhere."""
    v, _, _, _, F = take(rest_frame=True)
    rng = np.random.default_rng(0)
    bad = rng.random(len(v)) < 0.15
    est = v.copy()
    est[bad] += rng.normal(size=(bad.sum(), 3))
    prec = np.where(bad, 1e-6, 1.0)
    np.testing.assert_allclose(project_to_hull_weighted(est, F), project_to_hull(est, F), atol=1e-10)
    w = project_to_hull_weighted(est, F, prec)
    o = project_to_hull(est, F)
    assert np.linalg.norm(w - v, axis=1).max() < 1e-4
    assert np.linalg.norm(o - v, axis=1).mean() > 0.02  # the orthogonal projection keeps part of the error
    # a point already in the hull stays, whatever the weights
    np.testing.assert_allclose(project_to_hull_weighted(F[3], F, prec), F[3], atol=1e-9)


def test_neutral_report_numbers():
    v, _, _, _, F = take()
    pv = v + np.array([0.003, 0.0, 0.004])  # 0.05 cm = 0.5 mm away from the estimate at every vertex
    r = neutral_report(F, pv, v, np.full(len(v), 0.02 ** 2))
    motion = np.linalg.norm(F - v, axis=-1).mean()
    assert abs(r["uncertainty_mm"] - 0.05) < 1e-9
    assert abs(r["posterior_sd_mm"] - 0.2) < 1e-9
    assert abs(r["motion_mm"] - 10 * motion) < 1e-9
    assert abs(r["relative_uncertainty"] - 0.005 / motion) < 1e-9
    assert r["warned"] is False
    json.dumps(r)  # plain floats and bools


def test_warn_uncertain_once(capsys):
    big = {"uncertainty_mm": 0.5, "motion_mm": 1.0, "relative_uncertainty": 0.5, "warned": False}
    small = {"uncertainty_mm": 0.05, "motion_mm": 1.0, "relative_uncertainty": 0.05, "warned": False}
    assert UNCERTAIN_RATIO < 0.5
    assert warn_uncertain(small) is False
    assert capsys.readouterr().err == ""
    assert warn_uncertain(big) is True
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "--source-neutral" in err and "0.50 mm" in err
    assert warn_uncertain(big) is True  # once: no second warning
    assert capsys.readouterr().err == ""


def _fit(W, exact: bool):
    return SimpleNamespace(weights=W if exact else 1.2 * W, scale=1.0, rotation=np.eye(3), translation=np.zeros(3),
                           identity=np.zeros(1), residual=np.full(len(W), 0.001 if exact else 0.5))


def test_estimate_neutral_reports_its_uncertainty(capsys):
    """A rig-made take with a given fit: exact fit -> the neutral exactly, uncertainty 0 and no warning;
    a fit with 20 % amplitude error -> an estimate whose reported uncertainty is of the order of its
    true error (neither zero nor ten times it), and the transfer back end's report is JSON."""
    from nfrtool.backends.transfer import TransferBackend

    v, f, D, W, F = take()
    rig = SimpleNamespace(neutral=v, identity=np.zeros((1, len(v), 3)), expression=D, faces=f)
    params = NeutralParams(still_frames=12)  # no second fit (it would need the ICT rig)
    est, info = estimate_neutral(F, f, rig, params, fit=_fit(W, True))
    np.testing.assert_allclose(est, v, atol=1e-9)
    u = info["uncertainty"]
    assert u["uncertainty_mm"] < 1e-6 and not u["warned"]
    assert "warning:" not in capsys.readouterr().err

    est, info = estimate_neutral(F, f, rig, params, fit=_fit(W, False))
    u = info["uncertainty"]
    true = 10 * np.linalg.norm(est - v, axis=1).mean()
    assert 0.3 * true < u["uncertainty_mm"] < 3 * true, (u, true)  # measured 0.066 mm against a true 0.069 mm
    assert abs(u["motion_mm"] - 10 * np.linalg.norm(F - est, axis=-1).mean()) < 1e-9
    assert u["warned"] == (u["relative_uncertainty"] > UNCERTAIN_RATIO)
    assert ("warning: the estimated source neutral" in capsys.readouterr().err) == u["warned"]

    be = TransferBackend.__new__(TransferBackend)  # no FaceKit needed for the report
    be.params, be.last_estimate = params, info
    rep = be.neutral_report()
    assert set(rep) >= {"uncertainty_mm", "motion_mm", "relative_uncertainty", "warned", "frames", "rig_residual_mm"}
    assert rep["frames"] == 12 and rep["rig_explains"] is False
    json.dumps(rep)
    be.last_estimate = {}
    assert be.neutral_report() is None


def test_hull_weighted_option():
    """NeutralParams(hull_weighted=True) (off by default, see its docstring): the same per-vertex estimate
    moved into the hull by precision instead of orthogonally; on the rig-made take both land far closer
    to the neutral than the mean frame, and they differ."""
    v, f, D, W, F = take()
    rig = SimpleNamespace(neutral=v, identity=np.zeros((1, len(v), 3)), expression=D, faces=f)
    fit = _fit(W, False)
    e0, i0 = estimate_neutral(F, f, rig, NeutralParams(still_frames=12), fit=fit)
    e1, i1 = estimate_neutral(F, f, rig, NeutralParams(still_frames=12, hull_weighted=True), fit=fit)
    err_mean = np.linalg.norm(F.mean(0) - v, axis=1).mean()
    for e in (e0, e1):
        assert np.linalg.norm(e - v, axis=1).mean() < 0.2 * err_mean
    assert np.abs(e1 - e0).max() > 1e-6
    assert NeutralParams().hull_weighted is False
