"""Study figures from a hand-built ``ablation.json`` dict: each figure's labelled elements (legend entries, titles,
axis labels, error-bar lengths), not pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rbencore_nav.metrics.scaling import ScalingFit, fit_k_scaling
from rbencore_nav.viz.intervals import seed_interval, wilson_interval
from rbencore_nav.viz.scaling import plot_scaling, plot_study_fit
from rbencore_nav.viz.study import (
    RefinedRun,
    metric_label,
    plot_frequency_vs_value,
    plot_metric_vs_value,
    plot_metrics_grid,
    plot_refined_distributions,
    write_study_figures,
)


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


def test_intervals_and_labels_by_hand() -> None:
    two = seed_interval([1.0, 3.0])  # two seeds: their range, never a t-interval past the data
    assert (two.mean, two.low, two.high, two.method, two.n) == (2.0, 1.0, 3.0, "range", 2)
    one = seed_interval([5.0])
    assert (one.low, one.high, one.method) == (5.0, 5.0, "none")
    boot = seed_interval([0.0, 0.0, 0.0, 10.0])  # bootstrap means are averages of the values: inside [0, 10]
    assert boot.method == "bootstrap" and 0.0 <= boot.low <= 2.5 <= boot.high <= 10.0
    assert seed_interval([0.0, 0.0, 0.0, 10.0]) == boot  # seeded: the same values give the same interval
    lo, hi = wilson_interval(np.array([0.0, 1.0, 0.5]), 10)
    assert lo[0] == 0.0 and hi[1] == 1.0 and (lo >= 0).all() and (hi <= 1).all()
    # Wilson at p = 0.5, n = 10: centre 0.5, half 1.96 * sqrt(0.025 + 0.0096) / 1.384 = 0.2634
    assert (lo[2], hi[2]) == pytest.approx((0.5 - 0.26340, 0.5 + 0.26340), abs=1e-4)
    assert metric_label("uniad.collision.avg", "percent") == "UniAD collision rate, avg (%)"
    assert metric_label("stp3.l2.3s", "m") == "ST-P3 L2, 3s (m)"
    assert metric_label("mean_ess") == "mean ess"


def test_metric_vs_k_has_seed_spread_and_baselines(study: dict) -> None:
    fig, ax = plot_metric_vs_value(study, "uniad.collision.avg")
    assert _legend(ax) == ["No reasoning: 5", "R&B-EnCoRe (mean and range, n = 2 seeds)"]
    assert ax.get_ylabel() == "UniAD collision rate, avg (%)" and ax.get_xlabel() == "posterior samples K"
    bottom, top = ax.get_ylim()  # the axis starts just below 0 % (4 % of the span): a line at 0 stays visible
    assert ax.get_xscale() == "log" and bottom == pytest.approx(-0.04 * top)
    assert [ln.get_ydata()[0] for ln in ax.get_lines() if ln.get_label().startswith("No reasoning")] == [5.0]
    # every seed is a dot: 6 points
    assert sum(len(c.get_offsets()) for c in ax.collections if c.get_offsets().ndim == 2) >= 6
    (bars,) = [c for c in ax.containers if hasattr(c, "lines")]
    seg = bars.lines[2][0].get_segments()  # K = 1, 2, 4: the range of the two seeds
    assert [v for s in seg for v in (s[0][1], s[1][1])] == pytest.approx([4.0, 6.0, 1.0, 3.0, 0.5, 0.5])
    with pytest.raises(KeyError, match="valid"):
        plot_metric_vs_value(study, "nope")


def test_metrics_grid_one_legend_for_the_figure(study: dict) -> None:
    fig, axes = plot_metrics_grid(study)
    assert axes.shape == (1, 2)
    assert [ax.get_ylabel() for ax in axes.flat] == ["UniAD L2, avg (m)", "UniAD collision rate, avg (%)"]
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["No reasoning", "Constant velocity",
                                                          "R&B-EnCoRe (mean and range, n = 2 seeds)"]


def test_frequency_vs_k_with_cis_and_warm_start(study: dict) -> None:
    fig, axes = plot_frequency_vs_value(study)
    assert [ax.get_title() for ax in axes] == ["A", "B"]  # one panel per primitive
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["warm start (realised keep rate)", "refined (SIR)"]
    assert "mean and range, n = 2 seeds" in fig.get_suptitle() and axes[0].get_ylim() == (0.0, 1.12)
    dotted = [ln for ax in axes for ln in ax.get_lines() if ln.get_linestyle() == ":"]
    assert [list(ln.get_ydata()) for ln in dotted] == [[0.45] * 3, [0.55] * 3]  # the realised keep rates
    one_seed = {**study, "cells": [c for c in study["cells"] if c["seed"] == 0]}
    fig1, _ = plot_frequency_vs_value(one_seed)
    assert "95 % Wilson CI over n = 20 refined demos (1 seed)" in fig1.get_suptitle()


def test_refined_distributions_side_by_side() -> None:
    runs = [RefinedRun("highway", {"A": 0.5, "B": 0.1}, 30, 0.5, 16, {"A": 0.52, "B": 0.48}, 120),
            RefinedRun("nuScenes", {"A": 0.7}, 10, 0.3, 8)]
    fig, axes = plot_refined_distributions(runs)
    assert [ax.get_title() for ax in axes] == ["highway, d = 0.5, K = 16\nn = 30 refined",
                                               "nuScenes, d = 0.3, K = 8\nn = 10 refined"]
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["warm start (realised)", "refined (SIR)"]
    assert [t.get_text() for t in axes[0].get_xticklabels()] == ["A", "B"]
    same = [RefinedRun("K = 2", {"A": 0.5}, 30, 0.5, 2, None, 0, {"A": 0.4}, 60),
            RefinedRun("K = 4", {"A": 0.6}, 30, 0.5, 4, None, 0, {"A": 0.4}, 120)]
    fig2, axes2 = plot_refined_distributions(same)  # the shared d goes to the figure title, K is not repeated
    assert fig2.get_suptitle().endswith(": d = 0.5")
    assert axes2[1].get_title() == "K = 4\nn = 30 refined, 120 candidates"
    with pytest.raises(ValueError, match="no runs"):
        plot_refined_distributions([])


def test_scaling_plot_elements() -> None:
    k = np.repeat([1.0, 2.0, 4.0, 8.0, 16.0], 3)
    rng = np.random.default_rng(0)
    y = (3.65 / k) ** 1.65 + 0.25 + rng.normal(0, 0.02, k.size)
    fit = fit_k_scaling(k, y, n_boot=60, seed=0)
    fig, ax = plot_scaling(fit, k, y, y_label="UniAD collision, avg (%)")
    labels = _legend(ax)
    assert labels[0] == "measured (n = 15)" and "per-K mean, 95 % bootstrap CI, n = 3 seeds" in labels
    assert "95% bootstrap band" in labels
    curve = next(t for t in labels if t.startswith("fit y = "))
    assert all(f"{p} = " in curve for p in "abc") and "[" in curve  # parameters with their intervals
    assert any(t.startswith(f"asymptote c = {fit.c:.3g} [") for t in labels)
    assert ax.get_ylabel() == "UniAD collision, avg (%)" and "NOT TRUSTWORTHY" not in ax.get_title()
    assert ax.get_title().startswith("K scaling of UniAD collision, avg: R² = ")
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
    assert ax.get_ylabel() == "UniAD collision rate, avg (%)"
    assert any(t.startswith("95% bootstrap band") for t in _legend(ax)) and ax.get_ylim()[0] >= 0.0
    files = write_study_figures(study, tmp_path)
    assert [f.name for f in files] == [f"{n}.{ext}" for n in ("metrics_vs_K", "primitive_freq_vs_K",
                                                                 "refined_distribution", "k_scaling")
                                       for ext in ("png", "pdf")]
    assert all(f.read_bytes()[:4] == b"%PDF" for f in files if f.suffix == ".pdf")
    assert all(f.stat().st_size > 1000 for f in files)


def test_metric_vs_d_is_linear_and_names_d(study: dict) -> None:
    d_study = {**study, "param": "warmstart.d", "column": "d",
               "cells": [{**c, "value": v} for c, v in zip(study["cells"], [0.1, 0.5, 0.9] * 2, strict=True)]}
    _, ax = plot_metric_vs_value(d_study, "uniad.l2.avg")
    assert ax.get_xscale() == "linear" and ax.get_xlabel() == "reasoning dropout d"
    assert ax.get_title() == "UniAD L2, avg vs reasoning dropout d"
    assert _legend(ax) == ["No reasoning: 2", "Constant velocity: 1.5", "R&B-EnCoRe (mean and range, n = 2 seeds)"]
