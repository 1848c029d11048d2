"""DiffusionNet (Sharp et al. 2022): discretization-agnostic learning on surfaces.

Two parts:

* per-mesh operators (:func:`compute_operators`): lumped vertex mass, the first
  ``k`` Laplacian eigenpairs (robust-laplacian, so non-manifold scans work) and
  spatial gradient operators expressed in per-vertex tangent frames; cached on
  disk as ``.npz`` keyed by a sha1 of the geometry;
* the network (:class:`DiffusionNet`): blocks of learned spectral diffusion,
  rotation-invariant gradient features and a per-vertex MLP with a residual.

Geometry enters as float64 numpy (any unit; NFR uses centimetres); the network
runs in float32 on whatever device the operators are on.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from torch import nn

from nfrtool.core.errors import MeshError
from nfrtool.core.fs import save_npz
from nfrtool.geometry.mesh import vertex_normals

__all__ = ["Operators", "compute_operators", "default_cache_dir", "DiffusionNet", "DiffusionBlock"]

#: bump when the operator construction changes, so stale cache files are not reused
_OPERATORS_VERSION = "1"


# --------------------------------------------------------------------------- operators


@dataclass
class Operators:
    """Per-mesh DiffusionNet operators (V vertices, F faces, k eigenpairs).

    mass:   (V,)   lumped (Voronoi-like) vertex areas, in unit²
    evals:  (k,)   Laplacian eigenvalues, ascending, ≥ 0, in 1/unit²
    evecs:  (V, k) eigenvectors, M-orthonormal (evecsᵀ diag(mass) evecs = I)
    grad_x, grad_y: (V, V) sparse; (grad_x @ f)[i], (grad_y @ f)[i] are the two
            components of the gradient of a vertex function f at vertex i in
            vertex i's tangent frame (1/unit)
    faces:  (F, 3) int64 (used by ``outputs_at='faces'``)

    numpy/scipy (float64) after :func:`compute_operators`; :meth:`to_torch`
    returns a copy holding float32 torch tensors (sparse COO gradients).
    """

    mass: np.ndarray | torch.Tensor
    evals: np.ndarray | torch.Tensor
    evecs: np.ndarray | torch.Tensor
    grad_x: sp.csr_matrix | torch.Tensor
    grad_y: sp.csr_matrix | torch.Tensor
    faces: np.ndarray | torch.Tensor

    @property
    def n_vertices(self) -> int:
        return int(self.mass.shape[0])

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])

    @property
    def is_torch(self) -> bool:
        return isinstance(self.mass, torch.Tensor)

    @property
    def device(self) -> torch.device:
        return self.mass.device if self.is_torch else torch.device("cpu")

    def to_torch(self, device: str | torch.device = "cpu") -> Operators:
        """Copy as float32 torch tensors on ``device`` (gradients as sparse COO)."""
        device = torch.device(device)

        def dense(a) -> torch.Tensor:
            if isinstance(a, torch.Tensor):
                return a.to(device=device, dtype=torch.float32)
            return torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)

        def sparse(a) -> torch.Tensor:
            if isinstance(a, torch.Tensor):
                return a.to(device=device, dtype=torch.float32)
            coo = sp.coo_matrix(a)
            idx = torch.as_tensor(np.vstack([coo.row, coo.col]).astype(np.int64))
            val = torch.as_tensor(coo.data.astype(np.float32))
            return torch.sparse_coo_tensor(idx, val, coo.shape, check_invariants=True).coalesce().to(device)

        faces = self.faces
        faces = (faces.to(device=device, dtype=torch.int64) if isinstance(faces, torch.Tensor)
                 else torch.as_tensor(np.asarray(faces, dtype=np.int64), device=device))
        return Operators(mass=dense(self.mass), evals=dense(self.evals), evecs=dense(self.evecs),
                         grad_x=sparse(self.grad_x), grad_y=sparse(self.grad_y), faces=faces)


def default_cache_dir() -> Path:
    """``<cache root>/operators`` (:func:`nfrtool.core.paths.cache_dir`)."""
    from nfrtool.core.paths import cache_dir

    return cache_dir("operators")


def _cache_key(vertices: np.ndarray, faces: np.ndarray, k: int) -> str:
    h = hashlib.sha1()
    h.update(f"nfrtool-operators-v{_OPERATORS_VERSION};V={vertices.shape};F={faces.shape};k={k};".encode())
    h.update(vertices.tobytes())
    h.update(faces.tobytes())
    return h.hexdigest()



def _csr_to_arrays(name: str, m: sp.csr_matrix) -> dict[str, np.ndarray]:
    m = sp.csr_matrix(m)
    return {f"{name}_data": m.data, f"{name}_indices": m.indices, f"{name}_indptr": m.indptr,
            f"{name}_shape": np.asarray(m.shape, dtype=np.int64)}


def _csr_from_arrays(name: str, z) -> sp.csr_matrix:
    return sp.csr_matrix((z[f"{name}_data"], z[f"{name}_indices"], z[f"{name}_indptr"]),
                         shape=tuple(int(s) for s in z[f"{name}_shape"]))


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,3) unit area-weighted vertex normals; +z where undefined (isolated vertices)."""
    n = vertex_normals(vertices, faces)
    n[~(np.linalg.norm(n, axis=1) > 0.5)] = (0.0, 0.0, 1.0)
    return n


