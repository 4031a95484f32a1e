"""BEV overlay of one planning sample: GT occupancy, GT and predicted trajectories, ego footprints, collisions.

Frame: the current LiDAR frame in metres, **x right, y forward** (forward is up in the plot), equal aspect.
The occupancy grid is drawn with ``origin="lower"`` so cell ``[row, col]`` sits at
``x = -50 + 0.5 col``, ``y = -50 + 0.5 row`` (the metric's layout, :mod:`rbencore_nav.metrics.planning.scoring`).
The union of the occupied cells of the 6 future frames is shaded; cells that are 255 (past the scene end) and
never occupied are tinted separately. The ego footprint (never rotated, centre 0.5 m ahead of the waypoint) is
drawn at every step; counted collisions (footprint hit, GT footprint clear) get a red X.

Example:
    >>> fig, ax = plot_bev(occ[i], gt[i], {"model": pred[i]}, title=token)   # doctest: +SKIP
    >>> fig.savefig("bev.png")                                                # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rbencore_nav.metrics.planning.conventions import PlanningPreset, get_planning_preset
from rbencore_nav.viz import style

__all__ = ["plot_bev", "plot_bev_grid"]


def _new_figure(size_in: tuple[float, float]) -> Any:
    """A pyplot-free figure on an Agg canvas (thread-safe, no GUI backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, dpi=style.DPI)
    FigureCanvasAgg(fig)
    return fig


def _check(occupancy: Any, gt: Any, preds: Mapping[str, Any], preset: PlanningPreset
           ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    occ = np.asarray(occupancy)
    t, size = preset.horizon, preset.grid_size
    if occ.shape != (t, size, size):
        raise ValueError(f"occupancy_6: expected shape ({t}, {size}, {size}), got {occ.shape}")
    out = {}
    for name, traj in {"gt": gt, **{f"preds[{k!r}]": v for k, v in preds.items()}}.items():
        arr = np.asarray(traj, dtype=np.float64)
        if arr.shape != (t, 2) or not np.isfinite(arr).all():
            raise ValueError(f"{name}: expected a finite ({t}, 2) trajectory in metres, got shape {arr.shape}")
        out[name] = arr
    gt_arr = out.pop("gt")
    return occ, gt_arr, {k: out[f"preds[{k!r}]"] for k in preds}


def _auto_collisions(occ: np.ndarray, gt: np.ndarray, preds: dict[str, np.ndarray],
                     preset: PlanningPreset) -> dict[str, np.ndarray]:
    from rbencore_nav.metrics.planning.scoring import footprint_hits_unchecked

    trajs = np.stack([gt, *preds.values()], axis=1)[None]  # (1, T, 1 + P, 2)
    hits = footprint_hits_unchecked(trajs, occ[None], preset)[0]  # (T, 1 + P)
    return {name: hits[:, j + 1] & ~hits[:, 0] for j, name in enumerate(preds)}


def _draw_grid(ax: Any, occ: np.ndarray, preset: PlanningPreset) -> None:
    from matplotlib.colors import ListedColormap

    ignore = occ == preset.ignore_value
    occupied = ((occ != 0) & ~ignore).any(axis=0)
    layer = np.where(occupied, 2, np.where(ignore.any(axis=0), 1, 0)).astype(float)
    cmap = ListedColormap(["#ffffff", style.BEV_IGNORE_COLOR, style.BEV_OCCUPIED_COLOR])
    lo, hi = preset.grid_lower, preset.grid_upper
    ax.imshow(layer, cmap=cmap, vmin=0, vmax=2, origin="lower", extent=(lo, hi, lo, hi), interpolation="nearest",
              zorder=0)


def _draw_traj(ax: Any, traj: np.ndarray, color: str, label: str, preset: PlanningPreset, dashed: bool) -> None:
    from matplotlib.patches import Rectangle

    path = np.vstack([[0.0, 0.0], traj])
    ax.plot(path[:, 0], path[:, 1], "--" if dashed else "-", color=color, lw=2.0, marker="o", ms=3.5,
            label=label, zorder=4)
    w, h = preset.ego_width, preset.ego_length
    for x, y in traj:
        ax.add_patch(Rectangle((x - w / 2, y + preset.ego_forward_offset - h / 2), w, h, facecolor=color,
                               edgecolor=color, alpha=style.BEV_FOOTPRINT_ALPHA, lw=1.0, zorder=3))


def _view(ax: Any, trajs: Sequence[np.ndarray], preset: PlanningPreset) -> None:
    pts = np.vstack([[0.0, 0.0], *trajs])
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    half = max(style.BEV_MIN_HALF_SPAN_M, float((pts.max(axis=0) - pts.min(axis=0)).max()) / 2 + style.BEV_MARGIN_M)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, forward)")


