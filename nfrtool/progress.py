"""Compatibility alias: the home of this module is :mod:`nfrtool.core.progress`."""
import sys

from .core import progress as _home

sys.modules[__name__] = _home
