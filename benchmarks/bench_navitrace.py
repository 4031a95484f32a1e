"""Benchmark: ``score_trace`` per (task, embodiment) row vs the full-image reference re-implementation.

Synthetic tasks at a realistic size (1080 x 1440 masks, ~1.5 Mpx, random label blobs), 1-2 GT traces walking up
from the bottom centre, and a noisy prediction around one of them. The reference (full-image KD-tree mask, Python
DTW) runs on a small subset only and its time per row is extrapolated; its scores on that subset double as a
parity check.

Usage:
    python benchmarks/bench_navitrace.py                     # 502 rows, reference on 3 of them
    python benchmarks/bench_navitrace.py --n-tasks 50 --n-reference 2
"""

from __future__ import annotations

import argparse
import json
import math
import time
import warnings
from typing import Any

import numpy as np

from rbencore_nav.metrics.navitrace import reference as ref
from rbencore_nav.metrics.navitrace.presets import EMBODIMENTS
from rbencore_nav.metrics.navitrace.scoring import score_trace

HEIGHT, WIDTH = 1080, 1440


def _mask(rng: np.random.Generator) -> np.ndarray:
    cell = int(rng.integers(24, 72))
    small = rng.integers(0, 66, (HEIGHT // cell + 1, WIDTH // cell + 1))
    return np.kron(small, np.ones((cell, cell), dtype=np.int64))[:HEIGHT, :WIDTH].copy()


def _walk(rng: np.random.Generator, n: int) -> np.ndarray:
    steps = rng.normal([0.0, -70.0], [45.0, 15.0], (n - 1, 2))
    start = np.array([[WIDTH / 2 + rng.normal(0, 20), HEIGHT * 0.95]])
    return np.clip(np.vstack([start, start + np.cumsum(steps, axis=0)]), 0, [WIDTH - 1, HEIGHT - 1])


def make_task(rng: np.random.Generator) -> dict[str, Any]:
    """One synthetic row: mask, 1-2 GT traces, an int pixel prediction and an embodiment."""
    gts = [_walk(rng, int(rng.integers(6, 16))) for _ in range(int(rng.integers(1, 3)))]
    base = gts[int(rng.integers(len(gts)))]
    n_pred = int(rng.integers(5, 20))
    t = np.linspace(0, len(base) - 1, n_pred)
    pred = np.column_stack([np.interp(t, np.arange(len(base)), base[:, k]) for k in (0, 1)])
    pred = np.trunc(pred + rng.normal(0, 40, pred.shape)).astype(np.int64)
    return {"mask": _mask(rng), "gts": gts, "pred": pred, "embodiment": EMBODIMENTS[int(rng.integers(4))]}


def _time_reference(tasks: list[dict[str, Any]]) -> tuple[float, list[float]]:
    scores = []
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for t in tasks:
            scores.append(ref.score(t["pred"].tolist(), [g.tolist() for g in t["gts"]], t["mask"], t["embodiment"]))
    return (time.perf_counter() - start) / max(len(tasks), 1), scores


def run(n_tasks: int = 502, seed: int = 0, n_reference: int = 3) -> dict[str, Any]:
    """Time ``score_trace`` on ``n_tasks`` synthetic rows and the reference on the first ``n_reference``.

    Returns:
        ``{"n_rows", "height", "width", "ms_per_row", "reference_ms_per_row", "speedup", "parity_max_abs_diff",
        "n_reference_rows"}`` (times are wall-clock on this machine).
    """
    rng = np.random.default_rng(seed)
    total = 0.0
    ours_first: list[float] = []
    ref_tasks: list[dict[str, Any]] = []
    for i in range(n_tasks):
        task = make_task(rng)
        start = time.perf_counter()
        r = score_trace(task["pred"], task["gts"], task["mask"], task["embodiment"], "navitrace")
        total += time.perf_counter() - start
        if i < n_reference:
            ours_first.append(r.score)
            ref_tasks.append(task)
    ref_s, ref_scores = _time_reference(ref_tasks)
    diffs = [abs(a - b) for a, b in zip(ours_first, ref_scores, strict=True) if not (math.isnan(a) and math.isnan(b))]
    ms = total / max(n_tasks, 1) * 1000
    return {"n_rows": n_tasks, "height": HEIGHT, "width": WIDTH, "ms_per_row": ms,
            "reference_ms_per_row": ref_s * 1000, "speedup": ref_s * 1000 / ms if ms else math.nan,
            "parity_max_abs_diff": max(diffs) if diffs else math.nan, "n_reference_rows": len(ref_tasks)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-tasks", type=int, default=502)
    parser.add_argument("--n-reference", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out = run(args.n_tasks, args.seed, args.n_reference)
    print(f"score_trace: {out['ms_per_row']:.1f} ms/row over {out['n_rows']} rows at {HEIGHT}x{WIDTH}")
    print(f"reference:   {out['reference_ms_per_row']:.0f} ms/row (on {out['n_reference_rows']} rows, extrapolated)")
    print(f"speedup:     {out['speedup']:.0f}x   parity max |diff| = {out['parity_max_abs_diff']:.3g}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
