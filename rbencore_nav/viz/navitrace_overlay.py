"""NaviTrace image overlay: the scene image with GT trace(s), predictions and the optional penalty mask.

Frames: pixel coordinates at native resolution, x = column, y = row, origin top-left (as the score uses).
Each GT trace has its own colour and line style (``style.GT_TRACE_COLORS``), the start (first point of GT 0) and
the goal (its last point) are marked, every method keeps one colour in all images (``style.method_colors``; pass
``colors`` to share a mapping), the penalty mask has a legend entry, and the instruction is printed in a box.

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


def _draw_gt(ax: Any, traces: Sequence[np.ndarray]) -> None:
    pts0 = None
    for j, gt in enumerate(traces):
        pts = _as_trace(gt, f"GT trace {j}")
        pts0 = pts if pts0 is None else pts0
        ax.plot(pts[:, 0], pts[:, 1], color=style.GT_TRACE_COLORS[j % len(style.GT_TRACE_COLORS)],
                ls=style.NAVITRACE_GT_LINESTYLES[j % len(style.NAVITRACE_GT_LINESTYLES)],
                label=f"GT {j}" if len(traces) > 1 else "GT", **style.NAVITRACE_GT_STYLE)
    if pts0 is not None and len(pts0):
        ax.scatter(pts0[:1, 0], pts0[:1, 1], label="start", **style.START_MARKER)
        ax.scatter(pts0[-1:, 0], pts0[-1:, 1], label="goal (end of GT 0)" if len(traces) > 1 else "goal",
                   **style.GOAL_MARKER)


def _draw_mask(ax: Any, mask: np.ndarray, shape: tuple[int, int], label: str) -> Any:
    from matplotlib import colormaps
    from matplotlib.patches import Patch

    mask = np.asarray(mask, dtype=np.float64)
    if mask.shape != shape:
        raise ValueError(f"penalty_mask shape {mask.shape} differs from the image's {shape}")
    ax.imshow(np.ma.masked_less_equal(mask, 0.0), cmap=style.NAVITRACE_PENALTY_CMAP, vmin=0.0,
              vmax=style.NAVITRACE_PENALTY_VMAX, alpha=style.NAVITRACE_PENALTY_ALPHA, interpolation="nearest")
    return Patch(facecolor=colormaps[style.NAVITRACE_PENALTY_CMAP](0.6), alpha=style.NAVITRACE_PENALTY_ALPHA,
                 label=label)


def _instruction(ax: Any, text: str) -> None:
    import textwrap

    ax.text(0.01, 0.01, textwrap.fill(text, style.NAVITRACE_INSTRUCTION_WRAP), transform=ax.transAxes, fontsize=8,
            va="bottom", ha="left", bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"}, zorder=8)


def plot_trace_overlay(image: Any, gt_traces_px: Sequence[np.ndarray], preds: Mapping[str, np.ndarray], *,
                       penalty_mask: np.ndarray | None = None, score: float | Mapping[str, float] | None = None,
                       ax: Any = None, title: str | None = None, instruction: str | None = None,
                       colors: Mapping[str, str] | None = None,
                       penalty_label: str = "penalty mask (shaded: off-path cost)") -> tuple[Any, Any]:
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
        instruction: The task's instruction, printed in a box at the bottom left.
        colors: ``{label: colour}`` shared between images; default ``style.method_colors(list(preds))``.
        penalty_label: Legend label of the shaded penalty mask.

    Returns:
        ``(fig, ax)``. The axes keep the image frame (points outside the image are clipped).
    """
    rgb = _as_rgb(image)
    height, width = rgb.shape[:2]
    fig, ax = _new_axes(height, width) if ax is None else (ax.figure, ax)
    ax.imshow(rgb, interpolation="nearest")
    mask_handle = None if penalty_mask is None else _draw_mask(ax, penalty_mask, (height, width), penalty_label)
    _draw_gt(ax, gt_traces_px)
    colors = dict(colors) if colors is not None else style.method_colors(list(preds))
    for name, pred in preds.items():
        pts = _as_trace(pred, f"prediction {name!r}")
        color = colors.get(name) or style.method_colors([*colors, name])[name]
        ax.plot(pts[:, 0], pts[:, 1], color=color, label=str(name), **style.NAVITRACE_PRED_STYLE)
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_axis_off()
    handles, _ = ax.get_legend_handles_labels()
    if mask_handle is not None:
        handles.append(mask_handle)
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.7)
    if instruction:
        _instruction(ax, instruction)
    text = _title(title, score)
    if text:
        ax.set_title(text, fontsize=10)
    return fig, ax
