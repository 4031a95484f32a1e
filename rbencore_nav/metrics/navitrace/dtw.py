"""Unconstrained dynamic time warping with a Euclidean local cost, as the NaviTrace score defines it.

Definition (``docs/metrics.md``, "DTW"): ``D(0,0) = 0``, ``D(i,0) = D(0,j) = inf`` for ``i, j >= 1``,
``D(i,j) = ||a_i - b_j||_2 + min(D(i-1,j), D(i,j-1), D(i-1,j-1))`` and ``DTW = D(n,m)``. No window, no
normalisation by length or image size: the value is a plain sum of pixel distances along the warping path.

The implementation is a numpy row recurrence: one vectorised pass per row of ``a``, where the
horizontal predecessor is folded in with a running minimum,
``D(i,j) = cs_j + min_{k<=j} (tmp_k - cs_k)`` with ``tmp = c + min(prev[:-1], prev[1:])`` and ``cs = cumsum(c)``.
It agrees with the plain O(n*m) Python DP to floating-point round-off (~1e-12 on pixel-scale inputs).
"""

from __future__ import annotations

import numpy as np

__all__ = ["dtw_distance"]


def _as_points(x: object, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"dtw_distance: {name} must be a non-empty (n, d) array of points, got shape {arr.shape}")
    return arr


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Unnormalised DTW between two point sequences with a Euclidean local cost.

    Args:
        a: ``(n, d)`` points (NaviTrace: ``d = 2`` pixel coordinates ``(x, y)``).
        b: ``(m, d)`` points in the same frame and units as ``a``.

    Returns:
        ``D(n, m)`` in the units of the inputs (pixels for NaviTrace). NaN if any coordinate is NaN.

    Raises:
        ValueError: If either input is empty, not 2-D, or the point dimensions differ.
    """
    a = _as_points(a, "a")
    b = _as_points(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"dtw_distance: point dimensions differ ({a.shape[1]} vs {b.shape[1]})")
    diff = a[:, None, :] - b[None, :, :]
    cost = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))  # (n, m) local Euclidean costs
    m = b.shape[0]
    prev = np.full(m + 1, np.inf)
    prev[0] = 0.0  # row 0 = [0, inf, ..., inf]
    row = np.empty(m + 1)
    row[0] = np.inf  # every later row has inf at column 0
    for c in cost:
        tmp = c + np.minimum(prev[:-1], prev[1:])  # vertical and diagonal predecessors
        cs = np.cumsum(c)
        row[1:] = np.minimum.accumulate(tmp - cs) + cs  # fold in the horizontal predecessor
        prev, row = row, prev
        row[0] = np.inf
    return float(prev[m])
