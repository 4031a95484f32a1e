"""Plot of the K-scaling fit ``y = (a/K)^b + c``: every point, per-K mean with a 95 % interval, the fitted curve,
its bootstrap band, the asymptote c, and the fitted parameters with their intervals in the legend.

A fit flagged degenerate (:attr:`rbencore_nav.metrics.scaling.ScalingFit.degenerate`) says so in the title; a fit
that did not converge draws no curve.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rbencore_nav.metrics.scaling import PARAMS, ScalingFit
from rbencore_nav.viz import style

POINT_STYLE = {"color": "tab:blue", "s": 14, "alpha": 0.5, "zorder": 3}
MEAN_STYLE = {"color": "tab:blue", "marker": "o", "ls": "none", "capsize": 3, "zorder": 4}
CURVE_STYLE = {"color": "tab:red", "lw": 1.8}
BAND_STYLE = {"color": "tab:red", "alpha": style.SCALING_BAND_ALPHA, "lw": 0}
ASYMPTOTE_STYLE = {"color": "tab:red", "ls": ":", "lw": 1.2}


def _param_text(fit: ScalingFit) -> str:
    parts = []
    for p in PARAMS:
        v = getattr(fit, p)
        ci = fit.ci.get(p)
        parts.append(f"{p} = {v:.3g}" + (f" [{ci[0]:.3g}, {ci[1]:.3g}]" if ci is not None else ""))
    return ", ".join(parts)


def plot_scaling(fit: ScalingFit, k: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray,
                 ax: Any = None, *, y_label: str = "Collision rate (%)", n_curve: int = 200,
                 band: tuple[Sequence[float], Sequence[float], Sequence[float]] | None = None) -> tuple[Any, Any]:
    """Draw points, per-K means with 95 % t-intervals, the fitted curve on a log-K axis, band and asymptote.

    Args:
        fit: The fitted law (NaN parameters: no curve is drawn).
        k: (n,) K of each point (> 0).
        y: (n,) measured value of each point.
        ax: Matplotlib axes to draw into; a new Agg figure is created when None.
        y_label: Y-axis label.
        n_curve: Number of K values at which the curve is evaluated (log-spaced over the data range).
        band: ``(k_grid, low, high)`` of a stored bootstrap band; default: from ``fit.boot_params`` if any.

    Returns:
        ``(fig, ax)``.
    """
    from rbencore_nav.viz.study import error_bars, new_figure, t_interval

    if ax is None:
        ax = new_figure((5.6, 3.9)).add_subplot(1, 1, 1)
    fig = ax.figure
    k = np.asarray(k, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    grid = np.geomspace(k.min(), k.max(), n_curve)
    ax.scatter(k, y, label=f"measured (n = {k.size})", **POINT_STYLE)
    ks = np.unique(k)
    st = [t_interval(y[k == v]) for v in ks]
    if ks.size < k.size:
        ax.errorbar(ks, [s[0] for s in st], yerr=error_bars(st), label="per-K mean, 95 % CI over seeds", **MEAN_STYLE)
    # a flat fit (a = 0, b not identified) draws its constant; a = inf (the logarithmic limit) draws no curve
    fitted = bool(np.isfinite(fit.c) and np.isfinite(fit.a))
    if fitted:
        b = fit.predict_band(grid) if band is None else None
        if band is not None:
            ax.fill_between(band[0], band[1], band[2], label=f"{fit.ci_level:.0%} bootstrap band", **BAND_STYLE)
        elif b is not None:
            ax.fill_between(grid, b[0], b[1], label=f"{fit.ci_level:.0%} bootstrap band", **BAND_STYLE)
        ax.plot(grid, fit.predict(grid), label=f"fit {fit.formula()}\n{_param_text(fit)}", **CURVE_STYLE)
        ci_c = fit.ci.get("c")
        c_txt = f"asymptote c = {fit.c:.3g}" + (f" [{ci_c[0]:.3g}, {ci_c[1]:.3g}]" if ci_c else "")
        ax.axhline(fit.c, label=c_txt, **ASYMPTOTE_STYLE)
    ax.set_xscale("log", base=2)
    ax.set_xticks(list(ks), [f"{v:g}" for v in ks])
    ax.set_xlabel("posterior samples K")
    ax.set_ylabel(y_label)
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    if float(np.ptp(y)) == 0.0:
        ax.set_ylim(y[0] - max(1.0, abs(y[0]) * 0.1), y[0] + max(1.0, abs(y[0]) * 0.1))
    r2 = "n/a" if not np.isfinite(fit.r2) else f"{fit.r2:.3f}"
    title = f"K scaling: R² = {r2}, {fit.n_k} distinct K, {fit.n_points} points"
    if fit.degenerate:
        title += f"\nNOT TRUSTWORTHY: {', '.join(fit.degenerate)}"
    ax.set_title(title, fontsize=9, color="black" if not fit.degenerate else "#b71c1c")
    if not fit.ci:
        ax.plot([], [], " ", label=f"no CI: {fit.ci_method}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    ax.grid(True, which="both", alpha=0.3)
    return fig, ax


def plot_study_fit(study: Mapping[str, Any], ax: Any = None) -> tuple[Any, Any]:
    """:func:`plot_scaling` of a K study's stored fit (``ablation.json``: ``fit``, ``cells``)."""
    from rbencore_nav.viz.study import metric_label

    fit_d = study["fit"]
    metric = fit_d["metric"]
    cells = study["cells"]
    k = [float(c["k"]) for c in cells]
    y = [c["metrics"][metric] for c in cells]
    stored = fit_d.get("band")
    band = None if not stored else (stored["k"], stored["low"], stored["high"])
    return plot_scaling(ScalingFit.from_dict(fit_d), k, y, ax,
                        y_label=metric_label(metric, cells[0].get("units", {}).get(metric, "")), band=band)
