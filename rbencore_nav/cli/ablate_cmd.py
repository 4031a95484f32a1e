"""Ablation studies (paper Figs. 4, 9-12): sweep one config field over values x refinement seeds, resumably.

Examples:
    rbencore-nav ablate --config configs/tiny_driving.yaml --param refine.k --values 1,2,4,8 --out runs/abl_k
    rbencore-nav ablate --config configs/nuscenes_av.yaml --param refine.k --values 4,8,12,16,32 --seeds 0,1,2 \\
        --out runs/abl_k
    rbencore-nav ablate --config configs/nuscenes_av.yaml --param refine.seed --values 0-31 --out runs/abl_seeds
    rbencore-nav ablate --config configs/tiny_driving.yaml --param warmstart.d --values 0.1,0.3,0.5,0.7,0.9 \\
        --out runs/abl_d
    rbencore-nav plot study runs/abl_k                      # redraw the figures
    rbencore-nav fit-scaling runs/abl_k/ablation.csv --metric uniad.collision.avg

Each (value, seed) is a cell folder under ``--out/cells``: refine -> bootstrap -> predict on val -> evaluation
with the config's presets (``eval.metrics``). Seeds are refinement seeds: one warm start (trained with the
config's seed) is shared unless the swept field changes it (``warmstart.*``, ``train.*``, ...: one per value).
Re-running the same command reuses finished cells; a changed value or config re-runs only the affected steps.
One progress line per cell (``-v`` shows the INFO lines; a bar with ETA on a terminal). Writes
``ablation.csv`` (tidy), ``ablation.json`` and the figures. For ``refine.k`` the law ``y = (a/K)^b + c`` is fitted
(``--fit-metric``); a refused or degenerate fit exits 1 (every file is still written).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rbencore_nav.cli.contract import EXIT_OK, EXIT_THRESHOLD
from rbencore_nav.cli.recipe_args import show_config

HELP = "sweep a config field (refine.k, warmstart.d, refine.seed, ...) over values x seeds; resumable"


def _csv_list(text: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    out: list[str] = []
    for t in items:  # integer ranges: 0-31
        lo, sep, hi = t.partition("-")
        if sep and lo.isdigit() and hi.isdigit():
            out += [str(i) for i in range(int(lo), int(hi) + 1)]
        else:
            out.append(t)
    return out


def _int_list(text: str) -> list[int]:
    try:
        return [int(t) for t in _csv_list(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rbencore-nav ablate``."""
    p.add_argument("--config", type=Path, help="recipe YAML: a path, or a shipped config by name (e.g. nuscenes_av, "
                   "tiny_driving); defaults apply when omitted")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value, e.g. --set train.max_steps=50 (repeatable)")
    p.add_argument("--param", help="config field to sweep (refine.k, warmstart.d, refine.temperature, ...) or "
                   "refine.seed (values are refinement seeds)")
    p.add_argument("--values", type=_csv_list, help="comma-separated values (integer ranges like 0-31 allowed)")
    p.add_argument("--seeds", type=_int_list, default=[0], help="comma-separated refinement seeds (default: 0)")
    p.add_argument("--out", type=Path, help="study folder (cells, ablation.csv/json, figures)")
    p.add_argument("--data-root", type=Path, default=None,
                   help="where data and the tiny base model are cached (default: the --out folder)")
    p.add_argument("--fit-metric", default=None,
                   help="metric of the K-scaling fit (default: <first eval preset>.collision.avg)")
    p.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples of the fit CI (default: 2000)")
    p.add_argument("--no-baselines", action="store_true", help="skip the baseline methods (reference lines)")
    p.add_argument("--warmstart-per-seed", action="store_true",
                   help="train one warm start per seed too (default: one shared warm start, the paper's protocol)")
    p.add_argument("--refuse-changed", action="store_true",
                   help="refuse (exit 2) instead of re-running a cell step whose config or inputs changed")
    p.add_argument("--show-config", action="store_true", help="print every config field with its help and exit")
    p.add_argument("--no-memory-check", action="store_true",
                   help="on CUDA, run even when a cell's train / refine phase exceeds the GPU's free memory")


def format_table(report: Any, metrics: list[str]) -> str:
    """The study's console table (:func:`rbencore_nav.evaluation.tables.render_rich`): one row per cell with its
    value, seed, whether it was reused, the given metrics, fallbacks / samples and the mean ESS."""
    from rbencore_nav.evaluation.tables import TableData, format_number, render_rich

    rows = tuple((str(c["value"]), str(c["seed"]), "yes" if c["reused"] else "no",
                  *(format_number(c["metrics"].get(m), 3, missing="-") for m in metrics),
                  f"{c['counts']['n_fallback']}/{c['counts']['n_samples']}", f"{c['mean_ess']:.2f}")
                 for c in report.cells)
    return render_rich(TableData(f"ablation of {report.param}", ("value", "seed", "reused", *metrics, "fallback",
                                                                  "ESS"), 3, rows))


def _print_fit(fit: Any) -> None:
    if fit.get("formula"):
        r2 = "n/a" if fit.get("r2") is None else f"{fit['r2']:.4f}"
        print(f"K scaling ({fit['metric']}): {fit['formula']}  R2 = {r2}")
        for name, (lo, hi) in fit.get("ci", {}).items():
            print(f"  {name}: {fit['ci_level']:.0%} CI [{lo}, {hi}]")


def run(args: argparse.Namespace) -> int:
    """Run the study and print its table, the fit and the written files; exit 1 on a refused/degenerate fit."""
    if args.show_config:
        return show_config()
    missing = [f"--{n}" for n in ("param", "values", "out") if getattr(args, n) is None]
    if missing:
        print(f"rbencore-nav ablate: error: {', '.join(missing)} required", file=sys.stderr)
        return 2
    from rbencore_nav.cli.recipe_args import memory_check
    from rbencore_nav.recipe.config import load_config
    from rbencore_nav.recipe.study import aggregate_metrics, check_values, run_study, value_config

    cfg = load_config(args.config, args.overrides)
    for value in check_values(cfg, args.param, args.values):  # every cell's train / refine phases, before any work
        memory_check(args, value_config(cfg, args.param, value), "train", "refine")
    report = run_study(cfg, args.out, param=args.param, values=args.values, seeds=args.seeds,
                       data_root=args.data_root, fit_metric=args.fit_metric, n_boot=args.n_boot,
                       baselines=not args.no_baselines, warmstart_per_seed=args.warmstart_per_seed,
                       overwrite=not args.refuse_changed)
    presets = list(dict.fromkeys(m.split(".")[0] for c in report.cells[:1] for m in c["metrics"]))
    print(format_table(report, aggregate_metrics(report.cells, presets)), end="")
    print(f"{len(report.cells)} cells: {report.n_reused} reused, {len(report.cells) - report.n_reused} run")
    for f in report.files:
        print(f"wrote {f}")
    if report.fit is not None:
        _print_fit(report.fit)
        if not report.fit_ok:
            from rbencore_nav.metrics.scaling import FLAG_MEANING

            flags = ", ".join(report.fit["degenerate"])
            note = f": {report.fit['note']}" if report.fit["note"] != flags else ""
            for flag in report.fit["degenerate"]:
                print(f"  {flag}: {FLAG_MEANING.get(flag, flag)}")
            print(f"rbencore-nav ablate: K-scaling fit of {report.fit['metric']} refused or degenerate: "
                  f"{flags}{note} (see `rbencore-nav fit-scaling --help`)",
                  file=sys.stderr)
            return EXIT_THRESHOLD
    return EXIT_OK
