"""The ICT standardization template: the face region, its openings, its size."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from nfrtool.core.errors import UsageError
from nfrtool.faces.facekit import FaceKit
from nfrtool.faces.ict import REGIONS as ICT_REGIONS
from nfrtool.geometry.mesh import boundary_loops
from nfrtool.standardize.params import CUT

# ICT FaceKit ranges (see nfrtool.ict.REGIONS); duplicated here so the template loader
# works without building the full rig.
_ICT_HIGH_STOP = ICT_REGIONS["head_and_neck"][1]  # Face + Head and Neck: the ICT "high" template
_ICT_NARROW_FACE_STOP = 6706  # "Narrow face area" 0..6705


# --------------------------------------------------------------------------- template

@dataclass
class StdTemplate:
    """The standardization target: vertices (V,3) cm centred at their mean, faces,
    ``core`` (mask of front-face vertices used for coverage), and facial ``openings``
    (name -> ordered boundary loop vertex ids)."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    core: np.ndarray
    openings: dict[str, np.ndarray]
    offset: np.ndarray  # the mean that was subtracted (template source frame -> centred)
    #: (68,) vertex indices of the Multi-PIE 68 landmarks (-1: unknown), or None
    landmarks: np.ndarray | None = None

    _tree: cKDTree | None = None

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.vertices)
        return self._tree


def _classify_openings(v: np.ndarray, f: np.ndarray) -> dict[str, np.ndarray]:
    """Eye and mouth loops of a centred, canonical (+z front, +y up) template."""
    loops = boundary_loops(f)
    zr = v[:, 2].max() - v[:, 2].min()
    cands = []
    for lp in loops:
        c = v[lp].mean(axis=0)
        ext = np.ptp(v[lp], axis=0)
        if (c[2] > v[:, 2].max() - CUT.opening_front_depth * zr and ext[0] < CUT.opening_max_width * np.ptp(v[:, 0])
                and len(lp) >= CUT.opening_min_loop):
            cands.append((lp, c))
    out: dict[str, np.ndarray] = {}
    if not cands:
        return out
    # the lowest is the mouth when three or more openings are found
    cands.sort(key=lambda t: t[1][1])
    if len(cands) >= 3:
        out["mouth"] = cands[0][0]
        cands = cands[1:]
    for lp, c in cands[:2]:
        out["eye_left" if c[0] > 0 else "eye_right"] = lp
    return out


def make_std_template(vertices: np.ndarray, faces: np.ndarray, core: np.ndarray | None = None,
                      name: str = "custom") -> StdTemplate:
    """A standardization target from a canonical-frame mesh (cm, +z front, +y up)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    used = np.unique(f)
    offset = v[used].mean(axis=0)
    vc = v - offset
    if core is None:
        core = vc[:, 2] > np.percentile(vc[used, 2], CUT.core_percentile)
    return StdTemplate(name, vc, f, np.asarray(core, bool), _classify_openings(vc, f), offset)


_TEMPLATE_CACHE: dict[str, StdTemplate] = {}


def ict_template(facekit: FaceKit | str | Path | None = None) -> StdTemplate:
    """The ICT ``high`` template (Face + Head and Neck, vertices 0..11247) as a StdTemplate.

    ``facekit``: a :class:`~nfrtool.faces.facekit.FaceKit`, or the ICT-FaceKit root or its FaceXModel
    folder; default ``$NFRTOOL_FACEKIT`` or an extracted copy under the nfrtool cache.
    """
    from nfrtool.faces.ict import LANDMARKS_68

    model = FaceKit.of(facekit).model_dir
    if model is None:
        raise UsageError("no ICT FaceKit found for the standardization template: give the FaceKit "
                         "or set NFRTOOL_FACEKIT to the ICT-FaceKit folder")
    key = str(model.resolve())
    if key in _TEMPLATE_CACHE:
        return _TEMPLATE_CACHE[key]
    from nfrtool.exchange.mesh import read_mesh  # noqa: PLC0415

    m = read_mesh(model / "generic_neutral_mesh.obj", check=False)
    keep = np.all(m.faces < _ICT_HIGH_STOP, axis=1)
    f = m.faces[keep]
    v = m.vertices[:_ICT_HIGH_STOP]
    core = np.zeros(len(v), bool)
    core[:_ICT_NARROW_FACE_STOP] = True
    t = make_std_template(v, f, core, name="ict-high")
    t.landmarks = np.asarray(LANDMARKS_68, np.int64)
    _TEMPLATE_CACHE[key] = t
    return t
