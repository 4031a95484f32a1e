"""Figures of an ablation study, drawn from the plain ``ablation.json`` dict (no recipe imports).

* :func:`plot_metric_vs_value`: a metric vs the swept value (K on a log axis), every seed as a dot, the mean with
  a 95 % t-interval over seeds, and each baseline method as a labelled horizontal line (paper Figs. 9-12).
* :func:`plot_frequency_vs_value`: refined primitive frequency vs the swept value with 95 % intervals (t over
  seeds; Wilson over the refined demonstrations with one seed), and the realised warm-start keep rate dotted.
* :func:`plot_refined_distributions`: refined primitive distributions of one or several runs side by side, bars
  with 95 % Wilson intervals, d, K and n in each title (paper Fig. 4 compares embodiments).
* :func:`write_study_figures`: all of them (and the K-scaling fit of :mod:`rbencore_nav.viz.scaling`) as PNGs.

Every plot function takes an optional ``ax`` and returns ``(fig, ax)``; figures are pyplot-free (Agg canvas).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.viz import style
from rbencore_nav.viz.primitives import wilson_interval

__all__ = ["RefinedRun", "error_bars", "metric_label", "new_figure", "plot_frequency_vs_value", "plot_metric_vs_value",
           "plot_refined_distributions", "save_figure", "t_interval", "write_study_figures"]


def new_figure(size_in: tuple[float, float]) -> Any:
    """A pyplot-free matplotlib figure on an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, dpi=style.STUDY_DPI)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as PNG (folders created) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def metric_label(metric: str, unit: str = "") -> str:
    """Axis label of a study metric: ``uniad.collision.avg`` + ``percent`` -> ``UniAD collision, avg (%)``."""
    parts = metric.split(".")
    if len(parts) == 3:
        preset, qty, horizon = parts
        qty = style.QUANTITY_NAMES.get(qty, qty.replace("_", " "))
        text = f"{style.PRESET_NAMES.get(preset, preset)} {qty}, {horizon}"
    else:
        text = metric.replace("_", " ")
    u = style.UNIT_NAMES.get(unit, unit)
    return f"{text} ({u})" if u else text


def t_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)``: Student-t interval of the mean (``low = high = mean`` for a single value).

    Args:
        values: (n,) finite values (e.g. one per seed).
        level: Confidence level.
    """
    from scipy.stats import t

    v = np.asarray(values, dtype=np.float64)
    m = float(v.mean())
    if v.size < 2:
        return m, m, m
    half = float(t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return m, m - half, m + half


def error_bars(stats: Sequence[tuple[float, float, float]]) -> np.ndarray:
    """``(2, n)`` non-negative error-bar lengths from ``(mean, low, high)`` triples."""
    return np.clip(np.array([[s[0] - s[1] for s in stats], [s[2] - s[0] for s in stats]], dtype=float), 0.0, None)


def _by_value(cells: Sequence[Mapping[str, Any]], get: Any) -> tuple[list[Any], list[list[float]]]:
    xs = sorted({c["value"] for c in cells})
    ys = [[float(get(c)) for c in cells if c["value"] == x and get(c) is not None] for x in xs]
    return xs, ys


def _x_axis(ax: Any, param: str, xs: Sequence[Any]) -> None:
    if param == "refine.k" and min(xs) > 0:
        ax.set_xscale("log", base=2)
        ax.set_xticks(list(xs), [f"{x:g}" for x in xs])
    ax.set_xlabel({"refine.k": "posterior samples K", "warmstart.d": "reasoning dropout d"}.get(param, param))
    ax.grid(True, alpha=0.3)


def _axes(ax: Any, size: tuple[float, float] = style.STUDY_PANEL_IN) -> tuple[Any, Any]:
    if ax is None:
        fig = new_figure(size)
        return fig, fig.add_subplot(1, 1, 1)
    return ax.figure, ax


def plot_metric_vs_value(study: Mapping[str, Any], metric: str, *, ax: Any = None,
                         baselines: bool = True) -> tuple[Any, Any]:
    """One metric vs the swept value: seeds as dots, mean with a 95 % t-interval, baselines as horizontal lines.

    Args:
        study: ``ablation.json`` content (``param``, ``cells``, ``baselines``).
        metric: A key of the cells' ``metrics`` (e.g. ``uniad.l2.avg``).
        ax: Axes to draw into (new figure when None).
        baselines: Draw the baseline methods that have this metric.

    Returns:
        ``(fig, ax)``.
    """
    fig, ax = _axes(ax)
    cells = study["cells"]
    if not cells or metric not in cells[0]["metrics"]:
        raise KeyError(f"metric {metric!r} not in the study; valid: {sorted(cells[0]['metrics']) if cells else []}")
    xs, ys = _by_value(cells, lambda c: c["metrics"].get(metric))
    n_seeds = max((len(y) for y in ys), default=0)
    colors = style.method_colors(["R&B-EnCoRe", *study.get("baselines", {})])
    for x, y in zip(xs, ys, strict=True):
        ax.scatter([x] * len(y), y, color=colors["R&B-EnCoRe"], **style.SEED_POINT_STYLE)
    stats = [t_interval(y) if y else (np.nan, np.nan, np.nan) for y in ys]
    mean = np.array([s[0] for s in stats])
    err = error_bars(stats)
    spread = f"mean, 95 % CI over {n_seeds} seeds" if n_seeds > 1 else "1 seed (no spread)"
    ax.errorbar(xs, mean, yerr=err, color=colors["R&B-EnCoRe"], marker="o", capsize=3,
                label=f"R&B-EnCoRe ({spread})", zorder=3)
    if baselines:
        for label, rec in study.get("baselines", {}).items():
            v = rec["metrics"].get(metric)
            if v is not None:
                ax.axhline(v, color=colors[label], ls="--", lw=1.2, label=f"{label} (baseline)")
    unit = cells[0].get("units", {}).get(metric, "")
    ax.set_ylabel(metric_label(metric, unit))
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    _x_axis(ax, study["param"], xs)
    ax.set_title(f"{metric_label(metric)} vs {study['param']}", fontsize=9)
    ax.legend(fontsize=6.5)
    return fig, ax


def headline_metrics(study: Mapping[str, Any]) -> list[str]:
    """The study's ``headline_metrics`` (else its ``<preset>.<quantity>.avg`` metrics), presets in order."""
    if study.get("headline_metrics"):
        return list(study["headline_metrics"])
    keys = list(study["cells"][0]["metrics"]) if study.get("cells") else []
    return [k for p in study.get("presets", []) for k in keys if k.startswith(f"{p}.") and k.endswith(".avg")]


