"""NFR network: shapes, triangulation independence, gradients, checkpoints, cost model."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from nfrtool.faces.procedural import delaunay_face, grid_face
from nfrtool.nn.checkpoint import count_parameters, flops_per_frame, load_checkpoint, load_model, save_checkpoint
from nfrtool.nn.inputs import prepare_mesh
from nfrtool.nn.model import C_IMG, NFR, Z_E, Z_I, ImageEncoder, preset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    cache = tmp_path_factory.mktemp("ops")
    out = []
    for V, F in (grid_face(n=24), delaunay_face(n_points=500, seed=1)):
        out.append(prepare_mesh(V, F, k=16, device="cpu", cache_dir=cache))
    return out


def _tiny(**kw):
    torch.manual_seed(0)
    return NFR(preset("tiny", **kw))


def test_image_encoder_shapes():
    enc = ImageEncoder(3)
    assert enc(torch.rand(2, 4, 64, 64)).shape == (2, C_IMG)  # depth channel ignored with 3 channels
    assert enc(torch.rand(3, 32, 32)).shape == (1, C_IMG)


def test_shapes_and_two_triangulations(meshes):
    model = _tiny(use_image=False)
    assert meshes[0]["faces"].shape[0] != meshes[1]["faces"].shape[0]
    for mesh in meshes:
        V, F = mesh["vertices"].shape[0], mesh["faces"].shape[0]
        z_i, c_i = model.identity_code(mesh["vfeat"], mesh["ops"])
        assert z_i.shape == (1, Z_I) and c_i.shape == (1, C_IMG)
        vf = mesh["vfeat"][None].repeat(3, 1, 1)
        z_e = model.expression_code(vf, mesh["ops"])
        assert z_e.shape == (3, Z_E)
        J = model.decode(mesh["tri"], z_e, z_i, c_i)
        assert J.shape == (3, F, 3, 3)
        X = model(mesh, z_e)
        assert X.shape == (3, V, 3) and torch.isfinite(X).all()
        assert torch.allclose(X.mean(dim=1), torch.zeros(3, 3), atol=1e-4)


def test_decoder_unnormalises_with_stored_stats(meshes):
    model = _tiny(use_image=False)
    mesh = meshes[0]
    z_i, c_i = model.identity_code(mesh["vfeat"], mesh["ops"])
    z = torch.zeros(1, Z_E)
    n = model.decode_normalised(mesh["tri"], z, z_i, c_i)
    model.set_jacobian_stats(np.arange(9), np.full(9, 2.0))
    J = model.decode(mesh["tri"], z, z_i, c_i).reshape(1, -1, 9)
    assert torch.allclose(J, n * 2.0 + torch.arange(9.0), atol=1e-5)


def test_gradients_reach_all_parameters(meshes):
    model = _tiny()  # with the image CNN
    mesh = dataclasses.replace(meshes[1], image=torch.rand(3, 64, 64))
    z_i, c_i = model.identity_code(mesh["vfeat"], mesh["ops"], mesh["image"])
    z_e = model.expression_code(mesh["vfeat"][None].repeat(2, 1, 1), mesh["ops"], torch.rand(2, 3, 64, 64))
    X = mesh["solver"].torch_solve(model.decode(mesh["tri"], z_e, z_i, c_i))
    (X.square().mean() + z_e.square().mean()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    zero = [n for n, p in model.named_parameters() if float(p.grad.abs().sum()) == 0.0]
    assert not zero, zero


def test_checkpoint_round_trip_bit_exact(tmp_path, meshes):
    model = _tiny()
    model.set_jacobian_stats(np.linspace(0.5, 1.5, 9), np.linspace(0.1, 0.2, 9))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    mesh = meshes[0]
    z_i, c_i = model.identity_code(mesh["vfeat"], mesh["ops"])
    model.decode(mesh["tri"], torch.zeros(1, Z_E), z_i, c_i).sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "m.pt", model, opt, step=7, meta={"note": "x", "rng": {"a": [1, 2]}})
    raw = torch.load(path, weights_only=True)  # plain tensors and containers only
    assert raw["step"] == 7 and isinstance(raw["model"], dict)
    doc = load_checkpoint(path)
    assert doc["meta"]["note"] == "x" and doc["config"] == model.config
    loaded = load_model(path, device="cpu")
    sd0, sd1 = model.state_dict(), loaded.state_dict()
    assert sd0.keys() == sd1.keys()
    for k in sd0:
        assert torch.equal(sd0[k], sd1[k]), k
    model.eval()
    with torch.no_grad():
        a = model(mesh, torch.full((1, Z_E), 0.3))
        b = loaded(mesh, torch.full((1, Z_E), 0.3))
    assert torch.equal(a, b)
    opt2 = torch.optim.Adam(loaded.parameters(), lr=1e-3)
    opt2.load_state_dict(raw["optimizer"])
    assert not list(tmp_path.glob(".m.*"))  # no temp file left behind


def test_presets_and_cost_model():
    paper = NFR(preset("paper"))
    assert len(paper.dn_e.blocks) == 4 and len(paper.dn_i.blocks) == 2
    assert paper.decoder.first.out_features == 256 and len(paper.decoder.hidden) == 6  # 8 linear layers
    assert all(lin.bias is None for lin in [paper.decoder.first, *paper.decoder.hidden, paper.decoder.out])
    p = count_parameters(paper)
    assert p["total"] == sum(v for k, v in p.items() if k != "total")
    F, w = 7000, 256
    fl = flops_per_frame(paper, F)
    d_in = 6 + C_IMG + Z_I + Z_E
    expected = 2 * F * 6 * w + 2 * (d_in - 6) * w + 6 * 2 * F * w * w + 2 * F * w * 9
    assert fl["decoder"] == expected
    assert fl["per_frame"] == fl["image_cnn"] + fl["expression_encoder"] + fl["decoder"]


def test_reconstruct_is_the_one_forward_pass(meshes):
    """reconstruct() == decode + Poisson, differentiable or not; forward() is reconstruct()."""
    model = _tiny()
    mesh = meshes[0]
    z = torch.randn(2, 128) * 0.1
    with torch.no_grad():
        z_i, c_i = model.identity(mesh)
        ref = mesh.solver.torch_solve(model.decode(mesh.tri, z, z_i, c_i))
        X, Jn = model.reconstruct(mesh, z, return_normalised=True)
        Xn = model.reconstruct(mesh, z, (z_i, c_i), differentiable=False)
    assert torch.allclose(X, ref, atol=1e-5)
    assert np.allclose(Xn, ref.double().numpy(), atol=1e-4)
    assert Jn.shape == (2, mesh.faces.shape[0], 9)
    assert torch.allclose(model(mesh, z), X, atol=1e-6)


def test_device_poisson_solver_matches_the_sparse_one():
    """DevicePoissonSolver (dense Cholesky in torch, the GPU path) = PoissonSolver: values and gradients."""
    from nfrtool.faces.procedural import grid_face
    from nfrtool.geometry.operators import JacobianOperator
    from nfrtool.geometry.poisson import DevicePoissonSolver, PoissonSolver

    v, f = grid_face(n=20)
    sparse = PoissonSolver(v, f)
    dense = DevicePoissonSolver(sparse, "cpu")
    rng = np.random.default_rng(0)
    E = v + 0.2 * rng.normal(size=(2, *v.shape))
    J = torch.tensor(JacobianOperator(v, f)(E), dtype=torch.float32, requires_grad=True)
    a, b = sparse.torch_solve(J), dense.torch_solve(J)
    assert a.shape == b.shape == (2, len(v), 3)
    assert float((a - b).abs().max()) < 1e-5 * float(a.abs().max())
    assert float(b.detach().mean(dim=1).abs().max()) < 1e-5  # zero mean, as the sparse solve
    w = torch.randn_like(a)
    ga, = torch.autograd.grad((a * w).sum(), J)
    gb, = torch.autograd.grad((dense.torch_solve(J) * w).sum(), J)
    assert float((ga - gb).abs().max()) < 1e-5 * float(ga.abs().max())
    one = dense.torch_solve(J[0])
    assert one.shape == (len(v), 3) and torch.allclose(one, b[0])


# --------------------------------------------------------------------------- basis decoder

def _basis(**kw):
    torch.manual_seed(0)
    cfg = dict(width=16, k_eig=16, image_size=32, dec_width=32, dec_depth=3, groups=4, n_freq=3,
               local_features=8, residual_width=16)
    cfg.update(kw)
    return NFR(preset("basis", **cfg))


def test_basis_decoder_is_affine_in_the_codes_and_matches_reconstruct(meshes):
    """J_n(z) = b_0 + sum_k z_k b_k (+ a residual that starts at zero): affine in z, one forward."""
    from nfrtool.nn.model import BasisDecoder

    model = _basis().eval()
    assert model.is_basis and isinstance(model.decoder, BasisDecoder)
    mesh = meshes[1]
    with torch.no_grad():
        B, h = model.bases(mesh)
        assert B.shape == (len(mesh.faces), 1 + Z_E, 9) and h.shape == (len(mesh.faces), 32)
        z = torch.rand(3, Z_E)
        Jn = model.decoder.contract((B, h), z)
        ref = B[:, 0][None] + torch.einsum("bk,fki->bfi", z, B[:, 1:])
        rest = (torch.eye(3).reshape(9) - model.jac_mean) / model.jac_std
        assert torch.allclose(B[:, 0], rest.expand(len(B), 9))  # z = 0 is the neutral by construction
        assert torch.allclose(Jn, ref, atol=1e-6)  # residual output layer starts at zero
        a, b = model.decoder.contract((B, h), z[:1]), model.decoder.contract((B, h), 2 * z[:1])
        c = model.decoder.contract((B, h), torch.zeros(1, Z_E))
        assert torch.allclose(b - c, 2 * (a - c), atol=1e-5)
        X1 = model.reconstruct(mesh, z)
        X2 = model.reconstruct(mesh, z, bases=(B, h))
        assert X1.shape == (3, len(mesh.vertices), 3) and torch.allclose(X1, X2, atol=1e-5)
    # gradients reach the bases MLP, the local DiffusionNet and the identity encoder
    model.train()
    model.reconstruct(mesh, torch.rand(2, Z_E)).square().sum().backward()
    for part in (model.decoder.first, model.dn_f.first, model.dn_i.first):
        assert part.weight.grad is not None and part.weight.grad.abs().sum() > 0
    assert count_parameters(model)["local_features"] > 0


def test_positional_encoding_known_values():
    from nfrtool.nn.model import positional_encoding

    x = torch.tensor([[0.25, 0.0, -0.5]])
    pe = positional_encoding(x, 2)
    assert pe.shape == (1, 12)
    # sin(pi/4), sin(0), sin(-pi/2), sin(pi/2), ... then the cosines
    assert np.allclose(pe[0, :6].numpy(), np.sin(np.pi * np.array([0.25, 0.5, 0.0, 0.0, -0.5, -1.0])), atol=1e-6)
    assert positional_encoding(x, 0).shape == (1, 0)


@pytest.mark.parametrize("share", [0.0, 0.5, 1.0])
def test_fit_codes_recovers_known_weights_from_exact_bases(meshes, monkeypatch, share):
    """Analysis by synthesis with bases equal to a rig's exact Jacobian deltas recovers its weights
    (in either measure, vertices or Jacobians, and blends of them)."""
    from nfrtool.geometry.operators import JacobianOperator
    from nfrtool.nn.codefit import CodeFitParams, fit_codes

    model = _basis().eval()
    mesh = meshes[0]
    V, F = mesh.vertices, mesh.faces
    rng = np.random.default_rng(0)
    c = V[:, :2]
    deltas = np.zeros((53, *V.shape))
    for k in range(53):  # smooth bumps at random places, random directions, 0.2-0.5 cm
        ctr = c[rng.integers(len(c))]
        r2 = ((c - ctr) ** 2).sum(-1) / (0.3 * np.ptp(c, axis=0).max()) ** 2
        deltas[k] = np.exp(-r2)[:, None] * rng.normal(0, 0.3, 3)
    jop = JacobianOperator(V, F)
    J0 = jop(V).reshape(len(F), 9)
    Jk = jop(V[None] + deltas).reshape(53, len(F), 9)
    std, mean = model.jac_std.numpy(), model.jac_mean.numpy()
    B = np.zeros((len(F), 1 + Z_E, 9), np.float32)
    B[:, 0] = (J0 - mean) / std
    B[:, 1:54] = ((Jk - J0[None]) / std).transpose(1, 0, 2)
    bases = (torch.as_tensor(B), torch.zeros(len(F), 32))
    w = np.zeros((4, 53))
    w[:, rng.choice(53, 6, replace=False)] = rng.uniform(0.2, 0.9, (4, 6))
    frames = V[None] + np.einsum("bk,kvd->bvd", w, deltas) + np.array([1.0, -2.0, 0.5])  # translation: no effect
    z = fit_codes(model, mesh, frames, bases=bases, params=CodeFitParams(ridge=1e-8, jacobian_share=share))
    assert z.shape == (4, Z_E) and np.all(z[:, 53:] == 0)
    assert np.abs(z[:, :53] - w).max() < 0.05, np.abs(z[:, :53] - w).max()
    assert z.min() >= 0 and z.max() <= 1
    # the stage-2 extras: the same deltas as extra bases 53..58 of a frame driven only through them
    B2 = B.copy()
    B2[:, 1:54] = 0
    B2[:, 54:60] = B[:, 1:7]
    w2 = rng.uniform(0.2, 0.9, (2, 6))
    fr2 = V[None] + np.einsum("bk,kvd->bvd", w2, deltas[:6])
    z2 = fit_codes(model, mesh, fr2, bases=(torch.as_tensor(B2), bases[1]), params=CodeFitParams(ridge=1e-8, n_extra=6, jacobian_share=share))
    assert np.abs(z2[:, 53:59] - w2).max() < 0.05 and np.all(z2[:, 59:] == 0)
    model.meta = {"train": {"rig_extras": 6}}  # the default: the model's own stage-2 extras
    z3 = fit_codes(model, mesh, fr2, bases=(torch.as_tensor(B2), bases[1]), params=CodeFitParams(ridge=1e-8, jacobian_share=share))
    assert np.allclose(z3, z2)
    with pytest.raises(Exception, match="do not match"):
        fit_codes(model, mesh, frames[:, :10], bases=bases)
    with pytest.raises(Exception, match="basis decoder"):
        fit_codes(_tiny(), mesh, frames)



def test_vertex_space_code_fit_sees_what_the_solve_integrates(meshes):
    """Bases that no deformation has exactly (per-triangle noise on the Jacobians): frames decoded
    from them through the Poisson solve give back their weights in vertex space (the fit's defining
    property), not in Jacobian space (it cannot see what the solve integrates)."""
    from nfrtool.nn.codefit import CodeFitParams, fit_codes

    model = _basis().eval()
    mesh = meshes[0]
    F = len(mesh.faces)
    rng = np.random.default_rng(3)
    std, mean = model.jac_std.numpy(), model.jac_mean.numpy()
    B = np.zeros((F, 1 + Z_E, 9), np.float32)
    B[:, 0] = (np.eye(3).reshape(9) - mean) / std
    B[:, 1:54] = rng.normal(0, 0.05, (F, 53, 9)) / std + rng.normal(0, 0.1, (1, 53, 9)) / std
    bases = (torch.as_tensor(B), torch.zeros(F, 32))
    w = np.zeros((3, 53))
    w[:, rng.choice(53, 5, replace=False)] = rng.uniform(0.2, 0.8, (3, 5))
    zt = torch.as_tensor(np.c_[w, np.zeros((3, Z_E - 53))], dtype=torch.float32)
    with torch.no_grad():
        frames = model.reconstruct(mesh, zt, bases=bases, differentiable=False)
    frames = np.asarray(frames, np.float64)
    zv = fit_codes(model, mesh, frames, bases=bases, params=CodeFitParams(ridge=1e-8, n_extra=0, jacobian_share=0.0))
    zj = fit_codes(model, mesh, frames, bases=bases, params=CodeFitParams(ridge=1e-8, n_extra=0, jacobian_share=1.0))
    ev, ej = np.abs(zv[:, :53] - w).max(), np.abs(zj[:, :53] - w).max()
    assert ev < 0.02 < ej, (ev, ej)
    from nfrtool.nn.codefit import CodeFitter

    fitter = CodeFitter(model, mesh, bases=bases, params=CodeFitParams(ridge=1e-8, n_extra=0, jacobian_share=0.0))
    np.testing.assert_allclose(np.concatenate([fitter(frames[:2]), fitter(frames[2])]), zv)  # prepared once, batches alike
    with pytest.raises(Exception, match="vertex weights"):
        fit_codes(model, mesh, frames, bases=bases, vertex_weights=np.zeros(len(mesh.vertices)),
                  params=CodeFitParams(jacobian_share=0.0))
    with pytest.raises(Exception, match="jacobian_share"):
        fit_codes(model, mesh, frames, bases=bases, params=CodeFitParams(jacobian_share=1.5))


def test_code_fit_weights_are_area_times_root_template_density():
    from nfrtool.nn.codefit import code_fit_weights

    a = np.array([1.0, 2.0, 4.0])
    assert np.allclose(code_fit_weights(a), a)
    assert np.allclose(code_fit_weights(a, np.array([1.0, 4.0, 16.0])), [1.0, 1.0, 1.0])
    assert np.allclose(code_fit_weights(a, np.full(3, 4.0)), a / 2)

def test_basis_checkpoint_round_trip(tmp_path, meshes):
    model = _basis().eval()
    path = save_checkpoint(tmp_path / "b.pt", model, step=3)
    back = load_model(path, device="cpu")
    assert back.is_basis and back.config.decoder == "basis"
    z = torch.rand(2, Z_E)
    with torch.no_grad():
        assert torch.equal(model.reconstruct(meshes[0], z), back.reconstruct(meshes[0], z))
    with pytest.raises(Exception, match="unknown decoder"):
        NFR(preset("tiny", decoder="cubic"))


def test_basis_decoder_reads_template_points_when_given(meshes):
    """With ``template_points`` the position input is each triangle's place on the mean face, not
    the mesh's own (so an identity's proportions do not move the field); without, the canonical
    centroid (the centred mesh plus its offset)."""
    import copy

    model = _basis().eval()
    mesh = copy.copy(meshes[0])
    with torch.no_grad():
        plain = model.triangle_input(mesh)
        cen = mesh.vertices[mesh.faces].mean(axis=1) + mesh.offset
        assert np.allclose(plain[:, :3].numpy(), 0.1 * cen, atol=1e-5)
        mesh.template_points = mesh.vertices * 1.3 + 2.0
        placed = model.triangle_input(mesh)
        assert np.allclose(placed[:, :3].numpy(), 0.1 * mesh.template_points[mesh.faces].mean(axis=1), atol=1e-5)
        assert torch.allclose(placed[:, 3:6], plain[:, 3:6])  # normals are the mesh's own
        assert not torch.allclose(model.bases(mesh)[0], model.bases(meshes[0])[0])


def _deformed_batch(mesh, n=16, seed=0):
    """(n, V, 6 + C_IMG) expression inputs: the mesh with a smooth bump of random height near one spot."""
    from nfrtool.nn.inputs import mesh_features

    rng = np.random.default_rng(seed)
    V = np.asarray(mesh.vertices, np.float64)
    spot = V[np.argmax(V[:, 1])]
    w = np.exp(-np.linalg.norm(V - spot, axis=1) ** 2 / (2 * (0.15 * np.ptp(V[:, 0])) ** 2))
    X = []
    for h in rng.uniform(0, 1.0, n):
        P = V + h * w[:, None] * [0.0, 0.0, 1.0]
        X.append(mesh_features(P, mesh.faces.cpu().numpy() if hasattr(mesh.faces, "cpu") else mesh.faces)[0])
    x = torch.as_tensor(np.stack(X))
    return torch.cat([x, torch.zeros(n, x.shape[1], C_IMG)], dim=-1)


def test_pooled_expression_head_sees_a_local_expression(meshes):
    """A local bump changes the paper's global-mean head's codes by ~1e-3 of their size; the pooled,
    normalised head's by order one. After recalibration one frame encodes as it does in a batch."""
    from nfrtool.nn.model import PooledExpressionEncoder

    m = meshes[0]
    x = _deformed_batch(m)
    spread = {}
    for head in ("mean", "pooled"):
        model = _tiny(expr_head=head, use_image=False)
        model.train()
        with torch.no_grad():
            z = model.dn_e(x, m.ops)
        spread[head] = float(z.std(dim=0).mean() / z.abs().mean().clamp_min(1e-12))
    assert spread["pooled"] > 100 * spread["mean"] and spread["pooled"] > 0.1  # measured 0.26 and 0.0011
    model = _tiny(expr_head="pooled", use_image=False)
    enc = model.dn_e
    assert isinstance(enc, PooledExpressionEncoder)
    with torch.no_grad():
        enc.recalibrate([enc.pooled(x, m.ops)])
        model.eval()
        batch = enc(x, m.ops)
        one = torch.stack([enc(x[i], m.ops)[0] for i in range(3)])
    assert torch.allclose(one, batch[:3], atol=1e-5)
    with pytest.raises(Exception, match="expression head"):
        _tiny(expr_head="attention")


