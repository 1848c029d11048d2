"""The command line's one error policy, and the small helpers every command module shares.

Policy (the README's *Errors*): bad data -- an :class:`~nfrtool.errors.NfrError` (mesh, weights,
checkpoint, dataset, config problems), a missing or unreadable input, an unwritable output
(``OSError``) -- prints ONE line ``error: <file>: <problem>`` and exits 1; wrong arguments
(:class:`~nfrtool.errors.UsageError`, click's usage problems) exit 2; ``--verbose`` adds the
traceback. Every command and group of the CLI is an :class:`NfrCommand` / :class:`NfrGroup`, so the
policy holds whether a command runs under ``nfrtool`` or on its own (``CliRunner().invoke(cmd)``).
"""
from __future__ import annotations

import re
import time
import traceback
from collections.abc import Iterable
from pathlib import Path

import click
import numpy as np

from nfrtool.core import progress
from nfrtool.core.errors import NfrError, UsageError, click_error

#: the library's words for what the command line spells as flags (the library's error messages name
#: no flag; :func:`cli_message` puts them in): (pattern, replacement), applied in order
FLAG_TERMS: tuple[tuple[str, str], ...] = tuple((re.compile(p), r) for p, r in (
    (r"\bup and front must be different axes", "--up and --front must be different axes"),
    (r"give its front/up axes", "pass its --front/--up"),
    (r"give its axes, e\.g\. front (\S+) up (\S+)", r"pass its axes, e.g. --front \1 --up \2"),
    (r"\(wrong up/front axes or cut mask\?\)", "(wrong --up/--front or cut mask?)"),
    (r"does not look like a face in units ", "does not look like a face in --units "),
    (r"check the units \(or units auto\)", "check --units (or --units auto)"),
    (r"use units mm\|cm\|m", "use --units mm|cm|m"),
    (r"give a model, or point the FaceKit folder /", "pass --model, or point --facekit /"),
    (r"give a model, or use the rig back end", "pass --model, or use --method rig"),
    (r"the (rig|transfer) back end needs", r"--method \1 needs"),
    (r"give the FaceKit folder or set", "pass --facekit DIR or set"),
    (r"give the FaceKit or set", "pass --facekit or set"),
    (r"\(the FaceKit folder / \$NFRTOOL_FACEKIT\)", "(--facekit / $NFRTOOL_FACEKIT)"),
    (r"for the codes file,", "for --codes,"),
    (r"or give the source neutral", "or pass --source-neutral"),
    (r"less accurate; give the FaceKit\)", "less accurate; pass --facekit)"),
    (r"^extended codes: (.*) for the nfr back end$", r"--extended: \1 for --method nfr"),
    (r"^rig file format ", "--format "),
    (r"^the contact sheet needs", "--sheet needs"),
    (r"^the comparison ", "--compare "),
    (r"give the correspondence file", "give --correspondence"),
    (r"\bweight assignment ", "--set "),
    (r"\b(identity|expression) weights\b", r"--\1-weights"),
    (r"^identity index ", "--identity "),
    (r"^worker processes (\d+):", r"--jobs \1:"),
    (r"\(choose another HTTP port\)", "(choose another: --http-port)"),
    (r"\(choose another UDP port\)", "(choose another: --port)"),
    (r"\(choose another WebSocket port\)", "(choose another: --ws-port)"),
    (r"^worker processes and a scheduler:", "--jobs and --scheduler:"),
    (r"^a Dask scheduler needs", "--scheduler needs"),
    (r"^real frames (\d+):", r"--real-frames \1:"),
    (r"or the FaceKit to build one", "or --facekit to build one"),
    (r"\(the basis preset\)", "(--preset basis)"),
))


def cli_message(text: str) -> str:
    """A library message in the command line's words: the options it means named by their flags."""
    for pattern, flag in FLAG_TERMS:
        text = pattern.sub(flag, text)
    return text


def _in_cli_words(exc: NfrError) -> NfrError:
    """``exc`` with its message in the command line's words (:func:`cli_message`), same type and file."""
    problem = cli_message(exc.problem)
    if problem != exc.problem:
        exc.problem = problem
        exc.args = (f"{exc.path}: {problem}" if exc.path is not None else problem, *exc.args[1:])
    return exc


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
        raise click_error(_in_cli_words(exc) if isinstance(exc, NfrError) else exc) from None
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


#: the keys every command's ``--json`` report carries (the README's *Reports*; tests/test_reports.py):
#: the command, its input and output files, the back end (None where there is no choice), each
#: standardized mesh's pose and confidence (an entry per mesh: mesh, standardized, pose, confidence,
#: units), and the wall-clock seconds
REPORT_KEYS = ("command", "inputs", "outputs", "method", "standardization", "seconds")


def report_of(command: str, report: dict, *, inputs: Iterable = (), outputs: Iterable = (), method: str | None = None,
              standardization: Iterable[dict] = (), t0: float | None = None) -> dict:
    """``report`` with every key of :data:`REPORT_KEYS` first: its own values where it has them (an
    ``outputs`` string becomes a list), else these; ``seconds`` since ``t0`` (``time.perf_counter``)."""
    out = report.get("outputs", [str(p) for p in outputs])
    head = {"command": report.get("command", command),
            "inputs": report.get("inputs", [str(p) for p in inputs]),
            "outputs": [out] if isinstance(out, str) else [str(p) for p in out],
            "method": report.get("method", method),
            "standardization": report.get("standardization", list(standardization)),
            "seconds": report.get("seconds", None if t0 is None else round(time.perf_counter() - t0, 3))}
    return {**head, **{k: v for k, v in report.items() if k not in head}}


def write_json_report(path: str | Path | None, report) -> None:
    """Write a machine-readable report (atomic, numpy-aware) when ``--json PATH`` was given."""
    if not path:
        return
    from nfrtool.core.fs import write_json

    write_json(Path(path), report)


def done(report: dict, json_path: str | None) -> None:
    """The end of a job command: the ``--json`` report (with :data:`REPORT_KEYS`), then its one-line summary."""
    write_json_report(json_path, report_of(report.get("command", ""), report))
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
