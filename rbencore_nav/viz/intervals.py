"""Intervals drawn in the figures, each inside the range of the quantity it is for.

* Rates (a fraction of rows: a primitive's frequency, a parse-failure rate) get the 95 % **Wilson** score
  interval (:func:`wilson_interval`), which lies in [0, 1] by construction.
* Means over seeds get a 95 % percentile **bootstrap** interval of the mean with three or more seeds; with two
  seeds the figure shows the **range** of the two values and says "n = 2 seeds"; with one seed no interval
  (:func:`seed_interval`). Both lie inside the range of the values, so inside the metric's range: nothing is
  clipped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Z95 = 1.959963984540054
BOOT_RESAMPLES = 2000
BOOT_SEED = 0

__all__ = ["Interval", "error_bars", "interval_note", "seed_interval", "wilson_interval"]


def wilson_interval(p: np.ndarray | float, n: int, z: float = Z95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion ``p`` observed over ``n`` trials.

    The bounds lie in [0, 1] analytically; floating-point rounding at ``p = 0`` or ``1`` (about 1e-17) is
    removed so that no bound leaves the range.

    Args:
        p: Proportion(s) in [0, 1].
        n: Number of trials (> 0; NaN bounds otherwise).
        z: Normal quantile (1.96 for 95 %).

    Returns:
        ``(low, high)`` arrays of the same shape as ``p``.
    """
    p = np.asarray(p, dtype=np.float64)
    if n <= 0:
        return np.full_like(p, np.nan), np.full_like(p, np.nan)
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(np.maximum(p * (1 - p), 0.0) / n + z * z / (4 * n * n)) / denom
    return np.minimum(np.maximum(centre - half, 0.0), p), np.maximum(np.minimum(centre + half, 1.0), p)


@dataclass(frozen=True)
class Interval:
    """A mean with its interval.

    Attributes:
        mean: Mean of the values (NaN when there are none).
        low: Lower bound (``<= mean``).
        high: Upper bound (``>= mean``).
        method: ``bootstrap`` (>= 3 values), ``range`` (2 values: their min and max), ``none`` (0 or 1 value).
        n: Number of values.
    """

    mean: float
    low: float
    high: float
    method: str
    n: int


def seed_interval(values: Sequence[float], *, level: float = 0.95, n_boot: int = BOOT_RESAMPLES,
                  seed: int = BOOT_SEED) -> Interval:
    """Interval of the mean of per-seed values, inside the values' range (see the module docstring).

    Args:
        values: (n,) finite values, one per seed.
        level: Confidence level of the bootstrap interval.
        n_boot: Bootstrap resamples.
        seed: Seed of the resampling (the same values give the same interval).

    Returns:
        The :class:`Interval`.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return Interval(float("nan"), float("nan"), float("nan"), "none", 0)
    m = float(v.mean())
    if v.size == 1:
        return Interval(m, m, m, "none", 1)
    if v.size == 2:
        return Interval(m, float(v.min()), float(v.max()), "range", 2)
    idx = np.random.default_rng(seed).integers(0, v.size, size=(n_boot, v.size))
    lo, hi = np.quantile(v[idx].mean(axis=1), [(1 - level) / 2, (1 + level) / 2])
    return Interval(m, min(float(lo), m), max(float(hi), m), "bootstrap", int(v.size))


def interval_note(intervals: Sequence[Interval]) -> str:
    """Legend text for intervals over seeds, e.g. ``95 % bootstrap CI, n = 3 seeds`` or ``range, n = 2 seeds``."""
    ns = sorted({iv.n for iv in intervals if iv.n > 0})
    if not ns:
        return "no values"
    n = f"n = {ns[0]}" if len(ns) == 1 else f"n = {ns[0]}-{ns[-1]}"
    unit = "seed" if ns[-1] == 1 else "seeds"
    methods = {iv.method for iv in intervals if iv.n > 0}
    if methods == {"none"}:
        return f"{n} {unit}, no interval"
    if "bootstrap" in methods:
        return f"mean, 95 % bootstrap CI, {n} {unit}"
    return f"mean and range, {n} {unit}"


def error_bars(intervals: Sequence[Interval]) -> np.ndarray:
    """``(2, n)`` error-bar lengths (below, above the mean) of ``intervals``; NaN where undefined."""
    return np.array([[iv.mean - iv.low for iv in intervals], [iv.high - iv.mean for iv in intervals]], dtype=float)