def test_pooled_head_checkpoint_round_trip(tmp_path, meshes):
    """The pooled head's normalisation statistics travel with the checkpoint; older checkpoints (no
    expr_head in their config) load with the paper's head."""
    from nfrtool.nn.model import ModelConfig

    m = meshes[0]
    model = _tiny(expr_head="pooled", use_image=False)
    x = _deformed_batch(m, n=4)
    with torch.no_grad():
        model.dn_e.recalibrate([model.dn_e.pooled(x, m.ops)])
    model.eval()
    save_checkpoint(tmp_path / "p.pt", model, None, 3)
    back = load_model(tmp_path / "p.pt", device="cpu")
    back.eval()
    with torch.no_grad():
        assert torch.equal(model.dn_e(x, m.ops), back.dn_e(x, m.ops))
    old = {k: v for k, v in dataclasses.asdict(ModelConfig()).items() if k != "expr_head"}
    assert ModelConfig.from_dict(old).expr_head == "mean"


def test_expression_codes_normalise_several_meshes_together(meshes):
    """expression_codes: the pooled head normalises the frames of several meshes (identities) as one
    batch; the paper's head codes each group on its own, as expression_code does."""
    a, b = meshes
    xa, xb = _deformed_batch(a, n=3, seed=1)[..., :6], _deformed_batch(b, n=2, seed=2)[..., :6]
    for head in ("pooled", "mean"):
        model = _tiny(expr_head=head, use_image=False)
        model.train()
        with torch.no_grad():
            za, zb = model.expression_codes([(xa, a.ops, None), (xb, b.ops, None)])
            if head == "pooled":
                enc = model.dn_e
                g = torch.cat([enc.pooled(model._dn_input(xa, model.image_code(None, 3)), a.ops),
                               enc.pooled(model._dn_input(xb, model.image_code(None, 2)), b.ops)])
                want = torch.split(enc.from_pooled(g), [3, 2])
            else:
                want = (model.expression_code(xa, a.ops), model.expression_code(xb, b.ops))
        assert za.shape == (3, Z_E) and zb.shape == (2, Z_E)
        assert torch.allclose(za, want[0], atol=1e-6) and torch.allclose(zb, want[1], atol=1e-6)
