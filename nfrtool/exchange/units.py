"""Units of a mesh: names to centimetres, guessing from the size, face-size sanity check."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MeshError, NfrError, UsageError
from nfrtool.core.fs import atomic_path, remove_stale_temps  # noqa: F401  (public re-export)

# --------------------------------------------------------------------------- units

UNIT_TO_CM = {"mm": 0.1, "cm": 1.0, "m": 100.0}


def guess_units(vertices: np.ndarray) -> str:
    """Guess the unit of a face/head mesh from its bounding box: 'mm', 'cm' or 'm'.

    The unit that makes the largest extent closest to 25 cm (a face with some head) wins.
    """
    v = np.asarray(vertices, dtype=np.float64)
    extent = float(np.max(v.max(axis=0) - v.min(axis=0)))
    if not math.isfinite(extent) or extent <= 0:
        raise NfrError("cannot guess units of a mesh with zero extent")
    return min(UNIT_TO_CM, key=lambda u: abs(math.log(extent * UNIT_TO_CM[u] / 25.0)))


#: plausible extent (cm) of a face/head mesh after unit conversion
FACE_EXTENT_CM = (5.0, 100.0)


def check_face_size(vertices_cm: np.ndarray, units: str, path: str | Path | None = None) -> float:
    """Largest extent (cm) of a mesh converted with ``units``; :class:`MeshError` when no face is that size."""
    v = np.asarray(vertices_cm, dtype=np.float64)
    extent = float(np.max(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    lo, hi = FACE_EXTENT_CM
    if not (lo <= extent <= hi):
        raise MeshError(f"{extent:.4g} cm across when read in {units}: wrong units? (a face is 15-35 cm; "
                        f"use units mm|cm|m)", path)
    return extent


def units_scale(units: str, vertices: np.ndarray) -> tuple[float, str]:
    """(factor that converts to centimetres, unit name) for ``--units mm|cm|m|auto``."""
    units = units.lower()
    if units == "auto":
        units = guess_units(vertices)
    if units not in UNIT_TO_CM:
        raise UsageError(f"unknown unit {units!r} (use mm, cm, m or auto)")
    return UNIT_TO_CM[units], units
