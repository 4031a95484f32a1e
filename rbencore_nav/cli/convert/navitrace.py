"""Convert NaviTrace parquet into navigation demonstrations with VQA-generated reasoning primitives.

Writes ``OUT/images/`` (the scene images), ``OUT/demos.jsonl`` (one demonstration per sample and embodiment,
actions in normalised image coordinates, primitives parsed from the VQA answers), ``OUT/vqa.jsonl`` (raw
answers and parse results), ``OUT/report.json`` (counts per primitive, parse issues, failures, env block and
the ground-truth parquet path for scoring) and ``OUT/vqa_cache/`` (resumable answer cache). With ``--holdout F``
also ``OUT/split.json``: a seeded holdout of a fraction F of the *scenes* (samples sharing an image; no scene on
both sides) that the recipe (``data.split``) and ``eval --sample-ids OUT/split.json`` read.

Examples:
    rbencore-nav convert navitrace --parquet rbencore_nav/data/samples/navitrace --out runs/nt \\
        --backend precomputed --responses rbencore_nav/data/samples/navitrace/responses.jsonl
    rbencore-nav convert navitrace --parquet navitrace/ --split validation --out runs/nt --backend openai \\
        --base-url http://127.0.0.1:8000/v1 --model Qwen/Qwen3-VL-30B-A3B-Instruct
    rbencore-nav convert navitrace --parquet navitrace/ --out runs/nt --backend transformers \\
        --model-path /models/Qwen3-VL-8B-Instruct --batch-size 4
    rbencore-nav convert navitrace --parquet navitrace/ --out runs/navitrace --backend openai \\
        --base-url http://127.0.0.1:8000/v1 --model Qwen3-VL-30B-A3B-Instruct --holdout 0.2 --holdout-seed 0

Exit code 1 when the fraction of (sample, embodiment) keys the backend failed to answer exceeds
``--max-failed-frac`` (default 0: any failure).
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import Any

from rbencore_nav.cli.contract import bounded_int, nonneg_float, positive_float, unit_fraction
from rbencore_nav.datasets.navitrace.split import SCENE_KEYS

HELP = "NaviTrace parquet + VQA reasoning primitives -> demos.jsonl, images/, report.json"

logger = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the ``convert navitrace`` options on ``p``."""
    p.add_argument("--parquet", required=True, help="dataset folder (data/<split>-*.parquet) or one parquet file")
    p.add_argument("--split", default="validation", help="split to read; 'all' reads every split (default: %(default)s)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--backend", required=True, choices=("precomputed", "openai", "transformers"),
                   help="VQA backend")
    p.add_argument("--responses", help="precomputed: JSONL of {sample_id, embodiment, text}")
    p.add_argument("--base-url", help="openai: endpoint base URL, e.g. http://127.0.0.1:8000/v1")
    p.add_argument("--model", help="openai: model name")
    p.add_argument("--api-key-env", help="openai: environment variable holding the API key (none sent if unset)")
    p.add_argument("--concurrency", type=bounded_int(1), default=4, help="openai: requests in flight (default: %(default)s)")
    p.add_argument("--timeout", type=positive_float, default=120.0, help="openai: per-request timeout in s")
    p.add_argument("--retries", type=bounded_int(0), default=3, help="openai: retries per request (default: %(default)s)")
    p.add_argument("--model-path", help="transformers: local model folder (never downloaded)")
    p.add_argument("--max-new-tokens", type=bounded_int(1), default=2048, help="transformers/openai: answer token cap")
    p.add_argument("--temperature", type=nonneg_float, default=0.0, help="sampling temperature (0 = greedy)")
    p.add_argument("--batch-size", type=bounded_int(1), default=8, help="VQA requests per backend call (default: %(default)s)")
    p.add_argument("--cache", help="VQA answer cache folder (default: OUT/vqa_cache)")
    p.add_argument("--limit", type=bounded_int(1), help="read only the first N samples")
    p.add_argument("--max-failed-frac", type=unit_fraction, default=0.0,
                   help="exit 1 when more than this fraction of keys failed (default: %(default)s)")
    p.add_argument("--holdout", type=open_fraction, default=None, metavar="F",
                   help="write split.json holding out a fraction F in (0, 1) of the scenes (paper: 0.2)")
    p.add_argument("--holdout-seed", type=bounded_int(0), default=0, help="seed of the scene holdout (default: %(default)s)")
    p.add_argument("--scene-key", choices=SCENE_KEYS, default="image",
                   help="scene identity: SHA-256 of the encoded image bytes, or of the decoded pixels "
                        "(default: %(default)s)")


