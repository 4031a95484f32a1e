"""Refinement throughput of :meth:`Qwen3VLReasoner.propose` on the tiny model (CPU), against raw ``generate``.

Three paths over the same demonstrations, K and generation cap, in the same run:

1. ``propose``: what ``refine`` runs -- all K x B posterior samples of a batch of B demonstrations in one cached
   decode loop that drops finished rows (exact tempered sampling, log q recorded while sampling), then the prior
   scoring of every candidate (one cached prompt per demonstration);
2. ``raw_generate``: ``model.generate`` alone on the same K x B posterior prompts (one call per batch, sampling at
   the same temperature, no scoring) -- the cost of sampling with the library and nothing else;
3. ``naive``: one ``generate`` call per candidate and one full teacher-forced scoring pass per candidate and
   term -- what a straightforward implementation of Alg. 2 costs.

Tokens/s counts the sampled tokens (through each candidate's end token) per second of the whole path; the
target is ``propose`` >= 0.8x ``raw_generate`` (it also scores). The candidates are synthetic driving
demonstrations with the embedded demo's text lengths; the model is warm-started for ``--train-steps`` steps so
that candidate lengths are realistic (the training is not timed).

Usage:
    python benchmarks/bench_refine.py                     # 32 demos, K = 16
    python benchmarks/bench_refine.py --n 64 --k 16 --json bench_refine.json
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_report import report_ratios


def synthetic_demos(n: int, image_dir: Path, seed: int) -> tuple[list, tuple]:
    """``n`` driving demonstrations with seven primitives of the embedded demo's lengths, and their types."""
    from PIL import Image

    from rbencore_nav.core.records import Context, Demonstration
    from rbencore_nav.datasets.highway.texts import HIGHWAY_PRIMITIVES

    rng = np.random.default_rng(seed)
    Image.fromarray((rng.random((32, 96, 3)) * 255).astype(np.uint8)).save(image_dir / "frame.png")
    goals = ("KEEP LANE", "CHANGE LANE LEFT", "CHANGE LANE RIGHT")
    demos = []
    for i in range(n):
        v = 18 + 10 * rng.random()
        action = np.round(np.stack([rng.normal(0, 1, 6).cumsum() * 0.3, v * 0.5 * np.arange(1, 7)], 1), 2)
        g = goals[int(rng.integers(3))]
        hist = ", ".join(f"({rng.normal():.1f},{-v * 0.5 * k:.1f})" for k in (4, 3, 2, 1))
        text = (f"*****Ego States:*****\n - Velocity (vx,vy): ({rng.normal() * 0.1:.2f},{v * 0.5:.2f})\n"
                f" - Heading Angular Velocity (v_yaw): (0.00)\n - Acceleration (ax,ay): (0.00,{rng.normal():.2f})\n"
                f" - Can Bus: (0.00,{rng.normal():.2f})\nHistorical Trajectory (last 2 seconds): [{hist}]")
        prims = {"Mission Goal": g,
                 "Perception": f"Lane 2 of 3; shoulders 6m left, 6m right\n - car in the left lane at (-4,{i % 30})",
                 "Notable Objects": f" - Notable Objects: car ahead, gap {i % 40}m, closing 1.5m/s\n"
                                    "   Potential Effects: keep distance",
                 "Collidable Objects": " - Notable Objects: None\n   Potential Effects: None",
                 "Driving Plan": f"{g} WITH CONSTANT SPEED",
                 "Experience": f"Similar experience (confidence 0.{i % 90 + 10}): "
                               f"[(0.0,{v:.1f}), (0.1,{2 * v:.1f}), (0.2,{3 * v:.1f})]",
                 "Weather": f"Overcast, {i % 30} C, calm; it feels mild."}
        demos.append(Demonstration(id=f"bench-{i:04d}", domain="driving",
                                   context=Context(images=("frame.png",), text=text), action=action, primitives=prims))
    return demos, HIGHWAY_PRIMITIVES


def tiny_reasoner(tmp: Path, demos: list, types: tuple, seed: int = 0):
    """A fresh LoRA reasoner on a tiny base (hidden 64, 2 layers, 2 heads, tags as tokens) built in ``tmp``."""
    from rbencore_nav.models.reasoner import Qwen3VLReasoner
    from rbencore_nav.models.tiny import build_tiny_checkpoint
    from rbencore_nav.recipe.base import tag_tokens, tokenizer_corpus

    ckpt = tmp / "base"
    if not (ckpt / "config.json").is_file():
        build_tiny_checkpoint(ckpt, corpus_texts=tokenizer_corpus(demos, types), hidden=64, layers=2, heads=2,
                              vocab_size=1024, seed=seed, whole_tokens=tag_tokens(types))
    return Qwen3VLReasoner.create(ckpt, primitive_types=types, domain="driving", image_root=tmp, lora_r=32,
                                  lora_alpha=64, max_pixels=64 * 64, seed=seed,
                                  modules_to_save=("embed_tokens", "lm_head"))


def run_propose(reasoner, demos, k: int, batch: int, seed: int) -> tuple[float, int]:
    t0, tokens = time.perf_counter(), 0
    for s in range(0, len(demos), batch):
        chunk = demos[s:s + batch]
        for prop in reasoner.propose(chunk, k, temperature=1.0, seeds=[seed + s + i for i in range(len(chunk))]):
            tokens += sum(c.n_tokens for c in prop.candidates)
    return time.perf_counter() - t0, tokens


