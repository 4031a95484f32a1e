"""``rbencore-nav convert highway``: record highway-env expert demonstrations with simulator-truth primitives.

Examples:
    rbencore-nav convert highway --out runs/highway --episodes 40 --steps 80 --seed 0 --workers 2
    rbencore-nav convert highway --out runs/hw_small --episodes 4 --steps 20 --env-id highway-fast-v0

Writes ``demos.jsonl`` / ``train.jsonl`` / ``dev.jsonl`` / ``test.jsonl``, ``images/``, ``eval_bundle/`` (the
held-out episodes' planning GT, for ``rbencore-nav eval --metric uniad --metric stp3 --gt DIR/eval_bundle --pred
preds.json``) and ``report.json``. A split without a held-out or a training episode is refused before any work
(exit 2, the message says how many episodes are needed).
"""

from __future__ import annotations

import argparse
import sys

from rbencore_nav.cli.contract import EXIT_INPUT, bounded_int, unit_fraction

HELP = "record highway-env expert demonstrations (embedded driving data)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--episodes", type=bounded_int(1), default=40, help="episodes to record (default 40)")
    parser.add_argument("--steps", type=bounded_int(1), default=80, help="demonstrations per episode at 2 Hz (default 80)")
    parser.add_argument("--seed", type=bounded_int(0), default=0, help="run seed (default 0)")
    parser.add_argument("--workers", type=bounded_int(1), default=2, help="processes; output does not depend on it")
    parser.add_argument("--env-id", default="highway-fast-v0", help="highway-env id (default highway-fast-v0)")
    parser.add_argument("--env-config", default=None, help="JSON object of env config overrides")
    parser.add_argument("--dev-fraction", type=unit_fraction, default=0.2,
                        help="fraction of episodes held out as the dev split (default 0.2)")
    parser.add_argument("--test-fraction", type=unit_fraction, default=0.0,
                        help="fraction of episodes (the last ones) held out as the test split (default 0)")


def run(args: argparse.Namespace) -> int:
    from rbencore_nav.core.staging import check_output_dir
    from rbencore_nav.core.strict_json import loads
    from rbencore_nav.datasets.highway.convert import generate_highway_demos, split_episodes

    config = loads(args.env_config, "--env-config", one_line=True) if args.env_config else None
    if config is not None and not isinstance(config, dict):
        raise SystemExit("--env-config must be a JSON object")
    try:
        split_episodes(args.episodes, args.dev_fraction, args.test_fraction)
    except ValueError as exc:
        raise SystemExit(f"convert highway: {exc}") from None
    if args.dev_fraction == 0 and args.test_fraction == 0:
        raise SystemExit("convert highway: --dev-fraction and --test-fraction are both 0: no held-out episode, so no "
                         "eval bundle; hold out at least one episode (e.g. --episodes 2 --dev-fraction 0.5)")
    check_output_dir(args.out)
    report = generate_highway_demos(args.out, n_episodes=args.episodes, steps_per_episode=args.steps, seed=args.seed,
                                    workers=args.workers, env_id=args.env_id, config=config,
                                    dev_fraction=args.dev_fraction, test_fraction=args.test_fraction)
    print(f"{report.n_demos} demonstrations ({report.n_train} train / {report.n_dev} dev / {report.n_test} test) from "
          f"{report.n_episodes} episodes in {report.timings['total']:.1f} s "
          f"({report.timings['demos_per_s']:.1f} demos/s); crashed episodes: {report.n_crashed_episodes}, "
          f"dropped steps: {report.n_dropped_steps}, without Experience: {report.n_no_experience}")
    for name, counts in report.label_distribution.items():
        total = sum(counts.values()) or 1
        print(f"  {name}: " + ", ".join(f"{k} {100 * v / total:.1f}%" for k, v in counts.items()))
    print(f"report: {report.out_dir}/report.json")
    if report.n_dev + report.n_test == 0 or report.bundle is None:
        held = report.split_episodes["dev"] + report.split_episodes["test"]
        print(f"rbencore-nav convert highway: error: no eval_bundle/ ({report.bundle_note or 'no held-out demonstrations'}"
              f"): the {held} held-out episode(s) gave no demonstration; give more --episodes (or larger "
              "--dev-fraction / --test-fraction)", file=sys.stderr)
        return EXIT_INPUT
    print(f"eval bundle: {report.bundle}")
    return 0
