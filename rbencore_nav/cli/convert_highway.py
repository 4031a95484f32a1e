"""``rbencore-nav convert highway``: record highway-env expert demonstrations with simulator-truth primitives.

Examples:
    rbencore-nav convert highway --out runs/highway --episodes 40 --steps 80 --seed 0 --workers 2
    rbencore-nav convert highway --out runs/hw_small --episodes 4 --steps 20 --env-id highway-fast-v0

Writes ``demos.jsonl`` / ``train.jsonl`` / ``val.jsonl``, ``images/``, ``eval_bundle/`` (the held-out episodes'
planning GT, for ``rbencore-nav eval --metric uniad --metric stp3 --gt DIR/eval_bundle --pred preds.json``) and
``report.json``. A split without a held-out episode (too few ``--episodes`` for ``--val-fraction``) is refused
before any work (exit 2, the message says how many episodes are needed).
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
    parser.add_argument("--val-fraction", type=unit_fraction, default=0.2, help="fraction of episodes held out (default 0.2)")


def check_split(n_episodes: int, val_fraction: float) -> None:
    """Refuse a split that holds out no episode: ``ValueError`` naming the smallest ``--episodes`` that works."""
    from rbencore_nav.sim.highway_data import val_episodes

    if val_episodes(n_episodes, val_fraction):
        return
    need = next((n for n in range(n_episodes + 1, 10_001) if val_episodes(n, val_fraction)), None)
    fix = (f"give --episodes {need} or more" if need is not None else "give --val-fraction > 0")
    raise ValueError(f"--episodes {n_episodes} with --val-fraction {val_fraction:g} holds out no episode, so there "
                     f"would be no validation demonstrations and no eval_bundle/; {fix}")


def run(args: argparse.Namespace) -> int:
    from rbencore_nav.core.staging import check_output_dir
    from rbencore_nav.core.strict_json import loads
    from rbencore_nav.sim.highway_data import generate_highway_demos, val_episodes

    config = loads(args.env_config, "--env-config", one_line=True) if args.env_config else None
    if config is not None and not isinstance(config, dict):
        raise SystemExit("--env-config must be a JSON object")
    check_output_dir(args.out)
    check_split(args.episodes, args.val_fraction)
    report = generate_highway_demos(args.out, n_episodes=args.episodes, steps_per_episode=args.steps, seed=args.seed,
                                    workers=args.workers, env_id=args.env_id, config=config,
                                    val_fraction=args.val_fraction)
    print(f"{report.n_demos} demonstrations ({report.n_train} train / {report.n_val} val) from "
          f"{report.n_episodes} episodes in {report.timings['total']:.1f} s "
          f"({report.timings['demos_per_s']:.1f} demos/s); crashed episodes: {report.n_crashed_episodes}, "
          f"dropped steps: {report.n_dropped_steps}, without Experience: {report.n_no_experience}")
    for name, counts in report.label_distribution.items():
        total = sum(counts.values()) or 1
        print(f"  {name}: " + ", ".join(f"{k} {100 * v / total:.1f}%" for k, v in counts.items()))
    print(f"report: {report.out_dir}/report.json")
    if report.n_val == 0 or report.bundle is None:
        print(f"rbencore-nav convert highway: error: no eval_bundle/ ({report.bundle_note or 'no val demonstrations'}"
              f"): the {len(val_episodes(args.episodes, args.val_fraction))} held-out episode(s) gave no "
              f"demonstration; give more --episodes (or a larger --val-fraction)", file=sys.stderr)
        return EXIT_INPUT
    print(f"eval bundle: {report.bundle}")
    return 0
