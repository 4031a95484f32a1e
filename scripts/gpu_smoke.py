"""GPU smoke test of the recipe on the real Qwen3-VL-4B architecture with random weights (no checkpoint needed).

Builds the shipped Qwen3-VL-4B-Instruct architecture (rbencore_nav/data/model_configs) in bf16 with random weights on
one GPU, wraps it with the nuscenes_av LoRA, and runs a few warmstart steps without and with activation
checkpointing (the second also writes a resumable Trainer checkpoint), one refine batch (K posterior samples per
demonstration, exactly scored) sampled twice -- in one pass and in passes of ``--rows-per-pass`` rows (the bounded
sampler; the candidates must agree) -- and one predict batch, on the bundled nuScenes-format demonstrations with
nuScenes-sized (1600 x 900) front images. Prints tokens/s and the peak GPU memory of each phase next to the
estimate of rbencore_nav/models/memory.py for the same shape (the measured token lengths), so a first GPU run
validates the estimator check-model uses. The tokenizer is our small offline BPE (the real one is not shipped), so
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
FULL = {"steps": 4, "batch_size": 2, "refine_demos": 4, "k": 4, "new_tokens": 64, "predict_batch": 8,
        "rows_per_pass": 4}
TINY = {"steps": 2, "batch_size": 2, "refine_demos": 2, "k": 2, "new_tokens": 8, "predict_batch": 2,
        "rows_per_pass": 1}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="tiny model on CPU (seconds; no GPU needed)")
    p.add_argument("--steps", type=int, default=None, help="warmstart optimizer steps (default: 4; tiny 2)")
    p.add_argument("--batch-size", type=int, default=None, help="training rows per step (default: 2; tiny 2)")
    p.add_argument("--refine-demos", type=int, default=None, help="demonstrations in the refine batch (4; tiny 2)")
    p.add_argument("--k", type=int, default=None, help="posterior samples per demonstration (4; tiny 2)")
    p.add_argument("--new-tokens", type=int, default=None, help="generated tokens per sequence (64; tiny 8)")
    p.add_argument("--predict-batch", type=int, default=None, help="demonstrations in the predict batch (8; tiny 2)")
    p.add_argument("--rows-per-pass", type=int, default=None,
                   help="rows per sampling pass of the bounded refine run (4; tiny 1)")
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
    from rbencore_nav.models.artifacts import TARGET_REGEX, ReasonerConfig
    from rbencore_nav.models.loading import ImageOnlyQwen3VLProcessor
    from rbencore_nav.models.reasoner import Qwen3VLReasoner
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
    import dataclasses

    import numpy as np
    import torch

    from rbencore_nav.encore.dropout import build_warmstart
    from rbencore_nav.models.training import CheckpointPolicy

    if not args.tiny and not torch.cuda.is_available():
        raise SystemExit("gpu_smoke: no CUDA device (use --tiny for the CPU version)")
    size, (lo, hi) = ((64, 36), (1024, 4096)) if args.tiny else ((1600, 900), (200704, 1003520))
    n = max(args.refine_demos, args.predict_batch, args.batch_size)
    demos, types = demos_with_images(work, size, n)
    with Phase("build") as build:
        reasoner = build_reasoner(types, args.tiny, lo, hi)
    n_params = sum(p.numel() for p in reasoner.model.parameters())
    seqs = build_warmstart(demos, types, 0.5, 2, 0).to_sequences(demos)
    phases, reports = {}, {}
    for name, ckpt in (("warmstart", False), ("warmstart_ckpt", True)):
        policy = CheckpointPolicy(save_steps=max(1, args.steps // 2), identity="gpu_smoke") if ckpt else None
        with Phase(name) as ph:
            rep = reasoner.train(seqs, output_dir=work / name, max_steps=args.steps, lr=1e-4,
                                 batch_size=args.batch_size, logging_steps=1, save=False, group_by_length=False,
                                 gradient_checkpointing=ckpt, checkpoints=policy)
        reports[name] = rep
        saved = sorted(p.name for p in (work / name).glob("checkpoint-*"))
        phases[name] = {"s": ph.seconds, "peak_gib": ph.peak_gib, "steps": rep.steps, "batch_size": args.batch_size,
                        "tokens": rep.n_tokens, "tokens_per_s": rep.tokens_per_s, "checkpointing": ckpt,
                        "loss": [v for _, v in rep.loss_curve], **({"saved": saved} if ckpt else {})}
    passes = {}
    for name, rows in (("refine_one_pass", args.refine_demos * args.k), ("refine", args.rows_per_pass)):
        reasoner.config = dataclasses.replace(reasoner.config, max_rows_per_pass=rows)
        with Phase(name) as ph:
            props = reasoner.propose(demos[:args.refine_demos], args.k, temperature=1.0,
                                     seeds=list(range(args.refine_demos)), max_new_tokens=args.new_tokens)
        assert all(np.isfinite(p.log_joint).all() and np.isfinite(p.log_posterior).all() for p in props)
        passes[name] = props
        tokens = sum(c.n_tokens for p in props for c in p.candidates)
        phases[name] = {"s": ph.seconds, "peak_gib": ph.peak_gib, "demos": args.refine_demos, "k": args.k,
                        "rows_per_pass": rows, "generated_tokens": tokens, "tokens_per_s": tokens / ph.seconds}
    one, split = passes["refine_one_pass"], passes["refine"]
    same = sum(a.text == b.text for p, q in zip(one, split, strict=True)
               for a, b in zip(p.candidates, q.candidates, strict=True))
    phases["refine"]["same_candidates_as_one_pass"] = f"{same}/{args.refine_demos * args.k}"
    phases["refine"]["max_abs_log_q_diff"] = max(float(np.max(np.abs(p.log_posterior - q.log_posterior)))
                                                 for p, q in zip(one, split, strict=True))
    with Phase("predict") as predict:
        gens = reasoner.generate(demos[:args.predict_batch], "prior", max_new_tokens=args.new_tokens,
                                 batch_size=args.predict_batch)
    predict_tokens = sum(g.n_new_tokens for g in gens)
    phases["predict"] = {"s": predict.seconds, "peak_gib": predict.peak_gib, "rows": len(gens),
                         "generated_tokens": predict_tokens, "tokens_per_s": predict_tokens / predict.seconds}
    add_estimates(phases, reasoner, seqs, demos, types, args)
    rows = len(reasoner.encode(seqs[0])["input_ids"])
    return {"model": "tiny" if args.tiny else "Qwen3-VL-4B (random weights, bf16)", "parameters": n_params,
            "trainable": reports["warmstart"].trainable_params, "tokens_per_row_example": rows,
            "phases": {"build": {"s": build.seconds, "peak_gib": build.peak_gib}, **phases}}


def add_estimates(phases: dict, reasoner, seqs, demos, types, args: argparse.Namespace) -> None:  # noqa: ANN001
    """The memory.py estimate of each phase for the shapes it ran (the longest row of the data, one GPU)."""
    from rbencore_nav.encore.sequences import render
    from rbencore_nav.models.memory import ArchSummary, generation_memory, scoring_memory, training_memory

    arch = ArchSummary.from_config(reasoner.model.get_base_model().config)
    dtype = str(reasoner.dtype).replace("torch.", "")
    trainable = sum(reasoner.trainable_parameters().values())
    frozen = sum(p.numel() for p in reasoner.model.parameters()) - trainable
    longest = max(reasoner.row_length(q) for q in seqs)
    completion = max(len(reasoner.completion_ids(q)) for q in seqs)
    prompt = max(len(reasoner._head(render(d, None, "posterior", types)).input_ids) for d in demos)
    train = {"frozen": frozen, "trainable": trainable, "batch": args.batch_size, "seq_len": longest,
             "completion_len": completion, "dtype": dtype, "strategy": "single", "gpus": 1}
    gen = {"params": frozen, "trainable": trainable, "prompt_len": prompt, "dtype": dtype}
    est = {"warmstart": training_memory(arch, **train),
           "warmstart_ckpt": training_memory(arch, **train, checkpointing=True)}
    score = scoring_memory(arch, **gen, rows=min(reasoner.config.score_batch_size, args.k),
                           new_tokens=args.new_tokens, title="refine score")
    for name in ("refine_one_pass", "refine"):
        sample = generation_memory(arch, **gen, rows=phases[name]["rows_per_pass"], new_tokens=args.new_tokens,
                                   title="refine sample")
        est[name] = max(sample, score, key=lambda e: e.total_bytes)
    est["predict"] = generation_memory(arch, **gen, rows=args.predict_batch, new_tokens=args.new_tokens,
                                       title="predict generate")
    for name, e in est.items():
        phases[name]["estimate_gib"] = e.total_bytes / 2 ** 30
        phases[name]["estimate_shape"] = f"{e.title}: {e.shape}"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu_smoke_") as tmp:
        res = run(args, Path(tmp))
    res["total_s"] = time.perf_counter() - t0
    print(f"gpu_smoke: {res['model']}, {res['parameters']:,} parameters ({res['trainable']:,} trainable)")
    for name, ph in res["phases"].items():
        rate = f", {ph['tokens_per_s']:,.0f} tokens/s" if "tokens_per_s" in ph else ""
        est = f", estimate {ph['estimate_gib']:.2f} GiB ({ph['estimate_shape']})" if "estimate_gib" in ph else ""
        print(f"  {name:<16} {ph['s']:8.1f} s{rate}, peak GPU memory {ph['peak_gib']:.2f} GiB{est}")
    r = res["phases"]["refine"]
    print(f"  bounded sampler: {r['rows_per_pass']} rows per pass vs one pass: {r['same_candidates_as_one_pass']} "
          f"candidates identical, max |log q diff| {r['max_abs_log_q_diff']:.2e}; warmstart_ckpt saved "
          f"{', '.join(res['phases']['warmstart_ckpt']['saved']) or 'no checkpoint'}")
    print(f"gpu_smoke: done in {res['total_s']:.1f} s")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
