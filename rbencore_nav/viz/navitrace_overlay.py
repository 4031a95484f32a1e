"""NaviTrace image overlay: the scene image with GT trace(s), predictions and the optional penalty mask.

Frames: pixel coordinates at native resolution, x = column, y = row, origin top-left (as the score uses).

Example:
    >>> from rbencore_nav.metrics.navitrace.scoring import penalty_mask                       # doctest: +SKIP
    >>> fig, ax = plot_trace_overlay(img, gts, {"model": pred},                        # doctest: +SKIP
    ...                              penalty_mask=penalty_mask(seg, gts[0], "Human"), score=41.3)
    >>> fig.savefig("overlay.png")                                                     # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rbencore_nav.viz import style

__all__ = ["plot_trace_overlay"]


def _as_rgb(image: Any) -> np.ndarray:
    if hasattr(image, "convert") and hasattr(image, "size"):  # PIL image
        image = np.asarray(image.convert("RGB"))
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 or a PIL image, got shape {arr.shape} dtype {arr.dtype}")
    return arr


def _as_trace(trace: Any, what: str) -> np.ndarray:
    arr = np.asarray(trace, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{what} must be an (n, 2) pixel array, got shape {arr.shape}")
    return arr


def _title(title: str | None, score: float | Mapping[str, float] | None) -> str:
    parts = [title] if title else []
    if isinstance(score, Mapping):
        parts += [f"{k}: {_fmt(v)}" for k, v in score.items()]
    elif score is not None:
        parts.append(f"score {_fmt(score)}")
    return "  |  ".join(parts)


def _fmt(value: float) -> str:
    return "invalid" if value is None or not math.isfinite(float(value)) else f"{float(value):.2f}"


def _new_axes(height: int, width: int) -> tuple[Any, Any]:
    from matplotlib.figure import Figure

    w_in = style.NAVITRACE_FIG_WIDTH_IN
    fig = Figure(figsize=(w_in, w_in * height / width + 0.4), dpi=style.NAVITRACE_DPI)
    return fig, fig.add_axes((0.0, 0.0, 1.0, 1.0 - 0.4 / (w_in * height / width + 0.4)))


def plot_trace_overlay(image: Any, gt_traces_px: Sequence[np.ndarray], preds: Mapping[str, np.ndarray], *,
                       penalty_mask: np.ndarray | None = None, score: float | Mapping[str, float] | None = None,
                       ax: Any = None, title: str | None = None) -> tuple[Any, Any]:
    """Draw GT trace(s) and predictions over the image.

    Args:
        image: ``(H, W, 3)`` uint8 array or PIL image.
        gt_traces_px: GT traces, each ``(m, 2)`` pixel points ``(x, y)``.
        preds: ``{label: (n, 2) pixel points (x, y)}``, drawn in distinct colours.
        penalty_mask: Optional ``(H, W)`` mask values (e.g. :func:`rbencore_nav.metrics.navitrace.scoring.penalty_mask`),
            shaded where non-zero.
        score: A score, or ``{label: score}``, shown in the title (NaN shows as "invalid").
        ax: Axes to draw into; a new figure sized to the image's aspect ratio is made when None.
        title: Title text placed before the score.

    Returns:
        ``(fig, ax)``. The axes keep the image frame (points outside the image are clipped).
    """
    rgb = _as_rgb(image)
    height, width = rgb.shape[:2]
    fig, ax = _new_axes(height, width) if ax is None else (ax.figure, ax)
    ax.imshow(rgb, interpolation="nearest")
    if penalty_mask is not None:
        mask = np.asarray(penalty_mask, dtype=np.float64)
        if mask.shape != (height, width):
            raise ValueError(f"penalty_mask shape {mask.shape} differs from the image's {(height, width)}")
        ax.imshow(np.ma.masked_less_equal(mask, 0.0), cmap=style.NAVITRACE_PENALTY_CMAP, vmin=0.0,
                  vmax=style.NAVITRACE_PENALTY_VMAX, alpha=style.NAVITRACE_PENALTY_ALPHA, interpolation="nearest")
    for j, gt in enumerate(gt_traces_px):
        pts = _as_trace(gt, f"GT trace {j}")
        ax.plot(pts[:, 0], pts[:, 1], label=f"GT {j}" if len(gt_traces_px) > 1 else "GT", **style.NAVITRACE_GT_STYLE)
    colors = style.NAVITRACE_PRED_COLORS
    for i, (name, pred) in enumerate(preds.items()):
        pts = _as_trace(pred, f"prediction {name!r}")
        ax.plot(pts[:, 0], pts[:, 1], color=colors[i % len(colors)], label=str(name), **style.NAVITRACE_PRED_STYLE)
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_axis_off()
    if gt_traces_px or preds:
        ax.legend(loc="upper right", fontsize=8, framealpha=0.7)
    text = _title(title, score)
    if text:
        ax.set_title(text, fontsize=10)
    return fig, ax
