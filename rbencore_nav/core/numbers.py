"""Strict numbers at the loading boundary: real numbers only (no strings, no booleans), with sane bounds.

:func:`real_array` turns nested lists / numpy arrays into float64 without the silent coercions of
``np.asarray(value, dtype=float)`` (``"1.23"`` -> 1.23, ``True`` -> 1.0). Non-finite values are kept, so the
loaders can count such rows as invalid; :func:`out_of_range` checks the magnitude bounds below.

Bounds (a value beyond them makes the row invalid, counted with a reason, never scored):

* :data:`PLANNING_LIMIT_M` = 1e4 m for planning waypoints and GT trajectories: the occupancy grid spans
  ±50 m and a 3 s horizon covers < 150 m at any road speed, so 10 km is absurd, while the float32
  accumulation of the reference L2 stays exact far beyond it (1e308 used to overflow it into ``n/a``).
* :data:`NAVITRACE_LIMIT` = 1e6 for NaviTrace normalised coordinates (x = col / W, y = row / H). Off-image
  points are legitimate and scored, unclipped, as in the reference (a model answering in pixels gives
  values of a few thousand, which must keep its very low score, not be dropped as invalid); 1e6 image
  sizes keeps every pixel value exactly representable after ``to_pixels``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

PLANNING_LIMIT_M = 1e4
NAVITRACE_LIMIT = 1e6


def _leaf(value: Any, allow_bool: bool) -> float:
    if isinstance(value, (bool, np.bool_)):
        if allow_bool:
            return float(value)
        raise ValueError(f"boolean {value!r} where a number is expected")
    if isinstance(value, (int, float, np.integer, np.floating)):
        try:
            return float(value)
        except OverflowError:  # an integer literal beyond the float range: as absurd as 1e400 (= inf)
            return math.inf if value > 0 else -math.inf
    if isinstance(value, str):
        raise ValueError(f"string {value!r} where a number is expected")
    if value is None:
        raise ValueError("null where a number is expected")
    raise ValueError(f"{type(value).__name__} where a number is expected")


def _flatten(value: Any, allow_bool: bool) -> Any:
    if isinstance(value, (list, tuple)):
        return [_flatten(v, allow_bool) for v in value]
    if isinstance(value, np.ndarray):
        return _from_ndarray(value, allow_bool).tolist()
    return _leaf(value, allow_bool)


def _from_ndarray(arr: np.ndarray, allow_bool: bool) -> np.ndarray:
    kind = arr.dtype.kind
    if kind in "iuf":
        return arr.astype(np.float64)
    if kind == "b" and allow_bool:
        return arr.astype(np.float64)
    if kind == "O":
        return np.asarray(_flatten(arr.tolist(), allow_bool), dtype=np.float64)
    raise ValueError(f"array of dtype {arr.dtype} where numbers are expected")


def real_array(value: Any, *, allow_bool: bool = False) -> np.ndarray:
    """A float64 array of a number / nested list / numpy array of real numbers.

    Args:
        value: The value read from a file (JSON lists, pickled numpy arrays, ...).
        allow_bool: Accept booleans as 0/1 (masks only).

    Returns:
        The float64 array (non-finite values kept; see :func:`out_of_range`).

    Raises:
        ValueError: A string, boolean, null or other non-number anywhere, or ragged nesting.
    """
    if isinstance(value, np.ndarray):
        return _from_ndarray(value, allow_bool)
    if hasattr(value, "__array__") and not isinstance(value, (list, tuple)):  # e.g. a torch tensor in a pickle
        return _from_ndarray(np.asarray(value), allow_bool)
    flat = _flatten(value, allow_bool)
    try:
        return np.asarray(flat, dtype=np.float64)
    except ValueError:
        raise ValueError("ragged nested lists (rows of different lengths)") from None


def out_of_range(arr: np.ndarray, limit: float) -> bool:
    """True when a finite value of ``arr`` exceeds ``limit`` in magnitude."""
    return bool(arr.size) and bool((np.abs(arr[np.isfinite(arr)]) > limit).any())
