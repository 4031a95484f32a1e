"""Figures of an ablation study, drawn from the plain ``ablation.json`` dict (no recipe imports).

* :func:`plot_metric_vs_value`: a metric vs the swept value (K on a log axis), every seed as a dot, the mean with
  its interval over seeds (:func:`rbencore_nav.viz.intervals.seed_interval`: bootstrap with >= 3 seeds, the range
  with 2, none with 1; always inside the metric's range), and each baseline method as a labelled horizontal line
  with its own dash pattern and its value in the legend (paper Figs. 9-12).
* :func:`plot_frequency_vs_value`: refined primitive frequency vs the swept value, one small panel per primitive
  (intervals over seeds; Wilson over the refined demonstrations with one seed), the realised warm-start keep rate
  dotted.
* :func:`plot_refined_distributions`: refined primitive distributions of one or several runs side by side, bars
  with 95 % Wilson intervals (paper Fig. 4 compares embodiments).
* :func:`write_study_figures`: all of them (and the K-scaling fit of :mod:`rbencore_nav.viz.scaling`) as PNG + PDF.

Every figure is pyplot-free (Agg canvas) and drawn under the package style (:mod:`rbencore_nav.viz.style`);
legends sit outside the data.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.viz import style
from rbencore_nav.viz.intervals import Interval, error_bars, interval_note, seed_interval, wilson_interval

__all__ = ["RefinedRun", "metric_label", "metric_range", "plot_frequency_vs_value", "plot_metric_vs_value",
           "plot_metrics_grid", "plot_refined_distributions", "refined_runs", "write_study_figures"]

RBE = "R&B-EnCoRe"


def metric_label(metric: str, unit: str = "") -> str:
    """Axis label of a study metric: ``uniad.collision.avg`` + ``percent`` -> ``UniAD collision rate, avg (%)``."""
    parts = metric.split(".")
    if len(parts) == 3:
        preset, qty, horizon = parts
        qty = style.QUANTITY_NAMES.get(qty, qty.replace("_", " "))
        text = f"{style.PRESET_NAMES.get(preset, preset)} {qty}, {horizon}"
    else:
        text = metric.replace("_", " ")
    u = style.UNIT_NAMES.get(unit, unit)
    return f"{text} ({u})" if u else text


def metric_range(unit: str) -> tuple[float, float]:
    """The range a metric of ``unit`` lies in (``percent``: [0, 100], ``m``: [0, inf), unknown: unbounded)."""
    return style.UNIT_RANGES.get(unit, (-math.inf, math.inf))


def _by_value(cells: Sequence[Mapping[str, Any]], get: Any) -> tuple[list[Any], list[list[float]]]:
    xs = sorted({c["value"] for c in cells})
    ys = [[float(get(c)) for c in cells if c["value"] == x and get(c) is not None] for x in xs]
    return xs, ys


def _x_axis(ax: Any, param: str, xs: Sequence[Any]) -> None:
    if param == "refine.k" and min(xs) > 0:
        ax.set_xscale("log", base=2)
        ax.set_xticks(list(xs), [f"{x:g}" for x in xs])
        ax.minorticks_off()
    ax.set_xlabel(param_label(param))


def param_label(param: str) -> str:
    """The axis label of a swept field (``refine.k`` -> ``posterior samples K``; others: the field name)."""
    return {"refine.k": "posterior samples K", "warmstart.d": "reasoning dropout d"}.get(param, param)


def _axes(ax: Any, size: tuple[float, float] = style.STUDY_PANEL_IN) -> tuple[Any, Any]:
    if ax is None:
        fig = style.new_figure(size)
        return fig, fig.add_subplot(1, 1, 1)
    return ax.figure, ax


def _range_axis(ax: Any, bounds: tuple[float, float]) -> None:
    """Start the y axis just below the metric's lower bound (4 % of the span, so a line at 0 % stays visible above
    the axis) and end it at most that far past the upper bound."""
    lo, hi = bounds
    bottom, top = ax.get_ylim()
    pad = 0.04 * (top - min(bottom, lo) if math.isfinite(lo) else top - bottom)
    if math.isfinite(lo):
        bottom = lo - pad
    if math.isfinite(hi) and top > hi:
        top = hi + pad
    ax.set_ylim(bottom, top)


def _fmt(v: float) -> str:
    return f"{v:.3g}"


@style.styled
def plot_metric_vs_value(study: Mapping[str, Any], metric: str, *, ax: Any = None, baselines: bool = True,
                         legend: bool = True) -> tuple[Any, Any]:
    """One metric vs the swept value: seeds as dots, the mean with its interval over seeds, baselines as lines.

    Args:
        study: ``ablation.json`` content (``param``, ``cells``, ``baselines``).
        metric: A key of the cells' ``metrics`` (e.g. ``uniad.l2.avg``).
        ax: Axes to draw into (new figure when None).
        baselines: Draw the baseline methods that have this metric (dashed, each its own dash pattern and colour,
            its value in the legend so coinciding lines are told apart).
        legend: Draw the legend right of the axes.

    Returns:
        ``(fig, ax)``.
    """
    fig, ax = _axes(ax)
    cells = study["cells"]
    if not cells or metric not in cells[0]["metrics"]:
        raise KeyError(f"metric {metric!r} not in the study; valid: {sorted(cells[0]['metrics']) if cells else []}")
    unit = cells[0].get("units", {}).get(metric, "")
    xs, ys = _by_value(cells, lambda c: c["metrics"].get(metric))
    names = list(study.get("baselines", {}))
    colors = style.method_colors([RBE, *names])
    for x, y in zip(xs, ys, strict=True):
        ax.scatter([x] * len(y), y, color=colors[RBE], **style.SEED_POINT_STYLE)
    stats = [seed_interval(y) for y in ys]
    ax.errorbar(xs, [s.mean for s in stats], yerr=error_bars(stats), color=colors[RBE], marker="o", zorder=4,
                label=f"{RBE} ({interval_note(stats)})")
    if baselines:
        for i, label in enumerate(names):
            v = study["baselines"][label]["metrics"].get(metric)
            if v is not None:
                ax.axhline(v, color=colors[label], ls=style.BASELINE_DASHES[i % len(style.BASELINE_DASHES)], lw=1.3,
                           label=f"{label}: {_fmt(v)}", zorder=3)
    _range_axis(ax, metric_range(unit))
    ax.set_ylabel(metric_label(metric, unit))
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    _x_axis(ax, study["param"], xs)
    ax.set_title(f"{metric_label(metric)} vs {param_label(study['param'])}")
    if legend:
        style.legend_outside(ax, where="right")
    return fig, ax


def headline_metrics(study: Mapping[str, Any]) -> list[str]:
    """The study's ``headline_metrics`` (else its ``<preset>.<quantity>.avg`` metrics), presets in order."""
    if study.get("headline_metrics"):
        return list(study["headline_metrics"])
    keys = list(study["cells"][0]["metrics"]) if study.get("cells") else []
    return [k for p in study.get("presets", []) for k in keys if k.startswith(f"{p}.") and k.endswith(".avg")]


