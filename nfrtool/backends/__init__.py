"""Retarget back ends: one interface, one registry, one documented choice for ``--method auto``.

A back end works in the canonical frame (:mod:`nfrtool.frame`: cm, +z front, +y up, eyes and
mouth cut) and is built by :func:`make_backend`. It offers

* ``encode(frames, faces, batch=16, neutral=None) -> (N, CODE_SIZE)``: expression codes of
  frames (N, V, 3) sharing ``faces``; the first :data:`~nfrtool.aus.N_AU` entries are the 53
  named ICT/ARKit weights;
* ``target(vertices, faces) -> Target``: a neutral target prepared once, whose
  ``deform(codes (N, CODE_SIZE or 53)) -> (N, V', 3)`` and ``blendshapes() -> (53, V', 3)``
  (displacements at weight 1) work per frame.

A back end that carries motion directly (``carries_motion = True``, e.g. deformation transfer
with a dense correspondence) also offers
``transfer(src_neutral (V, 3), src_frames (N, V, 3), src_faces, target) -> (N, V', 3)`` and the
estimate of a missing source neutral (``estimate_neutral``, ``rig_explains``, ``estimate_codes``,
``last_estimate``); :func:`nfrtool.jobs.retarget.retarget` then uses it instead of encode + deform.
Both interfaces are the Protocols of :mod:`nfrtool.backends.base` (``Backend``, ``MotionBackend``,
``Target``); what several back ends share is in :mod:`nfrtool.backends.common`, and no back end
imports another.

Adding a back end: a module in this package with its classes, and one :class:`BackendInfo`
line in :data:`REGISTRY` (name, factory, what it needs, a one-line help). ``--method`` choices,
``auto`` and the docs are built from that table.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from nfrtool.backends.base import Backend
from nfrtool.core.errors import UsageError
from nfrtool.core.paths import PACKAGE_MODEL


@dataclass(frozen=True)
class BackendInfo:
    """One line of the registry.

    ``factory(model=..., facekit=...)`` builds the back end (raises UsageError when what it
    needs is missing); ``available(model, facekit)`` says cheaply whether it could.
    """

    name: str
    factory: Callable[..., Backend]
    available: Callable[[str | Path | None, str | Path | None], bool]
    needs: str
    help: str


def _nfr(model=None, facekit=None, device=None):
    from nfrtool.backends.nfr import NFRBackend

    return NFRBackend(model, device=device, facekit=facekit)


def _rig(model=None, facekit=None, device=None):
    from nfrtool.backends.rig import RigBackend

    return RigBackend(facekit)


def _transfer(model=None, facekit=None, device=None):
    from nfrtool.backends.transfer import TransferBackend

    return TransferBackend(facekit)


def _has_model(model, facekit) -> bool:
    return Path(model).is_file() if model else PACKAGE_MODEL.exists()


def _has_facekit(model, facekit) -> bool:
    from nfrtool.faces.facekit import FaceKit

    return FaceKit.of(facekit).available


#: every back end, by ``--method`` name
REGISTRY: dict[str, BackendInfo] = {
    "nfr": BackendInfo("nfr", _nfr, _has_model, "an NFR checkpoint (--model, default the packaged one)",
                       "the neural model: Jacobian decoder + Poisson solve; codes fitted through the decoder "
                       "against the source's neutral (given, or estimated with the FaceKit), else read by its "
                       "DiffusionNet + CNN encoder"),
    "rig": BackendInfo("rig", _rig, _has_facekit, "the ICT FaceKit (--facekit / $NFRTOOL_FACEKIT)",
                       "ICT-rig fitting: inverse rig by bounded least squares, ICT's displacements carried over"),
    # auto takes it only with the FaceKit (standardization and a missing source neutral need it);
    # --method transfer --no-standardize --source-neutral works without
    "transfer": BackendInfo("transfer", _transfer, _has_facekit,
                            "nothing more (the ICT FaceKit for --codes, weights -> shapes, or a missing --source-neutral)",
                            "dense correspondence + deformation transfer: carries any motion, not only a rig's shapes"),
}


def register(info: BackendInfo) -> None:
    """Add (or replace) a back end in :data:`REGISTRY`."""
    REGISTRY[info.name] = info


#: what ``--method auto`` prefers per command, best first, with the measurement that put it there
#: (README, "Measured quality"; re-measure when a back end changes):
#:
#: * retarget: transfer — real (non-ICT) motion, ``../shared/tools/realmotion.py``, relative error
#:   0.058 with ``--source-neutral`` and 0.25 without (rig 0.58, nfr 0.42, doing nothing 1.0); cross-topology
#:   ICT retarget 0.031 mm (ICT-made motion is recognised and carried by the rig's weights; rig
#:   0.031, nfr 0.39, doing nothing 3.22);
#: * encode: rig — the same fit reads the weights (nfr by analysis by synthesis through the Poisson
#:   solve: AU error 0.0149 on ICT test meshes, zeros 0.054; on crosstopo's sources 0.040-0.044
#:   against 0.177 for zeros, the rig's fit exact; single expression meshes with no neutral,
#:   ``benchmarks/encode_single.py``: rig 0.0241, zeros 0.0903);
#: * rig / animate / blendshapes: rig — ARKit face-mesh blendshapes median 0.606, 47/51 better than
#:   nothing (nfr 0.67, nothing 1.0); transfer delegates these to the rig.
#:
#: ``auto`` runs the first available entry; an explicit ``--model`` means nfr.
AUTO_PREFERENCE: dict[str, tuple[str, ...]] = {
    "retarget": ("transfer", "rig", "nfr"),
    "encode": ("rig", "nfr"),
    "rig": ("rig", "nfr"),
    "animate": ("rig", "nfr"),
    "blendshapes": ("rig", "nfr"),
}
_DEFAULT_PREFERENCE = ("rig", "nfr")


def method_names() -> tuple[str, ...]:
    """``("auto", <every registered back end>)``: the choices of ``--method``."""
    return ("auto", *REGISTRY)


#: the choices of ``--method`` at import time (see :func:`method_names`)
METHODS = method_names()


def auto_choice(command: str | None, model=None, facekit=None) -> str | None:
    """The back end ``--method auto`` runs for ``command`` given what is available (None: none)."""
    if model:
        return "nfr"
    for name in AUTO_PREFERENCE.get(command or "", _DEFAULT_PREFERENCE):
        info = REGISTRY.get(name)
        if info is not None and info.available(model, facekit):
            return name
    return None


def make_backend(method: str = "auto", model: str | Path | None = None, facekit=None,
                 command: str | None = None, device=None) -> Backend:
    """The back end for ``method`` (a :data:`REGISTRY` name or ``auto``, see :data:`AUTO_PREFERENCE`)."""
    from nfrtool.faces.facekit import FaceKit

    facekit = FaceKit.of(facekit)  # resolved once for the choice and the back end
    if method == "auto":
        name = auto_choice(command, model, facekit)
        if name is None:
            raise UsageError("no back end available: give a model, or point the FaceKit folder / $NFRTOOL_FACEKIT "
                             "at the ICT FaceKit")
    elif method in REGISTRY:
        name = method
    else:
        raise UsageError(f"unknown method {method!r} (use {', '.join(method_names())})")
    return REGISTRY[name].factory(model=model, facekit=facekit, device=device)
