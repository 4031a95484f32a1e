"""Arguments shared by the recipe subcommands (``train``, ``refine``, ``predict``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_recipe_arguments(p: argparse.ArgumentParser) -> None:
    """``--config``, ``--set``, ``--data-root`` and ``--show-config``."""
    p.add_argument("--config", type=Path, help="recipe YAML: a path, or a shipped config by name (e.g. nuscenes_av, "
                   "tiny_driving); defaults apply when omitted")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value, e.g. --set refine.k=8 (repeatable; the value is read as YAML)")
    p.add_argument("--data-root", type=Path, default=Path("runs/data_cache"),
                   help="where generated/converted data and the tiny base model are cached (default: %(default)s)")
    p.add_argument("--show-config", action="store_true",
                   help="print every config value as resolved from the defaults, --config and --set, with its "
                        "source, type / range and help, and exit")


def load_recipe(args: argparse.Namespace, *, need_base: bool = True) -> tuple[Any, Any, Path | None]:
    """Resolve config, data and (when ``need_base``) the base checkpoint for a recipe subcommand.

    ``refine`` passes ``need_base=False``: it loads the base recorded in the warmstart run, so building the tiny
    base here would be wasted work.
    """
    from rbencore_nav.recipe.base import resolve_base
    from rbencore_nav.recipe.config import load_config
    from rbencore_nav.recipe.data import prepare_data

    cfg = load_config(args.config, args.overrides)
    data = prepare_data(cfg, args.data_root)
    base = resolve_base(cfg, args.data_root, data.train, data.types) if need_base else None
    return cfg, data, base


def show_config(args: argparse.Namespace) -> int:
    """Print the resolved config (``--config`` and ``--set`` applied) with each value's source."""
    from rbencore_nav.recipe.config import describe_config, resolve_config

    print(describe_config(resolve_config(args.config, args.overrides)))
    return 0