@style.styled
def plot_metrics_grid(study: Mapping[str, Any]) -> tuple[Any, np.ndarray]:
    """:func:`plot_metric_vs_value` for every headline metric: one row per preset, one column per quantity, and
    one figure legend below the panels (baseline values per panel stay in the panels' lines)."""
    metrics = headline_metrics(study)
    presets = list(dict.fromkeys(m.split(".")[0] for m in metrics))
    ncols = max(1, math.ceil(len(metrics) / max(len(presets), 1)))
    w, h = style.STUDY_PANEL_IN
    fig = style.new_figure((w * ncols, h * len(presets) + 0.9))
    axes = np.array(fig.subplots(len(presets), ncols, squeeze=False), dtype=object)
    for ax, metric in zip(axes.flat, metrics, strict=False):
        plot_metric_vs_value(study, metric, ax=ax, legend=False)
        ax.set_title(metric_label(metric))  # the figure title says "vs <param>"
    for ax in axes.flat[len(metrics):]:
        ax.set_visible(False)
    handles, labels = [], []
    for ax in axes.flat[:len(metrics)]:  # one entry per method: drop the per-panel values from the labels
        for hd, lb in zip(*ax.get_legend_handles_labels(), strict=True):
            name = lb.split(": ")[0] if not lb.startswith(RBE) else lb
            if name not in labels:
                handles.append(hd)
                labels.append(name)
    n = len(study["cells"])
    fig.suptitle(f"Open-loop metrics vs {param_label(study['param'])} ({n} cells; baselines dashed)")
    fig.legend(handles, labels, loc="outside lower center", ncol=min(3, len(labels)))
    return fig, axes


