"""The options every model-driven job shares, as one value: :class:`JobOptions`.

The command line builds one per command (the FaceKit resolved once, the axes checked once); the
library's job functions keep their keyword arguments and build it once at the entry
(:meth:`JobOptions.of`).
"""
from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfrtool.backends import make_backend
from nfrtool.backends.base import Backend
from nfrtool.exchange.mesh import Mesh
from nfrtool.faces.facekit import FaceKit
from nfrtool.standardize.axes import Pose
from nfrtool.standardize.frame import CanonicalFrame, prepare, prepare_sequence

__all__ = ["JobOptions", "LANDMARK_INSTALL", "check_landmark_models"]

#: the exact command that puts the packaged landmark model files back
LANDMARK_INSTALL = "pip install --force-reinstall --no-deps nfrtool"


def check_landmark_models() -> None:
    """Before any work: the two landmark model files standardization runs (when the face is found by
    its landmarks: the LiteRT runtime installed and ``NFRTOOL_LANDMARKS`` not off) exist and are not
    empty; else :class:`~nfrtool.core.errors.MissingComponentError` (exit 3) naming the file."""
    from nfrtool.core.errors import MissingComponentError
    from nfrtool.standardize import landmarks
    from nfrtool.standardize.params import FACE_FIND

    if not FACE_FIND.landmarks or os.environ.get("NFRTOOL_LANDMARKS", "").lower() in ("0", "off", "no"):
        return
    if not landmarks.runtime_available():  # standardization falls back to the axis search (and says so)
        return
    for name in (landmarks.DETECTOR_FILE, landmarks.LANDMARK_FILE):
        f = Path(landmarks.MODEL_DIR) / name
        if not f.is_file() or f.stat().st_size == 0:
            raise MissingComponentError("landmark model file missing (standardization needs it)", LANDMARK_INSTALL, f)


@dataclass(frozen=True)
class JobOptions:
    """What retarget, encode, rig, animate and blendshapes share.

    ``method``: a back end of :data:`nfrtool.backends.REGISTRY` or ``auto``; ``model``: an NFR checkpoint
    (None: the packaged one); ``facekit``: the ICT FaceKit (:class:`FaceKit`, found and loaded once);
    ``standardize``: False when the meshes are already in the canonical frame; ``units``: mm|cm|m|auto;
    ``pose``: the face's axes in the inputs (:class:`Pose`; by default standardization finds them);
    ``batch``: frames per batch; ``names``: ``ict`` or ``arkit`` (weights columns, rig-file shapes; None:
    each output's default); ``fps``: the frame rate of animated outputs; ``eyes``: ``rotate`` (exported
    eyeLook* shapes turn the eyeballs about their centres) or ``skull`` (the eyeballs stay with the skull,
    for rigs whose eyes are driven by bones).
    """

    method: str = "auto"
    model: str | Path | None = None
    facekit: FaceKit = field(default_factory=FaceKit)
    standardize: bool = True
    units: str = "auto"
    pose: Pose = field(default_factory=Pose)
    batch: int = 16
    names: str | None = None
    fps: float = 30.0
    eyes: str = "rotate"

    def __post_init__(self):
        object.__setattr__(self, "facekit", FaceKit.of(self.facekit))
        if not isinstance(self.pose, Pose):
            raise TypeError(f"pose must be a Pose, not {type(self.pose).__name__}")

    @classmethod
    def of(cls, options: JobOptions | None = None, *, front: str | None = None, up: str | None = None,
           **kwargs) -> JobOptions:
        """``options`` when given (it replaces the keyword arguments), else the options of the keywords
        (``front``/``up`` become the :class:`Pose`, ``facekit`` a :class:`FaceKit`)."""
        if options is not None:
            return options
        return cls(pose=Pose(front, up), **kwargs)

    def backend(self, command: str) -> Backend:
        """The back end of ``method`` for ``command`` (``auto``: the one measured best among those available)."""
        return make_backend(self.method, self.model, self.facekit, command=command)

    def check_components(self, outputs: Iterable[str | Path] = ()) -> None:
        """Before any work: every optional component this job needs is installed -- the landmark model
        files when it standardizes, usd-core / Blender for the rig files among ``outputs`` -- else
        :class:`~nfrtool.core.errors.MissingComponentError` (exit 3, the install command)."""
        from nfrtool.exchange.rigfile import check_rig_outputs

        check_rig_outputs(list(outputs))
        if self.standardize:
            check_landmark_models()

    def prepare(self, mesh: Mesh) -> CanonicalFrame:
        """A target ``mesh`` in the canonical frame (:func:`nfrtool.standardize.frame.prepare`), its sealed
        lips split (the frame's ``user`` is then the split mesh: write outputs in its topology)."""
        return prepare(mesh, self.standardize, self.units, self.facekit, pose=self.pose, split_lips=True)

    def prepare_sequence(self, first: Mesh, frames: np.ndarray) -> tuple[CanonicalFrame, np.ndarray]:
        """Frames (N, V, 3) of one topology in the canonical frame fixed by ``first``."""
        return prepare_sequence(first, frames, self.standardize, self.units, self.facekit, pose=self.pose)
