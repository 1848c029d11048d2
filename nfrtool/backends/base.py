"""backends.base: what the jobs may call on a back end, as Protocols (all arrays canonical frame, cm).

:class:`Backend` is every back end; :class:`MotionBackend` one that carries the source's motion
directly (``carries_motion``, e.g. ``transfer``); :class:`Target` what ``Backend.target`` prepares.
``tests/test_backends.py`` checks that each back end satisfies the Protocol it claims and that the
jobs call nothing on a back end outside them.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

#: length of an expression code: 53 named AU weights + 75 learned entries (paper: 128)
CODE_SIZE = 128


@runtime_checkable
class Target(Protocol):
    """A neutral target prepared once by a back end (canonical frame, cm)."""

    def deform(self, codes: np.ndarray, batch: int = ...) -> np.ndarray:
        """Codes (N, CODE_SIZE) or AU weights (N, 53) -> vertices (N, V, 3) cm, ``batch`` frames at a time."""

    def blendshapes(self) -> np.ndarray:
        """(53, V, 3) cm displacements of the 53 named shapes at weight 1."""


@runtime_checkable
class Backend(Protocol):
    """What every retarget back end offers (see :mod:`nfrtool.backends`)."""

    #: the ``--method`` name (``nfr``, ``rig``, ``transfer``, ...)
    name: str

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16,
               neutral: np.ndarray | None = None) -> np.ndarray:
        """Codes (N, CODE_SIZE) of frames (N, V, 3) cm sharing faces (F, 3), relative to ``neutral`` (V, 3) if given."""

    def target(self, vertices: np.ndarray, faces: np.ndarray, landmarks: np.ndarray | None = None) -> Target:
        """A neutral target (V, 3) cm, (F, 3), prepared once; ``landmarks`` (68, 3) cm: its face's, or None."""


@runtime_checkable
class MotionBackend(Backend, Protocol):
    """A back end that carries the source's motion itself (deformation transfer), not through codes."""

    #: True: :func:`nfrtool.jobs.retarget.retarget` calls :meth:`transfer` instead of encode + deform
    carries_motion: bool
    #: what the last :meth:`estimate_neutral` found: ``rig_residual_cm`` (median ICT-fit residual, cm),
    #: ``weights`` (n, 53), ``frame_ids`` (n,) of the frames fitted, ...
    last_estimate: dict

    def estimate_neutral(self, frames: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """The source neutral (V, 3) cm estimated from frames (N, V, 3) cm of one subject; fills ``last_estimate``."""

    def rig_explains(self) -> bool:
        """Whether the last estimate found ICT-made motion (its rig weights then carry it better than a transfer)."""

    def neutral_report(self) -> dict | None:
        """The last neutral estimate's uncertainty for a ``--json`` report (JSON-able), or None when none was made."""

    def estimate_codes(self, n_frames: int, frames: np.ndarray | None = None) -> np.ndarray | None:
        """The last estimate's codes (n_frames, CODE_SIZE), from its fit (held fixed for ``frames`` it did not use), or None."""

    def transfer(self, src_neutral: np.ndarray | None, src_frames: np.ndarray, src_faces: np.ndarray,
                 target: Target, progress: bool = True) -> np.ndarray:
        """Frames (N, V, 3) cm relative to src_neutral (V, 3; None: estimated) onto ``target``: (N, V', 3) cm."""
