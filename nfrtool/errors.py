"""Compatibility alias: the home of this module is :mod:`nfrtool.core.errors`."""
import sys

from .core import errors as _home

sys.modules[__name__] = _home
