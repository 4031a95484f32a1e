"""Fit the posterior-sample scaling law ``y = (a/K)^b + c`` to a CSV of (K, y) points.

Examples:
    rbencore-nav fit-scaling k_vs_collision.csv
    rbencore-nav fit-scaling runs.csv --k-col num_samples --y-col col_avg --plot fit.png --out fit.json
    rbencore-nav fit-scaling runs/abl_k/ablation.csv --metric uniad.collision.avg --plot fit.png

A tidy CSV (``rbencore-nav ablate``'s ``ablation.csv``: columns ``K``, ``metric``, ``y``) needs ``--metric`` to
pick the rows of one metric (it is refused when several metrics are present and none is chosen).

Several rows with the same K (one per seed) enable a stratified bootstrap confidence interval.

Degenerate fits (listed in the output JSON's ``fit.degenerate``, printed on stderr, exit code 1):
    zero_variance   every y is equal: refused, no curve (a, b, c, R2 null)
    few_k           fewer than 4 distinct K (3 parameters interpolate 3 points exactly)
    not_decreasing  the per-K means do not fall with log K (the law with a, b > 0 is strictly decreasing)
    flat_fit        the fitted curve is constant over the data (spread < 1e-6 of y's); when y never
                    co-varies positively with K^-b the fit is the constant mean: a = 0, b null, R2 = 0
    at_bound        parameters not identified: a = 0 (constant), or b at an end of the range the K values
                    set (the b -> 0 logarithmic limit, a = inf, or the b -> inf step at the smallest K)
    no_convergence  the fit produced no finite result (a, b, c, R2 null)
The fit is a function of the data (variable projection over b on a fixed grid, no starting guess), so the
same CSV gives the same parameters and flags on every machine.
The JSON is always strict JSON (no NaN tokens). Bad input (missing column, non-number, < 3 distinct K) exits 2.
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rbencore_nav.metrics.scaling import ScalingFit

logger = logging.getLogger(__name__)

HELP = "fit y = (a/K)^b + c to a CSV of K vs metric (with bootstrap CI over repeated K)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rbencore-nav fit-scaling``."""
    parser.add_argument("csv", type=Path, metavar="FILE.csv", help="CSV with a header row")
    parser.add_argument("--k-col", default="K", help="column holding K (default: K)")
    parser.add_argument("--y-col", default="y", help="column holding the metric (default: y)")
    parser.add_argument("--metric", default=None,
                        help="tidy CSV: use only the rows whose 'metric' column equals this (e.g. uniad.collision.avg)")
    parser.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples (default: 2000)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default: 0)")
    parser.add_argument("--ci", type=float, default=0.95, help="confidence level (default: 0.95)")
    parser.add_argument("--plot", type=Path, default=None, help="write a PNG of points + fit (+ CI band)")
    parser.add_argument("--out", type=Path, default=None, help="write the fit as JSON")


def read_k_y(path: Path, k_col: str, y_col: str, metric: str | None = None) -> tuple[list[float], list[float]]:
    """Read two numeric columns of a CSV; errors name the file, the line and the column.

    The file must be UTF-8 text without a BOM, with unique column names; every K and y must be a finite number.
    A tidy file with a ``metric`` column keeps the rows of ``metric`` only (required when it holds several).
    """
    from rbencore_nav.core.strict_json import read_text

    reader = csv.DictReader(io.StringIO(read_text(path, "CSV"), newline=""))
    cols = reader.fieldnames or []
    dup = sorted({c for c in cols if cols.count(c) > 1})
    if dup:
        raise ValueError(f"{path}: column names {dup} appear twice")
    for col in (k_col, y_col):
        if col not in cols:
            raise ValueError(f"{path}: no column {col!r}; columns: {cols}")
    rows = [(reader.line_num, row) for row in reader]
    if "metric" in cols:
        names = list(dict.fromkeys(r["metric"] for _, r in rows))
        if metric is None and len(names) > 1:
            raise ValueError(f"{path}: holds {len(names)} metrics; choose one with --metric (e.g. {names[0]!r})")
        if metric is not None:
            if metric not in names:
                raise ValueError(f"{path}: no rows of metric {metric!r}; metrics: {names[:12]}")
            rows = [(n, r) for n, r in rows if r["metric"] == metric]
    elif metric is not None:
        raise ValueError(f"{path}: --metric given but the file has no 'metric' column; columns: {cols}")
    ks, ys = [], []
    for lineno, row in rows:
        for col, dest in ((k_col, ks), (y_col, ys)):
            try:
                value = float(row[col])
            except (TypeError, ValueError):
                raise ValueError(f"{path}:{lineno}: column {col!r}: {row[col]!r} is not a number") from None
            if not math.isfinite(value):
                raise ValueError(f"{path}:{lineno}: column {col!r}: {row[col]!r} is not finite")
            dest.append(value)
    return ks, ys


