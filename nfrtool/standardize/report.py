"""The standardization report (pose, units, cut, confidence) and the axis parser."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MeshError
from nfrtool.geometry.align import apply_matrix, apply_matrix_inverse
from nfrtool.standardize.axes import axes_rotation, parse_axis  # noqa: F401  (public re-export)

# --------------------------------------------------------------------------- report

@dataclass
class StandardizeReport:
    """What :func:`standardize_mesh` did. ``as_dict()`` is JSON-able (index arrays are
    summarised unless ``indices=True``).

    matrix: 4x4 user -> standardized (units, scale, rotation and translation included);
    rotation/translation/scale: its parts (``matrix[:3,:3] = units_factor*scale*rotation``);
    kept_vertices (V',) input vertex per output vertex; faces (F',3) output faces.
    """

    path: str | None = None
    n_vertices_in: int = 0
    n_faces_in: int = 0
    n_vertices_out: int = 0
    n_faces_out: int = 0
    units: str = "cm"
    units_factor: float = 1.0
    scale: float = 1.0
    rotation: list = field(default_factory=lambda: np.eye(3).tolist())
    translation: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    matrix: list = field(default_factory=lambda: np.eye(4).tolist())
    fit_error_cm: float = 0.0
    decimated_from: int | None = None
    repair: dict = field(default_factory=dict)
    removed_components: int = 0
    removed_component_faces: int = 0
    removed_hidden_faces: int = 0
    cut_faces: int = 0
    cut_mask_vertices: int = 0
    openings: dict = field(default_factory=dict)
    n_cut_loops: int = 0
    n_boundary_loops: int = 0
    size_cm: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    pose: dict = field(default_factory=dict)
    pose_candidates: list = field(default_factory=list)
    confidence: float = 1.0
    #: how the face was found: source ('landmarks' | 'detector' | 'heuristic' | 'given axes'), detector
    #: score, landmark residual (cm, after the fit), the fitted landmarks (Multi-PIE 68, canonical cm)
    landmarks: dict = field(default_factory=dict)
    kept_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    kept_faces: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))

    # -- transforms
    @property
    def M(self) -> np.ndarray:
        return np.asarray(self.matrix, np.float64)

    def transform(self, vertices: np.ndarray) -> np.ndarray:
        """User-frame points (…,3) -> standardized frame."""
        return apply_matrix(self.M, vertices)

    def to_user(self, vertices: np.ndarray) -> np.ndarray:
        """Standardized-frame points (…,3) -> the user's frame and units."""
        return apply_matrix_inverse(self.M, vertices)

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        """A frame with the input's topology, (V,3) or (B,V,3) -> standardized (…, V', 3)."""
        v = np.asarray(vertices, np.float64)
        if v.shape[-2] != self.n_vertices_in:
            raise MeshError(f"frame has {v.shape[-2]} vertices, the standardized mesh expects {self.n_vertices_in}")
        return self.transform(v[..., self.kept_vertices, :])

    def as_dict(self, indices: bool = False) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("kept_vertices", "kept_faces", "faces")}
        if indices:
            d["kept_vertices"] = np.asarray(self.kept_vertices).tolist()
            d["kept_faces"] = np.asarray(self.kept_faces).tolist()
        return d

    def to_json(self, indices: bool = False) -> str:
        return json.dumps(self.as_dict(indices), indent=1)

    def summary(self) -> str:
        name = Path(self.path).name if self.path else "mesh"
        ops = ",".join(f"{k}:{v}" for k, v in self.openings.items()) or "none"
        return (f"{name}: {self.n_vertices_in}v/{self.n_faces_in}f -> {self.n_vertices_out}v/{self.n_faces_out}f, "
                f"units {self.units}, scale {self.scale:.3g}, fit {self.fit_error_cm:.2f} cm, "
                f"dropped {self.removed_components} parts, cut {self.cut_faces} faces, "
                f"{self.n_boundary_loops} loops (openings {ops})")