def open_fraction(text: str) -> float:
    """argparse ``type`` for a fraction in the open interval (0, 1)."""
    value = unit_fraction(text)
    if value in (0.0, 1.0):
        raise argparse.ArgumentTypeError(f"must be strictly between 0 and 1, got {text}")
    return value


def _backend_options(args: argparse.Namespace) -> dict[str, Any]:
    if args.backend == "precomputed":
        if not args.responses:
            raise SystemExit("convert navitrace: --backend precomputed needs --responses FILE")
        return {"responses": args.responses}
    if args.backend == "openai":
        if not (args.base_url and args.model):
            raise SystemExit("convert navitrace: --backend openai needs --base-url URL and --model NAME")
        return {"base_url": args.base_url, "model": args.model, "api_key_env": args.api_key_env,
                "concurrency": args.concurrency, "timeout_s": args.timeout, "retries": args.retries,
                "max_tokens": args.max_new_tokens, "temperature": args.temperature}
    if not args.model_path:
        raise SystemExit("convert navitrace: --backend transformers needs --model-path DIR")
    return {"model_path": args.model_path, "max_new_tokens": args.max_new_tokens, "temperature": args.temperature}


def run(args: argparse.Namespace) -> int:
    """Run the conversion; returns the exit code."""
    from rbencore_nav.core.staging import check_output_dir
    from rbencore_nav.datasets.navitrace.convert import convert_navitrace
    from rbencore_nav.vqa.backends import make_vqa_backend

    check_output_dir(args.out)
    options = _backend_options(args)
    config = {"parquet": args.parquet, "split": args.split, "out": args.out, "backend": args.backend,
              "backend_options": options, "cache": args.cache, "limit": args.limit, "batch_size": args.batch_size,
              "max_failed_frac": args.max_failed_frac, "holdout": args.holdout, "holdout_seed": args.holdout_seed,
              "scene_key": args.scene_key}
    logger.info("convert navitrace: %s", json.dumps(config, sort_keys=True))
    backend = make_vqa_backend(args.backend, **options)
    result = convert_navitrace(args.parquet, args.out, backend, split=None if args.split == "all" else args.split,
                               cache_dir=args.cache, limit=args.limit, batch_size=args.batch_size, config=config,
                               holdout=args.holdout, holdout_seed=args.holdout_seed, scene_key=args.scene_key)
    vqa = result.report["vqa"]
    print(f"samples {result.n_samples}  demos {result.n_demos}  answered {vqa['n_answered']} "
          f"(cached {vqa['n_cached']}, backend calls {vqa['n_backend_calls']})  failed {vqa['n_failed']}  "
          f"fully parsed {vqa['n_fully_parsed']}")
    for name, c in vqa["per_primitive"].items():
        print(f"  {name:<16} present {c['present']:>4}  missing {c['missing']:>4}  repeated {c['repeated']:>3}  "
              f"unclosed {c['unclosed']:>3}")
    held = result.report.get("holdout")
    if held:
        print(f"holdout {held['holdout']} of scenes (seed {held['seed']}, scene key {held['scene_key']}): "
              f"test {held['test']['n_scenes']} scenes / {held['test']['n_samples']} samples, "
              f"train {held['train']['n_scenes']} scenes / {held['train']['n_samples']} samples")
    print(f"wrote {result.out_dir}/demos.jsonl, images/, vqa.jsonl, report.json" + (", split.json" if held else ""))
    n_keys = max(1, vqa["n_keys"])
    if vqa["n_failed"] / n_keys > args.max_failed_frac:
        logger.error("%d of %d VQA keys failed (> %.3f); see report.json", vqa["n_failed"], n_keys,
                     args.max_failed_frac)
        return 1
    return 0
