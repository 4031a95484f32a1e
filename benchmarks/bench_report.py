"""What every benchmark prints last and writes with ``--json``: its ratios against the baseline of the same run."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from typing import Any


def report_ratios(args: argparse.Namespace, paths: Mapping[str, Any], ratios: Mapping[str, float],
                  labels: Mapping[str, str]) -> int:
    """Print one line per ratio (``labels[name]`` before the value) and write the ``--json`` record when asked.

    Args:
        args: The benchmark's parsed arguments (its config; ``args.json`` is the optional output path).
        paths: The measured rows per path.
        ratios: Named ratios against the baseline measured in the same run.
        labels: The printed label per ratio name (with the target where there is one).

    Returns:
        0, the benchmark's exit status.
    """
    from rbencore_nav.core.provenance import env_block

    width = max(len(v) for v in labels.values()) + 2
    for name, label in labels.items():
        head, _, target = label.partition(" (")
        print(f"{head + ':':<{width}}{ratios[name]:.2f}" + (f" ({target}" if target else ""))
    if args.json:
        config = {**vars(args), "json": str(args.json)}
        args.json.write_text(json.dumps({"config": config, "paths": dict(paths), "ratios": dict(ratios),
                                         "env": env_block({**vars(args), "json": None})}, indent=2))
    return 0