def run_raw(reasoner, demos, k: int, batch: int, max_new_tokens: int, seed: int) -> tuple[float, int]:
    import torch

    from rbencore_nav.encore.sequences import render

    t0, tokens = time.perf_counter(), 0
    for s in range(0, len(demos), batch):
        heads = [reasoner._head(render(d, None, "posterior", reasoner.types)) for d in demos[s:s + batch]]
        rows = [h for h in heads for _ in range(k)]
        inputs, _ = reasoner._batch(rows, [[]] * len(rows), "left")
        gc = reasoner._generation_config(max_new_tokens, 1.0)
        with torch.no_grad():
            torch.manual_seed(seed + s)
            out = reasoner.model.generate(**inputs, generation_config=gc)
        for row in out[:, inputs["input_ids"].shape[1]:].tolist():
            tokens += len(reasoner._cut(row)[0])
    return time.perf_counter() - t0, tokens


def run_naive(reasoner, demos, k: int, max_new_tokens: int, seed: int) -> tuple[float, int]:
    import torch

    from rbencore_nav.core.records import ReasoningTrace
    from rbencore_nav.encore.sequences import render

    t0, tokens = time.perf_counter(), 0
    for i, d in enumerate(demos):
        head = reasoner._head(render(d, None, "posterior", reasoner.types))
        inputs, _ = reasoner._batch([head], [[]], "left")
        gc = reasoner._generation_config(max_new_tokens, 1.0)
        traces = []
        for j in range(k):
            with torch.no_grad():
                torch.manual_seed(seed + i * k + j)
                out = reasoner.model.generate(**inputs, generation_config=gc)
            ids = reasoner._cut(out[0, inputs["input_ids"].shape[1]:].tolist())[0]
            tokens += len(ids)
            traces.append(ReasoningTrace.parse(reasoner.tokenizer.decode(ids, skip_special_tokens=True),
                                               reasoner.types))
        for t in traces:
            reasoner.log_joint(d, [t])
            reasoner.log_posterior(d, [t])
    return time.perf_counter() - t0, tokens


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=32, help="demonstrations")
    ap.add_argument("--k", type=int, default=16, help="candidates per demonstration")
    ap.add_argument("--batch", type=int, default=16, help="demonstrations per propose / generate call")
    ap.add_argument("--max-new-tokens", type=int, default=192)
    ap.add_argument("--train-steps", type=int, default=150, help="warm-start steps before timing (not timed)")
    ap.add_argument("--naive-demos", type=int, default=4, help="demonstrations for the naive path (slow)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)

    import dataclasses

    import torch

    from rbencore_nav.encore.dropout import build_warmstart
    from rbencore_nav.models.reasoner import Qwen3VLReasoner

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        demos, types = synthetic_demos(args.n, Path(tmp), args.seed)
        r = tiny_reasoner(Path(tmp), demos, types, args.seed)
        seqs = build_warmstart(demos, types, 0.5, 4, args.seed).to_sequences(demos)
        r.train(seqs, output_dir=Path(tmp) / "warm", max_steps=args.train_steps, lr=5e-3, batch_size=8,
                seed=args.seed)
        r = Qwen3VLReasoner.load(Path(tmp) / "warm", trainable=False)
        r.config = dataclasses.replace(r.config, max_new_tokens=args.max_new_tokens)
        run_propose(r, demos[:2], 2, 2, args.seed)  # warm-up
        results = {"propose": run_propose(r, demos, args.k, args.batch, args.seed),
                   "raw_generate": run_raw(r, demos, args.k, args.batch, args.max_new_tokens, args.seed),
                   "naive": run_naive(r, demos[:args.naive_demos], args.k, args.max_new_tokens, args.seed)}
    n_demos = {"propose": args.n, "raw_generate": args.n, "naive": args.naive_demos}
    rows = {name: {"seconds": s, "tokens": n, "demos_per_s": n_demos[name] / s, "tokens_per_s": n / s}
            for name, (s, n) in results.items()}
    print(f"tiny Qwen3-VL (hidden 64, 2 layers, 2 heads), {args.n} demos, K={args.k}, batch {args.batch}, "
          f"cap {args.max_new_tokens}, {args.threads} threads")
    print(f"{'path':<14}{'seconds':>9}{'tokens':>8}{'demos/s':>9}{'tokens/s':>10}")
    for name, row in rows.items():
        print(f"{name:<14}{row['seconds']:>9.2f}{row['tokens']:>8d}{row['demos_per_s']:>9.2f}"
              f"{row['tokens_per_s']:>10.1f}")
    ratios = {"propose_vs_raw_tokens_per_s": rows["propose"]["tokens_per_s"] / rows["raw_generate"]["tokens_per_s"],
              "propose_vs_naive_demos_per_s": rows["propose"]["demos_per_s"] / rows["naive"]["demos_per_s"]}
    return report_ratios(args, rows, ratios, {"propose_vs_raw_tokens_per_s": "propose / raw generate tokens/s "
                                              "(target >= 0.80)",
                                              "propose_vs_naive_demos_per_s": "propose / naive demos/s"})


if __name__ == "__main__":
    raise SystemExit(main())
