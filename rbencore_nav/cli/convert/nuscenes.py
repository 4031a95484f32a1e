"""``rbencore-nav convert nuscenes``: Agent-Driver ``data_samples_*.json`` -> demos.jsonl + report + eval bundle.

Examples:
    rbencore-nav convert nuscenes --annotations rbencore_nav/data/samples/nuscenes/data_samples_val.json \\
        --split-file rbencore_nav/data/samples/nuscenes/split.json --split val \\
        --images-dir rbencore_nav/data/samples/nuscenes/images --out runs/nusc_val
    rbencore-nav convert nuscenes --annotations data_samples_val.json --dataroot /data/nuscenes \\
        --version v1.0-trainval --out runs/nusc_val --skip-invalid --limit 500

Writes ``OUT/demos.jsonl`` (one Demonstration per line; image paths relative to OUT when inside it, else
absolute), ``OUT/report.json`` (per-primitive present/absent counts, skipped records, provenance) and
``OUT/eval_bundle/`` (planning GT) when every record has box annotations or ``--dataroot`` is given.

Every record needs a non-empty ``token``, a non-empty text ``ego`` (the context: current state and history)
and a planned trajectory (``planning_target`` or ``ego_fut_traj``). Exit codes: 1 when the skipped fraction
exceeds ``--max-invalid-frac``; 2 on a malformed record without ``--skip-invalid`` (the message names the
file, token and field), an empty annotation list, a split that selects no record, or an unusable ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys

from rbencore_nav.cli.contract import bounded_int, unit_fraction

HELP = "convert Agent-Driver nuScenes language annotations"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--annotations", required=True, help="data_samples_{train,val}.json (list or concatenated)")
    parser.add_argument("--split-file", default=None, help="split.json; keep only the tokens of --split")
    parser.add_argument("--split", default="val", help="split name in --split-file (default: val)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--images-dir", default=None, help="folder with <token>.jpg front-camera images")
    src.add_argument("--dataroot", default=None, help="nuScenes dataroot (needs the optional nuscenes-devkit)")
    parser.add_argument("--version", default="v1.0-trainval", help="nuScenes version for --dataroot")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--skip-invalid", action="store_true", help="skip and count malformed records")
    parser.add_argument("--limit", type=bounded_int(1), default=None, help="convert a seeded random subset of N records")
    parser.add_argument("--seed", type=bounded_int(0), default=0, help="seed of the --limit subset (default: 0)")
    parser.add_argument("--max-invalid-frac", type=unit_fraction, default=0.05,
                        help="exit 1 when more than this fraction of records is skipped (default: 0.05)")
    parser.add_argument("--allow-external-paths", action="store_true",
                        help="accept front images that resolve (symlinks followed) outside --images-dir / --dataroot")
    parser.add_argument("--json", action="store_true", help="print the full report as JSON")


def run(args: argparse.Namespace) -> int:
    from rbencore_nav.core.staging import check_output_dir
    from rbencore_nav.datasets.nuscenes.convert import convert_nuscenes

    check_output_dir(args.out)
    report = convert_nuscenes(args.annotations, split_file=args.split_file, split=args.split,
                              images_dir=args.images_dir, dataroot=args.dataroot, out_dir=args.out,
                              skip_invalid=args.skip_invalid, limit=args.limit, seed=args.seed,
                              version=args.version, allow_external_paths=args.allow_external_paths)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        _print_summary(report)
    attempted = report.n_converted + report.n_skipped  # records without a valid token are never "selected"
    frac = report.n_skipped / max(attempted, 1)
    if frac > args.max_invalid_frac:
        print(f"rbencore-nav convert nuscenes: {report.n_skipped} of {attempted} records skipped "
              f"({frac:.1%} > --max-invalid-frac {args.max_invalid_frac:.1%})", file=sys.stderr)
        return 1
    return 0


def _print_summary(report) -> None:  # noqa: ANN001 - ConversionReport, imported lazily
    print(f"records: {report.n_records}  selected: {report.n_selected}  converted: {report.n_converted}  "
          f"skipped: {report.n_skipped}")
    print(f"{'primitive':<20} {'source':<18} {'present':>8} {'absent':>7}  reasons")
    for name, s in report.primitives.items():
        reasons = "; ".join(f"{r} ({n})" for r, n in s["absent_reasons"].items())
        print(f"{name:<20} {s['source']:<18} {s['present']:>8} {s['absent']:>7}  {reasons}")
    for item in report.skipped[:10]:
        print(f"skipped {item['token']} [{item['field']}]: {item['reason']}")
    print(f"images: {report.images['found']} ({report.images['source']})")
    bundle = report.eval_bundle
    print(f"eval bundle: {bundle['path']} ({bundle.get('n_tokens', 0)} tokens)" if bundle.get("path")
          else f"eval bundle: not written ({bundle.get('reason')})")
    print(f"wrote {report.outputs['demos']} and {report.outputs['report']}")
