"""The ``nfrtool`` command line: a thin layer over the library functions.

Errors in the data (:class:`~nfrtool.errors.NfrError`) print one line ``error: <file>: <problem>``
and exit 1; usage errors exit 2; ``--verbose`` shows the traceback (see :mod:`nfrtool.cli.base`).

One module per command family (imports stay light: torch, pymeshlab and pyrender load inside the
commands): :mod:`~nfrtool.cli.meshes` (demo, transfer, render, check, aus),
:mod:`~nfrtool.cli.standardize` (standardize, augment), :mod:`~nfrtool.cli.jobs` (retarget, encode,
rig, animate, blendshapes), :mod:`~nfrtool.cli.exchange` (view; the rig-file output options), :mod:`~nfrtool.cli.live` (live),
:mod:`~nfrtool.cli.train` (train, eval, info), :mod:`~nfrtool.cli.ict` (``ict``), :mod:`~nfrtool.cli.data`
(``data``). Shared options live in :mod:`~nfrtool.cli.options`. To add a command: write it in its
family's module with ``@command(...)`` from :mod:`.base`, take its options from :mod:`.options`
(input files as ``InputPath``, outputs as ``OutputPath``), and add it to ``_register_commands`` below
(the order there is the order of ``nfrtool --help``).
"""
from __future__ import annotations

import click

from nfrtool import __version__
from nfrtool.cli.base import NfrCommand, NfrGroup, write_json_report  # noqa: F401  (public)
from nfrtool.core import progress


@click.group(cls=NfrGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110,
                                             "terminal_width": 110})
@click.version_option(__version__, "--version", prog_name="nfrtool")
@click.option("-v", "--verbose", is_flag=True, help="More messages; tracebacks on errors.")
@click.option("-q", "--quiet", is_flag=True, help="Only errors; no progress bars.")
def cli(verbose: bool, quiet: bool) -> None:
    """Neural Face Rigging: rig and retarget face meshes of any triangulation.

    Run `nfrtool COMMAND --help` for the options of each command.
    """
    progress.VERBOSITY = 0 if quiet else (2 if verbose else 1)


def _register_commands() -> None:
    from nfrtool.cli.data import data_group
    from nfrtool.cli.exchange import view_cmd
    from nfrtool.cli.ict import ict_group
    from nfrtool.cli.jobs import animate_cmd, blendshapes_cmd, encode_cmd, retarget_cmd, rig_cmd
    from nfrtool.cli.live import live_cmd
    from nfrtool.cli.meshes import aus_cmd, check_cmd, demo_cmd, render_cmd, transfer_cmd
    from nfrtool.cli.standardize import augment_cmd, standardize_cmd
    from nfrtool.cli.train import eval_cmd, info_cmd, train_cmd

    for c in (demo_cmd, transfer_cmd, render_cmd, check_cmd, aus_cmd, standardize_cmd, augment_cmd, retarget_cmd,
              encode_cmd, rig_cmd, animate_cmd, blendshapes_cmd, train_cmd, eval_cmd, info_cmd, ict_group,
              data_group, view_cmd, live_cmd):
        cli.add_command(c)


_register_commands()


def main() -> None:
    """Console-script entry point (``nfrtool``, ``python -m nfrtool.cli``, ``torchrun -m nfrtool.cli``)."""
    cli(prog_name="nfrtool")


__all__ = ["cli", "main", "NfrGroup", "NfrCommand", "write_json_report"]
