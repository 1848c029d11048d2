"""Network inputs: per-vertex features and the prepared mesh (spectral operators, renders)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from nfrtool.geometry.mesh import check_arrays, face_centroids, face_normals, vertex_normals
from nfrtool.geometry.poisson import PoissonSolver
from nfrtool.nn.diffusionnet import Operators, compute_operators

__all__ = ['PreparedMesh', 'prepare_mesh', 'mesh_features', 'torch_vertex_normals']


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
    V, F = check_arrays(vertices, faces)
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


def default_device() -> torch.device:
    """CUDA when available, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
