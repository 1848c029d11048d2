"""Progress bars and user-facing messages, honouring the CLI's --quiet/--verbose."""
from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")

#: 0 = quiet, 1 = normal, 2 = verbose. Set by the CLI.
VERBOSITY = 1


def progress_bar(it: Iterable[T], desc: str = "", total: int | None = None, disable: bool = False, **kw) -> Iterable[T]:
    """A tqdm bar on stderr, hidden when quiet or when ``disable``."""
    return tqdm(it, desc=desc, total=total, disable=disable or VERBOSITY == 0, file=sys.stderr,
                dynamic_ncols=True, leave=False, **kw)


def info(msg: str) -> None:
    """A one-line message on stderr unless quiet."""
    if VERBOSITY >= 1:
        print(msg, file=sys.stderr)


def debug(msg: str) -> None:
    if VERBOSITY >= 2:
        print(msg, file=sys.stderr)


def warn(msg: str) -> None:
    """A one-line warning on stderr (shown even with --quiet)."""
    print(f"warning: {msg}", file=sys.stderr)