def plot_metrics_grid(study: Mapping[str, Any]) -> tuple[Any, np.ndarray]:
    """:func:`plot_metric_vs_value` for every headline metric: one row per preset, one column per quantity."""
    metrics = headline_metrics(study)
    presets = list(dict.fromkeys(m.split(".")[0] for m in metrics))
    ncols = max(1, math.ceil(len(metrics) / max(len(presets), 1)))
    w, h = style.STUDY_PANEL_IN
    fig = new_figure((w * ncols, h * len(presets)))
    axes = np.array(fig.subplots(len(presets), ncols, squeeze=False), dtype=object)
    for ax, metric in zip(axes.flat, metrics, strict=False):
        plot_metric_vs_value(study, metric, ax=ax)
    for ax in axes.flat[len(metrics):]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    for ax in axes.flat:
        if ax.get_legend() is not None:
            ax.get_legend().remove()
    fig.tight_layout(rect=(0, 0.1 / max(len(presets), 1) + 0.02, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=min(3, len(labels)), fontsize=7)
    return fig, axes


def _freq_interval(values: Sequence[float], n: int) -> tuple[float, float, float]:
    """``(mean, low, high)`` of a frequency: t over seeds (clipped to [0, 1]), or Wilson over ``n`` rows."""
    if len(values) > 1:
        m, lo, hi = t_interval(values)
        return m, max(lo, 0.0), min(hi, 1.0)
    lo, hi = wilson_interval(values[0], n)
    return float(values[0]), float(lo), float(hi)


def plot_frequency_vs_value(study: Mapping[str, Any], *, ax: Any = None) -> tuple[Any, Any]:
    """Refined primitive frequency vs the swept value (95 % intervals) and the realised warm-start keep rate.

    With several seeds per value the interval is the t-interval of the seeds' mean; with one seed it is the
    Wilson interval over that cell's refined demonstrations. The warm-start rate is the keep rate the warm start
    realised per primitive (mean over the cells' warm starts), dotted in the primitive's colour.
    """
    fig, ax = _axes(ax, (6.4, 3.9))
    cells = study["cells"]
    names = list(cells[0]["refined_freq"])
    n = int(min(c["n_refined"] for c in cells))
    n_seeds = max(len(y) for y in _by_value(cells, lambda c: c["seed"])[1])
    for i, name in enumerate(names):
        color = style.PRIMITIVE_COLORS[i % len(style.PRIMITIVE_COLORS)]
        xs, ys = _by_value(cells, lambda c, nm=name: c["refined_freq"].get(nm))
        st = [_freq_interval(y, n) for y in ys]
        ax.errorbar(xs, [s[0] for s in st], yerr=error_bars(st), color=color, marker="o", capsize=2, label=name)
        wx, wy = _by_value(cells, lambda c, nm=name: c["warm_keep_rate"].get(nm))
        ax.plot(wx, [float(np.mean(y)) if y else np.nan for y in wy], ls=":", color=color, lw=1.2)
    from matplotlib.lines import Line2D

    proxy = Line2D([], [], ls=":", color="k", label="warm start (realised keep rate)")
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=[*handles, proxy], fontsize=7, ncol=2)
    ax.set_ylim(0, 1)
    ax.set_ylabel("refined frequency (fraction of demos)")
    ci = f"95 % CI over {n_seeds} seeds" if n_seeds > 1 else f"95 % Wilson CI, n = {n} demos"
    ax.set_title(f"Refined primitive frequency vs {study['param']} ({ci})", fontsize=9)
    _x_axis(ax, study["param"], sorted({c["value"] for c in cells}))
    return fig, ax


