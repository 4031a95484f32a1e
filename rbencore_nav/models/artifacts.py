"""Frozen artifacts of the Qwen3-VL reasoner: its saved configuration (`reasoner.json`), generations and training reports."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rbencore_nav.models.loading import DEFAULT_MAX_PIXELS, DEFAULT_MIN_PIXELS

#: LoRA on the language model's attention and MLP projections only (the vision blocks use attn.qkv/attn.proj and
#: mlp.linear_fc1/2, so they never match). For the MoE base only attention (and dense MLP layers) match: the fused
#: expert tensors are not ``nn.Linear``.
TARGET_REGEX = (r".*language_model\.layers\.\d+\."
                r"(self_attn\.(q_proj|k_proj|v_proj|o_proj)|mlp\.(gate_proj|up_proj|down_proj))")
REASONER_FILE = "reasoner.json"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class ReasonerConfig:
    """Everything needed to rebuild a reasoner around a base checkpoint (saved as ``reasoner.json``).

    Attributes:
        base_path: The base checkpoint folder (saved relative to the adapter folder; resolved on load).
        domain: ``"driving"`` or ``"navigation"``.
        primitive_types: The primitive types as dicts (``PrimitiveType.to_dict``), canonical order.
        action_format: How actions are written in the answers (``rbencore_nav.encore.action_format``).
        lora_r, lora_alpha, lora_dropout, target_regex: The LoRA configuration.
        modules_to_save: Extra language-model modules trained in full next to LoRA (peft ``modules_to_save``), e.g.
            ``("embed_tokens", "lm_head")`` for a tiny random-init base, whose random embeddings and head LoRA alone
            cannot adapt; empty (the default) for real checkpoints. Never a vision module.
        max_new_tokens: Default generation budget (tokens).
        min_pixels, max_pixels: Image area bounds after resizing (pixels; one visual token per 32×32 px).
        image_root: Folder that relative image paths are resolved against (None: the working directory; saved
            relative to the adapter folder).
        max_length: Refuse (never truncate) rows longer than this many tokens (None: no limit).
        score_batch_size: Rows per teacher-forced scoring forward pass.
        max_rows_per_pass: Sequences sampled together in one decode pass of ``propose`` (0: automatic, see
            :meth:`~rbencore_nav.models.reasoner.Qwen3VLReasoner.rows_per_pass`); the proposals do not depend on it.
        device, dtype: Where the model ran when saved (informational; loading picks the device again).
    """

    base_path: str
    domain: str
    primitive_types: tuple[Mapping[str, Any], ...]
    action_format: str = "metres"
    lora_r: int = 8
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    target_regex: str = TARGET_REGEX
    modules_to_save: tuple[str, ...] = ()
    max_new_tokens: int = 256
    min_pixels: int = DEFAULT_MIN_PIXELS
    max_pixels: int = DEFAULT_MAX_PIXELS
    image_root: str | None = None
    max_length: int | None = None
    score_batch_size: int = 16
    max_rows_per_pass: int = 0
    device: str = "cpu"
    dtype: str = "float32"

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["primitive_types"] = [dict(p) for p in self.primitive_types]
        return {"format_version": FORMAT_VERSION, **d}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ReasonerConfig:
        if int(d.get("format_version", FORMAT_VERSION)) != FORMAT_VERSION:
            raise ValueError(f"{REASONER_FILE}: unsupported format_version {d.get('format_version')!r}")
        missing = [k for k in ("base_path", "domain", "primitive_types") if k not in d]
        if missing:
            raise ValueError(f"{REASONER_FILE}: missing fields {missing}")
        kw = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        kw["primitive_types"] = tuple(dict(p) for p in d["primitive_types"])
        kw["modules_to_save"] = tuple(d.get("modules_to_save", ()))
        return cls(**kw)


@dataclass(frozen=True)
class Generation:
    """One generated answer.

    Attributes:
        demo_id: The demonstration id.
        text: Decoded text (special tokens removed); for ``forced`` it starts with the given prefix.
        n_new_tokens: Generated tokens, including the end-of-turn token when one was produced.
        latency_s: Per-sample share of the batched ``generate`` call that produced it: its wall time divided by
            the batch size (seconds), so that the sum over samples is the generation time.
        hit_cap: Generation stopped at the token budget without an end token.
    """

    demo_id: str
    text: str
    n_new_tokens: int
    latency_s: float
    hit_cap: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"demo_id": self.demo_id, "text": self.text, "n_new_tokens": self.n_new_tokens,
                "latency_s": self.latency_s, "hit_cap": self.hit_cap}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Generation:
        return cls(str(d["demo_id"]), str(d["text"]), int(d["n_new_tokens"]), float(d["latency_s"]),
                   bool(d.get("hit_cap", False)))


@dataclass(frozen=True)
class TrainReport:
    """Outcome of :meth:`Qwen3VLReasoner.train`.

    Attributes:
        n_sequences: Training rows.
        steps: Optimizer steps taken.
        epochs: Epochs completed (fractional).
        loss_curve: ``((step, mean loss over the logging window), ...)``; loss in nats per completion token.
        runtime_s: Training wall time.
        stopped_by_budget: True when ``time_budget_s`` ended training early.
        trainable_params: Trainable parameter count.
        adapter_dir: Where the adapter was saved ("" when not saved).
        n_tokens: Non-padding tokens processed (prompt + completion, all ranks).
    """

    n_sequences: int
    steps: int
    epochs: float
    loss_curve: tuple[tuple[int, float], ...]
    runtime_s: float
    stopped_by_budget: bool
    trainable_params: int
    adapter_dir: str = ""
    n_tokens: int = 0

    @property
    def tokens_per_s(self) -> float:
        """Non-padding tokens per second of training wall time."""
        return self.n_tokens / self.runtime_s if self.runtime_s > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"n_sequences": self.n_sequences, "steps": self.steps, "epochs": self.epochs,
                "loss_curve": [list(p) for p in self.loss_curve], "runtime_s": self.runtime_s,
                "stopped_by_budget": self.stopped_by_budget, "trainable_params": self.trainable_params,
                "adapter_dir": self.adapter_dir, "n_tokens": self.n_tokens, "tokens_per_s": self.tokens_per_s}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainReport:
        return cls(int(d["n_sequences"]), int(d["steps"]), float(d["epochs"]),
                   tuple((int(s), float(v)) for s, v in d["loss_curve"]), float(d["runtime_s"]),
                   bool(d["stopped_by_budget"]), int(d["trainable_params"]), str(d.get("adapter_dir", "")),
                   int(d.get("n_tokens", 0)))
