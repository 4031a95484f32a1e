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
    p.add_argument("--no-memory-check", action="store_true",
                   help="on CUDA, run even when check-model's estimate of a phase exceeds the GPU's free memory "
                        "(default: refuse before loading any weights)")


def add_overwrite_argument(p: argparse.ArgumentParser, finished: str) -> None:
    """``--overwrite``: replace a finished ``finished`` in ``--run-dir`` made from other inputs (default: refuse).

    Args:
        p: The subcommand's parser.
        finished: What the run folder holds, with what it depends on (for the help text).
    """
    p.add_argument("--overwrite", action="store_true",
                   help=f"replace a finished {finished} in --run-dir (default: refuse; the same config and inputs "
                        "skip it, an interrupted run resumes)")


def cuda_free_gib() -> float | None:
    """Free memory of this process's GPU (``LOCAL_RANK``) in GiB, or None without CUDA."""
    import os

    import torch

    if not torch.cuda.is_available():
        return None
    free, _ = torch.cuda.mem_get_info(int(os.environ.get("LOCAL_RANK", "0") or 0))
    return free / 2 ** 30


def memory_check(args: argparse.Namespace, cfg: Any, *commands: str) -> None:
    """Refuse (exit 2) a recipe command on CUDA when a phase it runs does not fit the device's free memory,
    before any weights are loaded; the message names the phase and the knob (``--no-memory-check`` skips it).

    The phases are sized as ``check-model`` sizes them, for the launcher's world size (``WORLD_SIZE``; FSDP when
    accelerate says so) and bf16.
    """
    import os

    from rbencore_nav.recipe.check import memory_preflight

    if getattr(args, "no_memory_check", False):
        return
    free = cuda_free_gib()
    if free is None:
        return
    gpus = int(os.environ.get("WORLD_SIZE", "1") or 1)
    fsdp = os.environ.get("ACCELERATE_USE_FSDP", "").lower() in ("1", "true")
    strategy = "fsdp" if fsdp else ("ddp" if gpus > 1 else "single")
    problems = [m for c in commands for m in memory_preflight(cfg, c, gpu_memory_gib=free, gpus=gpus,
                                                                strategy=strategy)]
    if problems:
        raise SystemExit(f"{'/'.join(commands)}: the config does not fit this GPU ({free:.1f} GiB free): "
                         + "; ".join(dict.fromkeys(problems))
                         + " (rbencore-nav check-model --config ... shows every term; --no-memory-check runs anyway)")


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
