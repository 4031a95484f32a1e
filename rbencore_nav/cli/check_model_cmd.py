"""Size a recipe's real model without weights: LoRA reach, trainable / frozen parameters, memory per GPU.

The architecture is ``model.base_path/config.json`` when the checkpoint is there, else the shipped config of the
same name (rbencore_nav/data/model_configs: Qwen3-VL-4B-Instruct, Qwen3-VL-30B-A3B-Instruct), or --arch. The model
is built on the meta device (no weights, seconds on a CPU) and wrapped with the recipe's LoRA settings.

Examples:
    rbencore-nav check-model --config nuscenes_av                                   # DDP on 4 GPUs, bf16
    rbencore-nav check-model --config configs/navitrace.yaml --strategy fsdp --gpus 4
    rbencore-nav check-model --config configs/navitrace.yaml --lora-experts         # LoRA on the MoE experts too
    rbencore-nav check-model --config configs/nuscenes_av.yaml --set train.batch_size=2 --json

Every phase is sized as the config gives it (train with or without train.gradient_checkpointing, refine's
sampling passes of refine.max_rows_per_pass rows and its scoring passes, predict's batch) against --gpu-memory.

Exit codes: 0 the check passed (vision tower frozen, LoRA matched modules, every phase fits --gpu-memory); 1 it
failed (each reason is printed: a phase that does not fit names the knob that fixes it); 2 bad input (config,
architecture).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rbencore_nav.cli.contract import positive_float

HELP = "size the recipe's model on the meta device: LoRA modules, trainable/frozen parameters, memory per GPU"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True,
                   help="recipe YAML: a path, or a shipped config by name (e.g. nuscenes_av)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value (repeatable)")
    p.add_argument("--arch", default=None, help="architecture: a shipped name or a config.json / checkpoint folder")
    p.add_argument("--strategy", choices=("single", "ddp", "fsdp"), default="ddp",
                   help="training strategy (default: %(default)s)")
    p.add_argument("--gpus", type=int, default=4, help="GPUs of the job for ddp / fsdp (default: %(default)s)")
    p.add_argument("--dtype", choices=("bfloat16", "float16", "float32"), default="bfloat16",
                   help="weight / activation dtype (default: %(default)s, the GPU default)")
    p.add_argument("--prompt-tokens", type=int, default=512,
                   help="assumed text tokens of a prompt, besides the image (default: %(default)s)")
    p.add_argument("--completion-tokens", type=int, default=None,
                   help="trained tokens per row (default: refine.max_new_tokens)")
    p.add_argument("--gpu-memory", type=positive_float, default=80.0, metavar="GIB",
                   help="memory of one GPU for the fit verdict (default: %(default)s GiB)")
    p.add_argument("--lora-experts", action="store_true",
                   help="MoE: also put LoRA on the fused expert tensors (peft target_parameters; not the recipe's)")
    p.add_argument("--json", action="store_true", help="print the full result as JSON")


def run(args: argparse.Namespace) -> int:
    from rbencore_nav.recipe.check import RunShape, check_model
    from rbencore_nav.recipe.config import load_config

    if args.gpus < 1 or args.prompt_tokens < 0 or (args.completion_tokens is not None and args.completion_tokens < 1):
        raise ValueError("--gpus must be >= 1, --prompt-tokens >= 0 and --completion-tokens >= 1")
    cfg = load_config(args.config, args.overrides)
    shape = RunShape(args.strategy, args.gpus, args.dtype, args.prompt_tokens, args.completion_tokens,
                     args.gpu_memory)
    result = check_model(cfg, arch=args.arch, shape=shape, lora_experts=args.lora_experts)
    if args.json:
        print(json.dumps({"config": str(args.config), **result.to_dict()}, indent=1))
    else:
        print("\n".join(render(result, args.config)))
    return 1 if result.problems else 0


def _gib(n: float) -> str:
    return f"{n / 2 ** 30:8.2f} GiB"


def render(result, config: Path) -> list[str]:  # noqa: ANN001 - ModelCheck, imported lazily
    """The human-readable report of a :class:`~rbencore_nav.recipe.check.ModelCheck`."""
    inv, src = result.inventory, result.source
    out = [f"check-model {config}: {src.name} ({result.model_class}; {src.origin} config {src.path})",
           f"built on the meta device + LoRA in {result.build_s:.1f} s (no weights)",
           f"LoRA r={inv.r} alpha={inv.alpha}, target regex: {inv.target_regex}"
           + (f"; target_parameters: {', '.join(inv.target_parameters)}" if inv.target_parameters else ""),
           f"matched {inv.n_matched} modules:"]
    out += [f"  {name:<64} x{n}" for name, n in inv.matched]
    out.append(f"parameters ({'trainable dtype ' + inv.trainable_bytes_dtype}):")
    out.append(f"  {'part':<10} {'total':>16} {'trainable':>14} {'frozen':>16}")
    for name, g in [*inv.groups.items(), ("all", inv.total)]:
        out.append(f"  {name:<10} {g.total:>16,} {g.trainable:>14,} {g.frozen:>16,}")
    if result.experts_option is not None:
        extra = result.experts_option.total.trainable - inv.total.trainable
        out.append(f"MoE experts: no LoRA (fused expert tensors are not nn.Linear); --lora-experts would add "
                   f"{extra:,} trainable parameters")
    for est in result.estimates:
        verdict = "fits" if result.fits(est) else "DOES NOT FIT"
        out.append(f"memory per GPU, {est.title} [{est.shape}]: {_gib(est.total_bytes).strip()} "
                   f"({verdict} in {result.shape.gpu_memory_gib:g} GiB)")
        out += [f"  {line.name:<32} {_gib(line.bytes)}   {line.formula}" for line in est.lines]
    out.append("assumptions:")
    out += [f"  - {a}" for a in result.assumptions]
    out += [f"CHECK FAILED: {p}" for p in result.problems] or [
        f"check passed: vision tower frozen, LoRA matched, every phase fits {result.shape.gpu_memory_gib:g} GiB"]
    return out
