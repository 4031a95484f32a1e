"""Train one stage of the recipe (or a baseline) into a run directory.

Examples (``--config`` takes a path or a shipped config's name: tiny_highway, tiny_driving, nuscenes_av, ...):
    rbencore-nav train --stage warmstart --config tiny_driving --run-dir runs/warm --set train.max_steps=50
    rbencore-nav train --stage warmstart --config configs/tiny_highway.yaml --run-dir runs/warm
    rbencore-nav train --stage bootstrap --config configs/tiny_highway.yaml --run-dir runs/boot \\
        --refined runs/refine/refined.jsonl
    rbencore-nav train --stage noreason --config configs/tiny_highway.yaml --run-dir runs/noreason
    rbencore-nav train --stage all_noreason --config configs/tiny_highway.yaml --run-dir runs/all_noreason \\
        --parent runs/all               # the all-primitives run post-trained without reasoning
    torchrun --nproc_per_node=4 -m rbencore_nav.cli.main train --stage warmstart --config configs/nuscenes_av.yaml \\
        --run-dir runs/av_warm          # DDP through the HF Trainer; FSDP: configs/accelerate_fsdp.yaml

Stages: warmstart (joint prior/posterior on reasoning dropout), bootstrap (fresh adapter on refined traces),
all (baseline: every primitive), noreason (baseline), all_noreason (baseline: the ``all`` run continued on
reasoning-free sequences, evaluated with action forcing). The ``random`` baseline is the warmstart run itself; the
zero-shot baseline needs no training (``rbencore-nav predict --mode zeroshot``).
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

STAGES = ("warmstart", "bootstrap", "all", "noreason", "all_noreason")
HELP = "train a stage: warmstart | bootstrap | all | noreason | all_noreason"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_recipe_arguments(p)
    p.add_argument("--stage", choices=STAGES, default=None,
                   help=f"the stage to train (required): {' | '.join(STAGES)}")
    p.add_argument("--run-dir", type=Path, help="output run directory (adapter, stage.json, logs)")
    p.add_argument("--refined", type=Path, help="refined.jsonl from `rbencore-nav refine` (stage bootstrap)")
    p.add_argument("--parent", type=Path, help="run directory of the stage this one continues (all_noreason: the "
                   "all run)")
    add_overwrite_argument(p, "stage made with another config or other inputs")


def run(args: argparse.Namespace) -> int:
    if args.show_config:
        return show_config(args)
    if args.stage is None:
        raise SystemExit(f"--stage is required: one of {', '.join(STAGES)}")
    if args.run_dir is None:
        raise SystemExit("--run-dir is required")
    if args.stage == "bootstrap" and args.refined is None:
        raise SystemExit("--stage bootstrap needs --refined runs/<refine>/refined.jsonl")
    from rbencore_nav.cli.outputs import check_inputs, check_run_dir
    from rbencore_nav.recipe.config import load_config

    memory_check(args, load_config(args.config, args.overrides), "train")  # a bad config / no fit: before any work
    check_run_dir(args.run_dir)
    check_inputs(refined=args.refined)
    if args.parent is not None and not (Path(args.parent) / "adapter").is_dir():
        raise FileNotFoundError(f"--parent {args.parent}: no adapter/ (train that stage first)")
    from rbencore_nav.recipe.stages import RefinedTraces, locked_run_folder, run_train_stage

    with locked_run_folder(Path(args.run_dir)):  # a second process on this run folder is refused before any work
        cfg, data, base = load_recipe(args)
        result = run_train_stage(cfg, args.stage, args.run_dir, data, base,
                                 refined=RefinedTraces.read(args.refined) if args.refined else None,
                                 parent=args.parent, overwrite=args.overwrite)
    rec = result.record
    tr = rec["train"]
    print(json.dumps({"stage": rec["stage"], "run_dir": str(args.run_dir), "reused": result.reused,
                      "n_sequences": rec["n_sequences"],
                      "steps": tr["steps"], "epochs": round(tr["epochs"], 3), "runtime_s": round(tr["runtime_s"], 1),
                      "final_loss": tr["loss_curve"][-1][1] if tr["loss_curve"] else None}, indent=1))
    return 0