def _tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal (basis_x, basis_y), each (V,3), perpendicular to ``normals``."""
    ref = np.zeros_like(normals)
    use_x = np.abs(normals[:, 0]) < 0.9
    ref[use_x, 0] = 1.0
    ref[~use_x, 1] = 1.0
    bx = ref - np.sum(ref * normals, axis=1, keepdims=True) * normals
    bx /= np.linalg.norm(bx, axis=1, keepdims=True)
    by = np.cross(normals, bx)
    return bx, by


def _gradient_operators(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Sparse (V,V) gradX, gradY from a per-vertex least-squares fit over the 1-ring.

    At vertex i with tangent frame (bx, by) and 1-ring edges e_ij = v_j - v_i
    projected to 2D, g minimises Σ_j (g·e_ij - (f_j - f_i))² + λ|g|², i.e.
    g = (EᵀE + λI)⁻¹ Eᵀ (f_N - f_i).
    """
    n_v = vertices.shape[0]
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=0)
    edges = np.concatenate([edges, edges[:, ::-1]], axis=0)
    edges = edges[edges[:, 0] != edges[:, 1]]
    edges = np.unique(edges, axis=0)
    i, j = edges[:, 0], edges[:, 1]

    normals = _vertex_normals(vertices, faces)
    bx, by = _tangent_frames(normals)
    e = vertices[j] - vertices[i]
    a = np.sum(e * bx[i], axis=1)
    b = np.sum(e * by[i], axis=1)

    # per-vertex normal matrix EᵀE (2x2, symmetric), regularised relative to the local scale
    saa = np.bincount(i, a * a, minlength=n_v)
    sab = np.bincount(i, a * b, minlength=n_v)
    sbb = np.bincount(i, b * b, minlength=n_v)
    count = np.bincount(i, minlength=n_v).astype(np.float64)
    mean_len2 = np.bincount(i, a * a + b * b, minlength=n_v) / np.maximum(count, 1.0)
    lam = 1e-5 * np.where(mean_len2 > 0, mean_len2, 1.0)
    saa = saa + lam
    sbb = sbb + lam
    det = saa * sbb - sab * sab
    det = np.where(np.abs(det) > 1e-300, det, np.inf)  # isolated vertex: zero gradient
    inv_aa, inv_ab, inv_bb = sbb / det, -sab / det, saa / det

    cx = inv_aa[i] * a + inv_ab[i] * b  # coefficient of (f_j - f_i) in g_x
    cy = inv_ab[i] * a + inv_bb[i] * b
    rows = np.concatenate([i, i])
    cols = np.concatenate([j, i])
    gx = sp.csr_matrix((np.concatenate([cx, -cx]), (rows, cols)), shape=(n_v, n_v))
    gy = sp.csr_matrix((np.concatenate([cy, -cy]), (rows, cols)), shape=(n_v, n_v))
    gx.sum_duplicates()
    gy.sum_duplicates()
    return gx, gy


def _laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """(L (V,V) PSD cotan-like Laplacian, mass (V,)) from robust-laplacian."""
    import robust_laplacian

    try:
        L, M = robust_laplacian.mesh_laplacian(vertices, faces)
    except Exception:  # degenerate / unusual connectivity: use the point-cloud Laplacian
        L, M = robust_laplacian.point_cloud_laplacian(vertices)
    L = sp.csr_matrix(L, dtype=np.float64)
    mass = np.asarray(M.diagonal(), dtype=np.float64)
    return L, mass


