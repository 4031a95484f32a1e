"""``check-model``: a recipe's real model sized without weights (meta device), its LoRA reach and a memory estimate.

Example:
    >>> from rbencore_nav.recipe.config import load_config
    >>> result = check_model(load_config("configs/nuscenes_av.yaml"))  # doctest: +SKIP
    >>> result.inventory.groups["vision"].trainable                    # doctest: +SKIP
    0
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rbencore_nav.models.arch import (
    EXPERT_PARAMETERS,
    ArchSource,
    LoraInventory,
    build_meta_model,
    load_arch_config,
    lora_inventory,
    resolve_architecture,
)
from rbencore_nav.models.loading import PIXELS_PER_TOKEN
from rbencore_nav.models.memory import ArchSummary, MemoryEstimate, generation_memory, training_memory
from rbencore_nav.models.records import ReasonerConfig

if TYPE_CHECKING:
    from rbencore_nav.recipe.config import RecipeConfig

STRATEGIES = ("single", "ddp", "fsdp")


@dataclass(frozen=True)
class RunShape:
    """The run the estimate assumes.

    Attributes:
        strategy: ``single``, ``ddp`` or ``fsdp`` (training; refine / predict always hold a full replica per GPU).
        gpus: GPUs of the job.
        dtype: Weight and activation dtype.
        prompt_tokens: Text tokens of a prompt (system + instruction + context), assumed.
        completion_tokens: Trained tokens per row (None: ``refine.max_new_tokens``).
        gpu_memory_gib: Memory of one GPU, for the fit verdict.
    """

    strategy: str = "ddp"
    gpus: int = 4
    dtype: str = "bfloat16"
    prompt_tokens: int = 512
    completion_tokens: int | None = None
    gpu_memory_gib: float = 80.0


@dataclass(frozen=True)
class ModelCheck:
    """What :func:`check_model` found.

    Attributes:
        source: Where the architecture came from.
        model_class: The transformers class built.
        build_s: Seconds to build on the meta device and wrap with LoRA.
        inventory: LoRA reach and parameter counts with the recipe's settings.
        experts_option: MoE only: the counts with LoRA on the fused experts too (peft ``target_parameters``).
        estimates: Per-GPU memory estimates (train, train with checkpointing, refine, predict).
        shape: The assumed run shape; assumptions: Every assumption, in words.
        problems: Reasons the check fails (vision parameters trainable, nothing matched); empty when it passes.
    """

    source: ArchSource
    model_class: str
    build_s: float
    inventory: LoraInventory
    experts_option: LoraInventory | None
    estimates: tuple[MemoryEstimate, ...]
    shape: RunShape
    assumptions: tuple[str, ...]
    problems: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"architecture": {"name": self.source.name, "config": str(self.source.path),
                                 "origin": self.source.origin, "class": self.model_class},
                "build_s": self.build_s, "lora": self.inventory.to_dict(),
                "experts_option": None if self.experts_option is None else self.experts_option.to_dict(),
                "memory": [e.to_dict() for e in self.estimates], "shape": self.shape.__dict__,
                "assumptions": list(self.assumptions), "problems": list(self.problems)}


def _wrapped(cfg: RecipeConfig, config: Any, dtype: str, experts: bool) -> tuple[Any, LoraInventory]:
    from rbencore_nav.models.records import TARGET_REGEX

    model = build_meta_model(config, dtype)
    keep = ("embed_tokens", "lm_head") if cfg.model.train_embeddings else ()
    return lora_inventory(model, r=cfg.model.lora_r, alpha=cfg.model.lora_alpha, target_regex=TARGET_REGEX,
                          modules_to_save=keep, target_parameters=EXPERT_PARAMETERS if experts else ())


def _layer_params(pm: Any) -> int:
    layer = pm.get_base_model().model.language_model.layers[0]
    return sum(p.numel() for p in layer.parameters())


def check_model(cfg: RecipeConfig, *, arch: str | None = None, shape: RunShape | None = None,
                lora_experts: bool = False) -> ModelCheck:
    """Build the recipe's model on the meta device, wrap it with the recipe's LoRA and estimate memory per GPU.

    Args:
        cfg: The recipe (``model.base_path``, LoRA settings, batch sizes, token caps, pixel budget).
        arch: Override the architecture (a shipped name or a config.json / checkpoint folder).
        shape: Run shape (default :class:`RunShape`).
        lora_experts: MoE only: also adapt the fused expert tensors (not what the recipe trains).
    """
    shape = shape or RunShape()
    if shape.strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {shape.strategy!r}")
    source = resolve_architecture(cfg.model.base_path, arch)
    config = load_arch_config(source.path)
    moe = config.model_type == "qwen3_vl_moe"
    if lora_experts and not moe:
        raise ValueError(f"{source.path}: --lora-experts needs a MoE architecture (qwen3_vl_moe), got "
                         f"{config.model_type!r}")
    t0 = time.perf_counter()
    pm, inv = _wrapped(cfg, config, shape.dtype, lora_experts)
    build_s = time.perf_counter() - t0
    option = _wrapped(cfg, config, shape.dtype, True)[1] if moe and not lora_experts else None
    arch_sum = ArchSummary.from_config(config, _layer_params(pm))
    problems = []
    if inv.groups["vision"].trainable:
        problems.append(f"{inv.groups['vision'].trainable:,} vision-tower parameters are trainable (must be 0)")
    if not inv.n_matched:
        problems.append("the LoRA target regex matched no module")
    estimates, assumptions = _estimates(cfg, arch_sum, inv, shape, lora_experts)
    return ModelCheck(source, type(pm.get_base_model()).__name__, build_s, inv, option, estimates, shape,
                      assumptions, tuple(problems))


def _tokens(cfg: RecipeConfig, shape: RunShape) -> tuple[int, int, int]:
    image = cfg.model.max_pixels // PIXELS_PER_TOKEN
    completion = shape.completion_tokens or cfg.refine.max_new_tokens
    return image, image + shape.prompt_tokens, completion


def _estimates(cfg: RecipeConfig, arch: ArchSummary, inv: LoraInventory, shape: RunShape, experts: bool
               ) -> tuple[tuple[MemoryEstimate, ...], tuple[str, ...]]:
    image, prompt, completion = _tokens(cfg, shape)
    gpus = 1 if shape.strategy == "single" else shape.gpus
    frozen, trainable = inv.total.frozen, inv.total.trainable
    train = {"frozen": frozen, "trainable": trainable, "batch": cfg.train.batch_size, "seq_len": prompt + completion,
             "completion_len": completion, "dtype": shape.dtype, "strategy": shape.strategy, "gpus": gpus,
             "expert_lora": experts}
    score_rows = min(ReasonerConfig.score_batch_size, cfg.refine.k)
    estimates = (
        training_memory(arch, **train),
        training_memory(arch, **train, checkpointing=True),
        generation_memory(arch, params=frozen, trainable=trainable, rows=cfg.refine.batch_size * cfg.refine.k,
                          prompt_len=prompt, new_tokens=cfg.refine.max_new_tokens, score_rows=score_rows,
                          dtype=shape.dtype, title="refine generate"),
        generation_memory(arch, params=frozen, trainable=trainable, rows=cfg.predict.batch_size, prompt_len=prompt,
                          new_tokens=cfg.predict.max_new_tokens, score_rows=0, dtype=shape.dtype,
                          title="predict generate"))
    global_batch = cfg.train.batch_size * cfg.train.grad_accum * gpus
    assumptions = (
        f"tokens per row: {image:,} image (model.max_pixels {cfg.model.max_pixels:,} / {PIXELS_PER_TOKEN} px, the "
        f"largest image the budget allows) + {shape.prompt_tokens:,} prompt text (assumed) + {completion:,} "
        f"completion (refine.max_new_tokens unless --completion-tokens)",
        f"weights and activations {shape.dtype}; LoRA adapters float32 (peft's upcast) with AdamW",
        "activations: SDPA / flash attention (no L x L scores), no activation checkpointing (the recipe has no "
        "switch for it; the checkpointed line shows what it would save); formulas in rbencore_nav/models/memory.py",
        "the frozen vision tower keeps no activations for backward; its transient forward peak is not counted",
        f"global batch = train.batch_size {cfg.train.batch_size} x grad_accum {cfg.train.grad_accum} x {gpus} GPU(s) "
        f"= {global_batch}",
        f"refine: {cfg.refine.batch_size} demos x K {cfg.refine.k} sampled together, scored {score_rows} rows per "
        "pass; refine and predict run data-parallel (a full replica per GPU, whatever the training strategy)",
        "framework overhead 2 GiB; expect the real peak within about +-25 % of the total")
    return estimates, assumptions
