"""Generate reasoning + action for evaluation demonstrations with a trained run.

Examples:
    rbencore-nav predict --run-dir runs/boot --demos runs/data_cache/data/highway/val.jsonl --out runs/boot/pred
    rbencore-nav predict --run-dir runs/boot --demos val.jsonl --out pred_forced --mode forced
    rbencore-nav predict --mode zeroshot --base /models/Qwen3-VL-4B-Instruct --demos val.jsonl --out pred_zs
    rbencore-nav eval --metric uniad --metric stp3 --pred runs/boot/pred/predictions.jsonl --gt <eval bundle>
    rbencore-nav predict --run-dir runs/nt/bootstrap --demos runs/navitrace/demos.jsonl \\
        --sample-ids runs/navitrace/split.json --out runs/nt/pred     # NaviTrace: the held-out scenes only

Writes ``predictions.jsonl`` (driving: token, trajectory, parse_failed; NaviTrace: sample_id, embodiment, trace), ``per_sample.jsonl``
(text, generated tokens, latency, parse failure) and ``predict.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "predict actions (with or without action forcing) for evaluation demonstrations"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-dir", type=Path, help="trained run directory (contains adapter/); not with zeroshot")
    p.add_argument("--base", type=Path, help="zeroshot: the base checkpoint folder (answers without any adapter)")
    p.add_argument("--demos", type=Path, required=True, help="demonstrations JSONL to predict")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--mode", choices=["reason", "forced", "noreason", "zeroshot"], default="reason",
                   help="reason: reasoning then action; forced: action forcing; noreason: the no-reasoning "
                        "format; zeroshot: the base checkpoint with a native chain-of-thought prompt "
                        "(default: %(default)s)")
    p.add_argument("--max-new-tokens", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--limit", type=int, default=0, help="predict only the first N demonstrations")
    p.add_argument("--sample-ids", default=None, metavar="IDS_OR_FILE",
                   help="navigation: predict only demonstrations of these samples (meta.sample_id): a split.json "
                        "(its test side; SPLIT.json:train for the other), a file with one id per line, or a,b,c")


def run(args: argparse.Namespace) -> int:
    from rbencore_nav.recipe.data import load_demos_jsonl
    from rbencore_nav.recipe.predict import predict_run, predict_zero_shot

    if (args.mode == "zeroshot") != (args.base is not None) or (args.mode == "zeroshot") == (args.run_dir is not None):
        raise SystemExit("predict: give --run-dir (a trained run) or, with --mode zeroshot, --base (a checkpoint)")
    demos = load_demos_jsonl(args.demos)
    if args.sample_ids:
        from rbencore_nav.datasets.navitrace.split import parse_id_list

        wanted = set(parse_id_list(args.sample_ids))
        demos = [d for d in demos if d.meta.get("sample_id") in wanted]
        if not demos:
            raise ValueError(f"--sample-ids {args.sample_ids}: no demonstration of {args.demos} belongs to them")
    if args.limit:
        demos = demos[: args.limit]
    if args.mode == "zeroshot":
        summary = predict_zero_shot(args.base, demos, args.out, max_new_tokens=args.max_new_tokens,
                                    batch_size=args.batch_size)
    else:
        summary = predict_run(args.run_dir, demos, args.out, mode=args.mode, max_new_tokens=args.max_new_tokens,
                              batch_size=args.batch_size)
    print(json.dumps(summary, indent=1, default=str))
    return 0
