"""The NFR network (Neural Face Rigging, SIGGRAPH 2023): encoders, Jacobian decoder, checkpoints.

Architecture (paper Sec. "Architecture"; what the paper leaves open, as the authors' public release does it):

* :class:`ImageEncoder` (``CNN``): front rendering (RGB, optionally + depth) -> code c (128).
  Four 4x4 stride-2 weight-normalised convolutions (16, 32, 64, 128 channels, LeakyReLU 0.2),
  a global average pool (so any image size works) and a linear layer to 128.
* ``DN_i`` (identity encoder): DiffusionNet, 2 blocks, on per-vertex [position, normal] of the
  neutral M_i concatenated with c_i broadcast to the vertices; mass-weighted global mean -> z_i (100).
* ``DN_e`` (expression encoder): DiffusionNet, 4 blocks, same input built from the expression
  mesh M_e and its own image code c_e; global mean -> z_e (128) = [z_FACS (53), z_ext (75)].
  ``ModelConfig.expr_head = "pooled"`` (:class:`PooledExpressionEncoder`) instead pools the per-vertex
  features by their mean and maximum and standardises the pooled features (batch normalisation)
  before a two-layer head: an expression moves a few per cent of the face, so its trace in a global
  mean of per-vertex features is ~1e-3 of their spread, and the paper's head stays static on CPU
  budgets (measured: code motion 0.001 after 300 steps on one identity; 0.32 with this head).
* decoder (NJF): MLP over triangles of M_i; input [centroid (3), normal (3), c_i, z_i, z_e];
  bias-free linear layers, GroupNorm(32) + ReLU after each hidden layer; output 9 = 3x3
  Jacobian in *normalised* units, un-normalised with the stored training mean/std buffers
  (``jac_mean``, ``jac_std``) before the Poisson solve.

The decoder's first layer is applied as ``W_tri @ tri_features + W_code @ codes``: the same
linear map as on the concatenated input, but the code part is computed once per frame
instead of once per triangle.

Geometry is in centimetres, centred (mean subtracted) by :func:`prepare_mesh`.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
from torch import nn

from nfrtool.core.errors import UsageError
from nfrtool.nn.diffusionnet import DiffusionNet, Operators
from nfrtool.nn.inputs import POSITION_SCALE, PreparedMesh, mesh_features

__all__ = ['ModelConfig', 'PRESETS', 'preset', 'ImageEncoder', 'NFR', 'BasisDecoder', 'PooledExpressionEncoder', 'FeatureGrid', 'GRID_BOX_DM', 'positional_encoding', 'Z_E', 'Z_I', 'C_IMG']

Z_E = 128  #: expression code size (first 53 = z_FACS)
Z_I = 100  #: identity code size
C_IMG = 128  #: image code size


@dataclass
class ModelConfig:
    """Network sizes. ``use_image=False`` replaces the image codes by zeros (no renderer needed)."""

    width: int = 128  #: DiffusionNet width
    n_blocks_e: int = 4  #: expression encoder blocks
    n_blocks_i: int = 2  #: identity encoder blocks
    k_eig: int = 128  #: Laplacian eigenpairs for the DiffusionNet operators
    image_size: int = 256  #: rendering size for the CNN
    image_channels: int = 3  #: 3 = RGB (as the released code), 4 = RGB + depth
    use_image: bool = True
    dec_width: int = 256
    dec_depth: int = 8  #: linear layers in the decoder MLP (depth-1 hidden layers + output)
    groups: int = 32  #: GroupNorm groups (clamped to divide dec_width)
    decoder: str = "mlp"  #: "mlp" (the paper's per-triangle MLP) or "basis" (rig-structured, see BasisDecoder)
    n_freq: int = 6  #: basis decoder: Fourier frequencies of the centroid positional encoding
    local_features: int = 32  #: basis decoder: per-triangle DiffusionNet features of the neutral (0 = off)
    residual_width: int = 64  #: basis decoder: width of the non-linear residual on the codes (0 = off)
    grid_levels: int = 3  #: basis decoder: levels of the canonical-space feature grid (0 = off)
    grid_base: int = 16  #: basis decoder: resolution of the coarsest level (doubling per level)
    grid_channels: int = 8  #: basis decoder: features per level
    expr_head: str = "mean"  #: DN_e's output: "mean" (the paper's global mean) or "pooled" (PooledExpressionEncoder)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise UsageError(f"unknown model config keys: {', '.join(sorted(unknown))}")
        return cls(**d)

    def as_dict(self) -> dict:
        return asdict(self)


#: tiny: minutes on 2 CPU cores; small: a laptop-sized model; paper: the paper's sizes.
PRESETS: dict[str, ModelConfig] = {
    "tiny": ModelConfig(width=32, n_blocks_e=2, n_blocks_i=1, k_eig=32, image_size=64, dec_width=64,
                        dec_depth=4, groups=8),
    "small": ModelConfig(width=64, n_blocks_e=4, n_blocks_i=2, k_eig=64, image_size=128, dec_width=128,
                         dec_depth=6, groups=16),
    "paper": ModelConfig(),
    # rig-structured decoder (per-triangle bases x z_e), trained on the rig's exact Jacobian bases
    "basis": ModelConfig(width=64, n_blocks_e=4, n_blocks_i=2, k_eig=64, image_size=128, dec_width=256,
                         dec_depth=4, groups=16, decoder="basis"),
}


def preset(name: str, **overrides) -> ModelConfig:
    if name not in PRESETS:
        raise UsageError(f"unknown preset {name!r} (use {', '.join(PRESETS)})")
    return replace(PRESETS[name], **overrides)


# --------------------------------------------------------------------------- parts

class ImageEncoder(nn.Module):
    """(B, C, H, W) rendering -> (B, 128) code; any H, W >= 16."""

    def __init__(self, in_channels: int = 3, code: int = C_IMG, channels=(16, 32, 64, 128)):
        super().__init__()
        wn = nn.utils.parametrizations.weight_norm
        layers: list[nn.Module] = []
        c = in_channels
        for co in channels:
            layers += [wn(nn.Conv2d(c, co, kernel_size=4, stride=2, padding=1)), nn.LeakyReLU(0.2)]
            c = co
        self.convs = nn.Sequential(*layers)
        self.fc = nn.Linear(c, code)
        self.in_channels = in_channels

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        if img.dim() == 3:
            img = img.unsqueeze(0)
        h = self.convs(img[:, : self.in_channels])
        return self.fc(h.mean(dim=(2, 3)))


class PooledExpressionEncoder(nn.Module):
    """DN_e with a pooled, standardised head: DiffusionNet per-vertex features (width) -> [mass-weighted
    mean, maximum] over the vertices (2 width) -> BatchNorm -> Linear -> ReLU -> Linear -> z_e.

    The batch normalisation is what lets the head see an expression at all (module docstring). In
    evaluation mode it uses running statistics: :meth:`recalibrate` recomputes them over frames with the
    final weights (training ends with it), so one mesh encodes as it would in a batch."""

    def __init__(self, c_in: int, c_out: int, width: int, n_block: int):
        super().__init__()
        self.c_in, self.c_out, self.width, self.n_block = c_in, c_out, width, n_block
        self.dn = DiffusionNet(c_in, width, width=width, n_block=n_block, outputs_at="vertices")
        self.norm = nn.BatchNorm1d(2 * width)
        self.head = nn.Sequential(nn.Linear(2 * width, 2 * width), nn.ReLU(), nn.Linear(2 * width, c_out))

    def pooled(self, x: torch.Tensor, ops: Operators) -> torch.Tensor:
        """(B, 2 width) pooled per-vertex features of x (B, V, c_in)."""
        h = self.dn(x if x.dim() == 3 else x[None], ops)  # (B, V, width)
        w = ops.mass / ops.mass.sum()
        return torch.cat([torch.einsum("bvc,v->bc", h, w), h.amax(dim=1)], dim=-1)

    def forward(self, x: torch.Tensor, ops: Operators) -> torch.Tensor:
        return self.from_pooled(self.pooled(x, ops))

    def from_pooled(self, g: torch.Tensor) -> torch.Tensor:
        """(B, 2 width) pooled features -> (B, c_out) codes (normalised with the batch's statistics in
        training, with the running ones in evaluation or for a single frame). Train on batches that mix
        identities (:meth:`NFR.expression_codes`): a batch of one identity's frames normalises its
        identity away, which no single mesh can do at inference (measured: codes moving at random,
        correlation 0.09 with the truth)."""
        if self.training and g.shape[0] == 1:  # one frame has no batch statistics: use the running ones
            g = nn.functional.batch_norm(g, self.norm.running_mean, self.norm.running_var, self.norm.weight,
                                         self.norm.bias, False, 0.0, self.norm.eps)
        else:
            g = self.norm(g)
        return self.head(g)

    @torch.no_grad()
    def recalibrate(self, pooled: list[torch.Tensor]) -> None:
        """Set the normalisation's running mean and variance to those of ``pooled`` [(B, 2 width)]
        (from :meth:`pooled` with the current weights)."""
        g = torch.cat(pooled, dim=0)
        self.norm.running_mean.copy_(g.mean(dim=0))
        self.norm.running_var.copy_(g.var(dim=0, unbiased=True) if len(g) > 1 else torch.ones_like(g[0]))


class JacobianDecoder(nn.Module):
    """Per-triangle MLP: [tri features (6), codes (c_i, z_i, z_e)] -> 9 (normalised Jacobian)."""

    def __init__(self, n_tri: int, n_code: int, width: int, depth: int, groups: int):
        super().__init__()
        if depth < 2:
            raise UsageError("decoder depth must be >= 2")
        g = max(1, min(groups, width))
        while width % g:
            g -= 1
        self.n_tri, self.n_code = n_tri, n_code
        self.first = nn.Linear(n_tri + n_code, width, bias=False)
        self.norms = nn.ModuleList([nn.GroupNorm(g, width)])
        self.hidden = nn.ModuleList()
        for _ in range(depth - 2):
            self.hidden.append(nn.Linear(width, width, bias=False))
            self.norms.append(nn.GroupNorm(g, width))
        self.out = nn.Linear(width, 9, bias=False)

    def forward(self, tri: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """tri (F, 6), codes (B, n_code) -> (B, F, 9)."""
        W = self.first.weight
        h = (tri @ W[:, : self.n_tri].T)[None] + (codes @ W[:, self.n_tri:].T)[:, None]  # (B,F,w)
        B, F, w = h.shape
        h = h.reshape(B * F, w)
        h = torch.relu(self.norms[0](h))
        for lin, norm in zip(self.hidden, self.norms[1:]):
            h = torch.relu(norm(lin(h)))
        return self.out(h).reshape(B, F, 9)


#: the canonical-frame box (decimetres, ICT FaceKit's frame: +y up, +z forward) the basis decoder's
#: feature grid covers: the face, jaw and chin; positions outside read the grid's border
GRID_BOX_DM = ((-1.1, -1.6, -0.4), (1.1, 1.1, 1.5))


class FeatureGrid(nn.Module):
    """Multi-resolution dense 3D feature grids over :data:`GRID_BOX_DM`, trilinearly interpolated:
    (N, 3) canonical positions (dm) -> (N, levels x channels). Grids fit a localised field (the
    rig's per-triangle bases) in far fewer steps than an MLP on positional encodings alone."""

    def __init__(self, levels: int = 3, base: int = 16, channels: int = 8):
        super().__init__()
        self.grids = nn.ParameterList([nn.Parameter(torch.randn(1, channels, r, r, r) * 1e-2)
                                       for r in (base * 2 ** k for k in range(levels))])
        lo, hi = (torch.tensor(b, dtype=torch.float32) for b in GRID_BOX_DM)
        self.register_buffer("lo", lo)
        self.register_buffer("hi", hi)
        self.out_features = levels * channels

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        import torch.nn.functional as Fn

        u = (2 * (p - self.lo) / (self.hi - self.lo) - 1).clamp(-1, 1)
        u = u[:, [2, 1, 0]][None, :, None, None, :]  # grid_sample's (x, y, z) index (W, H, D)
        return torch.cat([Fn.grid_sample(g, u, align_corners=True)[0, :, :, 0, 0].T for g in self.grids], dim=-1)


def positional_encoding(x: torch.Tensor, n_freq: int) -> torch.Tensor:
    """(…, D) -> (…, 2 D n_freq) [sin, cos](2^k pi x), k < n_freq (x in decimetres)."""
    if n_freq <= 0:
        return x[..., :0]
    f = (2.0 ** torch.arange(n_freq, device=x.device, dtype=x.dtype)) * math.pi
    a = (x[..., None] * f).flatten(-2)
    return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


class BasisDecoder(nn.Module):
    """Rig-structured Jacobian decoder: J_n(f) = b_0(f) + sum_k z_k b_k(f) + r(f, z).

    The bases b_0..b_K (K = ``n_code`` = |z_e|) of triangle f come from an MLP over the triangle's
    input (canonical centroid, its positional encoding and feature-grid features, normal, local
    DiffusionNet features) and the identity
    codes (c_i, z_i): computed once per neutral, every frame is then a contraction with z_e
    (:meth:`bases`, :meth:`contract`). ``r`` is a small non-linear residual on (trunk features, z_e)
    whose output layer starts at zero. Units: normalised Jacobians (see ``NFR.jac_mean/jac_std``).
    """

    def __init__(self, n_tri: int, n_id: int, n_code: int, width: int, depth: int, groups: int,
                 residual_width: int = 64):
        super().__init__()
        if depth < 2:
            raise UsageError("decoder depth must be >= 2")
        self.n_tri, self.n_id, self.n_code = n_tri, n_id, n_code
        self.first = nn.Linear(n_tri + n_id, width)
        self.hidden = nn.ModuleList(nn.Linear(width, width) for _ in range(depth - 2))  # no norms: fits faster
        self.out = nn.Linear(width, (1 + n_code) * 9)
        with torch.no_grad():  # bases start small: the first steps do not fight a random rig
            self.out.weight.mul_(0.1)
            self.out.bias.zero_()
        self.residual = None
        if residual_width:
            self.residual = nn.Sequential(nn.Linear(width + n_code, residual_width), nn.ReLU(),
                                          nn.Linear(residual_width, 9))
            with torch.no_grad():
                self.residual[-1].weight.zero_()
                self.residual[-1].bias.zero_()

    def bases(self, tri: torch.Tensor, id_codes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tri (F, n_tri), id_codes (n_id,) or (1, n_id) -> (bases (F, 1+K, 9), trunk features (F, width))."""
        W = self.first.weight
        h = tri @ W[:, : self.n_tri].T + (id_codes.reshape(1, -1) @ W[:, self.n_tri:].T) + self.first.bias
        h = torch.relu(h)
        for lin in self.hidden:
            h = torch.relu(lin(h))
        return self.out(h).reshape(len(tri), 1 + self.n_code, 9), h

    def contract(self, bases: tuple[torch.Tensor, torch.Tensor], z: torch.Tensor) -> torch.Tensor:
        """Bases from :meth:`bases`, codes z (B, K) -> (B, F, 9)."""
        Bk, h = bases
        Jn = Bk[:, 0][None] + torch.einsum("bk,fki->bfi", z, Bk[:, 1:])
        if self.residual is not None:
            F, w = h.shape
            x = torch.cat([h[None].expand(len(z), F, w), z[:, None, :].expand(len(z), F, z.shape[-1])], dim=-1)
            Jn = Jn + self.residual(x)
        return Jn


class NFR(nn.Module):
    """Neural Face Rigging network; see the module docstring."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = cfg = config or ModelConfig()
        self.cnn = ImageEncoder(cfg.image_channels) if cfg.use_image else None
        self.dn_i = DiffusionNet(6 + C_IMG, Z_I, width=cfg.width, n_block=cfg.n_blocks_i, outputs_at="global_mean")
        if cfg.expr_head == "pooled":
            self.dn_e = PooledExpressionEncoder(6 + C_IMG, Z_E, cfg.width, cfg.n_blocks_e)
        elif cfg.expr_head == "mean":
            self.dn_e = DiffusionNet(6 + C_IMG, Z_E, width=cfg.width, n_block=cfg.n_blocks_e, outputs_at="global_mean")
        else:
            raise UsageError(f"unknown expression head {cfg.expr_head!r} (use mean or pooled)")
        self.dn_f = self.grid = None
        if cfg.decoder == "basis":
            if cfg.local_features:
                self.dn_f = DiffusionNet(6, cfg.local_features, width=cfg.width, n_block=2, outputs_at="faces")
            self.grid = FeatureGrid(cfg.grid_levels, cfg.grid_base, cfg.grid_channels) if cfg.grid_levels else None
            n_tri = 6 + 6 * cfg.n_freq + cfg.local_features + (self.grid.out_features if self.grid is not None else 0)
            self.decoder = BasisDecoder(n_tri, C_IMG + Z_I, Z_E, cfg.dec_width, cfg.dec_depth, cfg.groups,
                                        cfg.residual_width)
        elif cfg.decoder == "mlp":
            self.decoder = JacobianDecoder(6, C_IMG + Z_I + Z_E, cfg.dec_width, cfg.dec_depth, cfg.groups)
        else:
            raise UsageError(f"unknown decoder {cfg.decoder!r} (use mlp or basis)")
        self.register_buffer("jac_mean", torch.eye(3).reshape(9).clone())
        self.register_buffer("jac_std", torch.ones(9))

    @property
    def device(self) -> torch.device:
        return self.jac_mean.device

    def set_jacobian_stats(self, mean, std) -> None:
        """Per-channel (9,) statistics of training Jacobians (std floored at 1e-3)."""
        m = torch.as_tensor(np.asarray(mean, np.float32).reshape(9), device=self.device)
        s = torch.as_tensor(np.maximum(np.asarray(std, np.float32).reshape(9), 1e-3), device=self.device)
        self.jac_mean.copy_(m)
        self.jac_std.copy_(s)

    def normalise_jacobians(self, J: torch.Tensor) -> torch.Tensor:
        return (J.reshape(*J.shape[:-2], 9) - self.jac_mean) / self.jac_std

    # -- codes
    def image_code(self, image: torch.Tensor | None, batch: int) -> torch.Tensor:
        """(B, C, H, W) or (C, H, W) rendering -> (B, 128); zeros when images are off."""
        if self.cnn is None or image is None:
            return torch.zeros(batch, C_IMG, device=self.device)
        return self.cnn(image.to(self.device))

    def _dn_input(self, vfeat: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        if vfeat.dim() == 2:
            vfeat = vfeat[None]
        B, V, _ = vfeat.shape
        if c.shape[0] != B:
            c = c.expand(B, -1)
        return torch.cat([vfeat, c[:, None, :].expand(B, V, C_IMG)], dim=-1)

    def identity_code(self, vfeat: torch.Tensor, ops: Operators, image: torch.Tensor | None = None):
        """Neutral mesh per-vertex [pos, normal] (V,6) or (B,V,6) -> (z_i (B,100), c_i (B,128))."""
        B = 1 if vfeat.dim() == 2 else vfeat.shape[0]
        c_i = self.image_code(image, B)
        return self.dn_i(self._dn_input(vfeat, c_i), ops), c_i

    def expression_code(self, vfeat: torch.Tensor, ops: Operators, image: torch.Tensor | None = None):
        """Expression mesh per-vertex [pos, normal] (B,V,6) (+ its renderings (B,C,H,W)) -> z_e (B,128)."""
        B = 1 if vfeat.dim() == 2 else vfeat.shape[0]
        c_e = self.image_code(image, B)
        return self.dn_e(self._dn_input(vfeat, c_e), ops)

    def expression_codes(self, groups: list) -> list[torch.Tensor]:
        """Codes of several meshes' frames in one batch: ``groups`` [(vfeat (B_g, V_g, 6), ops_g, image_g or
        None)] -> [z_e (B_g, 128)]. With the pooled head the normalisation sees all groups at once (frames
        of several identities); with the paper's head it is :meth:`expression_code` per group."""
        if not isinstance(self.dn_e, PooledExpressionEncoder):
            return [self.expression_code(v, o, im) for v, o, im in groups]
        pooled = []
        for v, o, im in groups:
            B = 1 if v.dim() == 2 else v.shape[0]
            pooled.append(self.dn_e.pooled(self._dn_input(v, self.image_code(im, B)), o))
        z = self.dn_e.from_pooled(torch.cat(pooled, dim=0))
        return list(torch.split(z, [len(g) for g in pooled]))

    # -- decoder
    @property
    def is_basis(self) -> bool:
        """Rig-structured decoder (:class:`BasisDecoder`)?"""
        return isinstance(self.decoder, BasisDecoder)

    def triangle_input(self, mesh: PreparedMesh) -> torch.Tensor:
        """Per-triangle decoder input of a prepared neutral: (F, 6) [centroid, normal] for the MLP
        decoder; for the basis decoder [position, normal, the position's encoding and grid
        features, local DiffusionNet features], the position being the triangle's place on the
        mean ICT face (``mesh.template_points``) or else its canonical-frame centroid."""
        if not self.is_basis:
            return mesh.tri
        tri = mesh.tri.to(self.device)
        tp = getattr(mesh, "template_points", None)
        if tp is not None:  # the triangle's place on the mean ICT face (identity and pose factored out)
            c = np.asarray(tp, np.float64)[mesh.faces].mean(axis=1) * POSITION_SCALE
            p = torch.as_tensor(c, dtype=torch.float32, device=self.device)
        else:  # canonical-frame centroids (the mesh was centred by prepare_mesh: add its offset back)
            off = torch.as_tensor(np.asarray(mesh.offset, np.float32) * POSITION_SCALE, device=self.device)
            p = tri[:, :3] + off
        parts = [p, tri[:, 3:], positional_encoding(p, self.config.n_freq)]
        if self.grid is not None:
            parts.append(self.grid(p))
        if self.dn_f is not None:
            parts.append(self.dn_f(mesh.vfeat.to(self.device), mesh.ops))
        return torch.cat(parts, dim=-1)

    def bases(self, mesh: PreparedMesh, identity=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Basis decoder only: (bases (F, 1+128, 9), trunk features) of a prepared neutral, computed
        once and reused for every frame (``reconstruct(..., bases=...)``, :meth:`fit_codes`)."""
        if not self.is_basis:
            raise UsageError("bases() needs a model with the basis decoder")
        z_i, c_i = identity if identity is not None else self.identity(mesh)
        return self.bases_from(self.triangle_input(mesh), z_i, c_i)

    def bases_from(self, tri: torch.Tensor, z_i: torch.Tensor, c_i: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`bases` from a triangle input and identity codes. b_0 is the rest Jacobian (the
        identity, normalised) by construction: the decoder decodes relative to the neutral it runs
        on, so z = 0 gives back that neutral exactly; the network's own b_0 channel is unused."""
        Bk, h = self.decoder.bases(tri.to(self.device), torch.cat([c_i.reshape(-1), z_i.reshape(-1)]))
        rest = ((torch.eye(3, device=self.device).reshape(9) - self.jac_mean) / self.jac_std).to(Bk.dtype)
        return torch.cat([rest.expand(len(Bk), 1, 9), Bk[:, 1:]], dim=1), h

    def decode_normalised(self, tri: torch.Tensor, z_e: torch.Tensor, z_i: torch.Tensor,
                          c_i: torch.Tensor) -> torch.Tensor:
        """(B, F, 9) Jacobians in normalised units (``tri``: :meth:`triangle_input`)."""
        z_e = z_e.reshape(-1, Z_E)
        if self.is_basis:
            return self.decoder.contract(self.bases_from(tri, z_i, c_i), z_e)
        B = z_e.shape[0]
        z_i = z_i.reshape(-1, Z_I).expand(B, -1)
        c_i = c_i.reshape(-1, C_IMG).expand(B, -1)
        return self.decoder(tri.to(self.device), torch.cat([c_i, z_i, z_e], dim=-1))

    def decode(self, tri: torch.Tensor, z_e: torch.Tensor, z_i: torch.Tensor, c_i: torch.Tensor) -> torch.Tensor:
        """Per-triangle features (F,6) of M_i, z_e (B,128), z_i, c_i -> Jacobians (B,F,3,3)."""
        n = self.decode_normalised(tri, z_e, z_i, c_i)
        J = n * self.jac_std + self.jac_mean
        return J.reshape(*J.shape[:-1], 3, 3)

    def identity(self, mesh: PreparedMesh) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_i (1,100), c_i (1,128)) of a prepared neutral mesh."""
        return self.identity_code(mesh.vfeat, mesh.ops, mesh.image)

    def reconstruct(self, mesh: PreparedMesh, z_e: torch.Tensor, identity=None, *,
                    return_normalised: bool = False, differentiable: bool = True, bases=None):
        """THE forward pass (training, validation, evaluation and the back end all use it).

        Codes z_e (B,128) -> per-triangle Jacobians -> Poisson solve on ``mesh`` -> vertices
        (B,V,3), zero mean, cm. ``identity``: (z_i, c_i) when already computed (else from ``mesh``).
        ``differentiable=False`` solves in float64 numpy (no autograd) and returns an array;
        ``return_normalised`` also returns the normalised Jacobians (B,F,9) (the L_g loss target).
        ``bases``: the basis decoder's :meth:`bases` of ``mesh`` when already computed.
        """
        J, Jn = self.jacobians(mesh, z_e, identity, bases=bases)
        if differentiable:
            X = mesh.solver.torch_solve(J)
        else:
            X = mesh.solver.solve(J.detach().cpu().double().numpy())
        return (X, Jn) if return_normalised else X

    def jacobians(self, mesh: PreparedMesh, z_e: torch.Tensor, identity=None, *, bases=None):
        """Codes z_e (B,128) -> (Jacobians (B,F,3,3), normalised Jacobians (B,F,9)) on ``mesh``
        (the decoder half of :meth:`reconstruct`; ``identity`` and ``bases`` as there)."""
        if self.is_basis:
            if bases is None:
                bases = self.bases(mesh, identity)
            Jn = self.decoder.contract(bases, z_e.reshape(-1, Z_E).to(self.device))
        else:
            z_i, c_i = identity if identity is not None else self.identity(mesh)
            Jn = self.decode_normalised(mesh.tri, z_e, z_i, c_i)
        return (Jn * self.jac_std + self.jac_mean).reshape(*Jn.shape[:-1], 3, 3), Jn

    def forward(self, mesh: PreparedMesh, z_e: torch.Tensor) -> torch.Tensor:
        """Deform a prepared mesh (see :func:`prepare_mesh`) with codes z_e (B,128) -> vertices (B,V,3)."""
        return self.reconstruct(mesh, z_e)

    def encode_expression_mesh(self, mesh: dict, vertices, renderer=None) -> torch.Tensor:
        """z_e (B,128) of expression frames (B,V,3) sharing ``mesh``'s topology (uses its operators)."""
        V = np.asarray(vertices, np.float64)
        if V.ndim == 2:
            V = V[None]
        V = V - V.mean(axis=1, keepdims=True)
        vf = torch.as_tensor(np.stack([mesh_features(v, mesh.faces)[0] for v in V]), device=self.device)
        img = None
        if self.cnn is not None and renderer is not None:
            img = torch.as_tensor(renderer.render_batch(list(V), mesh.faces), device=self.device)
        return self.expression_code(vf, mesh.ops, img)
