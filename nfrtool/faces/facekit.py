"""The ICT FaceKit as one value: found once, its rig loaded once, on first use.

:class:`FaceKit` is what every function that needs the FaceKit takes. The command line resolves it
once per command (``--facekit`` > ``$NFRTOOL_FACEKIT`` > the cache, :func:`nfrtool.core.paths.
resolve_facekit`) and hands the same value to standardization and the back ends, so the folder is
searched once and the 154 OBJ files (or their cached arrays) are read once. The library's entry
points keep accepting a path or None and convert once through :meth:`FaceKit.of`.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.faces.ict import FACEKIT_MISSING

if TYPE_CHECKING:
    from nfrtool.faces.ict import ICTRig

__all__ = ["FaceKit", "FACEKIT_MISSING"]

_UNSET = object()


class FaceKit:
    """The ICT FaceKit: ``path`` (what was given; None: the environment and the cache decide),
    ``model_dir`` (its ``FaceXModel/`` folder, None when none is found; resolved once), the full rig
    (:meth:`rig`, per template, loaded once) and the fit rig (:meth:`fit_rig`, the ``high`` template)."""

    def __init__(self, path: str | Path | None = None):
        self.path = None if path is None else Path(path).expanduser()
        self._model_dir = _UNSET
        self._error: NfrError | None = None
        self._rigs: dict[str, ICTRig] = {}
        self._fit_rig: ICTRig | None = None

    def __reduce__(self):
        """A FaceKit pickles as its path: a worker process (``--jobs``, Dask) finds and loads it itself."""
        return (type(self), (self.path,))

    @classmethod
    def of(cls, value: FaceKit | str | Path | None) -> FaceKit:
        """``value`` itself when it is a FaceKit, else a FaceKit of that path (None: the defaults)."""
        return value if isinstance(value, FaceKit) else cls(value)

    @classmethod
    def resolve(cls, explicit: str | Path | None = None) -> FaceKit:
        """The FaceKit of ``explicit`` (else ``$NFRTOOL_FACEKIT``, else the cache), resolved now: an
        explicit folder that is not an ICT FaceKit keeps its one-line error for the first use that
        needs it (:attr:`model_dir`); a missing FaceKit is ``model_dir`` None."""
        fk = cls(explicit)
        fk.find()
        return fk

    def find(self) -> Path | None:
        """Resolve once (later calls return the first answer): the ``FaceXModel/`` folder or None; an
        explicit non-FaceKit folder is remembered as its :class:`NfrError` (see :attr:`model_dir`)."""
        if self._model_dir is _UNSET:
            from nfrtool.core.paths import resolve_facekit

            try:
                self._model_dir = resolve_facekit(self.path)
            except NfrError as exc:
                self._model_dir, self._error = None, exc
        return self._model_dir

    @property
    def model_dir(self) -> Path | None:
        """The ``FaceXModel/`` folder, or None when no FaceKit is found; an explicit folder that is not
        one raises its :class:`NfrError` (naming the folder)."""
        found = self.find()
        if self._error is not None:
            raise self._error
        return found

    @property
    def available(self) -> bool:
        """Whether a usable FaceKit was found (never raises)."""
        return self.find() is not None

    def require(self, reason: str = FACEKIT_MISSING) -> Path:
        """:attr:`model_dir`, or :class:`UsageError` ``reason`` when there is none (an explicit folder
        that is not a FaceKit counts as none, as :func:`load_fit_rig` always did)."""
        found = self.find()
        if found is None:
            raise UsageError(reason)
        return found

    def rig(self, template: str = "full", cache_dir=None, progress: bool = True) -> ICTRig:
        """The ICT rig (full, or restricted to ``template``), loaded once per FaceKit and template."""
        if template not in self._rigs:
            from nfrtool.faces.ict import load_rig, make_template

            if "full" not in self._rigs:
                self._rigs["full"] = load_rig(self.model_dir or self.require(), cache_dir=cache_dir,
                                              progress=progress)
            full = self._rigs["full"]
            if template != "full":
                self._rigs[template] = full.restrict(make_template(full, template, cache_dir=cache_dir))
        return self._rigs[template]

    def fit_rig(self, reason: str = FACEKIT_MISSING) -> ICTRig:
        """The full rig restricted to the ``high`` template (what dense fits run against); UsageError
        ``reason`` when no FaceKit is found."""
        if self._fit_rig is None:
            self.require(reason)
            self._fit_rig = self.rig("high")
        return self._fit_rig

    def __repr__(self) -> str:
        found = "unresolved" if self._model_dir is _UNSET else self._model_dir
        return f"FaceKit({str(self.path) if self.path else None!r}, model_dir={found})"
