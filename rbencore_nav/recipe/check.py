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
from rbencore_nav.models.artifacts import ReasonerConfig
from rbencore_nav.models.loading import PIXELS_PER_TOKEN
from rbencore_nav.models.memory import (
    DTYPE_BYTES,
    GIB,
    OVERHEAD_GIB,
    ArchSummary,
    MemoryEstimate,
    generation_memory,
    max_generation_rows,
    scoring_memory,
    training_memory,
)

if TYPE_CHECKING:
    from rbencore_nav.recipe.config import RecipeConfig

STRATEGIES = ("single", "ddp", "fsdp")
PHASES = {"train": ("train",), "refine": ("refine sample", "refine score"), "predict": ("predict generate",)}
"""The memory phases each recipe command runs (the titles of :attr:`ModelCheck.estimates`)."""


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
        estimates: Per-GPU memory estimates of the phases as configured (train, refine sample, refine score,
            predict generate).
        shape: The assumed run shape; assumptions: Every assumption, in words.
        problems: Reasons the check fails (vision parameters trainable, nothing matched, a phase that does not fit
            ``shape.gpu_memory_gib``, naming the knob that fixes it); empty when it passes.
        memory_problems: The phase-misfit part of ``problems``, by phase title.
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
    memory_problems: tuple[tuple[str, str], ...] = ()

    def fits(self, estimate: MemoryEstimate) -> bool:
        """True when ``estimate`` fits one GPU of ``shape.gpu_memory_gib``."""
        return estimate.total_bytes <= self.shape.gpu_memory_gib * GIB

    def to_dict(self) -> dict[str, Any]:
        return {"architecture": {"name": self.source.name, "config": str(self.source.path),
                                 "origin": self.source.origin, "class": self.model_class},
                "build_s": self.build_s, "lora": self.inventory.to_dict(),
                "experts_option": None if self.experts_option is None else self.experts_option.to_dict(),
                "memory": [{**e.to_dict(), "fits": self.fits(e)} for e in self.estimates],
                "shape": self.shape.__dict__,
                "assumptions": list(self.assumptions), "problems": list(self.problems)}


def _wrapped(cfg: RecipeConfig, config: Any, dtype: str, experts: bool) -> tuple[Any, LoraInventory]:
    from rbencore_nav.models.artifacts import TARGET_REGEX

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
    estimates, fixes, assumptions = _estimates(cfg, arch_sum, inv, shape, lora_experts)
    budget = shape.gpu_memory_gib * GIB
    misfits = tuple((e.title, f"phase '{e.title}' needs {e.total_bytes / GIB:.1f} GiB per GPU, more than "
                              f"{shape.gpu_memory_gib:g} GiB: {fix}")
                    for e, fix in zip(estimates, fixes, strict=True) if e.total_bytes > budget)
    return ModelCheck(source, type(pm.get_base_model()).__name__, build_s, inv, option, estimates, shape,
                      assumptions, tuple(problems) + tuple(m for _, m in misfits), misfits)


def _tokens(cfg: RecipeConfig, shape: RunShape) -> tuple[int, int, int]:
    image = cfg.model.max_pixels // PIXELS_PER_TOKEN
    completion = shape.completion_tokens or cfg.refine.max_new_tokens
    return image, image + shape.prompt_tokens, completion


