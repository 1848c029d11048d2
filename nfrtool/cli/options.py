"""Options and argument types shared by the commands: declared once, with one help text each.

* :class:`InputPath` -- an input file or folder that must exist; a missing one is bad data
  (``error: <file>: no such file``, exit 1), not a usage error.
* :class:`OutputPath` -- an output file or folder whose location is checked at parse time, so a
  job never starts (and never writes a first mesh) when one of its outputs cannot be written.
* ``out_option`` (``-o/--out``; the old ``--output`` spelling is a hidden alias), ``facekit_option``
  (``$NFRTOOL_FACEKIT``), ``json_option``, ``units_option``, ``orientation_options``
  (``--front/--up``), ``method_option`` (choices from the back-end registry), ``model_option``.
"""
from __future__ import annotations

from pathlib import Path

import click

from nfrtool.core.errors import NfrError


def methods() -> tuple[str, ...]:
    """The ``--method`` choices: ``auto`` and every back end of :data:`nfrtool.backends.REGISTRY`."""
    from nfrtool.backends import method_names

    return method_names()


def method_help() -> str:
    """``--method``'s help, from the registry's one-line helps."""
    from nfrtool.backends import REGISTRY

    parts = [f"{name}: {info.help}" for name, info in REGISTRY.items()]
    return ("; ".join(parts) + "; auto: the back end measured best for the command among those available "
            "(with the FaceKit: transfer for retarget, the rig fit for the others; else nfr; --model means nfr).")


# --------------------------------------------------------------------------- path types


class InputPath(click.ParamType):
    """An existing input file (``kind="file"``), folder (``"dir"``) or either (``"any"``).

    A missing path, or a folder where a file is wanted, is bad data (exit 1) naming the path.
    ``-`` is passed through (stdin) when ``allow_dash``.
    """

    name = "path"

    def __init__(self, kind: str = "file", allow_dash: bool = False):
        self.kind = kind
        self.allow_dash = allow_dash

    def convert(self, value, param, ctx):
        if value is None or (self.allow_dash and value == "-"):
            return value
        p = Path(value)
        if not p.exists():
            raise NfrError("no such folder" if self.kind == "dir" else "no such file", p)
        if self.kind == "file" and p.is_dir():
            raise NfrError("is a folder, not a file", p)
        if self.kind == "dir" and not p.is_dir():
            raise NfrError("is a file, not a folder", p)
        return str(value)

    def get_metavar(self, param, ctx=None) -> str:  # noqa: ARG002 (click API)
        return {"file": "FILE", "dir": "DIR"}.get(self.kind, "PATH")


class OutputPath(click.ParamType):
    """An output file (``kind="file"``), folder (``"dir"``) or either (``"any"``), checked writable.

    The check (see :func:`nfrtool.io.check_writable`) runs while the arguments are parsed, before
    anything is read or written: an output in an unwritable place, under a file, or of the wrong
    kind fails with nothing left behind.
    """

    name = "path"

    def __init__(self, kind: str = "any"):
        self.kind = kind

    def convert(self, value, param, ctx):
        if value is None:
            return value
        from nfrtool.exchange.sequence import check_writable

        check_writable([value], kind=self.kind)
        return str(value)

    def get_metavar(self, param, ctx=None) -> str:  # noqa: ARG002 (click API)
        return {"file": "FILE", "dir": "DIR"}.get(self.kind, "PATH")


class AxisType(click.ParamType):
    """An axis of the input mesh: ``+x -x +y -y +z -z`` (a bare ``x`` means ``+x``)."""

    name = "axis"

    def convert(self, value, param, ctx):
        if value is None:
            return value
        s = str(value).strip().lower()
        if s in ("x", "y", "z"):
            s = "+" + s
        if s not in ("+x", "-x", "+y", "-y", "+z", "-z"):
            self.fail(f"{value!r} is not an axis (use +x -x +y -y +z -z)", param, ctx)
        return s

    def get_metavar(self, param, ctx=None) -> str:  # noqa: ARG002 (click API)
        return "[+-]x|y|z"


class AliasOption(click.Option):
    """An option with extra spellings that work but are not shown (``hidden_aliases``)."""

    def __init__(self, *args, hidden_aliases: tuple[str, ...] = (), **kwargs):
        super().__init__(*args, **kwargs)
        self.hidden_aliases = tuple(hidden_aliases)

    def _shown(self) -> list[str]:
        return [o for o in self.opts if o not in self.hidden_aliases]

    def get_help_record(self, ctx):
        opts = self.opts
        self.opts = self._shown()
        try:
            return super().get_help_record(ctx)
        finally:
            self.opts = opts

    def get_error_hint(self, ctx) -> str:
        return " / ".join(f"'{o}'" for o in self._shown())


# --------------------------------------------------------------------------- options


