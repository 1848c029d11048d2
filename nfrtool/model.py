"""The NFR network (Neural Face Rigging, SIGGRAPH 2023): encoders, Jacobian decoder, checkpoints.

Architecture (paper Sec. "Architecture"; what the paper leaves open, as the authors' public release does it):

* :class:`ImageEncoder` (``CNN``): front rendering (RGB, optionally + depth) -> code c (128).
  Four 4x4 stride-2 weight-normalised convolutions (16, 32, 64, 128 channels, LeakyReLU 0.2),
  a global average pool (so any image size works) and a linear layer to 128.
* ``DN_i`` (identity encoder): DiffusionNet, 2 blocks, on per-vertex [position, normal] of the
  neutral M_i concatenated with c_i broadcast to the vertices; mass-weighted global mean -> z_i (100).
* ``DN_e`` (expression encoder): DiffusionNet, 4 blocks, same input built from the expression
  mesh M_e and its own image code c_e; global mean -> z_e (128) = [z_FACS (53), z_ext (75)].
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

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .aus import N_AU
from .core.fs import atomic_path
from .diffusionnet import DiffusionNet, Operators, compute_operators
from .errors import NfrError, UsageError
from .geometry import PoissonSolver, face_centroids, face_normals, vertex_normals

__all__ = ["ModelConfig", "PRESETS", "preset", "ImageEncoder", "NFR", "PreparedMesh", "prepare_mesh", "mesh_features",
           "default_device", "save_checkpoint", "load_checkpoint", "load_model", "count_parameters",
           "flops_per_frame", "BasisDecoder", "FeatureGrid", "GRID_BOX_DM", "positional_encoding", "fit_codes", "CodeFitter", "CodeFitParams", "code_fit_weights", "Z_E", "Z_I", "C_IMG", "torch_vertex_normals", "DevicePoissonSolver"]

Z_E = 128  #: expression code size (first 53 = z_FACS)
Z_I = 100  #: identity code size
C_IMG = 128  #: image code size
CHECKPOINT_FORMAT = 1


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


def default_device() -> torch.device:
    """CUDA when available, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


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
        self.dn_e = DiffusionNet(6 + C_IMG, Z_E, width=cfg.width, n_block=cfg.n_blocks_e, outputs_at="global_mean")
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


@dataclass(frozen=True)
class CodeFitParams:
    """Analysis-by-synthesis encoder (:func:`fit_codes`): ``n_fit`` code entries fitted (the FACS
    part), bounded to [lower, upper], then ``n_extra`` extra entries (the ARKit residual bases a
    stage-2 rig step trained; same bounds); ``ridge``: Tikhonov weight relative to the Gram matrix's
    mean diagonal (keeps rarely-moving shapes from absorbing noise).

    ``jacobian_share``: what the decoded codes must match, a blend of two least squares, each
    scaled by its Gram matrix's mean diagonal: the frames' *vertices* through the same zero-mean
    Poisson solve the decoder's output goes through, weighted per vertex (0: only these), and the
    frames' per-triangle *Jacobians*, area-weighted (1: only these; the earlier encoder). Small
    Jacobian errors of the decoder that agree over a region integrate to drift the per-triangle
    fit does not see; the vertex term sees it and the codes make up for it, a little of the Jacobian
    term keeps them close to the named weights. Measured with the shipped model (ICT eval, low
    template, 60 frames; crosstopo: ``tools/crosstopo.py`` frames, 3 cases):

    ==============  =============  ========  =============
    jacobian_share  NFR mean (mm)  AU error  crosstopo (mm)
    ==============  =============  ========  =============
    0               0.218          0.0218    0.375
    0.1             0.219          0.0162    0.388
    0.25            0.223          0.0146    0.415
    0.5             0.231          0.0153    0.46
    1               0.271          0.0194    0.64
    ==============  =============  ========  =============
    """

    n_fit: int = 53
    lower: float = 0.0
    upper: float = 1.0
    ridge: float = 1e-4
    n_extra: int | None = None  #: extra entries fitted after the FACS part, same bounds (None: the model's stage-2 rig extras)
    ridge_extra: float = 1e-4  #: their Tikhonov weight (same scale as ``ridge``): larger keeps the motion in z_FACS
    jacobian_share: float = 0.1  #: 0: vertices through the solve only, 1: per-triangle Jacobians only