def _estimates(cfg: RecipeConfig, arch: ArchSummary, inv: LoraInventory, shape: RunShape, experts: bool
               ) -> tuple[tuple[MemoryEstimate, ...], tuple[str, ...], tuple[str, ...]]:
    """The phases' estimates as configured, the knob that fixes each when it does not fit, and the assumptions."""
    image, prompt, completion = _tokens(cfg, shape)
    gpus = 1 if shape.strategy == "single" else shape.gpus
    frozen, trainable = inv.total.frozen, inv.total.trainable
    t, r = cfg.train, cfg.refine
    train = {"frozen": frozen, "trainable": trainable, "batch": t.batch_size, "seq_len": prompt + completion,
             "completion_len": completion, "dtype": shape.dtype, "strategy": shape.strategy, "gpus": gpus,
             "expert_lora": experts}
    trained = training_memory(arch, **train, checkpointing=t.gradient_checkpointing)
    other = training_memory(arch, **train, checkpointing=not t.gradient_checkpointing)
    b = DTYPE_BYTES[shape.dtype]
    free = shape.gpu_memory_gib * GIB - frozen * b - trainable * 4.0 - OVERHEAD_GIB * GIB
    fit_r = max_generation_rows(arch, free_bytes=free, prompt_len=prompt, new_tokens=r.max_new_tokens, dtype_bytes=b)
    fit_p = max_generation_rows(arch, free_bytes=free, prompt_len=prompt, new_tokens=cfg.predict.max_new_tokens,
                                dtype_bytes=b)
    n_rows = r.batch_size * r.k
    rows = min(n_rows, r.max_rows_per_pass) if r.max_rows_per_pass else max(1, min(n_rows, fit_r))
    pred_rows = max(1, min(cfg.predict.batch_size, fit_p))
    score_rows = min(ReasonerConfig.score_batch_size, r.k)
    gen = {"params": frozen, "trainable": trainable, "prompt_len": prompt, "dtype": shape.dtype}
    estimates = (trained,
                 generation_memory(arch, **gen, rows=rows, new_tokens=r.max_new_tokens, title="refine sample"),
                 scoring_memory(arch, **gen, rows=score_rows, new_tokens=r.max_new_tokens, title="refine score"),
                 generation_memory(arch, **gen, rows=pred_rows, new_tokens=cfg.predict.max_new_tokens,
                                   title="predict generate"))
    if t.gradient_checkpointing:
        train_fix = ("lower train.batch_size and raise train.grad_accum to keep the global batch, or train with "
                     "--strategy fsdp")
    else:
        train_fix = (f"set train.gradient_checkpointing=true ({other.total_bytes / GIB:.1f} GiB), or lower "
                     "train.batch_size and raise train.grad_accum to keep the global batch")
    too_long = "lower refine.max_new_tokens or model.max_pixels (not even one row fits)"
    refine_fix = (too_long if fit_r < 1 else f"set refine.max_rows_per_pass to at most {fit_r} (0 = automatic)")
    fixes = (train_fix, refine_fix, "lower refine.max_new_tokens (the scored candidates' logits)",
             too_long.replace("refine.", "predict.") if fit_p < 1 else f"lower predict.batch_size to {fit_p}")
    global_batch = t.batch_size * t.grad_accum * gpus
    split = (f"refine.max_rows_per_pass {r.max_rows_per_pass}" if r.max_rows_per_pass else
             f"refine.max_rows_per_pass 0: automatic, {fit_r:,} rows fit the {shape.gpu_memory_gib:g} GiB")
    assumptions = (
        f"tokens per row: {image:,} image (model.max_pixels {cfg.model.max_pixels:,} / {PIXELS_PER_TOKEN} px, the "
        f"largest image the budget allows) + {shape.prompt_tokens:,} prompt text (assumed) + {completion:,} "
        f"completion (refine.max_new_tokens unless --completion-tokens)",
        f"weights and activations {shape.dtype}; LoRA adapters float32 (peft's upcast) with AdamW",
        f"activations: SDPA / flash attention (no L x L scores), train.gradient_checkpointing "
        f"{str(t.gradient_checkpointing).lower()} (the other setting: {other.total_bytes / GIB:.1f} GiB); formulas "
        "in rbencore_nav/models/memory.py",
        "the frozen vision tower keeps no activations for backward; its transient forward peak is not counted",
        f"global batch = train.batch_size {t.batch_size} x grad_accum {t.grad_accum} x {gpus} GPU(s) "
        f"= {global_batch}",
        f"refine: {r.batch_size} demos x K {r.k} = {n_rows:,} rows per call, sampled {rows:,} rows per pass ({split}),"
        f" scored {score_rows} candidates per pass; refine and predict run data-parallel (a full replica per GPU, "
        "whatever the training strategy)",
        f"predict: predict.batch_size {cfg.predict.batch_size}, {pred_rows} per pass on the GPU (capped to what fits)",
        "framework overhead 2 GiB; expect the real peak within about +-25 % of the total")
    return estimates, fixes, assumptions


def memory_preflight(cfg: RecipeConfig, command: str, *, gpu_memory_gib: float, gpus: int = 1,
                     strategy: str = "single") -> list[str]:
    """The misfit messages of the phases ``command`` (:data:`PHASES`) runs, against ``gpu_memory_gib`` per GPU
    (a recipe command on CUDA passes the device's free memory; empty: everything fits, or nothing to size for the
    tiny model of an empty ``model.base_path``)."""
    if not cfg.model.base_path:
        return []
    shape = RunShape(strategy=strategy, gpus=gpus, gpu_memory_gib=gpu_memory_gib)
    result = check_model(cfg, shape=shape)
    return [m for title, m in result.memory_problems
            if any(title == t or title.startswith(t + " with ") for t in PHASES[command])]
