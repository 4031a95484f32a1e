"""``rbencore-nav convert SOURCE ...``: convert an external dataset into demonstrations.

Examples:
    rbencore-nav convert nuscenes --annotations rbencore_nav/data/samples/nuscenes/data_samples_val.json \\
        --split-file rbencore_nav/data/samples/nuscenes/split.json --split val \\
        --images-dir rbencore_nav/data/samples/nuscenes/images --out runs/nusc_val
    rbencore-nav convert navitrace --help
    rbencore-nav convert highway --help

Each source lives in its own module exposing ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse

HELP = "convert nuScenes-language / NaviTrace / highway-env data into demonstrations"

SOURCES: dict[str, str] = {
    "nuscenes": "rbencore_nav.cli.convert.nuscenes",
    "navitrace": "rbencore_nav.cli.convert.navitrace",
    "highway": "rbencore_nav.cli.convert.highway",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One sub-subcommand per source module."""
    from rbencore_nav.cli.main import add_module_subparsers

    add_module_subparsers(parser.add_subparsers(dest="source", metavar="SOURCE"), SOURCES, "_convert_run")
    parser.set_defaults(_convert_parser=parser)


def run(args: argparse.Namespace) -> int:
    """Dispatch to the chosen source; prints the help and returns 2 when none was given."""
    fn = getattr(args, "_convert_run", None)
    if fn is None:
        args._convert_parser.print_help()
        return 2
    return int(fn(args) or 0)
