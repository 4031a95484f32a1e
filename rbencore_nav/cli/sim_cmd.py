"""``rbencore-nav sim closed-loop``: closed-loop evaluation of planners in highway-env.

Examples:
    rbencore-nav sim closed-loop --planner expert --planner constant-velocity --episodes 20 --duration 30 --out runs/cl
    rbencore-nav sim closed-loop --run-dir runs/tiny_driving --action-forcing --episodes 20 --out runs/cl_model

ContinuousAction at 10 Hz, pure-pursuit tracking, replanning every 0.5 s, all live episodes batched per tick.
Writes ``closed_loop.json`` (one report per planner, with params, counts and the env block), ``closed_loop.csv``
(one row per planner; rates in %, as the printed table) and prints a table.
Plans replaced by the constant-velocity fallback (unparseable or non-finite model output) are counted per planner
(``counts.n_fallback``, the table's "fallback (CV)" column) and warned about on the console.
"""

from __future__ import annotations

import argparse
import logging

from rbencore_nav.cli.contract import bounded_int, positive_float

log = logging.getLogger(__name__)

HELP = "closed-loop evaluation in highway-env"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    p = sub.add_parser("closed-loop", help="run planners in closed loop", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--planner", action="append", default=None,
                   help="registered planner: expert | constant-velocity (repeatable; default expert)")
    p.add_argument("--run-dir", default=None, help="trained run folder: adds a model planner")
    p.add_argument("--action-forcing", action="store_true", help="model answers the action directly (no reasoning)")
    p.add_argument("--episodes", type=bounded_int(1), default=20, help="episodes per planner (default 20)")
    p.add_argument("--duration", type=positive_float, default=30.0, help="episode length in seconds (default 30)")
    p.add_argument("--seed", type=bounded_int(0), default=0, help="seed (default 0)")
    p.add_argument("--env-id", default="highway-fast-v0", help="highway-env id")
    p.add_argument("--strips", type=bounded_int(0), default=0, help="save frame strips of the first N episodes")
    p.add_argument("--out", required=True, help="output folder")


def _model_planner(run_dir: str, forced: bool):  # noqa: ANN202
    try:
        from rbencore_nav.recipe.predict import make_predict_fn
    except ImportError as exc:
        raise SystemExit(f"--run-dir needs rbencore_nav.recipe.predict.make_predict_fn, which is not available "
                         f"({exc})") from None
    from rbencore_nav.sim.planners import ModelPlanner

    name = "model-forced" if forced else "model"
    return ModelPlanner(make_predict_fn(run_dir, forced), name=name, params={"run_dir": run_dir, "forced": forced})


def run(args: argparse.Namespace) -> int:
    if getattr(args, "sim_command", None) != "closed-loop":
        raise SystemExit("usage: rbencore-nav sim closed-loop --planner NAME --out DIR (see --help)")
    import csv
    import io
    from pathlib import Path

    from rbencore_nav.core.provenance import atomic_write_json, atomic_write_text, env_block
    from rbencore_nav.core.staging import check_output_dir
    from rbencore_nav.sim.closed_loop import CSV_COLUMNS, csv_rows, fallback_warnings, format_table, run_closed_loop
    from rbencore_nav.sim.planners import get_planner

    check_output_dir(args.out)
    names = args.planner or ([] if args.run_dir else ["expert"])
    planners = [get_planner(n) for n in names]
    if args.run_dir:
        planners.append(_model_planner(args.run_dir, args.action_forcing))
    out = Path(args.out)
    reports = []
    for planner in planners:
        reports.append(run_closed_loop(planner, n_episodes=args.episodes, seed=args.seed, duration_s=args.duration,
                                       env_id=args.env_id, work_dir=out / planner.name, strip_episodes=args.strips))
    config = {"planners": [p.name for p in planners], "episodes": args.episodes, "duration_s": args.duration,
              "seed": args.seed, "env_id": args.env_id}
    atomic_write_json(out / "closed_loop.json", {"config": config, "reports": [r.to_dict() for r in reports],
                                                 "env": env_block(config)})
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(csv_rows(reports))
    atomic_write_text(out / "closed_loop.csv", buf.getvalue())
    print(format_table(reports))
    for line in fallback_warnings(reports):
        log.warning("%s", line)
    print(f"results: {out / 'closed_loop.json'}, {out / 'closed_loop.csv'} (rates in %)")
    return 0
