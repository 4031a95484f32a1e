"""Per-GPU memory estimates of the recipe's training and generation for a Qwen3-VL architecture (no GPU needed).

A bookkeeping estimate, not a measurement: every term is a formula over the architecture, the parameter counts and
the run shape, listed with its assumption (:attr:`MemoryEstimate.assumptions`). Expect the real peak to differ by
roughly +-25 % (allocator fragmentation, kernel workspaces, the transient vision-tower forward).

Activations saved for backward, per token and decoder layer, in elements of the compute dtype (SDPA / flash
attention, so no L x L score matrix; LoRA's rank-r intermediates are negligible):

* attention: the input-norm input and output (2 H), q / k / v projections before and after q/k-norm + rotary
  (2 q + 3 kv with q = heads * head_dim, kv = kv_heads * head_dim; v is not rotated), the attention output (q);
* dense MLP: the post-attention norm input and output (2 H), gate, up, silu(gate) and their product (4 I);
* MoE MLP (per token, top-k experts): the norm input and output (2 H), router logits (2 E, float32), the k routed
  copies of the token (k H) and gate, up, silu(gate), product for each (4 k I_moe).

With activation checkpointing only each layer's input (H) is kept, plus one layer's activations being recomputed.
Logits exist only at trained (completion) positions (the collator's ``logits_to_keep``): bf16 logits, their float32
copy in the loss and its gradient, i.e. 10 bytes per position and vocabulary entry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

GIB = 2 ** 30
OVERHEAD_GIB = 2.0  # CUDA context, allocator reserve, NCCL buffers (assumed)
ADAM_BYTES = 16     # float32 LoRA weight + gradient + AdamW exp_avg + exp_avg_sq
DTYPE_BYTES = {"bfloat16": 2, "float16": 2, "float32": 4}


@dataclass(frozen=True)
class ArchSummary:
    """The dimensions the estimate needs (from a Qwen3-VL / Qwen3-VL-MoE config).

    Attributes:
        hidden, layers, heads, kv_heads, head_dim, intermediate, vocab: Text decoder sizes.
        experts, top_k, moe_intermediate: MoE sizes (0 for a dense model).
        layer_params: Parameters of one decoder layer (the FSDP unit that is all-gathered at once).
    """

    hidden: int
    layers: int
    heads: int
    kv_heads: int
    head_dim: int
    intermediate: int
    vocab: int
    experts: int = 0
    top_k: int = 0
    moe_intermediate: int = 0
    layer_params: int = 0

    @classmethod
    def from_config(cls, config: Any, layer_params: int = 0) -> ArchSummary:
        t = config.text_config
        return cls(hidden=t.hidden_size, layers=t.num_hidden_layers, heads=t.num_attention_heads,
                   kv_heads=t.num_key_value_heads, head_dim=t.head_dim, intermediate=t.intermediate_size,
                   vocab=t.vocab_size, experts=int(getattr(t, "num_experts", 0) or 0),
                   top_k=int(getattr(t, "num_experts_per_tok", 0) or 0),
                   moe_intermediate=int(getattr(t, "moe_intermediate_size", 0) or 0), layer_params=layer_params)

    def activation_elems(self) -> int:
        """Elements saved for backward per token per decoder layer (module docstring)."""
        q, kv = self.heads * self.head_dim, self.kv_heads * self.head_dim
        attn = 2 * self.hidden + 2 * q + 3 * kv + q
        if self.experts:
            mlp = 2 * self.hidden + 2 * self.experts + self.top_k * self.hidden + 4 * self.top_k * self.moe_intermediate
        else:
            mlp = 2 * self.hidden + 4 * self.intermediate
        return attn + mlp

    def kv_bytes_per_token(self, dtype_bytes: int) -> int:
        """KV-cache bytes per cached token (all layers, keys and values)."""
        return 2 * self.layers * self.kv_heads * self.head_dim * dtype_bytes


@dataclass(frozen=True)
class MemoryLine:
    """One term of an estimate: ``name``, ``bytes`` per GPU and the formula it came from."""

    name: str
    bytes: float
    formula: str


@dataclass(frozen=True)
class MemoryEstimate:
    """A per-GPU estimate: its terms, their sum and the run shape it assumed."""

    title: str
    lines: tuple[MemoryLine, ...]
    shape: str

    @property
    def total_bytes(self) -> float:
        return float(sum(x.bytes for x in self.lines))

    def to_dict(self) -> dict[str, Any]:
        return {"title": self.title, "shape": self.shape, "total_gib": self.total_bytes / GIB,
                "lines": [{"name": x.name, "gib": x.bytes / GIB, "formula": x.formula} for x in self.lines]}


def _shard(strategy: str, gpus: int) -> int:
    return gpus if strategy == "fsdp" else 1


def training_memory(arch: ArchSummary, *, frozen: int, trainable: int, batch: int, seq_len: int,
                    completion_len: int, dtype: str, strategy: str, gpus: int, checkpointing: bool = False,
                    expert_lora: bool = False) -> MemoryEstimate:
    """Per-GPU memory of one training micro-step (forward + backward + AdamW step).

    Args:
        arch: Architecture dimensions.
        frozen, trainable: Parameter counts (base weights frozen; LoRA in float32).
        batch: Rows per GPU per micro-step (``train.batch_size``).
        seq_len: Tokens per row (image + prompt + completion).
        completion_len: Trained tokens per row (positions that get logits).
        dtype: Base-weight and activation dtype.
        strategy: ``"single"``, ``"ddp"`` (full replica per GPU) or ``"fsdp"`` (weights, LoRA and optimizer state
            fully sharded over ``gpus``).
        gpus: GPUs sharing the job.
        checkpointing: Estimate with activation checkpointing (``train.gradient_checkpointing``).
        expert_lora: LoRA on the fused MoE experts (peft ``target_parameters``): peft adds the low-rank delta to
            each bf16 expert stack in every forward, and the merged stack (E x 3 I_moe x H) is kept for backward.
    """
    b, n = DTYPE_BYTES[dtype], _shard(strategy, gpus)
    tokens = batch * seq_len
    lines = [MemoryLine("base weights (frozen)", frozen * b / n, f"{frozen:,} x {b} B" + (f" / {n} GPUs" if n > 1 else "")),
             MemoryLine("LoRA weights + grads + AdamW", trainable * ADAM_BYTES / n,
                        f"{trainable:,} x {ADAM_BYTES} B (float32 weight, grad, 2 moments)" + (f" / {n}" if n > 1 else ""))]
    if strategy == "ddp":
        lines.append(MemoryLine("DDP gradient buckets", trainable * 4.0, f"{trainable:,} x 4 B"))
    if strategy == "fsdp":
        lines.append(MemoryLine("FSDP all-gathered layers", 2 * arch.layer_params * b,
                                f"2 layers (current + prefetched) x {arch.layer_params:,} x {b} B"))
    per_layer = arch.activation_elems() * b
    if checkpointing:
        act = tokens * (arch.layers * arch.hidden * b + per_layer)
        formula = f"{tokens:,} tokens x ({arch.layers} layers x {arch.hidden} x {b} B + one layer {per_layer:,} B)"
    else:
        act = tokens * arch.layers * per_layer
        formula = f"{tokens:,} tokens x {arch.layers} layers x {per_layer:,} B"
    lines.append(MemoryLine("activations" + (" (checkpointed)" if checkpointing else ""), act, formula))
    if expert_lora:
        merged = arch.experts * 3 * arch.moe_intermediate * arch.hidden * b
        kept = 1 if checkpointing else arch.layers
        lines.append(MemoryLine("merged expert weights (LoRA)", kept * merged,
                                f"{kept} layer(s) x {arch.experts} experts x 3 x {arch.moe_intermediate} x "
                                f"{arch.hidden} x {b} B"))
    lines.append(MemoryLine("logits at trained positions", batch * completion_len * arch.vocab * 10.0,
                            f"{batch} x {completion_len} x {arch.vocab:,} x 10 B"))
    lines.append(MemoryLine("framework overhead", OVERHEAD_GIB * GIB, f"{OVERHEAD_GIB} GiB assumed"))
    shape = (f"{strategy} x {gpus} GPU(s), {dtype}, batch {batch}/GPU, {seq_len:,} tokens/row "
             f"({completion_len:,} trained)")
    return MemoryEstimate("train" + (" with activation checkpointing" if checkpointing else ""), tuple(lines), shape)


def prefill_bytes_per_token(arch: ArchSummary, dtype_bytes: int) -> int:
    """Transient bytes per prompt token while one decoder layer runs the prefill (hidden in / out / residual, the
    q / k / v projections and the MLP's two intermediates; no activation is kept for backward)."""
    q, kv = arch.heads * arch.head_dim, arch.kv_heads * arch.head_dim
    inter = max(arch.intermediate, arch.top_k * arch.moe_intermediate)
    return (3 * arch.hidden + q + 2 * kv + 2 * inter) * dtype_bytes


SAMPLING_LOGIT_BYTES = 12
"""Per row and vocabulary entry while sampling one token: float32 logits, their log-softmax and the Gumbel noise."""
RESERVE_GIB = 1.0
"""Free memory a pass leaves unused at run time (allocator fragmentation, kernel workspaces)."""


def generation_row_bytes(arch: ArchSummary, *, prompt_len: int, new_tokens: int, dtype_bytes: int) -> float:
    """Bytes one generated row adds to a pass: its key/value cache (prompt + cap tokens), its prefill working set
    (:func:`prefill_bytes_per_token`) and its sampling logits."""
    return float((prompt_len + new_tokens) * arch.kv_bytes_per_token(dtype_bytes)
                 + prompt_len * prefill_bytes_per_token(arch, dtype_bytes) + arch.vocab * SAMPLING_LOGIT_BYTES)


def max_generation_rows(arch: ArchSummary, *, free_bytes: float, prompt_len: int, new_tokens: int,
                        dtype_bytes: int) -> int:
    """Rows of one generation pass that fit ``free_bytes`` (memory not yet used: weights already subtracted),
    keeping :data:`RESERVE_GIB` unused; 0 when not even one row fits."""
    row = generation_row_bytes(arch, prompt_len=prompt_len, new_tokens=new_tokens, dtype_bytes=dtype_bytes)
    return max(0, int((free_bytes - RESERVE_GIB * GIB) // row))


def _pass_sizes(arch: ArchSummary, params: int, trainable: int, prompt_len: int, new_tokens: int,
                dtype: str) -> tuple[int, int, int, int, list[MemoryLine]]:
    """Dtype bytes, KV bytes per token, sequence length, prefill bytes per token and the weight lines of a pass."""
    b = DTYPE_BYTES[dtype]
    lines = [MemoryLine("weights", params * b, f"{params:,} x {b} B"),
             MemoryLine("LoRA weights", trainable * 4.0, f"{trainable:,} x 4 B")]
    return b, arch.kv_bytes_per_token(b), prompt_len + new_tokens, prefill_bytes_per_token(arch, b), lines


def generation_memory(arch: ArchSummary, *, params: int, trainable: int, rows: int, prompt_len: int,
                      new_tokens: int, dtype: str, title: str) -> MemoryEstimate:
    """Per-GPU memory of one generation pass (refine / predict run data-parallel: a full replica per GPU).

    Args:
        arch: Architecture dimensions.
        params: Base parameter count; trainable: LoRA parameters (float32).
        rows: Sequences decoded together (refine: rows per pass of demos x K; predict: the batch).
        prompt_len, new_tokens: Prompt tokens and the generation cap (the KV cache holds both).
        dtype: Weight / cache dtype.
        title: Label (``"refine sample"``, ``"predict generate"``).
    """
    b, kv, seq, pre, lines = _pass_sizes(arch, params, trainable, prompt_len, new_tokens, dtype)
    lines += [MemoryLine("KV cache", rows * seq * kv, f"{rows} rows x {seq:,} tokens x {kv:,} B"),
             MemoryLine("prefill working set (one layer)", rows * prompt_len * pre,
                        f"{rows} rows x {prompt_len:,} tokens x {pre:,} B"),
             MemoryLine("sampling logits", rows * arch.vocab * float(SAMPLING_LOGIT_BYTES),
                        f"{rows} rows x {arch.vocab:,} x {SAMPLING_LOGIT_BYTES} B"),
             MemoryLine("framework overhead", OVERHEAD_GIB * GIB, f"{OVERHEAD_GIB} GiB assumed")]
    return MemoryEstimate(title, tuple(lines), f"{rows} rows per pass, {prompt_len:,} prompt + {new_tokens:,} new "
                          f"tokens, {dtype}")


def scoring_memory(arch: ArchSummary, *, params: int, trainable: int, rows: int, prompt_len: int,
                   new_tokens: int, dtype: str, title: str) -> MemoryEstimate:
    """Per-GPU memory of one teacher-forced scoring pass of ``rows`` candidates after one cached prompt.

    Args:
        arch: Architecture dimensions.
        params: Base parameter count; trainable: LoRA parameters (float32).
        rows: Candidates per pass (``score_batch_size``, at most K).
        prompt_len, new_tokens: The shared prompt and the scored continuation length (the cap).
        dtype: Weight / cache dtype.
        title: Label (``"refine score"``).
    """
    b, kv, seq, pre, lines = _pass_sizes(arch, params, trainable, prompt_len, new_tokens, dtype)
    lines += [MemoryLine("KV cache (prompt copied per row)", (rows + 1) * seq * kv,
                        f"({rows} rows + the prompt) x {seq:,} tokens x {kv:,} B"),
             MemoryLine("forward working set (one layer)", max(prompt_len, rows * new_tokens) * pre,
                        f"max({prompt_len:,}, {rows} x {new_tokens:,}) tokens x {pre:,} B"),
             MemoryLine("scoring logits", rows * new_tokens * arch.vocab * (b + 4.0),
                        f"{rows} rows x {new_tokens:,} x {arch.vocab:,} x ({b} + 4) B"),
             MemoryLine("framework overhead", OVERHEAD_GIB * GIB, f"{OVERHEAD_GIB} GiB assumed")]
    return MemoryEstimate(title, tuple(lines), f"{rows} rows per pass, {prompt_len:,} prompt + {new_tokens:,} "
                          f"scored tokens, {dtype}")
