"""backends.base."""
from __future__ import annotations

from typing import Protocol

import numpy as np

#: length of an expression code: 53 named AU weights + 75 learned entries (paper: 128)
CODE_SIZE = 128


class Target(Protocol):
    """A neutral target prepared once by a back end (canonical frame, cm)."""

    def deform(self, codes: np.ndarray, batch: int = ...) -> np.ndarray:
        """Codes (N, CODE_SIZE) or AU weights (N, 53) -> vertices (N, V, 3)."""

    def blendshapes(self) -> np.ndarray:
        """(53, V, 3) displacements of the 53 named shapes at weight 1."""


class Backend(Protocol):
    """What every retarget back end offers (see the module docstring)."""

    name: str

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16,
               neutral: np.ndarray | None = None) -> np.ndarray:
        """Codes (N, CODE_SIZE) of canonical frames (N, V, 3) sharing ``faces``."""

    def target(self, vertices: np.ndarray, faces: np.ndarray) -> Target:
        """A neutral target (V, 3), (F, 3) prepared for :meth:`Target.deform`."""