def _freq_interval(values: Sequence[float], n: int) -> Interval:
    """A frequency's interval: over seeds (:func:`seed_interval`), or Wilson over ``n`` rows with one seed."""
    if len(values) > 1:
        return seed_interval(values)
    lo, hi = wilson_interval(values[0], n)
    return Interval(float(values[0]), float(lo), float(hi), "wilson", 1)


@style.styled
def plot_frequency_vs_value(study: Mapping[str, Any]) -> tuple[Any, np.ndarray]:
    """Refined primitive frequency vs the swept value, one panel per primitive, and the realised warm-start rate.

    With several seeds per value the interval is over the seeds (:func:`seed_interval`); with one seed it is the
    95 % Wilson interval over that cell's refined demonstrations. The warm-start rate is the keep rate the warm
    start realised for the primitive (mean over the cells' warm starts), dotted. Panels share both axes; the y
    axis ends above 1.0.

    Returns:
        ``(fig, axes)`` with ``axes`` a ``(n_primitives,)`` object array.
    """
    from rbencore_nav.viz.primitives import frequency_axis

    cells = study["cells"]
    names = list(cells[0]["refined_freq"])
    n = int(min(c["n_refined"] for c in cells))
    ncols = len(names) if len(names) <= 4 else (3 if len(names) in (5, 6, 9) else 4)
    nrows = math.ceil(len(names) / ncols)
    fig = style.new_figure((2.5 * ncols, 2.1 * nrows + 0.9))
    grid = np.array(fig.subplots(nrows, ncols, squeeze=False), dtype=object)
    axes = grid.reshape(-1)
    for ax in axes[len(names):]:
        ax.set_visible(False)
    notes = []
    values = sorted({c["value"] for c in cells})
    for i, (ax, name) in enumerate(zip(axes, names, strict=False)):
        xs, ys = _by_value(cells, lambda c, nm=name: c["refined_freq"].get(nm))
        st = [_freq_interval(y, n) for y in ys]
        notes += st
        ax.errorbar(xs, [s.mean for s in st], yerr=error_bars(st), color=style.PRIMITIVE_BAR_COLORS[2], marker="o",
                    label="refined (SIR)", zorder=4)
        wx, wy = _by_value(cells, lambda c, nm=name: c["warm_keep_rate"].get(nm))
        ax.plot(wx, [float(np.mean(y)) if y else np.nan for y in wy], ls=":", color="k", lw=1.3,
                label="warm start (realised keep rate)", zorder=3)
        ax.set_title(name)
        frequency_axis(ax)
        _x_axis(ax, study["param"], values)
        if i % ncols:
            ax.set_ylabel("")
            ax.tick_params(labelleft=False)
        if i < len(names) - ncols:
            ax.set_xlabel("")
            ax.tick_params(labelbottom=False)
    if notes and notes[0].method == "wilson":
        ci = f"95 % Wilson CI over n = {n} refined demos (1 seed)"
    else:
        ci = interval_note(notes)
    fig.suptitle(f"Refined primitive frequency vs {param_label(study['param'])} ({ci})")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=2)
    return fig, axes[:len(names)]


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


def _shared(values: Sequence[Any]) -> Any:
    """The one value all runs share, else None."""
    return values[0] if len(set(values)) == 1 else None