def out_option(help: str, kind: str = "any", required: bool = True, default=None, show_default: bool = False,
               dest: str = "out"):
    """``-o/--out`` (``--output`` still works, hidden): where a command writes."""
    extra = {} if default is None else {"default": default}  # (an explicit None would satisfy required=True)
    return click.option("-o", "--out", "--output", dest, cls=AliasOption, hidden_aliases=("--output",),
                        type=OutputPath(kind), required=required, show_default=show_default, help=help, **extra)


FACEKIT_HELP = "ICT-FaceKit folder: the repository root or its FaceXModel/ (default: $NFRTOOL_FACEKIT)."


def facekit_option(required: bool = False):
    """``--facekit DIR`` with ``$NFRTOOL_FACEKIT`` as its default, on every command that uses the FaceKit."""
    return click.option("--facekit", type=InputPath("dir"), required=required, envvar="NFRTOOL_FACEKIT",
                        help=FACEKIT_HELP)


json_option = click.option("--json", "json_path", type=OutputPath("file"), default=None,
                           help="Also write a machine-readable JSON report to this file.")

units_option = click.option("--units", type=click.Choice(["auto", "mm", "cm", "m"]), default="auto",
                            show_default=True,
                            help="Units of the input meshes (auto: the unit that makes the face ~25 cm across).")


def orientation_options(f):
    """``--front AXIS`` and ``--up AXIS``: the input meshes' orientation when detection gets it wrong."""
    f = click.option("--up", type=AxisType(), default=None,
                     help="Up axis of the input meshes, e.g. +y or -z (default: detected).")(f)
    f = click.option("--front", type=AxisType(), default=None,
                     help="Front (face) axis of the input meshes, e.g. +z (default: detected).")(f)
    return f


def method_option(f):
    return click.option(
        "--method", type=click.Choice(methods()), default="auto", show_default=True, help=method_help())(f)


def model_option(help: str = "NFR checkpoint (default: the model shipped with nfrtool).", dest: str = "model"):
    return click.option("--model", dest, type=InputPath("file"), default=None, help=help)


def arkit_option(required: bool = False, multiple: bool = False, help: str | None = None):
    """``--arkit FILE``: a Live Link Face / ARKit CSV recording (one file per flag)."""
    text = help or ("Live Link Face / ARKit CSV recording" + (" (one file per flag; repeat the flag for more)."
                                                               if multiple else "."))
    return click.option("--arkit", "arkit", type=InputPath("file"), required=required, multiple=multiple,
                        help=text)


eyes_option = click.option(
    "--eyes", type=click.Choice(["rotate", "skull"]), default="rotate", show_default=True,
    help="Eyeballs in exported eyeLook* shapes (blendshapes, rig files): rotate about their centres, as ICT and "
         "the artist rigs measured do, or stay with the skull (for eyes driven by bones).")


def job_options(f):
    """Options of every model-driven job (retarget, encode, rig, animate, blendshapes)."""
    for o in reversed([method_option, model_option(), facekit_option(),
                       click.option("--no-standardize", "no_std", is_flag=True,
                                    help="Meshes are already standardized (canonical frame, eyes/mouth cut)."),
                       units_option, orientation_options, eyes_option, json_option]):
        f = o(f)
    return f


def batch_options(f):
    """``--jobs N``, ``--scheduler tcp://HOST:PORT`` and ``--skip-existing`` of the per-file folder commands
    (:class:`nfrtool.jobs.batch.BatchOptions`)."""
    f = click.option("--manifest", type=OutputPath("file"), default=None,
                     help="Write the batch's manifest (done / failed / skipped) here (default with --jobs, "
                          "--scheduler or --skip-existing: OUT/nfrtool-manifest.json).")(f)
    f = click.option("--skip-existing", is_flag=True,
                     help="Leave inputs whose output already exists (resume a killed batch).")(f)
    f = click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
                     help="Run the per-file jobs on this Dask distributed scheduler (pip install 'nfrtool[dask]').")(f)
    f = click.option("--jobs", "-j", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Worker processes (one file each at a time; outputs are the same as with 1).")(f)
    return f


def batch_of(jobs: int, scheduler: str | None, skip_existing: bool, manifest: str | None = None):
    """The :class:`~nfrtool.jobs.batch.BatchOptions` of the ``batch_options`` values."""
    from nfrtool.jobs.batch import BatchOptions

    return BatchOptions(jobs=jobs, scheduler=scheduler, skip_existing=skip_existing,
                        manifest=None if manifest is None else Path(manifest))


__all__ = ["InputPath", "OutputPath", "AxisType", "AliasOption", "out_option", "facekit_option", "json_option",
           "units_option", "orientation_options", "method_option", "model_option", "arkit_option", "job_options",
           "batch_options", "batch_of", "methods", "FACEKIT_HELP"]
