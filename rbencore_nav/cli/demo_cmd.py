"""Run the whole R&B-EnCoRe recipe on embedded highway-env data with the tiny model (CPU, offline).

Examples:
    rbencore-nav demo                       # <= 10 minutes on 2 cores; writes runs/demo/summary.{json,md}
    rbencore-nav demo --long                # a stronger run (configs/tiny_highway_long.yaml)
    rbencore-nav demo --set refine.k=8 --out runs/demo_k8
    rbencore-nav demo --config tiny_driving --out runs/demo_driving   # the bundled nuScenes-format sample

Stages: highway-env expert data -> warmstart (reasoning dropout) -> refine (K posterior samples, SIR) ->
bootstrap; baselines no-reasoning, all-primitives, random-primitives (the warmstarted prior) and constant
velocity; open-loop UniAD / ST-P3 evaluation; a short closed-loop run. Finished stages are skipped when the
command is re-run with the same config (delete the output folder to start over).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "run the whole recipe on embedded data with the tiny model"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default: %(default)s)")
    p.add_argument("--long", action="store_true", help="the bigger configuration configs/tiny_highway_long.yaml (estimated ~2 h on 2 cores)")
    p.add_argument("--config", type=Path, help="use this recipe YAML instead of configs/tiny_highway.yaml")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value (repeatable)")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop run")


def run(args: argparse.Namespace) -> int:
    from rbencore_nav.recipe.demo import run_demo

    s = run_demo(args.out, long=args.long, config=args.config, overrides=args.overrides,
                 closed_loop=not args.no_closed_loop)
    print(f"\nR&B-EnCoRe demo: {s['n_train']} train / {s['n_val']} val demonstrations (UniAD metric, L2 in m, "
          "collision in %)\n")
    print(s["table_markdown"])
    print("\nRefined primitive frequencies (warmstart rate 1 - d):\n")
    print(s["frequency_markdown"])
    print(f"\nWall time per stage (s): {json.dumps(s['timings_s'])}")
    print(f"\n{s['caveat']}\nOutputs: {args.out}/summary.json, summary.md, {Path(s['plot']).name}")
    return 0