def _fit(args: argparse.Namespace, ks: list[float], ys: list[float]) -> ScalingFit:
    from rbencore_nav.metrics.scaling import fit_k_scaling, unfitted

    try:
        return fit_k_scaling(ks, ys, n_boot=args.n_boot, seed=args.seed, ci=args.ci)
    except RuntimeError as exc:  # non-convergence: a degenerate (flagged) result, not a crash
        logger.info("%s: %s", args.csv, exc)
        return unfitted(ks)
    except ValueError as exc:
        raise ValueError(f"{args.csv}: {exc}") from None


def _print_fit(fit: ScalingFit) -> None:
    if math.isfinite(fit.c):  # a flat fit prints a = 0 and b = nan (not identified), the log limit a = inf
        print(fit.formula(digits=4))
        r2 = "n/a" if not math.isfinite(fit.r2) else f"{fit.r2:.6f}"
        print(f"a = {fit.a:.6g}  b = {fit.b:.6g}  c = {fit.c:.6g}  R2 = {r2}  "
              f"(n = {fit.n_points} points, {fit.n_k} distinct K)")
    for name, (lo, hi) in fit.ci.items():
        print(f"  {name}: {fit.ci_level:.0%} CI [{lo:.6g}, {hi:.6g}]")
    print(f"CI: {fit.ci_method}")


def run(args: argparse.Namespace) -> int:
    """Fit, print, write the JSON / plot; exit 1 on a degenerate fit (flags on stderr), 2 on bad input."""
    from rbencore_nav.core.provenance import atomic_write_json, env_block
    from rbencore_nav.core.staging import check_output_dir

    for flag, path in (("--out", args.out), ("--plot", args.plot)):
        if path is not None:
            check_output_dir(path.parent, flag)
    ks, ys = read_k_y(args.csv, args.k_col, args.y_col, args.metric)
    fit = _fit(args, ks, ys)
    _print_fit(fit)
    config = {"csv": str(args.csv), "k_col": args.k_col, "y_col": args.y_col, "metric": args.metric,
              "n_boot": args.n_boot, "seed": args.seed, "ci": args.ci}
    if args.out:
        atomic_write_json(args.out, {"fit": fit.to_dict(), "config": config, "env": env_block(config)},
                          allow_nan=False)
        print(f"wrote {args.out}")
    if args.plot and "no_convergence" not in fit.degenerate:  # a refused fit draws its points, no curve
        _plot(fit, ks, ys, args)
    if fit.degenerate:
        print(f"rbencore-nav fit-scaling: degenerate fit of {args.csv}: {', '.join(fit.degenerate)} "
              "(see `rbencore-nav fit-scaling --help`)", file=sys.stderr)
        return 1
    return 0


def _plot(fit: ScalingFit, ks: list[float], ys: list[float], args: argparse.Namespace) -> None:
    from rbencore_nav.viz.scaling import plot_scaling
    from rbencore_nav.viz.study import metric_label, save_figure

    fig, _ = plot_scaling(fit, ks, ys, y_label=metric_label(args.metric) if args.metric else args.y_col)
    save_figure(fig, args.plot)
    print(f"wrote {args.plot}")
