"""Pixel geometry of the NaviTrace score: rasterising, the semantic penalty band and resampling.

Conventions: ``docs/metrics.md`` (NaviTrace score).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from rbencore_nav.metrics.navitrace.presets import DISTANCE_THRESHOLD_PX, PENALTY_SCALE, class_values, label_values

# ------------------------------------------------------------------------------------------ rasterising


def _round_int(values: np.ndarray) -> np.ndarray:
    """Python ``round()`` semantics (half to even) then ``int``, as the reference does before rasterising."""
    return np.rint(values).astype(np.int64)


def rasterize_gt(trace: np.ndarray, height: int, width: int) -> np.ndarray:
    """GT raster: ``skimage.draw.line_aa`` per segment on rounded vertices, in-bounds pixels only.

    Every pixel ``line_aa`` returns counts (its anti-aliasing weights are ignored, as in the reference);
    a 1-point trace gives its rounded pixel.

    Args:
        trace: ``(n, 2)`` pixel points ``(x, y)``.
        height: Image height H.
        width: Image width W.

    Returns:
        ``(k, 2)`` int64 ``(row, col)`` pixels (possibly with repeats; ``k = 0`` when entirely off-image).
    """
    from skimage.draw import line_aa

    v = _round_int(np.asarray(trace, dtype=np.float64))
    if len(v) == 1:
        rr, cc = v[:, 1], v[:, 0]
    else:
        parts = [line_aa(int(v[i, 1]), int(v[i, 0]), int(v[i + 1, 1]), int(v[i + 1, 0]))[:2]
                 for i in range(len(v) - 1)]
        rr = np.concatenate([p[0] for p in parts])
        cc = np.concatenate([p[1] for p in parts])
    keep = (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
    return np.column_stack([rr[keep], cc[keep]]).astype(np.int64)


def rasterize_prediction(trace: np.ndarray, height: int, width: int, single_pixel: bool
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Bresenham ``skimage.draw.line`` per consecutive pair of rounded vertices, in-bounds, in order.

    Shared vertices are counted once per segment (twice overall), as in the reference. A 1-point trace has no
    segment and gives no pixel unless ``single_pixel`` (strict preset: the point's own pixel).
    """
    from skimage.draw import line

    v = _round_int(trace)
    if len(v) == 1:
        rr, cc = (v[:, 1], v[:, 0]) if single_pixel else (np.empty(0, np.int64), np.empty(0, np.int64))
    else:
        parts = [line(int(v[i, 1]), int(v[i, 0]), int(v[i + 1, 1]), int(v[i + 1, 0])) for i in range(len(v) - 1)]
        rr = np.concatenate([p[0] for p in parts])
        cc = np.concatenate([p[1] for p in parts])
    keep = (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
    return rr[keep], cc[keep]


@dataclass(frozen=True)
class PenaltyBand:
    """What the penalty needs from one GT: a KD-tree over its raster pixels and the class values."""

    tree: Any
    values: np.ndarray
    threshold: float


def penalty_at(rr: np.ndarray, cc: np.ndarray, seg: np.ndarray, band: PenaltyBand) -> float:
    """Mean mask value over the given pixels (NaN for none, like ``np.mean([])`` in the reference)."""
    if rr.size == 0:
        return math.nan
    vals = label_values(seg[rr, cc], band.values)
    cand = np.flatnonzero(vals > 0.0)  # only non-zero values can change with the band test
    if cand.size:
        # A bounded search is exact for the band test: every GT pixel within the threshold is found with its
        # exact distance; farther ones come back as inf (> threshold) and are penalised either way.
        dist, _ = band.tree.query(np.column_stack([rr[cand], cc[cand]]),
                                  distance_upper_bound=float(np.nextafter(band.threshold, np.inf)))
        vals[cand[dist <= band.threshold]] = 0.0  # inside the band (distance <= 35 px): no penalty
    return float(np.mean(vals))


def check_segmentation(segmentation: np.ndarray) -> np.ndarray:
    """``segmentation`` as a non-empty ``(H, W)`` integer array, else ``ValueError``."""
    seg = np.asarray(segmentation)
    if seg.ndim != 2 or seg.size == 0:
        raise ValueError(f"segmentation_mask must be a non-empty (H, W) array, got shape {seg.shape}")
    if not np.issubdtype(seg.dtype, np.integer):
        raise ValueError(f"segmentation_mask must hold integer label ids, got dtype {seg.dtype}")
    return seg


def check_gt(trace: Any, j: int) -> np.ndarray:
    """GT trace ``j`` as a non-empty, finite ``(n, 2)`` float64 array, else ``ValueError``."""
    gt = np.asarray(trace, dtype=np.float64)
    if gt.ndim != 2 or gt.shape[1] != 2 or len(gt) == 0:
        raise ValueError(f"ground truth trace {j} must be a non-empty (n, 2) pixel array, got shape {gt.shape}")
    if not np.all(np.isfinite(gt)):
        raise ValueError(f"ground truth trace {j} has a non-finite coordinate")
    return gt



def penalty_mask(segmentation: np.ndarray, gt_trace_px: np.ndarray, embodiment: str,
                 distance_threshold: float = DISTANCE_THRESHOLD_PX, scale: float = PENALTY_SCALE) -> np.ndarray:
    """The reference's full-image penalty mask for one GT (for plotting; scoring never builds it).

    Args:
        segmentation: ``(H, W)`` integer label ids.
        gt_trace_px: ``(n, 2)`` GT pixel points ``(x, y)``.
        embodiment: One of :data:`EMBODIMENTS`.
        distance_threshold: Band half-width in pixels (strictly greater is penalised).
        scale: Factor on the TSV values.

    Returns:
        ``(H, W)`` float64 mask: the class value where the label is 0..64 and the distance to the nearest GT
        raster pixel is > ``distance_threshold``, else 0.
    """
    from scipy.ndimage import distance_transform_edt

    seg = check_segmentation(segmentation)
    gt_px = rasterize_gt(check_gt(gt_trace_px, 0), *seg.shape)
    if len(gt_px) == 0:
        raise ValueError("penalty_mask: the GT trace has no pixel inside the image")
    free = np.ones(seg.shape, dtype=bool)
    free[gt_px[:, 0], gt_px[:, 1]] = False
    dist = distance_transform_edt(free)  # exact Euclidean distance to the nearest GT pixel
    vals = label_values(seg, class_values(embodiment, scale))
    vals[dist <= distance_threshold] = 0.0
    return vals


# ------------------------------------------------------------------------------------------- resampling


def _arc_resample(shorter: np.ndarray, n: int) -> np.ndarray:
    """Reference arc-length resampling of ``shorter`` (>= 2 points) to ``n`` points.

    Segment lengths use ``np.linalg.norm`` per segment, exactly like the reference, so the resampled points
    are bit-identical. For a zero-length trace (all points equal) the reference divides 0 by 0 and
    ``np.interp`` on the NaN parameter returns a constant trace; that is reproduced (warning silenced).
    """
    seg_len = [np.linalg.norm(shorter[i] - shorter[i - 1]) for i in range(1, len(shorter))]
    dists = np.cumsum([0.0] + seg_len)
    with np.errstate(invalid="ignore", divide="ignore"):
        dists = dists / dists[-1]
    t = np.linspace(0.0, 1.0, n)
    return np.column_stack([np.interp(t, dists, shorter[:, 0]), np.interp(t, dists, shorter[:, 1])])


def match_reference(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EVAL ``resample_to_match_length`` with its quirks; returns what the caller binds as (prediction, gt)."""
    if len(pred) == len(gt):
        return pred, gt
    pred_longer = len(pred) > len(gt)
    longer, shorter = (pred, gt) if pred_longer else (gt, pred)
    if len(shorter) == 1:
        # Q1: the 1-point trace is multiplied by N (numpy scalar multiply), not repeated; it stays 1 point.
        # Q2: the pair comes back as (shorter, longer) whichever is the prediction, so when the GT is the
        # 1-point trace the caller scores the scaled GT as the prediction and the prediction as the GT.
        return shorter * len(longer), longer
    resampled = _arc_resample(shorter, len(longer))
    return (longer, resampled) if pred_longer else (resampled, longer)


def match_strict(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fixed resampling: 1-point or zero-length traces become N copies of their first point; never swaps."""
    n = max(len(pred), len(gt))

    def fit(trace: np.ndarray) -> np.ndarray:
        if len(trace) == n:
            return trace
        if len(trace) == 1 or not np.any(trace != trace[0]):
            return np.repeat(trace[:1], n, axis=0)
        return _arc_resample(trace, n)

    return fit(pred), fit(gt)

