"""A straightforward re-implementation of the official NaviTrace scorer (EVAL ``2a7bfcb``), for tests only.

Written from ``docs/metrics.md`` (the NaviTrace score and its quirks), step for step as the reference does it:
a full-image penalty mask per GT (KD-tree over the GT raster, queried at every labelled pixel), a plain O(n*m) Python DTW, a Python
loop over the GT traces with the prediction variable overwritten in place (Q3), ``resample_to_match_length``
with its Q1/Q2 behaviour, ``np.mean`` over the gathered pixel values and Python ``min`` over the GT costs.

It raises where the reference raises (an empty GT raster makes the KD-tree fail; a NaN vertex fails in
``int(round(.))``). It is the parity oracle of ``tests/metrics/navitrace/test_scoring.py`` and the baseline of
``benchmarks/bench_navitrace.py``; it is slow (seconds per row at 1.5 Mpx) by construction. Do not use it to
score anything.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any, Sequence

import numpy as np

BAD_SCORE_THRESHOLD = 3234.75
DISTANCE_THRESHOLD = 35


def penalty_lookup(embodiment: str) -> dict[int, float]:
    """``{label id: 0.8 * TSV value}``, joined by exact class name as the reference joins TSV and config."""
    table = json.loads(resources.files("rbencore_nav.metrics.navitrace").joinpath("penalties.json")
                       .read_text(encoding="utf-8"))
    by_name = {c["name"]: c["raw"] for c in table["classes"]}
    id2label = {int(c["id"]): c["name"] for c in table["classes"]}
    return {label_id: float(by_name[name][embodiment]) * 0.8 for label_id, name in id2label.items()}


def rasterize_gt_trace(gt_trace: Any, height: int, width: int) -> np.ndarray:
    """GT pixels ``(row, col)``: ``line_aa`` per segment on ``int(round(.))`` vertices, in bounds only."""
    from skimage.draw import line_aa

    gt = np.array(gt_trace)
    pixels: list[tuple[int, int]] = []
    if len(gt) > 1:
        for i in range(len(gt) - 1):
            r0, c0 = int(round(gt[i][1])), int(round(gt[i][0]))
            r1, c1 = int(round(gt[i + 1][1])), int(round(gt[i + 1][0]))
            rr, cc, _ = line_aa(r0, c0, r1, c1)
            ok = (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
            pixels.extend(zip(rr[ok], cc[ok], strict=True))
    elif len(gt) == 1:
        r, c = int(round(gt[0][1])), int(round(gt[0][0]))
        if 0 <= r < height and 0 <= c < width:
            pixels.append((r, c))
    return np.array(pixels)


def create_penalty_mask(segmentation: np.ndarray, gt_trace: Any, embodiment: str,
                        distance_threshold: float = DISTANCE_THRESHOLD) -> np.ndarray:
    """Full-image mask: class value where the label is known and the GT distance is > threshold, else 0."""
    from scipy.spatial import KDTree

    height, width = segmentation.shape
    mask = np.zeros((height, width), dtype=float)
    tree = KDTree(rasterize_gt_trace(gt_trace, height, width))  # ValueError for an empty raster, as upstream
    lookup = penalty_lookup(embodiment)
    flat = segmentation.ravel()
    idx = np.where(np.isin(flat, list(lookup.keys())))[0]
    if idx.size == 0:
        return mask
    rows, cols = np.unravel_index(idx, (height, width))
    coords = np.vstack((rows, cols)).T
    dist, _ = tree.query(coords)
    far = coords[dist > distance_threshold]
    if far.size > 0:
        labels = segmentation[far[:, 0], far[:, 1]]
        mask[far[:, 0], far[:, 1]] = np.vectorize(lookup.get)(labels)
    return mask


def resample_to_match_length(trace_1: np.ndarray, trace_2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc-length resampling of the shorter trace, including Q1 (multiply) and Q2 (swapped return)."""
    if len(trace_1) == len(trace_2):
        return trace_1, trace_2
    if len(trace_1) > len(trace_2):
        longer, shorter = trace_1, trace_2
    else:
        shorter, longer = trace_1, trace_2
    if len(shorter) == 1:
        return shorter * len(longer), longer
    dists = np.cumsum([0] + [np.linalg.norm(shorter[i] - shorter[i - 1]) for i in range(1, len(shorter))])
    with np.errstate(invalid="ignore", divide="ignore"):
        dists = dists / dists[-1]
    t = np.linspace(0, 1, len(longer))
    shorter = np.column_stack([np.interp(t, dists, shorter[:, 0]), np.interp(t, dists, shorter[:, 1])])
    return (longer, shorter) if len(trace_1) > len(trace_2) else (shorter, longer)


def semantic_penalty(prediction: np.ndarray, mask: np.ndarray) -> float:
    """Mean mask value over the Bresenham pixels of each consecutive vertex pair (NaN when none)."""
    from skimage.draw import line

    height, width = mask.shape
    values: list[float] = []
    for i in range(len(prediction) - 1):
        x1, y1 = int(round(prediction[i][0])), int(round(prediction[i][1]))
        x2, y2 = int(round(prediction[i + 1][0])), int(round(prediction[i + 1][1]))
        rr, cc = line(y1, x1, y2, x2)
        ok = (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
        values.extend(mask[rr[ok], cc[ok]].tolist())
    if not values:
        return float("nan")  # np.mean([]) in the reference (with a RuntimeWarning)
    return float(np.mean(values))


def fde(prediction: np.ndarray, ground_truth: np.ndarray) -> float:
    """Distance between the last points."""
    return float(np.linalg.norm(prediction[-1] - ground_truth[-1]))


def dtw(prediction: np.ndarray, ground_truth: np.ndarray) -> float:
    """Plain O(n*m) DTW with a Euclidean local cost."""
    n, m = len(prediction), len(ground_truth)
    cost = np.full((n + 1, m + 1), np.inf)
    cost[0, 0] = 0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            d = np.linalg.norm(prediction[i - 1] - ground_truth[j - 1])
            cost[i, j] = d + min(cost[i - 1, j], cost[i, j - 1], cost[i - 1, j - 1])
    return float(cost[n, m])


def gt_costs(prediction: Any, ground_truths: Sequence[Any], segmentation: np.ndarray, embodiment: str
             ) -> list[float]:
    """``dtw + fde + penalty`` per GT, with the prediction variable carried over between GTs (Q3)."""
    costs = []
    for ground_truth in ground_truths:
        mask = create_penalty_mask(segmentation, ground_truth, embodiment)
        prediction, ground_truth = np.array(prediction), np.array(ground_truth)
        if len(prediction) != len(ground_truth):
            prediction, ground_truth = resample_to_match_length(prediction, ground_truth)
        costs.append(dtw(prediction, ground_truth) + fde(prediction, ground_truth)
                     + semantic_penalty(prediction, mask))
    return costs


def score(prediction: Any, ground_truths: Sequence[Any], segmentation: np.ndarray, embodiment: str) -> float:
    """Normalised score of the Python-``min`` GT cost: ``(3234.75 - raw) / 3234.75 * 100``."""
    raw = min(gt_costs(prediction, ground_truths, segmentation, embodiment))
    return (BAD_SCORE_THRESHOLD - raw) / BAD_SCORE_THRESHOLD * 100
