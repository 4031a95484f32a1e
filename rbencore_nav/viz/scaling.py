"""Plot of the K-scaling fit ``y = (a/K)^b + c``: every point, per-K mean with a 95 % interval, the fitted curve,
its bootstrap band, the asymptote c, and the fitted parameters with their intervals in the legend.

A fit flagged degenerate (:attr:`rbencore_nav.metrics.scaling.ScalingFit.degenerate`) says so in the title; a fit
that did not converge draws no curve. The per-K intervals are over seeds
(:func:`rbencore_nav.viz.intervals.seed_interval`: inside the data's range); a bootstrap band that leaves the
metric's range (``y_range``, e.g. below 0 % collision) is drawn only inside it and the legend says so.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rbencore_nav.metrics.scaling import PARAMS, ScalingFit
from rbencore_nav.viz import style
from rbencore_nav.viz.intervals import error_bars, interval_note, seed_interval

POINT_STYLE = {"color": style.OKABE_ITO["blue"], "s": 14, "alpha": 0.55, "zorder": 3, "linewidths": 0}
MEAN_STYLE = {"color": style.OKABE_ITO["blue"], "marker": "o", "ls": "none", "capsize": 3, "zorder": 4}
CURVE_STYLE = {"color": style.OKABE_ITO["vermillion"], "lw": 1.8}
BAND_STYLE = {"color": style.OKABE_ITO["vermillion"], "alpha": style.SCALING_BAND_ALPHA, "lw": 0}
ASYMPTOTE_STYLE = {"color": style.OKABE_ITO["vermillion"], "ls": ":", "lw": 1.2}


def _param_text(fit: ScalingFit) -> str:
    parts = []
    for p in PARAMS:
        v = getattr(fit, p)
        ci = fit.ci.get(p)
        parts.append(f"{p} = {v:.3g}" + (f" [{ci[0]:.3g}, {ci[1]:.3g}]" if ci is not None else ""))
    return ", ".join(parts)


@style.styled
def plot_scaling(fit: ScalingFit, k: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray,
                 ax: Any = None, *, y_label: str = "collision rate (%)", n_curve: int = 200,
                 band: tuple[Sequence[float], Sequence[float], Sequence[float]] | None = None,
                 y_range: tuple[float, float] | None = None) -> tuple[Any, Any]:
    """Draw points, per-K means with their intervals over seeds, the fitted curve on a log-K axis, band and
    asymptote; the legend sits below the axes.

    Args:
        fit: The fitted law (NaN parameters: no curve is drawn).
        k: (n,) K of each point (> 0).
        y: (n,) measured value of each point.
        ax: Matplotlib axes to draw into; a new Agg figure is created when None.
        y_label: Y-axis label (name the quantity and its unit).
        n_curve: Number of K values at which the curve is evaluated (log-spaced over the data range).
        band: ``(k_grid, low, high)`` of a stored bootstrap band; default: from ``fit.boot_params`` if any.
        y_range: The range the metric lies in (e.g. ``(0, 100)`` for a percentage); the band is drawn inside it
            (the legend says when it was cut) and the axis does not extend past it. None: unbounded.

    Returns:
        ``(fig, ax)``.
    """
    if ax is None:
        ax = style.new_figure((5.0, 4.4)).add_subplot(1, 1, 1)
    fig = ax.figure
    lo_y, hi_y = y_range if y_range is not None else (-np.inf, np.inf)
    k = np.asarray(k, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    grid = np.geomspace(k.min(), k.max(), n_curve)
    ax.scatter(k, y, label=f"measured (n = {k.size})", **POINT_STYLE)
    ks = np.unique(k)
    st = [seed_interval(y[k == v]) for v in ks]
    if ks.size < k.size:
        ax.errorbar(ks, [s.mean for s in st], yerr=error_bars(st), label=f"per-K {interval_note(st)}", **MEAN_STYLE)
    # a flat fit (a = 0, b not identified) draws its constant; a = inf (the logarithmic limit) draws no curve
    fitted = bool(np.isfinite(fit.c) and np.isfinite(fit.a))
    if fitted:
        if band is None:
            b = fit.predict_band(grid)
            band = None if b is None else (grid, b[0], b[1])
        if band is not None:
            bk, blo, bhi = (np.asarray(v, dtype=np.float64) for v in band)
            cut = bool((blo < lo_y).any() or (bhi > hi_y).any())
            note = f" (cut at the metric's range [{lo_y:g}, {hi_y:g}])" if cut else ""
            ax.fill_between(bk, np.maximum(blo, lo_y), np.minimum(bhi, hi_y),
                            label=f"{fit.ci_level:.0%} bootstrap band{note}", **BAND_STYLE)
        ax.plot(grid, fit.predict(grid), label=f"fit {fit.formula()}\n{_param_text(fit)}", **CURVE_STYLE)
        ci_c = fit.ci.get("c")
        c_txt = f"asymptote c = {fit.c:.3g}" + (f" [{ci_c[0]:.3g}, {ci_c[1]:.3g}]" if ci_c else "")
        ax.axhline(fit.c, label=c_txt, **ASYMPTOTE_STYLE)
    ax.set_xscale("log", base=2)
    ax.set_xticks(list(ks), [f"{v:g}" for v in ks])
    ax.minorticks_off()
    ax.set_xlabel("posterior samples K")
    ax.set_ylabel(y_label)
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    if float(np.ptp(y)) == 0.0:
        ax.set_ylim(y[0] - max(1.0, abs(y[0]) * 0.1), y[0] + max(1.0, abs(y[0]) * 0.1))
    bottom, top = ax.get_ylim()
    ax.set_ylim(max(bottom, lo_y), min(top, hi_y))
    r2 = "n/a" if not np.isfinite(fit.r2) else f"{fit.r2:.3f}"
    quantity = y_label.split(" (")[0]
    title = f"K scaling of {quantity}: R² = {r2}, {fit.n_k} distinct K, {fit.n_points} points"
    if fit.degenerate:
        title += f"\nNOT TRUSTWORTHY: {', '.join(fit.degenerate)}"
    ax.set_title(title, color="black" if not fit.degenerate else "#b71c1c")
    if not fit.ci:
        ax.plot([], [], " ", label=f"no CI: {fit.ci_method}")
    style.legend_outside(ax, where="below", ncol=1)
    return fig, ax


def plot_study_fit(study: Mapping[str, Any], ax: Any = None) -> tuple[Any, Any]:
    """:func:`plot_scaling` of a K study's stored fit (``ablation.json``: ``fit``, ``cells``), inside the metric's
    range (its unit's)."""
    from rbencore_nav.viz.study import metric_label, metric_range

    fit_d = study["fit"]
    metric = fit_d["metric"]
    cells = study["cells"]
    k = [float(c["k"]) for c in cells]
    y = [c["metrics"][metric] for c in cells]
    stored = fit_d.get("band")
    band = None if not stored else (stored["k"], stored["low"], stored["high"])
    unit = cells[0].get("units", {}).get(metric, "")
    return plot_scaling(ScalingFit.from_dict(fit_d), k, y, ax, y_label=metric_label(metric, unit), band=band,
                        y_range=metric_range(unit))
