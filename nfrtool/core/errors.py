"""Exception types shared by every stage.

The CLI turns an :class:`NfrError` into a one-line message and its class's exit code
(:data:`EXIT_CODES`): 1 bad data; 2 wrong arguments (:class:`UsageError`); 3 a missing optional
component (:class:`MissingComponentError`: usd-core, Blender, the landmark model files).
"""
from __future__ import annotations

from pathlib import Path

#: the command line's exit codes (the README's contract): done, bad data, wrong arguments, a missing
#: optional component (its install command in the one-line message)
EXIT_OK, EXIT_BAD_DATA, EXIT_USAGE, EXIT_MISSING = 0, 1, 2, 3
EXIT_CODES: dict[int, str] = {EXIT_OK: "done", EXIT_BAD_DATA: "bad data", EXIT_USAGE: "wrong arguments",
                              EXIT_MISSING: "missing optional component"}


class NfrError(Exception):
    """Bad data: the message names the file (when there is one) and the problem."""

    #: the command line's exit code for this kind of error
    exit_code: int = EXIT_BAD_DATA

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.problem = message
        super().__init__(f"{self.path}: {message}" if path is not None else message)


class MeshError(NfrError):
    """A mesh file that cannot be read or used."""


class UsageError(NfrError):
    """Wrong arguments (exit code 2)."""

    exit_code = EXIT_USAGE


class MissingComponentError(NfrError):
    """An optional component a requested output needs is not installed (exit code 3), found before any
    work starts; ``install`` is the exact command that installs it (part of the one-line message)."""

    exit_code = EXIT_MISSING

    def __init__(self, what: str, install: str, path: str | Path | None = None):
        self.install = install
        super().__init__(f"{what}: {install}", path)


def one_line(message: str, limit: int = 400) -> str:
    """``message`` squeezed onto one line (first line of a multi-line text), at most ``limit`` characters."""
    text = " ".join(str(message).split())
    return text if len(text) <= limit else text[: limit - 3].rstrip() + "..."


def error_message(exc: BaseException) -> str:
    """``<file>: <problem>`` of a library error or an OSError (not yet squeezed by :func:`one_line`)."""
    if isinstance(exc, OSError) and not isinstance(exc, NfrError):
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror or exc}" if where else str(exc.strerror or exc)
    return str(exc)


def click_error(exc: BaseException, exit_code: int | None = None):
    """The click exception that prints ``error: <file>: <problem>`` on one line and exits with the error's
    class's code (:data:`EXIT_CODES`: 1 bad data, 2 usage, 3 a missing optional component).

    Used by every CLI group so that a library error never shows a traceback (``--verbose`` does).
    """
    import click

    if exit_code is None:
        exit_code = getattr(exc, "exit_code", EXIT_BAD_DATA) if isinstance(exc, NfrError) else EXIT_BAD_DATA
    msg = error_message(exc)

    class _OneLine(click.ClickException):
        def show(self, file=None) -> None:
            click.echo(f"error: {one_line(self.message)}", err=True)

    err = _OneLine(msg)
    err.exit_code = exit_code
    return err
