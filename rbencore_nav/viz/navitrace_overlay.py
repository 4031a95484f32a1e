"""NaviTrace image overlay: the scene image with GT trace(s), predictions and the optional penalty mask.

Frames: pixel coordinates at native resolution, x = column, y = row, origin top-left (as the score uses).
Each GT trace has its own colour and line style (``style.GT_TRACE_COLORS``), every trace has a dark halo so it
reads on any image, the start (first point of GT 0) and the goal (its last point) are marked, every method keeps
one colour in all images (``style.method_colors``; pass ``colors`` to share a mapping). The penalty mask is
shaded in magenta, more opaque where the penalty is higher (scaled to the image's largest penalty), and outlined.
The legend and the instruction sit below the image, the title names the metric of the scores.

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

__all__ = ["penalty_rgba", "plot_trace_overlay"]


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


def _title(title: str | None, score: float | Mapping[str, float] | None, score_name: str) -> str:
    lines = [title] if title else []
    if isinstance(score, Mapping):
        lines.append(f"{score_name}: " + ", ".join(f"{k} {_fmt(v)}" for k, v in score.items()))
    elif score is not None:
        lines.append(f"{score_name}: {_fmt(score)}")
    return "\n".join(lines)


def _fmt(value: float) -> str:
    return "invalid" if value is None or not math.isfinite(float(value)) else f"{float(value):.2f}"


def _new_axes(height: int, width: int) -> tuple[Any, Any]:
    w_in = style.NAVITRACE_FIG_WIDTH_IN
    fig = style.new_figure((w_in, w_in * height / width + 1.3))  # title lines above, legend below
    return fig, fig.add_subplot(1, 1, 1)


def _halo() -> list[Any]:
    from matplotlib import patheffects

    return [patheffects.Stroke(linewidth=style.NAVITRACE_HALO, foreground="black"), patheffects.Normal()]


def _draw_gt(ax: Any, traces: Sequence[np.ndarray]) -> None:
    pts0 = None
    for j, gt in enumerate(traces):
        pts = _as_trace(gt, f"GT trace {j}")
        pts0 = pts if pts0 is None else pts0
        ax.plot(pts[:, 0], pts[:, 1], color=style.GT_TRACE_COLORS[j % len(style.GT_TRACE_COLORS)],
                ls=style.NAVITRACE_GT_LINESTYLES[j % len(style.NAVITRACE_GT_LINESTYLES)], path_effects=_halo(),
                label=f"GT {j}" if len(traces) > 1 else "GT", **style.NAVITRACE_GT_STYLE)
    if pts0 is not None and len(pts0):
        ax.scatter(pts0[:1, 0], pts0[:1, 1], label="start", **style.START_MARKER)
        ax.scatter(pts0[-1:, 0], pts0[-1:, 1], label="goal (end of GT 0)" if len(traces) > 1 else "goal",
                   **style.GOAL_MARKER)


def penalty_rgba(mask: np.ndarray) -> np.ndarray:
    """``(H, W, 4)`` float RGBA of a penalty mask: ``style.NAVITRACE_PENALTY_COLOR`` where the mask is > 0, its
    alpha rising linearly from the low to the high end of ``style.NAVITRACE_PENALTY_ALPHA`` with the penalty
    (relative to the mask's largest value), transparent elsewhere."""
    from matplotlib.colors import to_rgb

    mask = np.asarray(mask, dtype=np.float64)
    top = float(mask.max()) if mask.size else 0.0
    rgba = np.zeros((*mask.shape, 4))
    rgba[..., :3] = to_rgb(style.NAVITRACE_PENALTY_COLOR)
    if top > 0.0:
        lo, hi = style.NAVITRACE_PENALTY_ALPHA
        rgba[..., 3] = np.where(mask > 0.0, lo + (hi - lo) * mask / top, 0.0)
    return rgba


def _draw_mask(ax: Any, mask: np.ndarray, shape: tuple[int, int], label: str) -> Any:
    from matplotlib.patches import Patch

    mask = np.asarray(mask, dtype=np.float64)
    if mask.shape != shape:
        raise ValueError(f"penalty_mask shape {mask.shape} differs from the image's {shape}")
    ax.imshow(penalty_rgba(mask), interpolation="nearest", zorder=2)
    if (mask > 0).any() and (mask <= 0).any():
        ax.contour((mask > 0).astype(float), levels=[0.5], colors=[style.NAVITRACE_PENALTY_COLOR], linewidths=1.0,
                   zorder=3)
    return Patch(facecolor=style.NAVITRACE_PENALTY_COLOR, alpha=style.NAVITRACE_PENALTY_ALPHA[1],
                 edgecolor=style.NAVITRACE_PENALTY_COLOR, label=f"{label}, max {mask.max():g}")


def _instruction(text: str) -> str:
    import textwrap

    return textwrap.fill(f"task: {text}", style.NAVITRACE_INSTRUCTION_WRAP)


@style.styled
def plot_trace_overlay(image: Any, gt_traces_px: Sequence[np.ndarray], preds: Mapping[str, np.ndarray], *,
                       penalty_mask: np.ndarray | None = None, score: float | Mapping[str, float] | None = None,
                       ax: Any = None, title: str | None = None, instruction: str | None = None,
                       colors: Mapping[str, str] | None = None,
                       penalty_label: str = "penalty mask (darker: higher off-path cost)",
                       score_name: str = "NaviTrace score (0-100, higher is better)") -> tuple[Any, Any]:
    """Draw GT trace(s) and predictions over the image.

    Args:
        image: ``(H, W, 3)`` uint8 array or PIL image.
        gt_traces_px: GT traces, each ``(m, 2)`` pixel points ``(x, y)``.
        preds: ``{label: (n, 2) pixel points (x, y)}``, drawn in distinct colours.
        penalty_mask: Optional ``(H, W)`` mask values (e.g. :func:`rbencore_nav.metrics.navitrace.scoring.penalty_mask`),
            shaded where non-zero.
        score: A score, or ``{label: score}``, shown in the title (NaN shows as "invalid").
        ax: Axes to draw into; a new figure sized to the image's aspect ratio is made when None.
        title: First title line (the sample and embodiment).
        instruction: The task's instruction, the last title line(s).
        colors: ``{label: colour}`` shared between images; default ``style.method_colors(list(preds))``.
        penalty_label: Legend label of the shaded penalty mask (its largest value is appended).
        score_name: What the scores are (named in the title line before them).

    Returns:
        ``(fig, ax)``. The axes keep the image frame (points outside the image are clipped).
    """
    rgb = _as_rgb(image)
    height, width = rgb.shape[:2]
    fig, ax = _new_axes(height, width) if ax is None else (ax.figure, ax)
    ax.imshow(rgb, interpolation="nearest", zorder=1)
    mask_handle = None if penalty_mask is None else _draw_mask(ax, penalty_mask, (height, width), penalty_label)
    _draw_gt(ax, gt_traces_px)
    colors = dict(colors) if colors is not None else style.method_colors(list(preds))
    for name, pred in preds.items():
        pts = _as_trace(pred, f"prediction {name!r}")
        color = colors.get(name) or style.method_colors([*colors, name])[name]
        ax.plot(pts[:, 0], pts[:, 1], color=color, label=str(name), path_effects=_halo(),
                **style.NAVITRACE_PRED_STYLE)
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_axis_off()
    handles, _ = ax.get_legend_handles_labels()
    if mask_handle is not None:
        handles.append(mask_handle)
    if handles:
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.03), ncol=min(4, len(handles)),
                  borderaxespad=0.0)
    text = _title(title, score, score_name)
    if instruction:
        text = f"{text}\n{_instruction(instruction)}" if text else _instruction(instruction)
    if text:
        ax.set_title(text)
    return fig, ax
