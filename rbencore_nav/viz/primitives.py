"""Bar chart of primitive frequencies: warm start, posterior candidates, refined set, the trained policy's answers.

Each bar carries a 95 % Wilson interval for its binomial proportion (count over the rows that bar is computed on:
warm-start traces, candidates, refined demonstrations or generated answers), so a reader sees at a glance which
differences are larger than sampling noise. The title names d, K and the numbers of rows.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rbencore_nav.viz.style import PRIMITIVE_BAR_COLORS

Z95 = 1.959963984540054


def wilson_interval(p: np.ndarray | float, n: int, z: float = Z95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion ``p`` observed over ``n`` trials.

    Args:
        p: Proportion(s) in [0, 1].
        n: Number of trials (> 0).
        z: Normal quantile (1.96 for 95 %).

    Returns:
        ``(low, high)`` arrays of the same shape as ``p``.
    """
    p = np.asarray(p, dtype=np.float64)
    if n <= 0:
        return np.full_like(p, np.nan), np.full_like(p, np.nan)
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return centre - half, centre + half


@dataclass(frozen=True)
class FrequencySeries:
    """One group of bars: a frequency per primitive over ``n`` rows.

    Attributes:
        label: Legend label (e.g. ``"posterior candidates"``).
        freq: ``{primitive: frequency in [0, 1]}``.
        n: Rows the frequencies are computed over (for the confidence interval).
    """

    label: str
    freq: Mapping[str, float]
    n: int


def plot_primitive_frequencies(names: Sequence[str], series: Sequence[FrequencySeries], *, title: str,
                               reference: float | None = None, reference_label: str = "1 - d", ax: Any = None
                               ) -> tuple[Any, Any]:
    """Grouped bars (one group per primitive, one bar per series) with 95 % Wilson intervals.

    Args:
        names: Primitive names, in plotting order.
        series: The bar groups (see :class:`FrequencySeries`); a missing primitive counts as frequency 0.
        title: Figure title (name d, K and the row counts in it).
        reference: Optional horizontal reference line (e.g. the warm-start rate 1 - d).
        reference_label: Legend label of the reference line.
        ax: Axes to draw into (a new figure when None).

    Returns:
        ``(fig, ax)``.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(max(6.5, 1.25 * len(names)), 3.9), dpi=120)
    else:
        fig = ax.figure
    x = np.arange(len(names))
    width = 0.8 / max(len(series), 1)
    for i, s in enumerate(series):
        f = np.array([float(s.freq.get(n, 0.0)) for n in names])
        lo, hi = wilson_interval(f, s.n)
        err = np.clip(np.vstack([f - lo, hi - f]), 0.0, None)  # rounding at p = 0 or 1
        ax.bar(x + (i - (len(series) - 1) / 2) * width, f, width, yerr=err, capsize=2,
               color=PRIMITIVE_BAR_COLORS[i % len(PRIMITIVE_BAR_COLORS)], label=f"{s.label} (n={s.n})",
               error_kw={"lw": 0.8})
    if reference is not None:
        ax.axhline(reference, color="k", ls="--", lw=1, label=reference_label)
    ax.set_xticks(x, list(names), rotation=20, ha="right")
    ax.set_ylim(0, 1)
    ax.set_ylabel("fraction containing the primitive")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    fig.tight_layout()
    return fig, ax
