"""Action-unit (blendshape weight) names and per-frame weight files.

The 53 ICT FaceKit expression names, in ICT's order (``vertex_indices.json``),
are the first 53 entries of NFR's expression code (z_FACS).

ARKit / Live Link Face has 52 blendshapes. Mapping onto ICT's 53:

* ``BrowInnerUp`` -> both ``browInnerUp_L`` and ``browInnerUp_R``
* ``CheekPuff``   -> both ``cheekPuff_L`` and ``cheekPuff_R``
* ``TongueOut``   -> dropped (ICT has no tongue shape); written as 0 on export
* every other ``XxxLeft``/``XxxRight`` -> ``xxx_L``/``xxx_R``, the rest by name
  (``JawOpen`` -> ``jawOpen``), matched case-insensitively.

On export the ICT pairs ``browInnerUp_L/_R`` and ``cheekPuff_L/_R`` are averaged.
"""
from __future__ import annotations

import numpy as np

from nfrtool.core.errors import UsageError

#: The 53 ICT FaceKit expression names, ICT order.
AU_NAMES: tuple[str, ...] = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L",
    "browOuterUp_R", "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R",
    "eyeBlink_L", "eyeBlink_R", "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L",
    "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R", "eyeLookUp_L", "eyeLookUp_R",
    "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R", "jawForward", "jawLeft",
    "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R",
    "mouthFrown_L", "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L",
    "mouthLowerDown_R", "mouthPress_L", "mouthPress_R", "mouthPucker", "mouthRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthSmile_L", "mouthSmile_R", "mouthStretch_L", "mouthStretch_R",
    "mouthUpperUp_L", "mouthUpperUp_R", "noseSneer_L", "noseSneer_R",
)
N_AU = len(AU_NAMES)
AU_INDEX = {n: i for i, n in enumerate(AU_NAMES)}

#: ARKit's 52 names in Live Link Face column order.
ARKIT_NAMES: tuple[str, ...] = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft",
    "EyeSquintLeft", "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight",
    "EyeLookOutRight", "EyeLookUpRight", "EyeSquintRight", "EyeWideRight", "JawForward",
    "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel", "MouthPucker",
    "MouthRight", "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft",
    "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft",
    "MouthStretchRight", "MouthRollLower", "MouthRollUpper", "MouthShrugLower",
    "MouthShrugUpper", "MouthPressLeft", "MouthPressRight", "MouthLowerDownLeft",
    "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff",
    "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
)


def arkit_to_ict_names(arkit: str) -> list[str]:
    """ICT names fed by one ARKit name (0, 1 or 2 of them)."""
    low = arkit.lower()
    if low == "tongueout":
        return []
    if low == "browinnerup":
        return ["browInnerUp_L", "browInnerUp_R"]
    if low == "cheekpuff":
        return ["cheekPuff_L", "cheekPuff_R"]
    for suffix, tag in (("left", "_L"), ("right", "_R")):
        if low.endswith(suffix) and not low.startswith(("jaw", "mouthleft", "mouthright")):
            base = low[: -len(suffix)]
            for n in AU_NAMES:
                if n.lower() == base + tag.lower():
                    return [n]
    for n in AU_NAMES:
        if n.lower() == low:
            return [n]
    return []


#: ARKit's 52 shape names as ARKit, glTF avatars (Ready Player Me, three.js) and USD pipelines spell
#: them (lower camel case: ``eyeBlinkLeft``, ``browInnerUp``, ``tongueOut``), Live Link order.
ARKIT_SHAPE_NAMES: tuple[str, ...] = tuple(n[0].lower() + n[1:] for n in ARKIT_NAMES)

#: the name sets ``--names`` chooses between
NAME_SETS = ("arkit", "ict")


def ict_to_arkit_name(ict: str) -> str:
    """The ARKit shape name (lower camel case) an ICT name feeds: ``eyeBlink_L`` -> ``eyeBlinkLeft``,
    ``browInnerUp_L``/``_R`` -> ``browInnerUp``."""
    for a in ARKIT_SHAPE_NAMES:
        if ict in arkit_to_ict_names(a):
            return a
    raise KeyError(ict)


