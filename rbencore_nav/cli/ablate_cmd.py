"""Ablate the number of posterior samples K or the dropout rate d (paper Fig. 12, App. D).

Examples:
    rbencore-nav ablate --config configs/tiny_driving.yaml --param refine.k --values 2,4,8,16 --out runs/abl_k
    rbencore-nav ablate --config configs/nuscenes_av.yaml --param refine.k --values 8,12,16,32 --seeds 0,1 \\
        --out runs/abl_k
    rbencore-nav ablate --config configs/tiny_driving.yaml --param warmstart.d --values 0.1,0.3,0.5,0.7,0.9 \\
        --out runs/abl_d
    rbencore-nav fit-scaling runs/abl_k/ablation.csv --k-col k --y-col uniad_col_avg --plot fit.png

Per (value, seed): [warmstart] -> refine -> bootstrap -> predict on val -> UniAD / ST-P3 open-loop evaluation.
For ``refine.k`` one warmstart per seed is shared by every K. Seeds change training and sampling only; the
data are those of the config's seed. Re-running the same command resumes (finished stages are skipped).
Writes ``ablation.csv``, ``ablation.json`` and plots into ``--out``; prints a table and, for K, the fit
``y = (a/K)^b + c``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rbencore_nav.cli.recipe_args import show_config

HELP = "ablate refine.k (K-scaling fit) or warmstart.d: train, predict and evaluate per value"


def _csv_list(text: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return items


def _int_list(text: str) -> list[int]:
    try:
        return [int(t) for t in _csv_list(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="recipe YAML (configs/*.yaml); defaults apply when omitted")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value, e.g. --set train.max_steps=50 (repeatable)")
    p.add_argument("--param", help="parameter to ablate: refine.k or warmstart.d")
    p.add_argument("--values", type=_csv_list, help="comma-separated values, e.g. 2,4,8,16 or 0.1,0.5,0.9")
    p.add_argument("--seeds", type=_int_list, default=[0], help="comma-separated recipe seeds (default: 0)")
    p.add_argument("--out", type=Path, help="ablation folder (run folders, ablation.csv/json, plots)")
    p.add_argument("--data-root", type=Path, default=None,
                   help="where data and the tiny base model are cached (default: the --out folder)")
    p.add_argument("--fit-col", default="uniad_col_avg",
                   help="metric the K-scaling law is fitted to (default: %(default)s)")
    p.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples of the fit CI (default: 2000)")
    p.add_argument("--show-config", action="store_true", help="print every config field with its help and exit")


def format_table(report: Any) -> str:
    """Plain-text table of the rows (value, seed, UniAD / ST-P3 L2 and collision, parse failures, tokens, ESS)."""
    col = report.column
    head = [col, "seed", "uniad L2", "uniad col%", "stp3 L2", "stp3 col%", "L2 1s", "L2 2s", "L2 3s",
            "parse fail", "tokens", "ESS"]
    lines = [" | ".join(f"{h:>10}" for h in head)]
    for r in report.rows:
        m = r.metrics
        cells = [f"{r.value:g}", str(r.seed), *(f"{m[k]:.3f}" for k in (
            "uniad_l2_avg", "uniad_col_avg", "stp3_l2_avg", "stp3_col_avg", "uniad_l2_1s", "uniad_l2_2s",
            "uniad_l2_3s")), f"{r.n_parse_failed}/{r.n_samples}", f"{r.mean_tokens:.1f}", f"{r.mean_ess:.2f}"]
        lines.append(" | ".join(f"{c:>10}" for c in cells))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.show_config:
        return show_config()
    missing = [f"--{n}" for n in ("param", "values", "out") if getattr(args, n) is None]
    if missing:
        print(f"rbencore-nav ablate: error: {', '.join(missing)} required", file=sys.stderr)
        return 2
    from rbencore_nav.recipe.config import load_config
    from rbencore_nav.recipe.study import run_ablation

    try:
        cfg = load_config(args.config, args.overrides)
        report = run_ablation(cfg, args.out, param=args.param, values=args.values, seeds=args.seeds,
                              data_root=args.data_root, fit_col=args.fit_col, n_boot=args.n_boot)
    except (OSError, ValueError, KeyError) as exc:
        print(f"rbencore-nav ablate: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(report))
    if report.fit is not None:
        fit = report.fit
        r2 = "n/a" if fit.get("r2") is None else f"{fit['r2']:.4f}"
        flags = f"  (degenerate: {', '.join(fit['degenerate'])})" if fit.get("degenerate") else ""
        print(f"K scaling ({fit['y_col']}): {fit['formula']}  R2 = {r2}{flags}")
    elif report.fit_note:
        print(report.fit_note)
    for f in report.files:
        print(f"wrote {f}")
    return 0