def _eigenpairs(L: sp.csr_matrix, mass: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """First k eigenpairs of L φ = λ M φ (ascending), M-orthonormal."""
    n = L.shape[0]
    if k <= 0:
        return np.zeros(0), np.zeros((n, 0))
    positive = mass[mass > 0]
    floor = 1e-6 * (float(positive.mean()) if positive.size else 1.0)
    safe_mass = np.where(mass > 0, mass, floor)  # unreferenced vertices would make M singular
    M = sp.diags(safe_mass).tocsc()
    # scale-aware shift: sigma=-0.01 in the unit of L; retry with a stronger shift on failure
    eps = 1e-8 * float(np.mean(np.abs(L.diagonal())) or 1.0)
    last_err: Exception | None = None
    for attempt in range(4):
        shift = eps * (10 ** (2 * attempt))
        Lr = (L + shift * M).tocsc()
        try:
            evals, evecs = spla.eigsh(Lr, k=k, M=M, sigma=-0.01, which="LM", v0=np.ones(n))
            evals = evals - shift
            break
        except Exception as err:  # ARPACK / factorisation failure
            last_err = err
    else:
        raise MeshError(f"Laplacian eigen-decomposition failed ({last_err})")
    order = np.argsort(evals)
    evals = np.clip(evals[order], 0.0, None)
    evecs = evecs[:, order]
    # re-normalise against M (eigsh is M-orthonormal up to round-off)
    norms = np.sqrt(np.einsum("vk,v,vk->k", evecs, safe_mass, evecs))
    evecs = evecs / norms[None, :]
    return evals, evecs


def compute_operators(vertices: np.ndarray, faces: np.ndarray, k: int = 128,
                      cache_dir: str | Path | None = None, use_cache: bool = True) -> Operators:
    """DiffusionNet operators for one mesh, loaded from / stored in the on-disk cache.

    vertices (V,3) float (any unit), faces (F,3) int. ``k`` is clamped to V-2.
    Cache: ``cache_dir`` (default :func:`default_cache_dir`), file
    ``<sha1(vertices, faces, k)>.npz`` written atomically. Returns numpy
    operators; call ``.to_torch(device)`` for the network.
    """
    V = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64))
    F = np.ascontiguousarray(np.asarray(faces, dtype=np.int64))
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] < 3:
        raise MeshError(f"vertices must be (V>=3, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] < 1:
        raise MeshError(f"faces must be (F>=1, 3), got {F.shape}")
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise MeshError(f"face index out of range [0, {V.shape[0]})")
    if not np.all(np.isfinite(V)):
        raise MeshError("vertices contain NaN or infinite values")
    k = int(max(0, min(int(k), V.shape[0] - 2)))

    path = None
    if use_cache:
        path = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        path = path / f"{_cache_key(V, F, k)}.npz"
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    return Operators(mass=z["mass"], evals=z["evals"], evecs=z["evecs"],
                                     grad_x=_csr_from_arrays("grad_x", z), grad_y=_csr_from_arrays("grad_y", z),
                                     faces=z["faces"])
            except Exception:  # unreadable / truncated cache file: recompute and overwrite
                pass

    L, mass = _laplacian(V, F)
    evals, evecs = _eigenpairs(L, mass, k)
    gx, gy = _gradient_operators(V, F)
    ops = Operators(mass=mass, evals=evals, evecs=evecs, grad_x=gx, grad_y=gy, faces=F)
    if path is not None:
        try:
            save_npz(path, **{"mass": mass, "evals": evals, "evecs": evecs, "faces": F,
                                    **_csr_to_arrays("grad_x", gx), **_csr_to_arrays("grad_y", gy)})
        except OSError:  # read-only cache location: operators are still usable
            pass
    return ops


# --------------------------------------------------------------------------- network


def _gradients(ops: Operators, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Tangent-frame gradient components (gx, gy), each (V,B,C), of x (V,B,C).

    One sparse product with the stacked (2V,V) operator for the whole batch;
    the (V,B,C) layout makes every reshape here a view.
    """
    V, B, C = x.shape
    cached = getattr(ops, "_grad_xy", None)  # (grad_x, grad_y, stacked), cached on the instance
    if cached is not None and cached[0] is ops.grad_x and cached[1] is ops.grad_y:
        G = cached[2]
    else:
        G = torch.cat([ops.grad_x, ops.grad_y], dim=0).coalesce()
        ops._grad_xy = (ops.grad_x, ops.grad_y, G)
    g = torch.sparse.mm(G, x.reshape(V, B * C))
    return g[:V].reshape(V, B, C), g[V:].reshape(V, B, C)


class LearnedTimeDiffusion(nn.Module):
    """Spectral heat diffusion with one learned time per channel (t ≥ 1e-8, unit²)."""

    def __init__(self, channels: int):
        super().__init__()
        self.diffusion_time = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor, ops: Operators) -> torch.Tensor:
        """x (V,B,C) -> (V,B,C)."""
        with torch.no_grad():  # clamp the stored value; the gradient still flows to it
            self.diffusion_time.clamp_(min=1e-8)
        t = self.diffusion_time
        V, B, C = x.shape
        coefs = ops.evecs.T @ (x * ops.mass[:, None, None]).reshape(V, B * C)  # (k, B*C)
        decay = torch.exp(-ops.evals[:, None] * t[None, :])  # (k,C)
        coefs = (coefs.reshape(-1, B, C) * decay[:, None, :]).reshape(-1, B * C)
        return (ops.evecs @ coefs).reshape(V, B, C)


class SpatialGradientFeatures(nn.Module):
    """Rotation-invariant features tanh(Re(conj(w) · A w)) of per-channel gradients w = gx + i·gy."""

    def __init__(self, channels: int):
        super().__init__()
        self.A_re = nn.Linear(channels, channels, bias=False)
        self.A_im = nn.Linear(channels, channels, bias=False)

    def forward(self, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
        """gx, gy (…,C) tangent-frame gradient components -> (…,C)."""
        b_re = self.A_re(gx) - self.A_im(gy)
        b_im = self.A_re(gy) + self.A_im(gx)
        return torch.tanh(gx * b_re + gy * b_im)


class DiffusionBlock(nn.Module):
    """Diffusion + gradient features + per-vertex MLP, with a residual connection."""

    def __init__(self, width: int, mlp_hidden: tuple[int, ...] | None = None, dropout: bool = False):
        super().__init__()
        self.diffusion = LearnedTimeDiffusion(width)
        self.gradient_features = SpatialGradientFeatures(width)
        hidden = mlp_hidden if mlp_hidden is not None else (width, width)
        layers: list[nn.Module] = []
        c = 3 * width
        for h in hidden:
            layers.append(nn.Linear(c, h))
            if dropout:
                layers.append(nn.Dropout(0.5))
            layers.append(nn.ReLU())
            c = h
        layers.append(nn.Linear(c, width))
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, ops: Operators) -> torch.Tensor:
        """x (V,B,width) -> (V,B,width) (vertex-major layout, see :class:`DiffusionNet`)."""
        x_diffused = self.diffusion(x, ops)
        gx, gy = _gradients(ops, x_diffused)
        grad_feat = self.gradient_features(gx, gy)
        return x + self.mlp(torch.cat([x, x_diffused, grad_feat], dim=-1))


class DiffusionNet(nn.Module):
    """DiffusionNet: c_in per-vertex features -> c_out per vertex / face / whole mesh.

    ``forward(x, ops)`` with x (V,c_in) or (B,V,c_in) float32 on the operators'
    device (B feature sets on the same mesh share one set of operators).
    Output: (…,V,c_out) for 'vertices', (…,F,c_out) for 'faces' (mean of the
    face's three vertices), (…,c_out) for 'global_mean' (mass-weighted mean).
    """

    def __init__(self, c_in: int, c_out: int, width: int = 128, n_block: int = 4,
                 outputs_at: Literal["vertices", "faces", "global_mean"] = "vertices",
                 dropout: bool = False, mlp_hidden: tuple[int, ...] | None = None):
        super().__init__()
        if outputs_at not in ("vertices", "faces", "global_mean"):
            raise ValueError(f"outputs_at must be 'vertices', 'faces' or 'global_mean', not {outputs_at!r}")
        self.c_in, self.c_out, self.width, self.n_block = c_in, c_out, width, n_block
        self.outputs_at = outputs_at
        self.first = nn.Linear(c_in, width)
        self.blocks = nn.ModuleList(DiffusionBlock(width, mlp_hidden, dropout) for _ in range(n_block))
        self.last = nn.Linear(width, c_out)

    def forward(self, x: torch.Tensor, ops: Operators, faces: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        if not ops.is_torch:
            ops = ops.to_torch(x.device)
        squeeze = x.dim() == 2
        if squeeze:
            x = x.unsqueeze(0)
        if x.dim() != 3 or x.shape[-1] != self.c_in or x.shape[1] != ops.n_vertices:
            raise ValueError(f"x must be (V={ops.n_vertices}, {self.c_in}) or (B, V, {self.c_in}); got {tuple(x.shape)}")
        x = x.to(device=ops.device, dtype=torch.float32)

        # internally vertex-major (V,B,C): sparse and spectral products see (V, B*C) views
        h = self.first(x.transpose(0, 1).contiguous())
        for block in self.blocks:
            h = block(h, ops)
        h = self.last(h)  # (V,B,c_out)

        if self.outputs_at == "global_mean":
            w = ops.mass / ops.mass.sum()
            h = torch.einsum("vbc,v->bc", h, w)
        else:
            if self.outputs_at == "faces":
                f = ops.faces if faces is None else faces
                f = torch.as_tensor(np.asarray(f) if not isinstance(f, torch.Tensor) else f)
                h = h[f.to(device=h.device, dtype=torch.int64)].mean(dim=1)  # (F,3,B,C) -> (F,B,C)
            h = h.transpose(0, 1)  # (B,V|F,C)
        return h.squeeze(0) if squeeze else h
