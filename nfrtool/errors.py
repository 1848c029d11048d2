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
