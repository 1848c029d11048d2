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


class Steps:
    """A bar over the named steps of one long job (e.g. standardizing a large scan), on stderr like
    :func:`progress_bar`: ``steps = Steps("standardize", ["read", "repair", ...])``, then
    ``steps.next("repair")`` as each step starts and ``steps.close()`` at the end (or ``with Steps(...)``).
    The bar shows the step in progress; ``seconds`` keeps each step's wall time and ``peak_mb`` the
    process's peak memory at its end (both shown with --verbose).
    A step not in the list still counts (the bar grows); hidden when quiet or ``disable``."""

    def __init__(self, desc: str, names: list[str], disable: bool = False):
        import time

        self._clock = time.perf_counter
        self.desc, self.names = desc, list(names)
        self.seconds: dict[str, float] = {}
        self.peak_mb: dict[str, float] = {}  #: this process's peak RSS (MB) so far, at each step's end
        self._cur: str | None = None
        self._t = self._clock()
        self._bar = tqdm(total=len(self.names), desc=desc, disable=disable or VERBOSITY == 0, file=sys.stderr,
                         dynamic_ncols=True, leave=False, bar_format="{desc} |{bar}| {n}/{total} steps [{elapsed}]")

    def total_changed(self) -> None:
        """``names`` was extended: the bar's total follows."""
        self._bar.total = len(self.names)
        self._bar.refresh()

    def next(self, name: str) -> None:
        """Step ``name`` starts (the previous one is done)."""
        self._done()
        if name not in self.names:
            self.names.append(name)
            self._bar.total = len(self.names)
        self._cur = name
        self._bar.set_description_str(f"{self.desc}: {name}", refresh=True)

    def _done(self) -> None:
        now = self._clock()
        if self._cur is not None:
            self.seconds[self._cur] = round(self.seconds.get(self._cur, 0.0) + now - self._t, 3)
            self.peak_mb[self._cur] = _peak_rss_mb()
            self._bar.update(1)
        self._cur, self._t = None, now

    def close(self) -> None:
        self._done()
        self._bar.close()
        if self.seconds:
            debug(f"{self.desc}: " + ", ".join(f"{k} {v:.1f} s (peak {self.peak_mb.get(k, 0):.0f} MB)"
                                               for k, v in self.seconds.items()))

    def __enter__(self) -> Steps:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _peak_rss_mb() -> float:
    """This process's peak resident memory so far, MB (0 where the platform does not say)."""
    try:
        import resource
    except ImportError:  # Windows
        return 0.0
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / (1024 * 1024) if sys.platform == "darwin" else kb / 1024  # bytes on macOS, KiB on Linux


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
