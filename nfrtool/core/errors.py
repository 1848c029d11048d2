"""Exception types shared by every stage.

The CLI turns an :class:`NfrError` into a one-line message and exit code 1
(bad data); :class:`UsageError` gives exit code 2.
"""
from __future__ import annotations

from pathlib import Path


class NfrError(Exception):
    """Bad data: the message names the file (when there is one) and the problem."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.problem = message
        super().__init__(f"{self.path}: {message}" if path is not None else message)


class MeshError(NfrError):
    """A mesh file that cannot be read or used."""


class UsageError(NfrError):
    """Wrong arguments (exit code 2)."""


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
    """The click exception that prints ``error: <file>: <problem>`` on one line and exits 1 (2 for usage).

    Used by every CLI group so that a library error never shows a traceback (``--verbose`` does).
    """
    import click

    if exit_code is None:
        exit_code = 2 if isinstance(exc, UsageError) else 1
    msg = error_message(exc)

    class _OneLine(click.ClickException):
        def show(self, file=None) -> None:
            click.echo(f"error: {one_line(self.message)}", err=True)

    err = _OneLine(msg)
    err.exit_code = exit_code
    return err
