"""The NaviTrace score, exact to the official scorer, with two named presets.

Conventions: ``docs/metrics.md`` (EVAL = ``leggedrobotics/navitrace_evaluation``
``src/run_evaluation.ipynb`` at commit ``2a7bfcb``). Everything is in **image pixels at native resolution**:
x = column, y = row, origin top-left; the segmentation mask is indexed ``[row, col]``.

Per GT trace ``G_j`` of the embodiment: ``cost_j = DTW + FDE + penalty_j`` (after resampling the shorter of
prediction / GT to the longer length by arc length), ``raw = min_j cost_j`` and
``score = (3234.75 - raw) / 3234.75 * 100`` (100 = perfect, unbounded below, no clipping).

Presets (registered in :data:`rbencore_nav.metrics.registry.METRICS`):

* ``navitrace`` reproduces EVAL ``2a7bfcb`` bit for bit, quirks Q1-Q3 included (each is commented where it is
  reproduced). Where the reference crashes (a GT entirely off-image, a non-finite prediction coordinate) it
  returns an invalid row with a reason instead.
* ``navitrace-strict`` is the same metric with the bugs fixed (the preset table in ``docs/metrics.md``).

The penalty is computed exactly as the reference's full-image mask would give, but only at the predicted
line's pixels: a KD-tree over the GT raster pixels is queried at those pixels (and only where the class value
is non-zero, since a zero value is zero inside or outside the band).

Example:
    >>> pts = parse_trace("[[0.5, 0.95], [0.5, 0.6]]")
    >>> pred = to_pixels(pts, width=1440, height=1080)                       # doctest: +SKIP
    >>> score_trace(pred, gts, mask, "Human", preset="navitrace").score      # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from rbencore_nav.core.numbers import NAVITRACE_LIMIT, out_of_range
from rbencore_nav.metrics.navitrace.dtw import dtw_distance
from rbencore_nav.metrics.navitrace.geometry import (
    PenaltyBand,
    check_gt,
    check_segmentation,
    match_reference,
    match_strict,
    penalty_at,
    rasterize_gt,
    rasterize_prediction,
)
from rbencore_nav.metrics.navitrace.parse import parse_trace, parse_trace_strict, to_pixels
from rbencore_nav.metrics.navitrace.presets import (
    NAVITRACE,
    NAVITRACE_STRICT,
    REFERENCE_COMMIT,
    NaviTracePreset,
    check_embodiment,
    class_values,
    get_preset,
)
from rbencore_nav.metrics.navitrace.summary import NaviTraceSummary, TraceScore
from rbencore_nav.metrics.registry import MetricFamily, MetricSpec, Quantity, register_metric

logger = logging.getLogger(__name__)

__all__ = ["score_response", "score_trace"]

# ----------------------------------------------------------------------------------------------- presets



def navitrace_quantities(result: NaviTraceSummary | None, preset: NaviTracePreset) -> list[Quantity]:
    """The reported numbers of a NaviTrace summary: ``score`` (0-100) ``overall`` and per embodiment (NaN, the
    mean of no valid row, as None)."""
    if result is None:
        return [Quantity("score", "overall", None, "score")]
    groups = [("overall", result.overall), *result.per_embodiment.items()]
    return [Quantity("score", g, float(st.mean) if math.isfinite(st.mean) else None, "score") for g, st in groups]


NAVITRACE_FAMILY = MetricFamily("navitrace", domain="navigation", result_type=NaviTraceSummary,
                                quantities=navitrace_quantities, headline=("score", "overall"),
                                fallback_metric="navitrace")

register_metric(MetricSpec(
    "navitrace", NAVITRACE_FAMILY, NAVITRACE,
    f"NaviTrace score exactly as EVAL {REFERENCE_COMMIT} (quirks Q1-Q3 reproduced; NaN rows dropped)"))
register_metric(MetricSpec(
    "navitrace-strict", NAVITRACE_FAMILY, NAVITRACE_STRICT,
    "NaviTrace score with the reference's bugs fixed (no Q1-Q3; strict parsing; invalid rows counted)"))


# ------------------------------------------------------------------------------------------------ scoring


def _invalid(reason: str) -> TraceScore:
    nan = math.nan
    return TraceScore(nan, nan, nan, nan, nan, False, reason, -1)


@dataclass(frozen=True)
class _GTCost:
    cost: float
    dtw: float
    fde: float
    penalty: float
    n_points: int
    n_pixels: int


def _gt_cost(pred: np.ndarray, gt: np.ndarray, seg: np.ndarray, band: PenaltyBand, single_pixel: bool) -> _GTCost:
    rr, cc = rasterize_prediction(pred, seg.shape[0], seg.shape[1], single_pixel)
    pen = penalty_at(rr, cc, seg, band)
    fde = float(np.linalg.norm(pred[-1] - gt[-1]))
    dtw = dtw_distance(pred, gt)
    return _GTCost(dtw + fde + pen, dtw, fde, pen, len(pred), int(rr.size))


def _costs_reference(pred: np.ndarray, gts: Sequence[np.ndarray], seg: np.ndarray,
                     bands: Sequence[PenaltyBand]) -> list[_GTCost] | str:
    out = []
    for gt, band in zip(gts, bands, strict=True):
        p, g = match_reference(pred, gt)
        if len(p) > 1 and not np.all(np.isfinite(p)):
            return "non_finite"  # the reference would crash in int(round(.)) here
        out.append(_gt_cost(p, g, seg, band, single_pixel=False))
        # Q3: the (resampled or Q1-scaled, possibly Q2-swapped) prediction carries over to the next GT.
        pred = p
    return out


def _costs_strict(pred: np.ndarray, gts: Sequence[np.ndarray], seg: np.ndarray,
                  bands: Sequence[PenaltyBand]) -> list[_GTCost]:
    out = []
    for gt, band in zip(gts, bands, strict=True):
        p, g = match_strict(pred, gt)  # always from the original prediction
        out.append(_gt_cost(p, g, seg, band, single_pixel=True))
    return out


def _select_python_min(costs: Sequence[_GTCost]) -> int:
    """Index Python's ``min`` picks: keep the first, replace only when strictly less (NaN never is, so
    ``[finite, NaN]`` gives the finite value and ``[NaN, finite]`` gives NaN)."""
    best = 0
    for j in range(1, len(costs)):
        if costs[j].cost < costs[best].cost:
            best = j
    return best


def _select_finite_min(costs: Sequence[_GTCost]) -> int:
    finite = [j for j, c in enumerate(costs) if math.isfinite(c.cost)]
    return min(finite, key=lambda j: (costs[j].cost, j)) if finite else -1


def _nan_reason(c: _GTCost) -> str:
    if c.n_points == 1 and c.n_pixels == 0:
        return "single_point"
    return "off_image" if c.n_pixels == 0 else "nan_cost"


def _finish(costs: Sequence[_GTCost], preset: NaviTracePreset) -> TraceScore:
    j = _select_python_min(costs) if preset.reproduce_quirks else _select_finite_min(costs)
    if j < 0:
        return _invalid("off_image")
    c = costs[j]
    thr = preset.bad_score_threshold
    score = (thr - c.cost) / thr * 100
    valid = math.isfinite(score)
    return TraceScore(score, c.cost, c.dtw, c.fde, c.penalty, valid, "" if valid else _nan_reason(c), j)


def _check_prediction(pred_px: Any) -> np.ndarray | str:
    pred = np.asarray(pred_px, dtype=np.float64)
    if pred.size == 0:
        return "empty"
    if pred.ndim != 2 or pred.shape[1] != 2:
        raise ValueError(f"prediction must be an (n, 2) pixel array, got shape {pred.shape}")
    return pred if np.all(np.isfinite(pred)) else "non_finite"


def score_trace(pred_px: np.ndarray, gt_traces_px: Sequence[np.ndarray], segmentation_mask: np.ndarray,
                embodiment: str, preset: str | NaviTracePreset = "navitrace") -> TraceScore:
    """Score one prediction against the GT traces of one embodiment.

    Args:
        pred_px: ``(n, 2)`` predicted pixel points ``(x, y)`` (usually from :func:`to_pixels`).
        gt_traces_px: The embodiment's GT traces, each ``(m_j, 2)`` float pixel points ``(x, y)``.
        segmentation_mask: ``(H, W)`` integer Mapillary-Vistas label ids, indexed ``[row, col]``.
        embodiment: ``Human``, ``Legged Robot``, ``Wheeled Robot`` or ``Bicycle``.
        preset: ``"navitrace"``, ``"navitrace-strict"`` or a :class:`NaviTracePreset`.

    Returns:
        A :class:`TraceScore`; invalid predictions give ``valid=False`` with a reason and NaN score.

    Raises:
        ValueError: Unknown embodiment, malformed mask, no GT (e.g. the hidden test split) or a malformed GT.
    """
    cfg = get_preset(preset)
    values = class_values(embodiment, cfg.penalty_scale)
    seg = check_segmentation(segmentation_mask)
    if gt_traces_px is None or len(gt_traces_px) == 0:
        raise ValueError("no ground-truth traces (hidden test split or missing embodiment)")
    gts = [check_gt(g, j) for j, g in enumerate(gt_traces_px)]
    pred = _check_prediction(pred_px)
    if isinstance(pred, str):
        return _invalid(pred)
    bands = []
    for gt in gts:
        gt_px = rasterize_gt(gt, *seg.shape)
        if len(gt_px) == 0:  # the reference raises ValueError building the KD-tree of an empty raster
            return _invalid("gt_off_image")
        bands.append(PenaltyBand(_kdtree(gt_px), values, cfg.distance_threshold_px))
    if cfg.reproduce_quirks:
        costs = _costs_reference(pred, gts, seg, bands)
        if isinstance(costs, str):
            return _invalid(costs)
    else:
        costs = _costs_strict(pred, gts, seg, bands)
    return _finish(costs, cfg)


def _kdtree(points: np.ndarray) -> Any:
    from scipy.spatial import cKDTree

    return cKDTree(points)


def score_response(text: str | None, gt_traces_px: Sequence[np.ndarray], segmentation_mask: np.ndarray,
                   embodiment: str, image_size: tuple[int, int],
                   preset: str | NaviTracePreset = "navitrace") -> TraceScore:
    """Parse a raw model answer with the preset's parser, convert to pixels and score it.

    Args:
        text: Raw model answer (normalised ``[[x, y], ...]``).
        gt_traces_px: As in :func:`score_trace`.
        segmentation_mask: As in :func:`score_trace`.
        embodiment: As in :func:`score_trace`.
        image_size: ``(W, H)`` of the image (PIL ``size``).
        preset: Preset name or object.

    Returns:
        The :class:`TraceScore`; an unparseable answer is invalid with reason ``unparseable``.
    """
    cfg = get_preset(preset)
    pts = (parse_trace_strict if cfg.strict_parse else parse_trace)(text)
    if pts is None or len(pts) == 0:
        check_embodiment(embodiment)
        return _invalid("unparseable")
    if not np.all(np.isfinite(pts)):
        check_embodiment(embodiment)
        return _invalid("non_finite")
    if out_of_range(pts, NAVITRACE_LIMIT):  # 1e308 would overflow to_pixels' int64 cast into garbage pixels
        check_embodiment(embodiment)
        return _invalid("out_of_range")
    return score_trace(to_pixels(pts, *image_size), gt_traces_px, segmentation_mask, embodiment, cfg)

