"""DiffusionNet operators and network (small meshes, k ≤ 32: runs in a few seconds)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from nfrtool.nn.diffusionnet import DiffusionNet, Operators, compute_operators

K = 32


def _blob(vertices: np.ndarray, which: int = 0) -> np.ndarray:
    """Map unit-sphere points to a smooth asymmetric blob (no degenerate eigenvalues)."""
    d = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    x, y, z = d.T
    if which == 0:
        r = 1.0 + 0.15 * np.sin(2.0 * x + 1.0) * np.cos(1.5 * y) + 0.1 * z
        radii = np.array([1.0, 0.8, 0.65])
    else:
        r = 1.0 + 0.25 * np.cos(3.0 * z) * np.sin(2.0 * x + 0.3) - 0.1 * y
        radii = np.array([0.7, 1.0, 0.9])
    return d * r[:, None] * radii[None, :] * 10.0  # ~cm scale


def _features(vertices: np.ndarray, faces: np.ndarray) -> torch.Tensor:
    """(V,6) float32 xyz + vertex normals, the NFR per-vertex features."""
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    return torch.as_tensor(np.hstack([vertices / 10.0, normals]), dtype=torch.float32)


@pytest.fixture(scope="module")
def blob_a() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices
    return _blob(np.asarray(m.vertices)), np.asarray(m.faces)


def _net(outputs_at: str = "global_mean", seed: int = 0, n_block: int = 2, width: int = 32) -> DiffusionNet:
    torch.manual_seed(seed)
    net = DiffusionNet(6, 8, width=width, n_block=n_block, outputs_at=outputs_at)
    # non-trivial diffusion times so the spectral part matters in the invariance tests
    with torch.no_grad():
        for block in net.blocks:
            block.diffusion.diffusion_time.uniform_(0.0, 5.0)
    return net.eval()


def test_operators_cached(tmp_path, blob_a):
    V, F = blob_a
    ops1 = compute_operators(V, F, k=K, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temp file
    mtime = files[0].stat().st_mtime_ns
    ops2 = compute_operators(V, F, k=K, cache_dir=tmp_path)
    assert files[0].stat().st_mtime_ns == mtime  # loaded, not rewritten
    for name in ("mass", "evals", "evecs", "faces"):
        np.testing.assert_array_equal(getattr(ops1, name), getattr(ops2, name))
    for name in ("grad_x", "grad_y"):
        assert (getattr(ops1, name) != getattr(ops2, name)).nnz == 0
    # a different k is a different cache entry
    compute_operators(V, F, k=K - 2, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_cache_env_var(tmp_path, monkeypatch, blob_a):
    V, F = blob_a
    monkeypatch.setenv("NFRTOOL_CACHE", str(tmp_path / "env"))
    compute_operators(V, F, k=8)
    assert len(list((tmp_path / "env" / "operators").glob("*.npz"))) == 1


def test_eigenvectors_m_orthonormal(tmp_path, blob_a):
    V, F = blob_a
    ops = compute_operators(V, F, k=K, cache_dir=tmp_path)
    assert ops.evecs.shape == (len(V), K) and ops.evals.shape == (K,) and ops.mass.shape == (len(V),)
    gram = ops.evecs.T @ (ops.mass[:, None] * ops.evecs)
    np.testing.assert_allclose(gram, np.eye(K), atol=1e-8)
    assert np.all(np.diff(ops.evals) >= -1e-9) and ops.evals[0] < 1e-6 and ops.evals[1] > 0
    # lumped mass sums to the surface area
    area = trimesh.Trimesh(V, F, process=False).area
    assert abs(ops.mass.sum() - area) < 1e-6 * area


def test_unit_sphere_spectrum_and_gradient(tmp_path):
    m = trimesh.creation.icosphere(subdivisions=3)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    ops = compute_operators(V, F, k=9, cache_dir=tmp_path)
    # spherical harmonics: 0, 2 (x3), 6 (x5)
    np.testing.assert_allclose(ops.evals, [0, 2, 2, 2, 6, 6, 6, 6, 6], atol=0.1)
    # tangential gradient of f = x has length sqrt(1 - n_x^2)
    f = V[:, 0]
    g = np.hypot(ops.grad_x @ f, ops.grad_y @ f)
    np.testing.assert_allclose(g, np.sqrt(1 - V[:, 0] ** 2 / np.sum(V**2, 1)), atol=0.05)


def test_tiny_mesh_clamps_k(tmp_path):
    m = trimesh.creation.box()  # 8 vertices
    ops = compute_operators(m.vertices, m.faces, k=128, cache_dir=tmp_path)
    assert ops.k == 6 and ops.evecs.shape == (8, 6)
    net = DiffusionNet(3, 2, width=8, n_block=1, outputs_at="global_mean")
    out = net(torch.as_tensor(np.asarray(m.vertices), dtype=torch.float32), ops.to_torch())
    assert out.shape == (2,) and torch.isfinite(out).all()


def test_permutation_invariance(tmp_path, blob_a):
    V, F = blob_a
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(V))
    inv = np.argsort(perm)
    Vp, Fp = V[perm], inv[F]  # new vertex i is old vertex perm[i]
    net = _net()
    with torch.no_grad():
        out = net(_features(V, F), compute_operators(V, F, k=K, cache_dir=tmp_path).to_torch())
        out_p = net(_features(Vp, Fp), compute_operators(Vp, Fp, k=K, cache_dir=tmp_path).to_torch())
    assert torch.allclose(out, out_p, atol=1e-4, rtol=0), (out - out_p).abs().max()

    # per-vertex outputs permute with the vertices
    net_v = _net("vertices")
    with torch.no_grad():
        y = net_v(_features(V, F), compute_operators(V, F, k=K, cache_dir=tmp_path).to_torch())
        y_p = net_v(_features(Vp, Fp), compute_operators(Vp, Fp, k=K, cache_dir=tmp_path).to_torch())
    assert torch.allclose(y[perm], y_p, atol=1e-4, rtol=0)


def test_retriangulation_nearly_invariant(tmp_path):
    ico = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices, uniform triangles
    uv = trimesh.creation.uv_sphere(count=[24, 36])  # ~1600 vertices, pole-concentrated triangles
    meshes = {
        "a_ico": (_blob(np.asarray(ico.vertices), 0), np.asarray(ico.faces)),
        "a_uv": (_blob(np.asarray(uv.vertices), 0), np.asarray(uv.faces)),
        "b_ico": (_blob(np.asarray(ico.vertices), 1), np.asarray(ico.faces)),
    }
    diffs_same, diffs_other = [], []
    for seed in range(3):
        net = _net(seed=seed)
        with torch.no_grad():
            out = {name: net(_features(V, F), compute_operators(V, F, k=K, cache_dir=tmp_path).to_torch())
                   for name, (V, F) in meshes.items()}
        diffs_same.append((out["a_ico"] - out["a_uv"]).norm().item())
        diffs_other.append((out["a_ico"] - out["b_ico"]).norm().item())
        assert diffs_same[-1] < 0.05 * diffs_other[-1], (diffs_same, diffs_other)


def test_gradients_reach_every_parameter(tmp_path, blob_a):
    V, F = blob_a
    ops = compute_operators(V, F, k=K, cache_dir=tmp_path).to_torch()
    torch.manual_seed(0)
    net = DiffusionNet(6, 4, width=16, n_block=2, outputs_at="global_mean")  # default init (t = 0 -> 1e-8)
    loss = (net(_features(V, F), ops) ** 2).sum()
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.count_nonzero(p.grad) > 0, name


@pytest.mark.parametrize("outputs_at", ["vertices", "faces", "global_mean"])
def test_batch_equals_loop(tmp_path, blob_a, outputs_at):
    V, F = blob_a
    ops = compute_operators(V, F, k=K, cache_dir=tmp_path).to_torch()
    net = _net(outputs_at)
    rng = np.random.default_rng(0)
    frames = [V + rng.normal(scale=0.2, size=V.shape) for _ in range(3)]
    x = torch.stack([_features(Vi, F) for Vi in frames])  # (3,V,6)
    with torch.no_grad():
        batched = net(x, ops)
        looped = torch.stack([net(x[b], ops) for b in range(len(frames))])
    expected = {"vertices": (3, len(V), 8), "faces": (3, len(F), 8), "global_mean": (3, 8)}[outputs_at]
    assert batched.shape == expected and batched.dtype == torch.float32
    torch.testing.assert_close(batched, looped, atol=1e-5, rtol=1e-5)


def test_faces_output_is_vertex_mean(tmp_path, blob_a):
    V, F = blob_a
    ops = compute_operators(V, F, k=K, cache_dir=tmp_path).to_torch()
    x = _features(V, F)
    with torch.no_grad():
        nv = _net("vertices")(x, ops)
        nf = _net("faces")(x, ops)
    torch.testing.assert_close(nf, nv[torch.as_tensor(F)].mean(1))


def test_numpy_operators_accepted(tmp_path, blob_a):
    V, F = blob_a
    ops = compute_operators(V, F, k=K, cache_dir=tmp_path)
    assert isinstance(ops, Operators) and not ops.is_torch
    net = _net()
    with torch.no_grad():
        torch.testing.assert_close(net(_features(V, F), ops), net(_features(V, F), ops.to_torch("cpu")))
