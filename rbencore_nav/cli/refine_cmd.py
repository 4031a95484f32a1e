"""Refine the training demonstrations' reasoning with the warmstarted model (paper Alg. 2).

Examples:
    rbencore-nav refine --config configs/tiny_highway.yaml --warm-run runs/warm --run-dir runs/refine
    torchrun --nproc_per_node=2 -m rbencore_nav.cli.main refine --config C --warm-run W --run-dir R

K posterior samples per demonstration, importance weights log p(Z,A|C) - log q(Z|C,A), one trace resampled
from Cat(w). Writes ``refined.jsonl`` incrementally (resumable after a kill: re-run the same command),
``primitive_stats.json`` (raw / refined frequencies, information-benefit estimates) and ``stage.json``.
Under torchrun each rank refines its shard; rank 0 merges (same refined set as one process).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rbencore_nav.cli.recipe_args import (
    add_overwrite_argument,
    add_recipe_arguments,
    load_recipe,
    memory_check,
    show_config,
)

HELP = "refine reasoning traces by importance resampling (Alg. 2)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_recipe_arguments(p)
    p.add_argument("--warm-run", type=Path, help="run directory of the warmstart stage")
    p.add_argument("--run-dir", type=Path, help="output run directory")
    add_overwrite_argument(p, "refinement made with another config, warm start or data")


def run(args: argparse.Namespace) -> int:
    if args.show_config:
        return show_config(args)
    if args.warm_run is None or args.run_dir is None:
        raise SystemExit("--warm-run and --run-dir are required")
    from rbencore_nav.cli.outputs import check_run_dir
    from rbencore_nav.recipe.config import load_config
    from rbencore_nav.recipe.stages import adapter_digest, locked_run_folder, run_refine

    memory_check(args, load_config(args.config, args.overrides), "refine")  # a bad config / no fit: before any work
    check_run_dir(args.run_dir)
    if not Path(args.warm_run).is_dir():
        raise FileNotFoundError(f"--warm-run {args.warm_run}: no such run folder (train --stage warmstart first)")
    adapter_digest(args.warm_run)  # names the folder when it holds no trained adapter

    with locked_run_folder(Path(args.run_dir)):  # a second process on this run folder is refused before any work
        cfg, data, _ = load_recipe(args, need_base=False)
        result = run_refine(cfg, args.warm_run, args.run_dir, data, overwrite=args.overwrite)
    if result.refined is None:
        return 0  # non-zero ranks
    out = result.record
    rows = out["primitive_stats"].get("primitives", out["primitive_stats"])
    print(json.dumps({"n_demos": out["n_demos"], "k": out["k"], "world_size": out["world_size"],
                      "primitives": rows}, indent=1, default=str))
    return 0
