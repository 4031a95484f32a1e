"""Fit the posterior-sample scaling law ``y = (a/K)^b + c`` to a CSV of (K, y) points.

Examples:
    rbencore-nav fit-scaling rbencore_nav/data/samples/k_vs_collision.csv --y-col collision
    rbencore-nav fit-scaling rbencore_nav/data/samples/k_vs_collision.csv --k-col K --y-col collision \\
        --y-label "collision rate (%)" --y-range 0,100 --plot --out runs/fit
    rbencore-nav fit-scaling runs/abl_k/ablation.csv --metric uniad.collision.avg --plot --out runs/abl_k/fit

``--out DIR`` writes ``fit.json`` and, with ``--plot``, ``k_scaling.png`` and ``k_scaling.pdf``.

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
    parser.add_argument("--plot", action="store_true",
                        help="also draw points + fit (+ CI band) into --out as k_scaling.png and .pdf")
    parser.add_argument("--y-label", default=None, metavar="TEXT",
                        help="the plot's y label: name the quantity and its unit, e.g. 'collision rate (%%)' "
                             "(default: the metric's label for --metric, else the --y-col name)")
    parser.add_argument("--y-range", type=_range, default=None, metavar="LO,HI",
                        help="the range the metric lies in, e.g. 0,100 for a percentage: the plotted band stays "
                             "inside it (the legend says when it is cut); default: the --metric's unit, else none")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output folder: fit.json (and the plot with --plot)")


def _range(text: str) -> tuple[float, float]:
    """``LO,HI`` (``inf`` allowed) with LO < HI."""
    parts = text.split(",")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI (two numbers), got {text!r}") from None
    if not lo < hi:
        raise argparse.ArgumentTypeError(f"expected LO < HI, got {text!r}")
    return lo, hi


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

    if args.plot and args.out is None:
        raise ValueError("--plot writes into --out DIR: give --out")
    if args.out is not None:
        if args.out.suffix.lower() in (".json", ".png", ".pdf", ".svg"):
            raise ValueError(f"--out {args.out}: is a folder (fit.json and the plot go into it); "
                             f"e.g. --out {args.out.with_suffix('')}")
        check_output_dir(args.out, "--out")
    ks, ys = read_k_y(args.csv, args.k_col, args.y_col, args.metric)
    fit = _fit(args, ks, ys)
    _print_fit(fit)
    config = {"csv": str(args.csv), "k_col": args.k_col, "y_col": args.y_col, "metric": args.metric,
              "n_boot": args.n_boot, "seed": args.seed, "ci": args.ci}
    if args.out:
        atomic_write_json(args.out / "fit.json", {"fit": fit.to_dict(), "config": config, "env": env_block(config)},
                          allow_nan=False)
        print(f"wrote {args.out / 'fit.json'}")
    if args.plot and "no_convergence" not in fit.degenerate:  # a refused fit draws its points, no curve
        _plot(fit, ks, ys, args)
    if fit.degenerate:
        print(f"rbencore-nav fit-scaling: degenerate fit of {args.csv}: {', '.join(fit.degenerate)} "
              "(see `rbencore-nav fit-scaling --help`)", file=sys.stderr)
        return 1
    return 0


def _plot(fit: ScalingFit, ks: list[float], ys: list[float], args: argparse.Namespace) -> None:
    from rbencore_nav.viz.scaling import plot_scaling
    from rbencore_nav.viz.study import metric_label, metric_range
    from rbencore_nav.viz.style import save_figure

    unit = _tidy_unit(args) if args.metric else ""
    label = args.y_label or (metric_label(args.metric, unit) if args.metric else args.y_col)
    y_range = args.y_range or (metric_range(unit) if unit else None)
    fig, _ = plot_scaling(fit, ks, ys, y_label=label, y_range=y_range)
    for path in save_figure(fig, args.out / "k_scaling.png"):
        print(f"wrote {path}")


def _tidy_unit(args: argparse.Namespace) -> str:
    """The ``unit`` column of the tidy CSV's ``--metric`` rows (``ablation.csv`` has one), else ``""``."""
    from rbencore_nav.core.strict_json import read_text

    rows = [r for r in csv.DictReader(io.StringIO(read_text(args.csv, "CSV"), newline=""))
            if r.get("metric") == args.metric]
    units = {r.get("unit") or "" for r in rows}
    return units.pop() if len(units) == 1 else ""