def plot_bev(occupancy_6: Any, gt: Any, preds: Mapping[str, Any], *,
             collisions: Mapping[str, Any] | None = None, ax: Any = None, title: str | None = None,
             convention: str | PlanningPreset = "uniad") -> tuple[Any, Any]:
    """Draw one token's BEV: occupancy union, GT and predicted trajectories, footprints, collision markers.

    Args:
        occupancy_6: ``(6, 200, 200)`` integer grid ``[row = y, col = x]`` (0 free, 255 past scene end).
        gt: ``(6, 2)`` GT waypoints (m, x right / y forward).
        preds: ``{label: (6, 2) waypoints}``, drawn in ``style.COLORS`` order.
        collisions: ``{label: (6,) bool}`` steps to mark; default: computed with the metric's GT-masked
            footprint test.
        ax: Existing matplotlib axes; a new Agg figure of ``style.BEV_FIG_SIZE_IN`` at ``style.DPI`` otherwise.
        title: Axes title.
        convention: Preset supplying grid and ego box.

    Returns:
        ``(fig, ax)``.
    """
    preset = get_planning_preset(convention)
    occ, gt_arr, pred_arr = _check(occupancy_6, gt, preds, preset)
    if collisions is None:
        marks = _auto_collisions(occ, gt_arr, pred_arr, preset)
    else:
        marks = {k: np.asarray(v, dtype=bool).reshape(preset.horizon) for k, v in collisions.items()}
    if ax is None:
        ax = _new_figure(style.BEV_FIG_SIZE_IN).add_subplot(1, 1, 1)
    fig = ax.figure
    _draw_grid(ax, occ, preset)
    _draw_traj(ax, gt_arr, style.GT_COLOR, "GT", preset, dashed=True)
    for i, (name, traj) in enumerate(pred_arr.items()):
        _draw_traj(ax, traj, style.COLORS[i % len(style.COLORS)], str(name), preset, dashed=False)
        hit = marks.get(name, np.zeros(preset.horizon, dtype=bool))
        if hit.any():
            ax.scatter(traj[hit, 0], traj[hit, 1], color=style.COLLISION_COLOR, **style.BEV_COLLISION_MARKER)
    _view(ax, [gt_arr, *pred_arr.values()], preset)
    if title:
        ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small")
    return fig, ax


def plot_bev_grid(tokens: Sequence[str], occupancy: Mapping[str, Any], gt: Mapping[str, Any],
                  preds: Mapping[str, Mapping[str, Any]], *, ncols: int = 3,
                  collisions: Mapping[str, Mapping[str, Any]] | None = None,
                  convention: str | PlanningPreset = "uniad") -> tuple[Any, np.ndarray]:
    """A grid of :func:`plot_bev` panels, one per token.

    Args:
        tokens: Sample tokens to draw, in order.
        occupancy: ``{token: (6, 200, 200)}``.
        gt: ``{token: (6, 2)}``.
        preds: ``{label: {token: (6, 2)}}``; a label lacking a token is left out of that panel.
        ncols: Panels per row.
        collisions: Optional ``{label: {token: (6,) bool}}``.
        convention: Preset supplying grid and ego box.

    Returns:
        ``(fig, axes)`` with ``axes`` a ``(rows, ncols)`` object array (unused panels are hidden).
    """
    if not tokens or ncols < 1:
        raise ValueError("plot_bev_grid: need at least one token and ncols >= 1")
    for tok in tokens:
        missing = [name for name, m in (("occupancy", occupancy), ("gt", gt)) if tok not in m]
        if missing:
            raise KeyError(f"token {tok!r} missing from: {', '.join(missing)}")
    nrows = math.ceil(len(tokens) / ncols)
    w, h = style.BEV_FIG_SIZE_IN
    fig = _new_figure((w * ncols, h * nrows))
    axes = np.array(fig.subplots(nrows, ncols, squeeze=False), dtype=object)
    for k, ax in enumerate(axes.flat):
        if k >= len(tokens):
            ax.set_visible(False)
            continue
        tok = tokens[k]
        marks = None if collisions is None else {n: c[tok] for n, c in collisions.items() if tok in c}
        plot_bev(occupancy[tok], gt[tok], {n: p[tok] for n, p in preds.items() if tok in p}, collisions=marks, ax=ax,
                 title=tok, convention=convention)
    fig.tight_layout()
    return fig, axes
