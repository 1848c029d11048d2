"""The ``rig`` back end: classical ICT FaceKit rig fitting (no network).

Inverse rig by the vertex-tracked fit of :mod:`nfrtool.fit` (53 weights, zeros after); targets get
ICT's 53 expression displacements carried over through the fitted correspondence.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from nfrtool.backends.base import CODE_SIZE
from nfrtool.core.errors import UsageError
from nfrtool.core.progress import info
from nfrtool.exchange.names import N_AU


class RigBackend:
    """Classical ICT rig fitting (no network)."""

    name = "rig"

    def __init__(self, facekit: str | Path | None = None):
        from nfrtool.faces.ict import load_fit_rig

        try:
            self.rig = load_fit_rig(facekit)
        except UsageError:
            raise UsageError("--method rig needs the ICT FaceKit: pass --facekit DIR or set NFRTOOL_FACEKIT") from None

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16,
               neutral: np.ndarray | None = None) -> np.ndarray:
        """Codes (N, CODE_SIZE) (53 weights, zeros after) of canonical frames (N, V, 3). With the
        subject's ``neutral`` (V, 3) identity and pose come from it (far more reliable for one
        or a few frames); without, they are estimated jointly from all frames (one subject)."""
        from nfrtool.rigfit.expressions import fit_expressions
        from nfrtool.rigfit.neutral import fit_neutral

        info(f"fitting the ICT rig to {len(frames)} frame(s) (inverse rig)")
        if neutral is not None:
            nf = fit_neutral(np.asarray(neutral, np.float64), faces, self.rig)
            weights = fit_expressions(frames, faces, self.rig, neutral_fit=nf, fit_identity=False).weights
        else:
            weights = fit_expressions(frames, faces, self.rig).weights
        return np.concatenate([weights, np.zeros((len(weights), CODE_SIZE - N_AU))], axis=1)

    def target(self, vertices: np.ndarray, faces: np.ndarray) -> RigTarget:
        return RigTarget(self, vertices, faces)


#: cm: displacements shorter than this are ICT's scan noise and skin sliding, not the expression
BLENDSHAPE_FLOOR_CM = 0.03


class RigTarget:
    """A neutral target fitted once: its (53, V, 3) blendshape displacements."""

    def __init__(self, backend: RigBackend, vertices: np.ndarray, faces: np.ndarray):
        from nfrtool.rigfit.fitcache import blendshape_deltas_cached, fit_neutral_cached

        self.vertices = np.asarray(vertices, np.float64)
        info(f"fitting the ICT rig to the target ({len(self.vertices)} vertices)")
        fit = fit_neutral_cached(self.vertices, faces, backend.rig)  # fit_neutral, never redone
        self.deltas = blendshape_deltas_cached(fit, backend.rig, self.vertices, faces)  # (53, V, 3)

    def deform(self, codes: np.ndarray, batch: int = 0) -> np.ndarray:
        w = np.atleast_2d(np.asarray(codes, np.float64))[:, :N_AU]
        return self.vertices + np.einsum("nk,kvd->nvd", w, self.deltas)

    def blendshapes(self) -> np.ndarray:
        """(53, V, 3) exported blendshapes: the deltas less ICT's sub-millimetre far-field motion
        (:func:`nfrtool.fit.noise_floor`, ``BLENDSHAPE_FLOOR_CM``; ARKit face mesh vs its artist's
        targets: median 0.685 -> 0.604, 43 -> 46 of 51 better than nothing; 0.606, 47/51 with the
        eyelids kept apart). ``deform`` keeps the exact deltas (a floor costs the ICT cross-topology
        retarget 0.03 -> 0.33 mm). What is left is ICT's shapes against an artist's, not how they are
        carried: no carrying of each ICT shape onto its ARKit namesake beats 0.556 there, even at the
        best amplitude per shape (``benchmarks/blendshapes.py --ceiling``)."""
        from nfrtool.rigfit.blendshapes import noise_floor

        return noise_floor(self.deltas, BLENDSHAPE_FLOOR_CM)