def code_fit_weights(areas: np.ndarray, template_areas: np.ndarray | None = None) -> np.ndarray:
    """Per-vertex weights (V,) of the vertex-space code fit (:func:`fit_codes`): vertex ``areas`` (V,)
    times the square root of the ICT template's vertex density at each vertex's place
    (``template_areas`` (V,): the template vertex area there, transferred through the dense fit).
    ICT's topology is dense where expressions are told apart (eyelids, lips, nose), so the codes
    read those regions more than the skull, whatever the mesh's own triangulation (cross-topology
    retarget AU error 0.069 -> 0.045 against plain areas, vertices unchanged). None: plain areas."""
    a = np.asarray(areas, np.float64)
    if template_areas is None:
        return a
    t = np.asarray(template_areas, np.float64)
    return a / np.sqrt(np.maximum(t, 1e-12 * max(float(t.max()), 1e-30)))


class CodeFitter:
    """The analysis-by-synthesis encoder prepared once per neutral (see :func:`fit_codes`): the
    bases solved as displacements, the Gram matrix and its factor. Calling it with frames
    (N, V, 3) returns their codes (N, 128); a sequence's batches share all of it."""

    def __init__(self, model: NFR, mesh: PreparedMesh, identity=None, bases=None,
                 params: CodeFitParams = CodeFitParams(), vertex_weights: np.ndarray | None = None):
        from scipy.linalg import cholesky

        from .geometry import JacobianOperator, face_areas, vertex_areas

        if not model.is_basis:
            raise UsageError("analysis-by-synthesis encoding needs a model with the basis decoder")
        share = float(params.jacobian_share)
        if not 0.0 <= share <= 1.0:
            raise UsageError(f"jacobian_share must be in [0, 1], got {share}")
        with torch.no_grad():
            Bk, _ = bases if bases is not None else model.bases(mesh, identity)
        B = Bk.detach().cpu().double().numpy()  # (F, 1+K, 9)
        self.mesh, self.params = mesh, params
        self.mean = model.jac_mean.cpu().double().numpy()
        self.std = model.jac_std.cpu().double().numpy()
        n_x = params.n_extra if params.n_extra is not None else int((getattr(model, "meta", None) or {})
                                                                    .get("train", {}).get("rig_extras", 0) or 0)
        n_x = max(0, min(int(n_x), Z_E - N_AU))
        self.cols = cols = np.r_[np.arange(int(params.n_fit)), N_AU + np.arange(n_x)]
        n, F = len(cols), len(mesh.faces)
        G = np.zeros((n, n))
        self.P = self.s_v = self.jop = None
        if share < 1.0:  # vertices: each basis solved as a displacement (b_0, the rest Jacobian, solves to the neutral)
            solver = mesh.solver if mesh.solver is not None else PoissonSolver(mesh.vertices, mesh.faces)
            self.P = solver.solve((B[:, 1 + cols] * self.std).transpose(1, 0, 2).reshape(n, F, 3, 3))  # (n, V, 3)
            w = vertex_areas(mesh.vertices, mesh.faces) if vertex_weights is None else np.asarray(vertex_weights, np.float64)
            if w.shape != (len(mesh.vertices),) or not np.all(np.isfinite(w)) or w.min() < 0 or w.max() <= 0:
                raise UsageError(f"vertex weights must be ({len(mesh.vertices)},) finite, >= 0, not all zero")
            self.w = w / float(w.mean())
            Gv = np.einsum("kvd,lvd,v->kl", self.P, self.P, self.w)
            self.s_v = (1.0 - share) / max(float(np.trace(Gv)) / n, 1e-30)
            G += self.s_v * Gv
        if share > 0.0:  # per-triangle Jacobians relative to the neutral
            self.jop = JacobianOperator(mesh.vertices, mesh.faces)
            self.b0 = B[:, 0]
            self.A = B[:, 1 + cols]  # (F, n, 9)
            a = face_areas(mesh.vertices, mesh.faces)
            self.a = a / max(float(a.mean()), 1e-30)
            Gj = np.einsum("fki,fli,f->kl", self.A, self.A, self.a)
            self.s_j = share / max(float(np.trace(Gj)) / n, 1e-30)
            G += self.s_j * Gj
        lam = np.r_[np.full(int(params.n_fit), params.ridge), np.full(n_x, params.ridge_extra)]
        self.G = G + max(float(np.trace(G)) / n, 1e-12) * np.diag(lam)
        self.L = cholesky(self.G, lower=True)

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        """Codes (N, 128) of frames (N, V, 3) or (V, 3), cm, in the neutral's topology and frame."""
        from scipy.linalg import solve_triangular
        from scipy.optimize import lsq_linear

        mesh, params, cols = self.mesh, self.params, self.cols
        X = np.asarray(frames, np.float64)
        if X.ndim == 2:
            X = X[None]
        if X.shape[1:] != mesh.vertices.shape:
            raise NfrError(f"frames {X.shape[1:]} do not match the neutral's {mesh.vertices.shape}")
        Xc = X - X.mean(axis=1, keepdims=True)
        h = np.zeros((len(X), len(cols)))
        if self.P is not None:
            D = Xc - (mesh.vertices - mesh.vertices.mean(axis=0))[None]
            h += self.s_v * np.einsum("kvd,nvd,v->nk", self.P, D, self.w)
        if self.jop is not None:
            R = (self.jop(Xc).reshape(len(X), len(mesh.faces), 9) - self.mean) / self.std - self.b0[None]  # (N, F, 9)
            h += self.s_j * np.einsum("fki,nfi,f->nk", self.A, R, self.a)
        z = np.zeros((len(X), Z_E))
        if np.isinf(params.lower) and np.isinf(params.upper):
            z[:, cols] = np.linalg.solve(self.G, h.T).T
            return z
        for i in range(len(X)):
            rhs = solve_triangular(self.L, h[i], lower=True)
            z[i, cols] = np.clip(lsq_linear(self.L.T, rhs, bounds=(params.lower, params.upper), method="bvls").x,
                               params.lower, params.upper)
        return z


