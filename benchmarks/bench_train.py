"""Training throughput of the reasoner's ``train`` (HF Trainer + peft) against bare PyTorch loops, same run.

Four paths over the same rows (a warm-start mixture of synthetic driving demonstrations with the demo's text
lengths), the same tiny model initialisation, batch size and number of optimizer steps:

1. ``ours``: :meth:`Qwen3VLReasoner.train` as the recipe runs it (logits only at trained positions, uniform
   batches -- the default);
2. ``ours_grouped``: the same with ``group_by_length=True`` (length-grouped batches in random order);
3. ``bare_grouped``: a bare forward / backward / AdamW loop computing logits only at target positions over
   length-grouped batches -- the reference the issue asks for (target: ``ours`` >= 0.8x);
4. ``full_logits``: a bare loop with the model's own loss (logits and log-softmax at every position, uniform
   batches): what a training step cost before logits were restricted to the trained positions.

Tokens/s counts non-padding tokens (prompt + completion) per second of the timed steps (the first
``--warmup`` steps of every path are not timed).

Usage:
    python benchmarks/bench_train.py                 # 40 timed steps per path, batch 8
    python benchmarks/bench_train.py --steps 80 --json bench_train.json
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_report import report_ratios

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_refine import synthetic_demos, tiny_reasoner  # noqa: E402


def bare_loop(reasoner, rows, steps: int, warmup: int, batch_size: int, grouped: bool, full_logits: bool,
              seed: int) -> tuple[float, int]:
    """A plain PyTorch loop; returns ``(seconds, non-padding tokens)`` of the timed steps."""
    import torch

    from rbencore_nav.models.training import completion_loss

    model = reasoner.model
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.0)
    rng = np.random.default_rng(seed)
    lengths = np.array([len(r["input_ids"]) for r in rows])
    batches: list[np.ndarray] = []
    while len(batches) < steps + warmup:
        perm = rng.permutation(len(rows))
        if grouped:
            mega = [perm[i:i + 50 * batch_size] for i in range(0, len(perm), 50 * batch_size)]
            groups = [m[np.argsort(-lengths[m], kind="stable")] for m in mega]
            epoch = [g[i:i + batch_size] for g in groups for i in range(0, len(g), batch_size)]
            epoch = [epoch[i] for i in rng.permutation(len(epoch))]
        else:
            epoch = [perm[i:i + batch_size] for i in range(0, len(perm), batch_size)]
        batches += epoch
    tokens, t0 = 0, 0.0
    for i, b in enumerate(batches[:steps + warmup]):
        if i == warmup:
            t0, tokens = time.perf_counter(), 0
        batch = reasoner.collate([rows[j] for j in b])
        tokens += int(batch["attention_mask"].sum())
        if full_logits:
            batch.pop("logits_to_keep")
            loss = model(**batch).loss
        else:
            labels = batch.pop("labels")
            loss = completion_loss(model(**batch), labels)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    model.eval()
    return time.perf_counter() - t0, tokens


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=96, help="demonstrations (x 4 warm-start traces)")
    ap.add_argument("--steps", type=int, default=40, help="timed optimizer steps per path")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import torch

    from rbencore_nav.encore.dropout import build_warmstart

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        demos, types = synthetic_demos(args.n, Path(tmp), args.seed)
        seqs = build_warmstart(demos, types, 0.5, 4, args.seed).to_sequences(demos)
        results = {}
        for name in ("ours", "ours_grouped", "bare_grouped", "full_logits"):
            r = tiny_reasoner(Path(tmp), demos, types)
            if name.startswith("ours"):
                results[name] = _ours(r, seqs, args, name == "ours_grouped", Path(tmp) / name)
            else:
                rows = [r.encode(s) for s in seqs]
                results[name] = bare_loop(r, rows, args.steps, args.warmup, args.batch_size,
                                          grouped=name == "bare_grouped", full_logits=name == "full_logits",
                                          seed=args.seed)
    table = {k: {"seconds": s, "tokens": n, "tokens_per_s": n / s} for k, (s, n) in results.items()}
    print(f"tiny Qwen3-VL (hidden 64, 2 layers, 2 heads), {len(seqs)} rows, batch {args.batch_size}, "
          f"{args.steps} timed steps per path, {args.threads} threads")
    print(f"{'path':<14}{'seconds':>9}{'tokens':>9}{'tokens/s':>10}")
    for k, row in table.items():
        print(f"{k:<14}{row['seconds']:>9.2f}{row['tokens']:>9d}{row['tokens_per_s']:>10.0f}")
    ratios = {"ours_vs_bare_grouped": table["ours"]["tokens_per_s"] / table["bare_grouped"]["tokens_per_s"],
              "ours_grouped_vs_bare_grouped": table["ours_grouped"]["tokens_per_s"]
              / table["bare_grouped"]["tokens_per_s"],
              "ours_vs_full_logits": table["ours"]["tokens_per_s"] / table["full_logits"]["tokens_per_s"]}
    return report_ratios(args, table, ratios, {"ours_vs_bare_grouped": "ours / bare grouped (target >= 0.80)",
                                               "ours_grouped_vs_bare_grouped": "ours grouped / bare grouped",
                                               "ours_vs_full_logits": "ours / full-logits loop"})


def _ours(reasoner, seqs, args, grouped: bool, out: Path) -> tuple[float, int]:
    """Time ``reasoner.train`` after its warm-up steps (a callback marks the clock)."""
    from transformers import TrainerCallback

    marks: dict[str, float] = {}

    class _Clock(TrainerCallback):
        def on_step_end(self, a, state, control, **kw):  # noqa: D102
            if state.global_step == args.warmup:
                marks["t0"], marks["n0"] = time.perf_counter(), float(state.num_input_tokens_seen)

        def on_train_end(self, a, state, control, **kw):  # noqa: D102
            marks["t1"], marks["n1"] = time.perf_counter(), float(state.num_input_tokens_seen)

    reasoner.train(seqs, output_dir=out, max_steps=args.steps + args.warmup, lr=1e-3, batch_size=args.batch_size,
                   seed=args.seed, group_by_length=grouped, save=False, logging_steps=10 ** 6, callbacks=[_Clock()])
    return marks["t1"] - marks["t0"], int(marks["n1"] - marks["n0"])


if __name__ == "__main__":
    raise SystemExit(main())
