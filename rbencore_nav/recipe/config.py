"""Recipe configuration: documented dataclasses composed from YAML, with dotted overrides.

A config file is a YAML mapping with the sections below; every field has a ``help`` text
(``rbencore-nav train --show-config`` prints them). Unknown keys are errors, never ignored.

Example:
    cfg = load_config("configs/tiny_highway.yaml", overrides=["refine.k=8", "train.epochs=2"])
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


def _f(default: Any, help: str) -> Any:  # noqa: A002 - mirrors dataclasses.field(metadata={"help": ...})
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata={"help": help})
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class DataConfig:
    domain: str = _f("driving", "'driving' or 'navigation'")
    source: str = _f("highway", "where demonstrations come from: 'highway' (generated), 'nuscenes-sample' "
                     "(bundled Agent-Driver-format sample), 'navitrace-sample' (bundled NaviTrace parquet + "
                     "precomputed VQA), or 'jsonl' (train/val paths below)")
    train: str = _f("", "train demonstrations JSONL (source 'jsonl')")
    val: str = _f("", "evaluation demonstrations JSONL (source 'jsonl')")
    split: str = _f("", "NaviTrace scene split (split.json of `convert navitrace --holdout`; source 'jsonl'): "
                    "data.train holds every demonstration, the split's train side trains and its test side is "
                    "evaluated (data.val stays empty)")
    eval_gt: str = _f("", "planning eval bundle / reference GT folder, or NaviTrace parquet folder")
    primitives: list = _f([], "restrict to these primitive names (empty = all of the domain)")
    extra_primitives: list = _f([], "user primitives: list of {name, tag, style, description}")
    highway_episodes: int = _f(24, "highway: number of episodes to simulate")
    highway_steps: int = _f(40, "highway: 2 Hz steps recorded per episode")
    highway_val_fraction: float = _f(0.25, "highway: fraction of episodes held out for evaluation")
    max_train: int = _f(0, "cap on training demonstrations (0 = all)")
    max_val: int = _f(0, "cap on evaluation demonstrations (0 = all)")


@dataclass(frozen=True)
class ModelConfig:
    base_path: str = _f("", "local checkpoint folder (Qwen3-VL 2B/4B/8B/30B-A3B); empty = build the tiny model")
    tiny_hidden: int = _f(64, "tiny model: text hidden size")
    tiny_layers: int = _f(2, "tiny model: text layers")
    tiny_vocab: int = _f(512, "tiny model: BPE vocabulary size")
    tiny_heads: int = _f(4, "tiny model: attention heads (hidden / heads dims each; 2 is faster on CPU)")
    tiny_tag_tokens: bool = _f(False, "tiny model: each primitive tag is one token (a trace's structure is then one "
                               "decision per primitive)")
    lora_r: int = _f(8, "LoRA rank")
    lora_alpha: int = _f(16, "LoRA alpha")
    train_embeddings: bool = _f(False, "also train the text embeddings and LM head in full (peft modules_to_save); "
                                "needed for a tiny random-init base, leave off for real checkpoints")
    min_pixels: int = _f(32 * 32, "image processor lower pixel bound")
    max_pixels: int = _f(64 * 64, "image processor upper pixel bound (explicit budget)")


@dataclass(frozen=True)
class PretrainConfig:
    steps: int = _f(0, "tiny base only: causal-LM steps on the domain's plain texts before the recipe (0 = off; "
                    "never for real checkpoints)")
    batch_size: int = _f(16, "tiny base pretraining: blocks per step")
    lr: float = _f(3e-3, "tiny base pretraining: peak learning rate")
    block_size: int = _f(256, "tiny base pretraining: tokens per block")
    paired_primitives: list = _f([], "tiny base pretraining: primitives that describe the motion (e.g. Driving Plan), "
                                 "each also shown followed by its demonstration's action list")


@dataclass(frozen=True)
class WarmstartConfig:
    d: float = _f(0.5, "reasoning dropout rate (each primitive dropped with probability d)")
    m: int = _f(4, "warmstart traces per demonstration (paper: AV 32, navigation 8)")
    shuffle: bool = _f(False, "shuffle primitive order per trace (canonical order otherwise)")
    steps: int = _f(0, "optimizer steps of the warm start (0 = train.max_steps); it trains prior AND posterior on M "
                    "traces per demonstration, so it usually gets more steps than the single-format stages, which "
                    "all share train.max_steps")


@dataclass(frozen=True)
class TrainConfig:
    epochs: float = _f(1.0, "training epochs")
    lr: float = _f(2e-4, "learning rate (tiny random models need ~1e-2)")
    batch_size: int = _f(8, "per-device batch size")
    grad_accum: int = _f(1, "gradient accumulation steps")
    max_steps: int = _f(-1, "stop after this many optimizer steps (-1 = epochs decide)")
    time_budget_s: float = _f(0.0, "stop training after this many seconds (0 = no limit); baselines share it")
    group_by_length: bool = _f(True, "batch rows of similar token length (less padding)")
    warmup_steps: float = _f(0.0, "learning-rate warmup steps (< 1: fraction of training)")


@dataclass(frozen=True)
class RefineConfig:
    k: int = _f(16, "posterior samples per demonstration (paper: AV 16, navigation 4)")
    temperature: float = _f(1.0, "posterior sampling temperature (paper: 1.0, navigation 0.7)")
    max_new_tokens: int = _f(256, "cap on generated reasoning tokens per candidate")
    batch_size: int = _f(16, "demonstrations per batched posterior-sampling call (fixes the batch composition, "
                         "so it is part of the run's identity)")
    weighting: str = _f("joint", "importance weights: 'joint' (exact, p(Z,A|C)/q(Z|C,A)) or 'action' (ablation: "
                        "log p(A|C,Z) only)")
    malformed: str = _f("keep", "malformed candidates: 'keep' (exact SIR, weighed as sampled) or 'reject' "
                        "(zero weight; a demo without any well-formed candidate falls back to exact weights, "
                        "counted)")


@dataclass(frozen=True)
class PredictConfig:
    max_new_tokens: int = _f(384, "cap on generated tokens (reasoning + action)")
    batch_size: int = _f(16, "generation batch size")
    action_forcing: bool = _f(False, "also predict with action forcing (answer the action directly)")


@dataclass(frozen=True)
class EvalConfig:
    metrics: list = _f(["uniad", "stp3"], "planning presets the demo and studies report (the first is the headline)")


@dataclass(frozen=True)
class ClosedLoopConfig:
    episodes: int = _f(4, "closed-loop episodes per planner")
    duration_s: float = _f(10.0, "closed-loop episode length (s)")


@dataclass(frozen=True)
class RecipeConfig:
    name: str = _f("recipe", "run name")
    seed: int = _f(0, "global seed (data, dropout, training, sampling, resampling)")
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    warmstart: WarmstartConfig = field(default_factory=WarmstartConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    predict: PredictConfig = field(default_factory=PredictConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    baselines: list = _f(["noreason", "all", "random", "all_noreason", "zeroshot"],
                         "baselines: noreason, all, random (the warm start), all_noreason (the all run post-trained "
                         "without reasoning, predicted with action forcing), zeroshot (the base checkpoint, native "
                         "chain-of-thought prompt); trained ones share the data and train.max_steps")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"config section {where or '<root>'!r} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown config keys in {where or '<root>'!r}: {unknown}; valid: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        ftype = fields[name].type
        sub = _SECTIONS.get(name) if cls is RecipeConfig else None
        kwargs[name] = _build(sub, value, f"{where}.{name}".strip(".")) if sub else _coerce(value, ftype, name)
    return cls(**kwargs)


def _coerce(value: Any, ftype: Any, name: str) -> Any:
    t = ftype if isinstance(ftype, str) else getattr(ftype, "__name__", str(ftype))
    try:
        if t == "int" and not isinstance(value, bool):
            return int(value)
        if t == "float":
            return float(value)
        if t == "bool":
            return value if isinstance(value, bool) else str(value).lower() in ("1", "true", "yes")
    except (TypeError, ValueError):
        raise ValueError(f"config key {name!r}: expected {t}, got {value!r}") from None
    return value


_SECTIONS = {"data": DataConfig, "model": ModelConfig, "pretrain": PretrainConfig, "warmstart": WarmstartConfig, "train": TrainConfig,
             "refine": RefineConfig, "predict": PredictConfig, "eval": EvalConfig, "closed_loop": ClosedLoopConfig}


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` overrides (values parsed as YAML scalars) to a raw config mapping."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for ov in overrides:
        if "=" not in ov:
            raise ValueError(f"override {ov!r} must look like section.key=value")
        key, raw = ov.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {ov!r}: {p!r} is not a section")
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> RecipeConfig:
    """Load a recipe YAML (or the defaults when ``path`` is None) and apply dotted overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        text = Path(path).read_text(encoding="utf-8")
        data = yaml.safe_load(text) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a recipe config must be a YAML mapping")
    data = apply_overrides(data, overrides or [])
    try:
        return _build(RecipeConfig, data, "")
    except ValueError as exc:
        raise ValueError(f"{path or '<defaults>'}: {exc}") from None


def describe_config() -> str:
    """Every config field with its default and help text (for ``--show-config``)."""
    lines = []
    for name, cls in [("", RecipeConfig), *_SECTIONS.items()]:
        for f in dataclasses.fields(cls):
            if cls is RecipeConfig and f.name in _SECTIONS:
                continue
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            lines.append(f"{(name + '.' if name else '')}{f.name} = {default!r}  # {f.metadata.get('help', '')}")
    return "\n".join(lines)
