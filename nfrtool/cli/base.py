"""The command line's one error policy, and the small helpers every command module shares.

Policy (the README's *Errors*): bad data -- an :class:`~nfrtool.errors.NfrError` (mesh, weights,
checkpoint, dataset, config problems), a missing or unreadable input, an unwritable output
(``OSError``) -- prints ONE line ``error: <file>: <problem>`` and exits 1; wrong arguments
(:class:`~nfrtool.errors.UsageError`, click's usage problems) exit 2; ``--verbose`` adds the
traceback. Every command and group of the CLI is an :class:`NfrCommand` / :class:`NfrGroup`, so the
policy holds whether a command runs under ``nfrtool`` or on its own (``CliRunner().invoke(cmd)``).
"""
from __future__ import annotations

import traceback
from pathlib import Path

import click
import numpy as np

from nfrtool.core import progress
from nfrtool.core.errors import NfrError, UsageError, click_error


def _apply_policy(fn, *args):
    """Run ``fn(*args)`` (argument parsing or a command body) under the error policy."""
    try:
        return fn(*args)
    except (click.exceptions.Exit, click.exceptions.Abort):
        raise
    except click.BadParameter as exc:  # a value click itself refused (not an int, not a choice...)
        if isinstance(exc, click.MissingParameter):
            raise
        raise click_error(UsageError(exc.format_message())) from None
    except click.ClickException:  # usage errors, or an error this policy already turned into one line
        raise
    except (NfrError, OSError) as exc:  # bad data; unreadable inputs, unwritable outputs, full disks
        if progress.VERBOSITY >= 2:
            traceback.print_exc()
        raise click_error(exc) from None
    except MemoryError:
        raise click_error(NfrError("out of memory (try smaller batches or fewer frames)")) from None


class NfrCommand(click.Command):
    """A command whose parsing and body follow the error policy."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        return _apply_policy(super().parse_args, ctx, args)

    def invoke(self, ctx: click.Context):
        return _apply_policy(super().invoke, ctx)


class NfrGroup(click.Group):
    """A group (``nfrtool``, ``nfrtool ict``, ``nfrtool data``) under the error policy; commands keep
    the order they were added in."""

    command_class = NfrCommand
    group_class = type  # sub-groups are NfrGroups too

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        return _apply_policy(super().parse_args, ctx, args)

    def invoke(self, ctx: click.Context):
        return _apply_policy(super().invoke, ctx)

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(self.commands)


def command(name: str, **kwargs):
    """``click.command`` under the error policy."""
    return click.command(name, cls=NfrCommand, **kwargs)


def group(name: str, **kwargs):
    """``click.group`` under the error policy."""
    return click.group(name, cls=NfrGroup, **kwargs)


# --------------------------------------------------------------------------- shared helpers


def write_json_report(path: str | Path | None, report) -> None:
    """Write a machine-readable report (atomic, numpy-aware) when ``--json PATH`` was given."""
    if not path:
        return
    from nfrtool.core.fs import write_json

    write_json(Path(path), report)


def done(report: dict, json_path: str | None) -> None:
    """The end of a job command: the ``--json`` report, then its one-line summary."""
    write_json_report(json_path, report)
    progress.info(report["summary"])


def read_table(reader, path) -> tuple[np.ndarray, list[str]]:
    """Weights (N, 53) and frame labels read by ``reader`` (``read_weights`` / ``read_livelink``), checked.

    Binary, empty or non-finite content is an :class:`NfrError` naming the file (never a
    traceback), found before anything is written.
    """
    import csv

    try:
        w, names = reader(path)
    except (UnicodeDecodeError, csv.Error):
        raise NfrError("not a text CSV/JSON weights file (binary data?)", path) from None
    except (AttributeError, TypeError, KeyError, IndexError, ValueError) as exc:  # well-formed text, wrong layout
        raise NfrError(f"not a weights file ({type(exc).__name__}: {exc})", path) from None
    w = np.asarray(w, dtype=np.float64)
    if len(w) == 0:
        raise NfrError("no frames", path)
    bad = ~np.all(np.isfinite(w), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise NfrError(f"frame {i} ({names[i]}): non-finite weight (NaN/inf)", path)
    return w, names
