"""Benchmark ``evaluate_planning`` against the per-sample reference loop on synthetic nuScenes-sized inputs.

Usage:
    python benchmarks/bench_planning.py            # 6,019 samples, seed 0
    python benchmarks/bench_planning.py --n 2000 --seed 3

The synthetic set mimics nuScenes val: straight-ish GT trajectories (0-15 m/s, small yaw rate), predictions with
step-growing noise, 8-30 moving vehicle boxes per sample (some in the ego lane), and ~15 % scene-end samples
whose last 1-6 steps are masked (GT zero-filled, occupancy 255). Occupancy is drawn from a pool of
``pool`` rasterised samples to keep generation fast.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from rbencore_nav.metrics.planning.occupancy import BoxBEV, occupancy_from_boxes
from rbencore_nav.metrics.planning.reference import reference_planning
from rbencore_nav.metrics.planning.scoring import evaluate_planning

_CLASSES = ("car", "car", "car", "truck", "bus", "pedestrian", "bicycle", "trailer")


def _trajectories(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 6, 2) straight-ish GT: heading +y, speed 0-15 m/s, yaw rate N(0, 0.08) rad/s, 0.5 s steps."""
    speed = rng.uniform(0.0, 15.0, (n, 1)) + np.cumsum(rng.normal(0.0, 0.3, (n, 6)), axis=1)
    heading = math.pi / 2 + np.cumsum(np.repeat(rng.normal(0.0, 0.08, (n, 1)), 6, axis=1) * 0.5, axis=1)
    step = np.clip(speed, 0.0, None) * 0.5
    return np.cumsum(np.stack([step * np.cos(heading), step * np.sin(heading)], axis=-1), axis=1)


def _boxes(rng: np.random.Generator) -> list[list[BoxBEV]]:
    """Six frames of constant-velocity boxes; a few start in the ego lane ahead."""
    k = int(rng.integers(8, 31))
    x = rng.uniform(-40, 40, k)
    y = rng.uniform(-40, 40, k)
    x = np.where(np.abs(x) < 3.0, x + np.sign(x + 1e-9) * 3.0, x)  # keep the ego corridor mostly clear
    lane = rng.random(k) < 0.1  # lead vehicles in the ego lane, driving on ahead
    x[lane], y[lane] = rng.normal(0, 0.8, lane.sum()), rng.uniform(12, 40, lane.sum())
    yaw = np.where(lane | (rng.random(k) < 0.6), math.pi / 2, rng.uniform(-math.pi, math.pi, k))
    v = np.where(lane, rng.uniform(6, 14, k), rng.uniform(0, 10, k))
    cls = rng.choice(_CLASSES, k)
    frames = []
    for t in range(1, 7):
        frames.append([BoxBEV(float(x[i] + v[i] * 0.5 * t * math.cos(yaw[i])),
                              float(y[i] + v[i] * 0.5 * t * math.sin(yaw[i])),
                              1.9 if cls[i] != "bus" else 2.9, 4.6 if cls[i] != "bus" else 11.0,
                              float(yaw[i]), str(cls[i])) for i in range(k)])
    return frames


def make_synthetic(n: int = 6019, seed: int = 0, pool: int = 64) -> dict[str, np.ndarray]:
    """Synthetic ``pred``, ``gt``, ``gt_mask`` (N, 6, 2) and ``occupancy`` (N, 6, 200, 200) uint8."""
    rng = np.random.default_rng(seed)
    gt = _trajectories(n, rng)
    pred = gt + rng.normal(0.0, 1.0, (n, 6, 2)) * (0.1 + 0.15 * np.arange(1, 7))[None, :, None]
    occ_pool = np.stack([occupancy_from_boxes(_boxes(rng)) for _ in range(pool)])
    occupancy = occ_pool[rng.integers(0, pool, n)]
    mask = np.ones((n, 6, 2))
    # nuScenes val: 150 scenes, the last 6 keyframes of each have 1..6 missing future steps (~15 % of samples)
    ends = np.flatnonzero(rng.random(n) < 6 * 150 / 6019)
    for i, first in zip(ends, rng.integers(0, 6, ends.size), strict=True):
        mask[i, first:] = 0.0
        gt[i, first:] = 0.0
        occupancy[i, first:] = 255
    return {"pred": pred, "gt": gt, "gt_mask": mask, "occupancy": occupancy}


def run(n: int = 6019, seed: int = 0, repeats: int = 7, ref_subset: int = 300) -> dict:
    """Time the vectorised metric (best of ``repeats``) and the per-sample loop on ``ref_subset`` samples.

    Returns:
        Dict with ``n``, ``vectorised_ms`` (best wall time), ``vectorised_cpu_ms`` (best process time, robust
        on a shared machine), ``reference_ms_extrapolated``, ``speedup`` and the ``uniad`` table.
    """
    data = make_synthetic(n, seed)
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        res = evaluate_planning(data["pred"], data["gt"], data["gt_mask"], data["occupancy"], "uniad")
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    m = min(ref_subset, n)
    t0 = time.perf_counter()
    reference_planning(data["pred"][:m], data["gt"][:m], data["gt_mask"][:m], data["occupancy"][:m])
    ref_ms = (time.perf_counter() - t0) * 1e3 * n / m
    best_ms = min(times) * 1e3
    return {"n": n, "seed": seed, "vectorised_ms": round(best_ms, 2), "vectorised_median_ms":
            round(float(np.median(times)) * 1e3, 2), "vectorised_cpu_ms": round(min(cpu) * 1e3, 2),
            "reference_ms_extrapolated": round(ref_ms, 1),
            "reference_subset": m, "speedup": round(ref_ms / best_ms, 1), "l2": res.l2, "collision": res.collision,
            "n_gt_collision": res.n_gt_collision, "n_masked_steps": res.n_masked_steps}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=6019)
    ap.add_argument("--seed", type=int, default=0)
    ns = ap.parse_args()
    out = run(ns.n, ns.seed)
    print(json.dumps(out, indent=2))
