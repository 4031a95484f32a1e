"""Study figures from a hand-built ``ablation.json`` dict: each figure's labelled elements (legend entries, titles,
axis labels, error-bar lengths), not pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rbencore_nav.metrics.scaling import ScalingFit, fit_k_scaling
from rbencore_nav.viz.scaling import plot_scaling, plot_study_fit
from rbencore_nav.viz.study import (
    RefinedRun,
    metric_label,
    plot_frequency_vs_value,
    plot_metric_vs_value,
    plot_metrics_grid,
    plot_refined_distributions,
    t_interval,
    write_study_figures,
)

T_975_1 = 12.706204736174707  # Student t quantile 0.975 with 1 degree of freedom


def _cell(k: int, seed: int, col: float, l2: float, freq_a: float) -> dict:
    return {"value": k, "seed": seed, "k": k, "d": 0.5, "cell": f"K{k}_s{seed}",
            "metrics": {"uniad.l2.avg": l2, "uniad.collision.avg": col},
            "units": {"uniad.l2.avg": "m", "uniad.collision.avg": "percent"},
            "refined_freq": {"A": freq_a, "B": 0.25}, "candidate_freq": {"A": 0.5, "B": 0.5}, "n_refined": 20,
            "n_candidates": 20 * k, "warm_keep_rate": {"A": 0.45, "B": 0.55}, "n_warm_traces": 40}


@pytest.fixture
def study() -> dict:
    # collision: seeds 0 and 1 at K = 2 give 1.0 and 3.0 -> mean 2.0, s.d. sqrt(2), t-CI half 12.706 * 1.0
    cells = [_cell(k, s, col, 1.0 + 0.1 * s, fa) for k, s, col, fa in
             [(1, 0, 4.0, 0.6), (2, 0, 1.0, 0.7), (4, 0, 0.5, 0.8), (1, 1, 6.0, 0.6), (2, 1, 3.0, 0.9),
              (4, 1, 0.5, 0.8)]]
    return {"param": "refine.k", "column": "K", "presets": ["uniad"], "cells": cells,
            "baselines": {"No reasoning": {"metrics": {"uniad.l2.avg": 2.0, "uniad.collision.avg": 5.0}},
                          "Constant velocity": {"metrics": {"uniad.l2.avg": 1.5, "uniad.collision.avg": None}}},
            "fit": None}


def _legend(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_t_interval_and_labels_by_hand() -> None:
    m, lo, hi = t_interval([1.0, 3.0])
    assert (m, lo, hi) == pytest.approx((2.0, 2.0 - T_975_1, 2.0 + T_975_1))
    assert t_interval([5.0]) == (5.0, 5.0, 5.0)
    assert metric_label("uniad.collision.avg", "percent") == "UniAD collision, avg (%)"
    assert metric_label("stp3.l2.3s", "m") == "ST-P3 L2, 3s (m)"
    assert metric_label("mean_ess") == "mean ess"


def test_metric_vs_k_has_seed_spread_and_baselines(study: dict) -> None:
    fig, ax = plot_metric_vs_value(study, "uniad.collision.avg")
    assert _legend(ax) == ["No reasoning (baseline)", "R&B-EnCoRe (mean, 95 % CI over 2 seeds)"]
    assert ax.get_ylabel() == "UniAD collision, avg (%)" and ax.get_xlabel() == "posterior samples K"
    assert ax.get_xscale() == "log"
    assert [ln.get_ydata()[0] for ln in ax.get_lines() if ln.get_linestyle() == "--"] == [5.0]
    # every seed is a dot: 6 points
    assert sum(len(c.get_offsets()) for c in ax.collections if c.get_offsets().ndim == 2) >= 6
    (bars,) = [c for c in ax.containers if hasattr(c, "lines")]
    seg = bars.lines[2][0].get_segments()  # K = 1, 2, 4 error bars
    assert [s[1][1] - s[0][1] for s in seg] == pytest.approx([2 * T_975_1 * 1.0, 2 * T_975_1 * 1.0, 0.0])
    with pytest.raises(KeyError, match="valid"):
        plot_metric_vs_value(study, "nope")


def test_metrics_grid_one_legend_for_the_figure(study: dict) -> None:
    fig, axes = plot_metrics_grid(study)
    assert axes.shape == (1, 2)
    assert [ax.get_ylabel() for ax in axes.flat] == ["UniAD L2, avg (m)", "UniAD collision, avg (%)"]
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["No reasoning (baseline)", "Constant velocity (baseline)",
                                                          "R&B-EnCoRe (mean, 95 % CI over 2 seeds)"]


def test_frequency_vs_k_with_cis_and_warm_start(study: dict) -> None:
    fig, ax = plot_frequency_vs_value(study)
    assert _legend(ax) == ["A", "B", "warm start (realised keep rate)"]
    assert "95 % CI over 2 seeds" in ax.get_title() and ax.get_ylim() == (0.0, 1.0)
    dotted = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
    assert [list(ln.get_ydata()) for ln in dotted] == [[0.45] * 3, [0.55] * 3]  # the realised keep rates
    one_seed = {**study, "cells": [c for c in study["cells"] if c["seed"] == 0]}
    _, ax1 = plot_frequency_vs_value(one_seed)
    assert "95 % Wilson CI, n = 20 demos" in ax1.get_title()


def test_refined_distributions_side_by_side() -> None:
    runs = [RefinedRun("highway", {"A": 0.5, "B": 0.1}, 30, 0.5, 16, {"A": 0.52, "B": 0.48}, 120),
            RefinedRun("nuScenes", {"A": 0.7}, 10, 0.3, 8)]
    fig, axes = plot_refined_distributions(runs)
    assert [ax.get_title() for ax in axes] == ["highway: d = 0.5, K = 16, n = 30", "nuScenes: d = 0.3, K = 8, n = 10"]
    assert _legend(axes[0]) == ["warm start (realised) (n=120)", "refined (SIR) (n=30)"]
    assert _legend(axes[1]) == ["refined (SIR) (n=10)"]
    assert [t.get_text() for t in axes[0].get_xticklabels()] == ["A", "B"]
    with pytest.raises(ValueError, match="no runs"):
        plot_refined_distributions([])


def test_scaling_plot_elements() -> None:
    k = np.repeat([1.0, 2.0, 4.0, 8.0, 16.0], 3)
    rng = np.random.default_rng(0)
    y = (3.65 / k) ** 1.65 + 0.25 + rng.normal(0, 0.02, k.size)
    fit = fit_k_scaling(k, y, n_boot=60, seed=0)
    fig, ax = plot_scaling(fit, k, y, y_label="UniAD collision, avg (%)")
    labels = _legend(ax)
    assert labels[0] == "measured (n = 15)" and "per-K mean, 95 % CI over seeds" in labels
    assert "95% bootstrap band" in labels
    curve = next(t for t in labels if t.startswith("fit y = "))
    assert all(f"{p} = " in curve for p in "abc") and "[" in curve  # parameters with their intervals
    assert any(t.startswith(f"asymptote c = {fit.c:.3g} [") for t in labels)
    assert ax.get_ylabel() == "UniAD collision, avg (%)" and "NOT TRUSTWORTHY" not in ax.get_title()
    asym = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
    assert asym[0].get_ydata()[0] == pytest.approx(fit.c)


def test_scaling_plot_of_flagged_and_failed_fits() -> None:
    k = [1.0, 2.0, 4.0]
    fit = fit_k_scaling(k, [3.0, 2.0, 1.5], n_boot=0)
    _, ax = plot_scaling(fit, k, [3.0, 2.0, 1.5])
    assert ax.get_title().endswith("NOT TRUSTWORTHY: few_k") and "no CI: none: no repeated K" in _legend(ax)
    flat = fit_k_scaling([1, 2, 4, 8], [0.5] * 4)
    _, ax2 = plot_scaling(flat, [1, 2, 4, 8], [0.5] * 4)
    assert not [ln for ln in ax2.get_lines() if ln.get_label().startswith("fit")]  # no curve for a refused fit
    assert "zero_variance" in ax2.get_title() and ax2.get_ylim() == (-0.5, 1.5)
    assert math.isnan(ScalingFit.from_dict(flat.to_dict()).a)


def test_study_fit_and_write_all_figures(study: dict, tmp_path) -> None:
    from rbencore_nav.recipe.study import fit_study

    study["fit"] = fit_study(study["cells"], "uniad.collision.avg", n_boot=10)
    assert study["fit"]["degenerate"] == ["few_k"] and "band" in study["fit"]
    _, ax = plot_study_fit(study)
    assert ax.get_ylabel() == "UniAD collision, avg (%)" and "95% bootstrap band" in _legend(ax)
    files = write_study_figures(study, tmp_path)
    assert [f.name for f in files] == ["metrics_vs_K.png", "primitive_freq_vs_K.png", "refined_distribution.png",
                                       "k_scaling.png"]
    assert all(f.stat().st_size > 1000 for f in files)


def test_metric_vs_d_is_linear_and_names_d(study: dict) -> None:
    d_study = {**study, "param": "warmstart.d", "column": "d",
               "cells": [{**c, "value": v} for c, v in zip(study["cells"], [0.1, 0.5, 0.9] * 2, strict=True)]}
    _, ax = plot_metric_vs_value(d_study, "uniad.l2.avg")
    assert ax.get_xscale() == "linear" and ax.get_xlabel() == "reasoning dropout d"
    assert ax.get_title() == "UniAD L2, avg vs warmstart.d"
    assert _legend(ax) == ["No reasoning (baseline)", "Constant velocity (baseline)",
                           "R&B-EnCoRe (mean, 95 % CI over 2 seeds)"]
