"""GPU smoke test of the recipe on the real Qwen3-VL-4B architecture with random weights (no checkpoint needed).

Builds the shipped Qwen3-VL-4B-Instruct architecture (rbencore_nav/data/model_configs) in bf16 with random weights on
one GPU, wraps it with the nuscenes_av LoRA, and runs a few warmstart steps, one refine batch (K posterior samples
per demonstration, exactly scored) and one predict batch on the bundled nuScenes-format demonstrations with
nuScenes-sized (1600 x 900) front images. Prints tokens/s and the peak GPU memory of each phase, next to the
check-model estimate of the training step. The tokenizer is our small offline BPE (the real one is not shipped), so
the special-token ids of the config are replaced by the tokenizer's; every tensor shape is the real model's.

``--tiny`` runs the same phases with the tiny model on CPU in seconds (what the test suite runs).

Usage:
    bash scripts/gpu_smoke.sh                 # one GPU, under 8 minutes on an H100 (a timeout enforces it)
    python scripts/gpu_smoke.py --tiny        # CPU, tiny model
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FULL = {"steps": 4, "batch_size": 2, "refine_demos": 4, "k": 4, "new_tokens": 64, "predict_batch": 8}
TINY = {"steps": 2, "batch_size": 2, "refine_demos": 2, "k": 2, "new_tokens": 8, "predict_batch": 2}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="tiny model on CPU (seconds; no GPU needed)")
    p.add_argument("--steps", type=int, default=None, help="warmstart optimizer steps (default: 4; tiny 2)")
    p.add_argument("--batch-size", type=int, default=None, help="training rows per step (default: 2; tiny 2)")
    p.add_argument("--refine-demos", type=int, default=None, help="demonstrations in the refine batch (4; tiny 2)")
    p.add_argument("--k", type=int, default=None, help="posterior samples per demonstration (4; tiny 2)")
    p.add_argument("--new-tokens", type=int, default=None, help="generated tokens per sequence (64; tiny 8)")
    p.add_argument("--predict-batch", type=int, default=None, help="demonstrations in the predict batch (8; tiny 2)")
    p.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    args = p.parse_args(argv)
    defaults = TINY if args.tiny else FULL
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    return args


def demos_with_images(work: Path, size: tuple[int, int], n: int) -> tuple[list, tuple]:
    """The bundled nuScenes-format training demonstrations, each with a fresh random front image of ``size``."""
    import dataclasses

    import numpy as np
    from PIL import Image

    from rbencore_nav.recipe.config import load_config
    from rbencore_nav.recipe.data import prepare_data

    data = prepare_data(load_config(REPO / "configs" / "tiny_driving.yaml"), work)
    rng = np.random.default_rng(0)
    out = []
    for i, d in enumerate(data.train[:n]):
        path = work / "images" / f"{i}.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path, quality=85)
        out.append(dataclasses.replace(d, context=dataclasses.replace(d.context, images=(str(path),))))
    return out, data.types


def build_reasoner(types: tuple, tiny: bool, min_pixels: int, max_pixels: int):
    """A LoRA reasoner around a random-weight model: the real 4B architecture on CUDA in bf16, or the tiny one."""
    import torch
    from peft import LoraConfig, get_peft_model
    from transformers import Qwen2VLImageProcessorPil, Qwen3VLForConditionalGeneration

    from rbencore_nav.models.arch import SHIPPED_DIR, load_arch_config
    from rbencore_nav.models.loading import ImageOnlyQwen3VLProcessor
    from rbencore_nav.models.reasoner import Qwen3VLReasoner
    from rbencore_nav.models.records import TARGET_REGEX, ReasonerConfig
    from rbencore_nav.models.tiny import CHAT_TEMPLATE, build_tokenizer, default_corpus, tiny_config
    from rbencore_nav.recipe.base import tag_tokens

    tok = build_tokenizer(default_corpus(), 512, tag_tokens(types))
    ids = {k: tok.convert_tokens_to_ids(t) for k, t in (("image_token_id", "<|image_pad|>"),
           ("video_token_id", "<|video_pad|>"), ("vision_start_token_id", "<|vision_start|>"),
           ("vision_end_token_id", "<|vision_end|>"))}
    if tiny:
        config, device, dtype = tiny_config(tok), torch.device("cpu"), torch.float32
    else:
        config, device, dtype = load_arch_config(SHIPPED_DIR / "Qwen3-VL-4B-Instruct.json"), torch.device("cuda"), \
            torch.bfloat16
        for k, v in ids.items():
            setattr(config, k, v)
        config.text_config.pad_token_id = tok.pad_token_id
    torch.manual_seed(0)
    with torch.device(device):
        model = Qwen3VLForConditionalGeneration._from_config(config, dtype=dtype).eval()
    model.generation_config.eos_token_id = [tok.convert_tokens_to_ids("<|im_end|>"), tok.pad_token_id]
    model.generation_config.pad_token_id = tok.pad_token_id
    ip = Qwen2VLImageProcessorPil(patch_size=16, temporal_patch_size=2, merge_size=2, image_mean=[0.5] * 3,
                                  image_std=[0.5] * 3, size={"shortest_edge": min_pixels, "longest_edge": max_pixels})
    tok.chat_template = CHAT_TEMPLATE
    processor = ImageOnlyQwen3VLProcessor(image_processor=ip, tokenizer=tok, video_processor=None,
                                          chat_template=CHAT_TEMPLATE)
    pm = get_peft_model(model, LoraConfig(r=16, lora_alpha=32, lora_dropout=0.0, target_modules=TARGET_REGEX,
                                          bias="none", task_type="CAUSAL_LM"))
    cfg = ReasonerConfig(base_path="(random weights)", domain="driving", primitive_types=tuple(t.to_dict() for t in types),
                         lora_r=16, lora_alpha=32, min_pixels=min_pixels, max_pixels=max_pixels,
                         device=str(device), dtype=str(dtype).replace("torch.", ""))
    return Qwen3VLReasoner(pm, processor, cfg)


class Phase:
    """Wall time and peak CUDA memory of one phase (memory 0 on CPU)."""

    def __init__(self, name: str) -> None:
        self.name, self.seconds, self.peak_gib = name, 0.0, 0.0

    def __enter__(self) -> Phase:
        import torch

        if torch.cuda.is_available():
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        import torch

        if torch.cuda.is_available():
            torch.cuda.synchronize()
            self.peak_gib = torch.cuda.max_memory_allocated() / 2 ** 30
        self.seconds = time.perf_counter() - self._t0


def run(args: argparse.Namespace, work: Path) -> dict:
    import numpy as np
    import torch

    from rbencore_nav.encore.dropout import build_warmstart

    if not args.tiny and not torch.cuda.is_available():
        raise SystemExit("gpu_smoke: no CUDA device (use --tiny for the CPU version)")
    size, (lo, hi) = ((64, 36), (1024, 4096)) if args.tiny else ((1600, 900), (200704, 1003520))
    n = max(args.refine_demos, args.predict_batch, args.batch_size)
    demos, types = demos_with_images(work, size, n)
    with Phase("build") as build:
        reasoner = build_reasoner(types, args.tiny, lo, hi)
    n_params = sum(p.numel() for p in reasoner.model.parameters())
    seqs = build_warmstart(demos, types, 0.5, 2, 0).to_sequences(demos)
    with Phase("warmstart") as warm:
        report = reasoner.train(seqs, output_dir=work / "warm", max_steps=args.steps, lr=1e-4,
                                batch_size=args.batch_size, logging_steps=1, save=False, group_by_length=False)
    with Phase("refine") as refine:
        props = reasoner.propose(demos[:args.refine_demos], args.k, temperature=1.0,
                                 seeds=list(range(args.refine_demos)), max_new_tokens=args.new_tokens)
    refine_tokens = sum(c.n_tokens for p in props for c in p.candidates)
    assert all(np.isfinite(p.log_joint).all() and np.isfinite(p.log_posterior).all() for p in props)
    with Phase("predict") as predict:
        gens = reasoner.generate(demos[:args.predict_batch], "prior", max_new_tokens=args.new_tokens,
                                 batch_size=args.predict_batch)
    predict_tokens = sum(g.n_new_tokens for g in gens)
    rows = len(reasoner.encode(seqs[0])["input_ids"])
    return {"model": "tiny" if args.tiny else "Qwen3-VL-4B (random weights, bf16)", "parameters": n_params,
            "trainable": report.trainable_params, "tokens_per_row_example": rows,
            "phases": {
                "build": {"s": build.seconds, "peak_gib": build.peak_gib},
                "warmstart": {"s": warm.seconds, "peak_gib": warm.peak_gib, "steps": report.steps,
                              "batch_size": args.batch_size, "tokens": report.n_tokens,
                              "tokens_per_s": report.tokens_per_s,
                              "loss": [v for _, v in report.loss_curve]},
                "refine": {"s": refine.seconds, "peak_gib": refine.peak_gib, "demos": args.refine_demos, "k": args.k,
                           "generated_tokens": refine_tokens, "tokens_per_s": refine_tokens / refine.seconds},
                "predict": {"s": predict.seconds, "peak_gib": predict.peak_gib, "rows": len(gens),
                            "generated_tokens": predict_tokens, "tokens_per_s": predict_tokens / predict.seconds}}}


def estimate_gib(batch_size: int) -> float:
    """check-model's training-step estimate for this shape (nuscenes_av, single GPU, the given batch)."""
    from rbencore_nav.recipe.check import RunShape, check_model
    from rbencore_nav.recipe.config import load_config

    cfg = load_config(REPO / "configs" / "nuscenes_av.yaml", [f"train.batch_size={batch_size}"])
    return check_model(cfg, shape=RunShape(strategy="single", gpus=1)).estimates[0].total_bytes / 2 ** 30


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu_smoke_") as tmp:
        res = run(args, Path(tmp))
    res["total_s"] = time.perf_counter() - t0
    if not args.tiny:
        res["check_model_train_estimate_gib"] = estimate_gib(args.batch_size)
    print(f"gpu_smoke: {res['model']}, {res['parameters']:,} parameters ({res['trainable']:,} trainable)")
    for name, ph in res["phases"].items():
        rate = f", {ph['tokens_per_s']:,.0f} tokens/s" if "tokens_per_s" in ph else ""
        print(f"  {name:<10} {ph['s']:8.1f} s{rate}, peak GPU memory {ph['peak_gib']:.2f} GiB")
    if "check_model_train_estimate_gib" in res:
        print(f"  check-model estimate of the training step (batch {args.batch_size}, up to 2,260 tokens/row, "
              f"no checkpointing): {res['check_model_train_estimate_gib']:.2f} GiB")
    print(f"gpu_smoke: done in {res['total_s']:.1f} s")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