def shape_names(names: str = "ict") -> tuple[str, ...]:
    """The blendshape names of a name set: ``ict`` (53, ICT order) or ``arkit`` (52, Live Link order)."""
    if names == "ict":
        return AU_NAMES
    if names == "arkit":
        return ARKIT_SHAPE_NAMES
    raise UsageError(f"unknown name set {names!r} (use {' or '.join(NAME_SETS)})")


def arkit_matrix() -> np.ndarray:
    """(52, 53) 0/1: which ICT shapes feed each ARKit shape (Live Link order)."""
    m = np.zeros((len(ARKIT_NAMES), N_AU))
    for j, a in enumerate(ARKIT_NAMES):
        for t in arkit_to_ict_names(a):
            m[j, AU_INDEX[t]] = 1.0
    return m


def shapes_for_names(deltas: np.ndarray, names: str = "ict", warn_tongue: bool = True
                     ) -> tuple[np.ndarray, tuple[str, ...]]:
    """ICT-order blendshape deltas (53, V, 3) renamed to a name set: ((S, V, 3), S names).

    ``arkit``: 52 shapes; ``browInnerUp`` = ``browInnerUp_L`` + ``browInnerUp_R`` (and ``cheekPuff``
    likewise): a Live Link import drives both halves with the one ARKit weight, so the merged
    shape is their sum and ``sum_j a_j S_j`` equals ICT's ``sum_i w_i D_i`` for the weights
    :func:`ict_to_arkit` gives whenever the halves of a pair are equal. ``tongueOut`` is an
    empty (all-zero) shape: ICT has no tongue (a warning says so).
    """
    d = np.asarray(deltas, np.float64)
    if d.shape[0] != N_AU:
        raise ValueError(f"expected {N_AU} ICT-order shapes, got {d.shape[0]}")
    if names == "ict":
        return d, AU_NAMES
    shape_names(names)
    if warn_tongue:
        from nfrtool.core.progress import warn

        warn("ARKit names: tongueOut is an empty shape (the ICT FaceKit has no tongue)")
    return np.einsum("ak,k...->a...", arkit_matrix(), d), ARKIT_SHAPE_NAMES


def weights_for_names(weights: np.ndarray, names: str = "ict") -> np.ndarray:
    """ICT weights (N, 53) in a name set's order: ``ict`` unchanged, ``arkit`` (N, 52) with the
    pairs averaged and ``tongueOut`` 0 (:func:`ict_to_arkit`)."""
    w = np.atleast_2d(np.asarray(weights, np.float64))
    if names == "ict":
        return w
    shape_names(names)
    return ict_to_arkit(w)


def weights_from_names(weights: np.ndarray, names: str = "ict") -> np.ndarray:
    """Inverse of :func:`weights_for_names`: (N, 52) ARKit -> (N, 53) ICT (pairs both get the weight)."""
    w = np.atleast_2d(np.asarray(weights, np.float64))
    if names == "ict":
        return w
    shape_names(names)
    return arkit_to_ict(w, ARKIT_SHAPE_NAMES)


def ict_lookup() -> dict[str, str]:
    return {n.lower(): n for n in AU_NAMES}


def arkit_to_ict(weights: np.ndarray, names: list[str] | tuple[str, ...] = ARKIT_NAMES) -> np.ndarray:
    """Map ARKit weights (N, len(names)) onto ICT's 53: (N, 53) float64."""
    w = np.asarray(weights, dtype=np.float64)
    out = np.zeros((w.shape[0], N_AU))
    for j, name in enumerate(names):
        for ict in arkit_to_ict_names(name):
            out[:, AU_INDEX[ict]] = w[:, j]
    return out


def ict_to_arkit(weights: np.ndarray) -> np.ndarray:
    """Map ICT weights (N, 53) to ARKit's 52 (Live Link order); pairs averaged, TongueOut 0."""
    w = np.asarray(weights, dtype=np.float64)
    out = np.zeros((w.shape[0], len(ARKIT_NAMES)))
    for j, name in enumerate(ARKIT_NAMES):
        targets = arkit_to_ict_names(name)
        if targets:
            out[:, j] = np.mean([w[:, AU_INDEX[t]] for t in targets], axis=0)
    return out