@dataclass(frozen=True)
class RefinedRun:
    """A refined primitive distribution to draw.

    Attributes:
        label: Panel label (run name or embodiment).
        freq: ``{primitive: refined frequency}``.
        n: Refined demonstrations the frequencies are over.
        d: Reasoning-dropout rate of its warm start (None when unknown).
        k: Posterior samples K (None when unknown).
        warm_rate: ``{primitive: realised warm-start keep rate}`` (empty when unknown).
        n_warm: Warm-start traces the keep rates are over.
        candidates: ``{primitive: frequency among the K posterior candidates}`` (empty when unknown).
        n_candidates: Candidates the candidate frequencies are over.
    """

    label: str
    freq: Mapping[str, float]
    n: int
    d: float | None = None
    k: int | None = None
    warm_rate: Mapping[str, float] | None = None
    n_warm: int = 0
    candidates: Mapping[str, float] | None = None
    n_candidates: int = 0


def plot_refined_distributions(runs: Sequence[RefinedRun]) -> tuple[Any, np.ndarray]:
    """One panel per run, side by side: refined frequencies (and the realised warm-start rates) with 95 % Wilson
    intervals; each title names the run, d, K and n.

    Returns:
        ``(fig, axes)`` with ``axes`` a ``(len(runs),)`` object array.
    """
    from rbencore_nav.viz.primitives import FrequencySeries, plot_primitive_frequencies

    if not runs:
        raise ValueError("plot_refined_distributions: no runs")
    names = list(dict.fromkeys(n for r in runs for n in r.freq))
    w = max(5.0, 1.0 * len(names))
    ncols = min(3, len(runs))
    nrows = math.ceil(len(runs) / ncols)
    fig = new_figure((w * ncols, 3.9 * nrows))
    axes = np.array(fig.subplots(nrows, ncols, squeeze=False), dtype=object).reshape(-1)
    for ax in axes[len(runs):]:
        ax.set_visible(False)
    axes = axes[:len(runs)]
    for ax, r in zip(axes, runs, strict=True):
        # the palette of viz.primitives: warm start, posterior candidates, refined, answers
        series = [FrequencySeries("warm start (realised)", r.warm_rate or {}, r.n_warm),
                  FrequencySeries("posterior candidates", r.candidates or {}, r.n_candidates),
                  FrequencySeries("refined (SIR)", r.freq, r.n)]
        series = [x for x in series if x.freq]
        d = "?" if r.d is None else f"{r.d:g}"
        k = "?" if r.k is None else str(r.k)
        plot_primitive_frequencies(names, series, title=f"{r.label}: d = {d}, K = {k}, n = {r.n}", ax=ax)
    fig.tight_layout()
    return fig, axes


def refined_runs(study: Mapping[str, Any]) -> list[RefinedRun]:
    """One :class:`RefinedRun` per swept value (its lowest seed), in value order."""
    out = []
    for v in sorted({c["value"] for c in study["cells"]}):
        c = min((c for c in study["cells"] if c["value"] == v), key=lambda c: c["seed"])
        out.append(RefinedRun(f"{study['param']} = {v:g}" if isinstance(v, float) else f"{study['param']} = {v}",
                              c["refined_freq"], int(c["n_refined"]), c.get("d"), c.get("k"), c["warm_keep_rate"],
                              int(c.get("n_warm_traces", 0)), c.get("candidate_freq"),
                              int(c.get("n_candidates", 0))))
    return out


def write_study_figures(study: Mapping[str, Any], out_dir: str | Path) -> list[Path]:
    """Write ``metrics_vs_<col>.png``, ``primitive_freq_vs_<col>.png``, ``refined_distribution.png`` and, for a
    K study, ``k_scaling.png`` (a refused fit draws its points and says why) into ``out_dir``; returns the paths."""
    from rbencore_nav.viz.scaling import plot_study_fit

    out = Path(out_dir)
    col = study.get("column") or study["param"].replace(".", "_")
    files = [save_figure(plot_metrics_grid(study)[0], out / f"metrics_vs_{col}.png"),
             save_figure(plot_frequency_vs_value(study)[0], out / f"primitive_freq_vs_{col}.png"),
             save_figure(plot_refined_distributions(refined_runs(study))[0], out / "refined_distribution.png")]
    fit = study.get("fit")
    if fit is not None:
        files.append(save_figure(plot_study_fit(study)[0], out / "k_scaling.png"))
    return files