def fit_codes(model: NFR, mesh: PreparedMesh, frames: np.ndarray, identity=None, bases=None,
              params: CodeFitParams = CodeFitParams(), vertex_weights: np.ndarray | None = None) -> np.ndarray:
    """Codes (N, 128) of expression frames (N, V, 3) (cm, same topology and frame as ``mesh``, the
    frames' prepared *neutral*) by analysis by synthesis through the basis decoder: the bounded
    least squares z_FACS whose decoded shape (b_0 + sum_k z_k b_k) best matches the frames (the
    residual head is left out; the other code entries are zero; translation has no effect).
    ``params.jacobian_share`` blends the two measures of the match (:class:`CodeFitParams`): the
    vertices through the zero-mean Poisson solve, weighted by ``vertex_weights`` (V,) (None: vertex
    areas), and the per-triangle Jacobians relative to the neutral, area-weighted. Needs
    ``model.is_basis``. For many batches of one neutral, build a :class:`CodeFitter` once."""
    return CodeFitter(model, mesh, identity, bases, params, vertex_weights)(frames)


def torch_vertex_normals(V: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals of (B,V,3) positions (differentiable)."""
    p0, p1, p2 = V[:, faces[:, 0]], V[:, faces[:, 1]], V[:, faces[:, 2]]
    fn = torch.cross(p1 - p0, p2 - p0, dim=-1)
    n = torch.zeros_like(V)
    for k in range(3):
        n = n.index_add(1, faces[:, k], fn)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


# --------------------------------------------------------------------------- mesh preparation

#: positions enter the networks in decimetres (cm x 0.1): O(1) inputs like the normals
POSITION_SCALE = 0.1


def mesh_features(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(per-vertex [pos, normal] (V,6), per-triangle [centroid, normal] (F,6)) float32.

    Positions (cm, centred) are multiplied by :data:`POSITION_SCALE`.
    """
    V = np.asarray(vertices, np.float64)
    vf = np.concatenate([V * POSITION_SCALE, vertex_normals(V, faces)], axis=1).astype(np.float32)
    tf = np.concatenate([face_centroids(V, faces) * POSITION_SCALE, face_normals(V, faces)],
                        axis=1).astype(np.float32)
    return vf, tf


@dataclass
class PreparedMesh:
    """Everything a mesh needs once (reuse it for a whole sequence), from :func:`prepare_mesh`.

    vertices (V,3) float64 centred, cm; offset (3,) the subtracted mean; faces (F,3) int64;
    ops: DiffusionNet operators (torch, on the model's device); vfeat (V,6) / tri (F,6) float32
    tensors [position, normal]; image (C,H,W) tensor or None; solver: :class:`PoissonSolver` or
    None; faces_t (F,3) int64 tensor; template_points (V,3) or None: where each vertex sits on
    the mean ICT neutral (canonical frame, cm; a dense fit to the ICT template gives it), read by the
    basis decoder instead of the mesh's own positions. ``mesh["key"]`` still works.
    """

    vertices: np.ndarray
    offset: np.ndarray
    faces: np.ndarray
    ops: Operators
    vfeat: torch.Tensor
    tri: torch.Tensor
    image: torch.Tensor | None
    solver: PoissonSolver | None
    faces_t: torch.Tensor
    template_points: np.ndarray | None = None  #: (V, 3) cm: each vertex's point on the mean ICT face (basis decoder)

    def __getitem__(self, key: str):
        return getattr(self, key)

    def __setitem__(self, key: str, value) -> None:
        setattr(self, key, value)

    def get(self, key: str, default=None):
        return getattr(self, key, default)


def prepare_mesh(vertices: np.ndarray, faces: np.ndarray, renderer=None, k: int = 128,
                 device: str | torch.device | None = None, cache_dir=None, center: bool = True,
                 solver: bool = True) -> PreparedMesh:
    """Prepare a mesh once for the network (see :class:`PreparedMesh`).

    ``renderer``: renders the CNN's input image (None: no image); ``k``: eigenpairs of the
    DiffusionNet operators; ``center``: subtract the vertex mean; ``solver``: factorise the
    Poisson system (not needed to encode).
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise NfrError(f"expected vertices (V,3) and faces (F,3), got {V.shape} and {F.shape}")
    device = torch.device(device) if device is not None else default_device()
    offset = V.mean(axis=0) if center else np.zeros(3)
    V = V - offset
    ops = compute_operators(V, F, k=k, cache_dir=cache_dir).to_torch(device)
    vf, tf = mesh_features(V, F)
    image = None
    if renderer is not None:
        image = torch.as_tensor(renderer.render_features(V, F), device=device)
    return PreparedMesh(V, offset, F, ops, torch.as_tensor(vf, device=device), torch.as_tensor(tf, device=device),
                        image, PoissonSolver(V, F) if solver else None, torch.as_tensor(F, device=device))


class DevicePoissonSolver:
    """The :class:`PoissonSolver` system solved with torch on the model's device (dense Cholesky).

    Same minimiser as ``solver`` (same pinned vertices, same centring): the reduced Laplacian
    L_ff is factorised densely once (float64, |free|^2 x 8 bytes: 107 MB at the ICT low
    template's 3,653 vertices), the right-hand side G^T W J^T is a sparse product, and autograd
    differentiates through ``torch.cholesky_solve``. On CUDA this keeps the solve, and its
    backward pass, on the GPU instead of a CPU round trip per step; on the CPU it is a
    reference the tests compare with the sparse solver.
    """

    def __init__(self, solver: PoissonSolver, device: str | torch.device):
        import scipy.sparse as sp

        self.base = solver
        dev = torch.device(device)
        free = solver.free
        L = solver.laplacian.tocsr()[free][:, free].toarray()
        self.chol = torch.linalg.cholesky(torch.as_tensor(L, dtype=torch.float64, device=dev))
        gtw = sp.coo_matrix(solver.GtW[free])
        self.gtw = torch.sparse_coo_tensor(np.vstack([gtw.row, gtw.col]), gtw.data, gtw.shape,
                                           dtype=torch.float64, device=dev, check_invariants=True).coalesce()
        self.free = torch.as_tensor(free, device=dev)
        self.referenced = torch.as_tensor(solver.referenced, device=dev)
        self.rest_offset = torch.as_tensor(solver._rest_offset, dtype=torch.float64, device=dev)
        self.n_vertices, self.device = solver.n_vertices, dev

    def solve(self, J: np.ndarray) -> np.ndarray:
        """numpy in and out, as :meth:`PoissonSolver.solve` (the sparse solver's float64 path)."""
        return self.base.solve(J)

    def torch_solve(self, J: torch.Tensor) -> torch.Tensor:
        """(B,F,3,3) or (F,3,3) Jacobians -> (B,V,3) or (V,3) vertices, differentiable, on ``J``'s device."""
        with torch.autocast(device_type=self.device.type, enabled=False):  # float64 whatever the caller's AMP
            return self._solve(J)

    def _solve(self, J: torch.Tensor) -> torch.Tensor:
        single = J.dim() == 3
        Jd = (J[None] if single else J).to(device=self.device, dtype=torch.float64)
        B, F = Jd.shape[:2]
        flat = Jd.transpose(-1, -2).reshape(B, 3 * F, 3).permute(1, 0, 2).reshape(3 * F, 3 * B)
        x_free = torch.cholesky_solve(torch.sparse.mm(self.gtw, flat), self.chol)  # (|free|, 3B)
        X = torch.zeros(self.n_vertices, 3 * B, dtype=torch.float64, device=self.device)
        X = X.index_copy(0, self.free, x_free).reshape(self.n_vertices, B, 3).permute(1, 0, 2)
        X = X - X[:, self.referenced].mean(dim=1, keepdim=True)
        if not bool(self.referenced.all()):
            X = torch.where(self.referenced[None, :, None], X, self.rest_offset[None])
        X = X.to(J.dtype)
        return X[0] if single else X


# --------------------------------------------------------------------------- checkpoints

def _plain_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


def save_checkpoint(path: str | Path, model: NFR, optimizer: torch.optim.Optimizer | None = None,
                    step: int = 0, meta: dict | None = None, extra_tensors: dict | None = None) -> Path:
    """Atomically write {format, config, model (tensors), optimizer, step, meta (JSON text)}.

    Loadable with ``torch.load(path, weights_only=True)``; ``meta`` must be JSON-serialisable.
    """
    meta = dict(meta or {})
    try:
        meta_text = json.dumps(meta)
    except TypeError as exc:
        raise UsageError(f"checkpoint metadata is not JSON-serialisable: {exc}") from None
    doc = {"format": CHECKPOINT_FORMAT, "kind": "nfrtool-nfr", "config": json.dumps(model.config.as_dict()),
           "model": _plain_state(model), "step": int(step), "meta": meta_text,
           "extra": {k: v.detach().cpu().clone() for k, v in (extra_tensors or {}).items()}}
    if optimizer is not None:
        doc["optimizer"] = optimizer.state_dict()
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(doc, tmp)
    return path


def _checkpoint_problem(path: Path, exc: Exception) -> str:
    """Why ``torch.load(path, weights_only=True)`` refused a file, in one line (never PyTorch's advice)."""
    import pickle
    import re
    import zipfile

    if path.stat().st_size == 0:
        return "empty file, not an nfrtool checkpoint"
    with open(path, "rb") as fh:
        head = fh.read(4)
    torch_file = zipfile.is_zipfile(path) or head == b"\x80\x02\x8a\x0a"  # zip archive or legacy torch pickle
    if isinstance(exc, pickle.UnpicklingError) and torch_file:
        what = re.search(r"GLOBAL ([\w.]+)", str(exc))
        return ("checkpoint holds Python objects beyond tensors and plain data"
                + (f" ({what.group(1)})" if what else "") + "; nfrtool refuses to load arbitrary objects")
    if isinstance(exc, pickle.UnpicklingError):
        return "not an nfrtool checkpoint (not a PyTorch file)"
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return f"not a readable nfrtool checkpoint (truncated or damaged: {first})"


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """The checkpoint dict with ``config`` as :class:`ModelConfig` and ``meta`` as a dict."""
    path = Path(path)
    if not path.is_file():
        raise NfrError("no such model checkpoint", path)
    try:
        doc = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise NfrError(_checkpoint_problem(path, exc), path) from None
    if not isinstance(doc, dict) or doc.get("kind") != "nfrtool-nfr":
        raise NfrError("not an nfrtool NFR checkpoint", path)
    doc = dict(doc)
    try:
        doc["config"] = ModelConfig.from_dict(json.loads(doc["config"]))
        doc["meta"] = json.loads(doc["meta"])
        doc["model"], doc["step"] = dict(doc["model"]), int(doc.get("step", 0))
    except (KeyError, ValueError, TypeError, UsageError) as exc:
        raise NfrError(f"damaged nfrtool checkpoint (config, meta or weights unreadable: {exc})", path) from None
    return doc


def load_model(path: str | Path, device: str | torch.device | None = None) -> NFR:
    """NFR network from a checkpoint (eval mode, on ``device`` or the default device)."""
    doc = load_checkpoint(path)
    model = NFR(doc["config"])
    try:
        model.load_state_dict(doc["model"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise NfrError(f"damaged nfrtool checkpoint (weights do not fit its config: {first})", path) from None
    model.meta = doc["meta"]
    model.step = doc["step"]
    return model.to(device if device is not None else default_device()).eval()


# --------------------------------------------------------------------------- size and cost

def count_parameters(model: NFR) -> dict[str, int]:
    parts = {"image_cnn": model.cnn, "identity_encoder": model.dn_i, "expression_encoder": model.dn_e,
             "decoder": model.decoder, "local_features": model.dn_f, "feature_grid": model.grid}
    out = {k: (sum(p.numel() for p in m.parameters()) if m is not None else 0) for k, m in parts.items()}
    out["total"] = sum(out.values())
    return out


def _dn_flops(dn: DiffusionNet, V: int, k: int) -> int:
    fl = 0
    for m in dn.modules():
        if isinstance(m, nn.Linear):
            fl += 2 * V * m.in_features * m.out_features
    fl += dn.n_block * 2 * (2 * V * k * dn.width)  # to / from the spectral basis per block
    return fl


def flops_per_frame(model: NFR, n_faces: int, n_vertices: int | None = None) -> dict[str, int]:
    """Matmul/conv FLOPs (2 per multiply-add) of one frame, analytically.

    Counts the expression encoder (per frame) and the decoder; the identity encoder and the
    identity image code are per mesh and reported separately. Sparse gradient products,
    norms and activations are not counted. ``n_vertices`` defaults to n_faces / 2.
    """
    cfg = model.config
    V = int(n_vertices if n_vertices is not None else max(3, n_faces // 2))
    F = int(n_faces)
    cnn = 0
    if model.cnn is not None:
        h = w = cfg.image_size
        for m in model.cnn.convs:
            if isinstance(m, nn.Conv2d):
                h, w = h // 2, w // 2
                cnn += 2 * h * w * m.in_channels * m.out_channels * 16
        cnn += 2 * model.cnn.fc.in_features * model.cnn.fc.out_features
    dec = model.decoder
    w = dec.first.out_features
    dec_fl = 2 * F * dec.n_tri * w + 2 * dec.n_code * w
    dec_fl += sum(2 * F * lin.in_features * lin.out_features for lin in dec.hidden) + 2 * F * w * 9
    enc_e = _dn_flops(model.dn_e, V, cfg.k_eig)
    enc_i = _dn_flops(model.dn_i, V, cfg.k_eig)
    return {"image_cnn": cnn, "expression_encoder": enc_e, "decoder": dec_fl, "identity_encoder_per_mesh": enc_i,
            "per_frame": cnn + enc_e + dec_fl}