@style.styled
def plot_refined_distributions(runs: Sequence[RefinedRun]) -> tuple[Any, np.ndarray]:
    """One panel per run: the realised warm-start rates, posterior-candidate and refined frequencies, bars with
    95 % Wilson intervals; what the runs share (d, K) is in the figure title, what differs and every row count in
    the panel titles, one legend below the panels.

    Returns:
        ``(fig, axes)`` with ``axes`` a ``(len(runs),)`` object array.
    """
    from rbencore_nav.viz.primitives import FrequencySeries, plot_primitive_frequencies

    if not runs:
        raise ValueError("plot_refined_distributions: no runs")
    names = list(dict.fromkeys(n for r in runs for n in r.freq))
    ncols = 2 if len(runs) == 4 else min(3, len(runs))
    nrows = math.ceil(len(runs) / ncols)
    fig = style.new_figure((max(3.6, 0.75 * len(names) + 1.2) * ncols, 2.9 * nrows + 0.9))
    axes = np.array(fig.subplots(nrows, ncols, squeeze=False, sharey=True), dtype=object).reshape(-1)
    for ax in axes[len(runs):]:
        ax.set_visible(False)
    axes = axes[:len(runs)]
    d_all = _shared([r.d for r in runs])
    k_all = _shared([r.k for r in runs])
    for i, (ax, r) in enumerate(zip(axes, runs, strict=True)):
        # the palette of viz.primitives: warm start, posterior candidates, refined, answers
        series = [FrequencySeries("warm start (realised)", r.warm_rate or {}, r.n_warm),
                  FrequencySeries("posterior candidates", r.candidates or {}, r.n_candidates),
                  FrequencySeries("refined (SIR)", r.freq, r.n)]
        series = [x for x in series if x.freq]
        facts = [] if d_all is not None else [f"d = {'?' if r.d is None else f'{r.d:g}'}"]
        facts += [] if k_all is not None else [f"K = {'?' if r.k is None else r.k}"]
        facts = [f for f in facts if f not in r.label]
        counts = f"n = {r.n} refined" + (f", {r.n_candidates} candidates" if r.candidates else "")
        title = ", ".join([r.label, *facts]) + f"\n{counts}"
        plot_primitive_frequencies(names, series, title=title, ax=ax, legend=False)
        if i % ncols:
            ax.set_ylabel("")
        if i < len(runs) - ncols:
            ax.set_xlabel("")
    shared = [f"d = {d_all:g}"] if d_all is not None else []
    shared += [f"K = {k_all}"] if k_all is not None else []
    fig.suptitle("Refined primitive distribution (95 % Wilson CI)" + (f": {', '.join(shared)}" if shared else ""))
    handles, labels = [], []
    for ax in axes:
        for hd, lb in zip(*ax.get_legend_handles_labels(), strict=True):
            lb = lb.split(" (n = ")[0]
            if lb not in labels:
                handles.append(hd)
                labels.append(lb)
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels))
    return fig, axes


def refined_runs(study: Mapping[str, Any]) -> list[RefinedRun]:
    """One :class:`RefinedRun` per swept value (its lowest seed), in value order."""
    out = []
    for v in sorted({c["value"] for c in study["cells"]}):
        c = min((c for c in study["cells"] if c["value"] == v), key=lambda c: c["seed"])
        name = {"refine.k": "K", "warmstart.d": "d"}.get(study["param"], study["param"])
        out.append(RefinedRun(f"{name} = {v:g}" if isinstance(v, float) else f"{name} = {v}",
                              c["refined_freq"], int(c["n_refined"]), c.get("d"), c.get("k"), c["warm_keep_rate"],
                              int(c.get("n_warm_traces", 0)), c.get("candidate_freq"),
                              int(c.get("n_candidates", 0))))
    return out


def write_study_figures(study: Mapping[str, Any], out_dir: str | Path) -> list[Path]:
    """Write ``metrics_vs_<col>``, ``primitive_freq_vs_<col>``, ``refined_distribution`` and, for a K study,
    ``k_scaling`` (a refused fit draws its points and says why) into ``out_dir``, each as ``.png`` and ``.pdf``;
    returns the paths."""
    from rbencore_nav.viz.scaling import plot_study_fit

    out = Path(out_dir)
    col = study.get("column") or study["param"].replace(".", "_")
    files = [*style.save_figure(plot_metrics_grid(study)[0], out / f"metrics_vs_{col}.png"),
             *style.save_figure(plot_frequency_vs_value(study)[0], out / f"primitive_freq_vs_{col}.png"),
             *style.save_figure(plot_refined_distributions(refined_runs(study))[0], out / "refined_distribution.png")]
    if study.get("fit") is not None:
        files += style.save_figure(plot_study_fit(study)[0], out / "k_scaling.png")
    return files
