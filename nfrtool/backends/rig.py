"""The ``rig`` back end: classical ICT FaceKit rig fitting (no network).

Inverse rig by the vertex-tracked fit of :mod:`nfrtool.fit` (53 weights, zeros after); targets get
ICT's 53 expression displacements carried over through the fitted correspondence. The fit's codes and
targets live in :mod:`nfrtool.backends.common` (the ``transfer`` back end uses them too).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from nfrtool.backends.common import BLENDSHAPE_FLOOR_CM, RigTarget, rig_codes
from nfrtool.faces.facekit import FaceKit

__all__ = ["BLENDSHAPE_FLOOR_CM", "RigBackend", "RigTarget"]


class RigBackend:
    """Classical ICT rig fitting (no network)."""

    name = "rig"

    def __init__(self, facekit: FaceKit | str | Path | None = None):
        self.facekit = FaceKit.of(facekit)
        self.rig = self.facekit.fit_rig(
            reason="the rig back end needs the ICT FaceKit: give the FaceKit folder or set NFRTOOL_FACEKIT")

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16,
               neutral: np.ndarray | None = None) -> np.ndarray:
        """Codes (N, CODE_SIZE) (53 weights, zeros after) of canonical frames (N, V, 3). With the
        subject's ``neutral`` (V, 3) identity and pose come from it (far more reliable for one
        or a few frames); without, they are estimated jointly from all frames (one subject)."""
        return rig_codes(self.rig, frames, faces, neutral=neutral)

    def target(self, vertices: np.ndarray, faces: np.ndarray, landmarks: np.ndarray | None = None) -> RigTarget:
        """A neutral target (V, 3), (F, 3) fitted once (``landmarks`` (68, 3): constraints of the fit):
        its (53, V, 3) ICT deltas."""
        return RigTarget(self.rig, vertices, faces, landmarks=landmarks)
