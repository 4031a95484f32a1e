"""Bar chart of primitive frequencies: warm start, posterior candidates, refined set, the trained policy's answers.

Each bar carries a 95 % Wilson interval for its binomial proportion (count over the rows that bar is computed on:
warm-start traces, candidates, refined demonstrations or generated answers; :func:`rbencore_nav.viz.intervals.
wilson_interval`), so a reader sees at a glance which differences are larger than sampling noise. The y axis ends
above 1.0 (``style.FREQ_YMAX``) so a bar at 1.0 keeps its cap, the legend sits below the axes (off the bars) and
names each series' row count.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rbencore_nav.viz import style
from rbencore_nav.viz.intervals import wilson_interval

__all__ = ["FrequencySeries", "plot_primitive_frequencies"]

FREQ_YLABEL = "fraction of rows with the primitive"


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


def frequency_axis(ax: Any) -> None:
    """A frequency y axis: 0 to ``style.FREQ_YMAX`` with ticks at 0, 0.25, ..., 1 and the shared label."""
    ax.set_ylim(0.0, style.FREQ_YMAX)
    ax.set_yticks([0.0, 0.25, 0.5, 0.75, 1.0])
    ax.set_ylabel(FREQ_YLABEL)


@style.styled
def plot_primitive_frequencies(names: Sequence[str], series: Sequence[FrequencySeries], *, title: str,
                               reference: float | None = None, reference_label: str = "1 - d", ax: Any = None,
                               legend: bool = True) -> tuple[Any, Any]:
    """Grouped bars (one group per primitive, one bar per series) with 95 % Wilson intervals.

    Args:
        names: Primitive names, in plotting order.
        series: The bar groups (see :class:`FrequencySeries`); a missing primitive counts as frequency 0.
        title: Figure title (name the quantity and d, K; the row counts are in the legend).
        reference: Optional horizontal reference line (e.g. the warm-start rate 1 - d).
        reference_label: Legend label of the reference line.
        ax: Axes to draw into (a new pyplot-free figure when None).
        legend: Draw the legend below the axes (a caller drawing several panels may draw one figure legend).

    Returns:
        ``(fig, ax)``.
    """
    if ax is None:
        fig = style.new_figure((max(5.5, 0.95 * len(names) + 1.5), 3.6))
        ax = fig.add_subplot(1, 1, 1)
    fig = ax.figure
    x = np.arange(len(names))
    width = 0.8 / max(len(series), 1)
    for i, s in enumerate(series):
        f = np.array([float(s.freq.get(n, 0.0)) for n in names])
        lo, hi = wilson_interval(f, s.n)
        ax.bar(x + (i - (len(series) - 1) / 2) * width, f, width, yerr=np.vstack([f - lo, hi - f]), capsize=2,
               color=style.PRIMITIVE_BAR_COLORS[i % len(style.PRIMITIVE_BAR_COLORS)], edgecolor="white", lw=0.4,
               label=f"{s.label} (n = {s.n})", error_kw={"lw": 0.8}, zorder=2)
    if reference is not None:
        ax.axhline(reference, color="k", ls="--", lw=1, label=reference_label, zorder=3)
    ax.set_xticks(x, list(names), rotation=20, ha="right")
    ax.set_xlabel("reasoning primitive")
    ax.grid(False, axis="x")
    frequency_axis(ax)
    ax.set_title(title)
    if legend:
        style.legend_outside(ax, where="right")
    return fig, ax
