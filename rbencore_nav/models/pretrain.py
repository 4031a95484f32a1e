"""Language pretraining of a tiny random Qwen3-VL: the stand-in for a pretrained VLM in the CPU demo.

A real recipe starts from Qwen3-VL, which already reads and writes the domain's language. A random tiny model
does not, so the embedded demo first trains it (all text-model weights; the vision tower is not used and stays
frozen) as a plain causal language model on the domain's texts -- contexts, primitive texts and trajectories --
cut from the TRAINING demonstrations, shuffled, and packed into fixed-length blocks. None of the recipe's formats
appear (no prompts, question tags or action headers), and texts of one demonstration are not kept together, so
the base learns the language, not the context-to-action mapping; every recipe stage then starts from this base
with a fresh LoRA adapter, as the paper's stages start from Qwen3-VL.

The result is a regular checkpoint folder (``save_pretrained`` + tokenizer, image processor, chat template) that
loads through :func:`rbencore_nav.models.loading.load_base` like a real one.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rbencore_nav.core.staging import apply_umask
from rbencore_nav.models.loading import load_base
from rbencore_nav.models.train_console import TrainConsoleCallback

logger = logging.getLogger(__name__)
_COPY = ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "chat_template.jinja",
         "preprocessor_config.json", "added_tokens.json", "vocab.json", "merges.txt")


@dataclass(frozen=True)
class PretrainReport:
    """Outcome of :func:`pretrain_checkpoint`.

    Attributes:
        n_texts: Documents in the corpus.
        n_tokens: Tokens in the packed stream.
        n_blocks: Training blocks of ``block_size`` tokens.
        steps: Optimizer steps taken.
        epochs: Passes over the blocks (fractional).
        loss_curve: ``((step, loss), ...)`` in nats per token.
        runtime_s: Training wall time.
    """

    n_texts: int
    n_tokens: int
    n_blocks: int
    steps: int
    epochs: float
    loss_curve: tuple[tuple[int, float], ...]
    runtime_s: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["loss_curve"] = [list(p) for p in self.loss_curve]
        return d


def pack_blocks(texts: Sequence[str], tokenizer: Any, block_size: int, seed: int, separator: str = "\n\n"
                ) -> torch.Tensor:
    """Shuffle ``texts`` (seeded), join them with ``separator`` and cut the token stream into full blocks.

    Returns:
        ``(n_blocks, block_size)`` int64 token ids (the ragged tail is dropped).
    """
    if block_size < 8:
        raise ValueError(f"block_size must be >= 8, got {block_size}")
    order = np.random.default_rng(seed).permutation(len(texts))
    sep = tokenizer(separator, add_special_tokens=False)["input_ids"]
    stream: list[int] = []
    for i in order:
        stream += tokenizer(texts[int(i)], add_special_tokens=False)["input_ids"] + sep
    n = len(stream) // block_size
    if n == 0:
        raise ValueError(f"pretraining corpus has {len(stream)} tokens, fewer than one block of {block_size}")
    return torch.tensor(stream[:n * block_size], dtype=torch.long).view(n, block_size)


class _Blocks(torch.utils.data.Dataset):
    def __init__(self, blocks: torch.Tensor) -> None:
        self.blocks = blocks

    def __len__(self) -> int:
        return self.blocks.shape[0]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ids = self.blocks[i]
        return {"input_ids": ids, "labels": ids.clone(), "attention_mask": torch.ones_like(ids)}


def pretrain_checkpoint(base_dir: str | Path, out_dir: str | Path, texts: Sequence[str], *, steps: int,
                        batch_size: int = 16, lr: float = 3e-3, block_size: int = 256, seed: int = 0,
                        warmup_steps: int | float = 0.05) -> PretrainReport:
    """Train the text model of ``base_dir`` as a causal LM on ``texts`` and save a full checkpoint to ``out_dir``.

    Args:
        base_dir: A (tiny) Qwen3-VL checkpoint folder.
        out_dir: Destination checkpoint folder (created; the caller makes the write atomic, e.g. by renaming).
        texts: Plain-text documents (see the module docstring for what belongs there).
        steps: Optimizer steps (> 0).
        batch_size: Blocks per step.
        lr: Peak learning rate (linear decay after warmup).
        block_size: Tokens per block.
        seed: Seeds the document order and the data order.
        warmup_steps: Warmup steps (< 1: fraction of ``steps``).

    Returns:
        The :class:`PretrainReport` (also saved as ``out_dir/pretrain_report.json`` by the caller).
    """
    from transformers import PrinterCallback, Trainer, TrainingArguments

    if steps < 1:
        raise ValueError(f"pretraining needs steps >= 1, got {steps}")
    base_dir, out = Path(base_dir), Path(out_dir)
    model, processor = load_base(base_dir)
    for name, p in model.named_parameters():
        p.requires_grad_("visual" not in name.split("."))
    blocks = pack_blocks(texts, processor.tokenizer, block_size, seed)
    out.mkdir(parents=True, exist_ok=True)
    on_cuda = model.device.type == "cuda"
    args = TrainingArguments(
        output_dir=str(out / "trainer"), max_steps=steps, learning_rate=lr, per_device_train_batch_size=batch_size,
        lr_scheduler_type="linear", warmup_steps=warmup_steps, weight_decay=0.0, seed=seed, data_seed=seed,
        logging_strategy="steps", logging_steps=max(1, steps // 10), save_strategy="no", report_to="none",
        remove_unused_columns=False, dataloader_num_workers=0, use_cpu=not on_cuda,
        bf16=on_cuda and model.dtype == torch.bfloat16, disable_tqdm=True)  # the bar: TrainConsoleCallback
    trainer = Trainer(model=model, args=args, train_dataset=_Blocks(blocks), callbacks=[TrainConsoleCallback("pretrain")])
    trainer.remove_callback(PrinterCallback)
    t0 = time.perf_counter()
    result = trainer.train()
    runtime = time.perf_counter() - t0
    model.eval()
    model.save_pretrained(str(out))
    for name in _COPY:
        if (base_dir / name).is_file():
            shutil.copy2(base_dir / name, out / name)
    shutil.rmtree(out / "trainer", ignore_errors=True)
    apply_umask(out)  # safetensors writes the weights 0600
    curve = tuple((int(h["step"]), float(h["loss"])) for h in trainer.state.log_history if "loss" in h)
    n_tokens = int(blocks.numel())
    logger.debug("pretrained %s for %d steps in %.1f s on %d tokens; final loss %s", out, result.global_step,
                runtime, n_tokens, curve[-1][1] if curve else "n/a")
    return PretrainReport(len(texts), n_tokens, int(blocks.shape[0]), int(result.global_step),
                          float(trainer.state.epoch or 0.0), curve, runtime)
