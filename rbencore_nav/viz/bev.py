"""BEV overlay of one planning sample: GT occupancy, GT and predicted trajectories, ego footprints, collisions.

Frame: the current LiDAR frame in metres, **x right, y forward** (forward is up in the plot), equal aspect.
The occupancy grid is drawn with ``origin="lower"`` so cell ``[row, col]`` sits at
``x = -50 + 0.5 col``, ``y = -50 + 0.5 row`` (the metric's layout, :mod:`rbencore_nav.metrics.planning.scoring`).
Obstacles are drawn **per time step**: the cells occupied at step t are shaded in the t-th colour of
``style.BEV_TIME_CMAP`` (light = 0.5 s, dark = 3 s; a colour bar names the steps), so a box that the ego only
passes after it moved away does not look like a collision; :func:`plot_bev_steps` draws one panel per step
instead. Cells that are 255 (past the scene end) and never occupied are tinted separately. The ego footprint
(never rotated, centre 0.5 m ahead of the waypoint) is outlined at every step (no fill, so obstacles and lines
stay visible); counted collisions (footprint hit at that step, GT footprint clear) get a yellow X with a legend
entry per method. The GT line is drawn on top of every method (black, dashed, white halo). The title carries the
sample's name and each method's mean L2 over the steps and its number of colliding steps; the legend sits below
the map. A grid has one colour bar and one legend for all panels. Methods keep their colour across images
(``style.method_colors``; pass ``colors`` to share one mapping between calls).

When the sample has a front camera (an image and its nuScenes calibration), :func:`plot_bev_camera` draws the
image with the same trajectories projected onto it (pinhole model, waypoints on the ground plane:
:class:`rbencore_nav.datasets.nuscenes.camera.FrontCamera`) beside the BEV; waypoints behind the camera are
dropped and their number is in the panel's title.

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

__all__ = ["draw_camera", "legend_handles", "plot_bev", "plot_bev_camera", "plot_bev_grid", "plot_bev_steps",
           "summary_title", "time_colors"]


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


def time_colors(n: int) -> list[tuple[float, float, float, float]]:
    """``n`` RGBA colours of ``style.BEV_TIME_CMAP`` from light (first step) to dark (last step)."""
    from matplotlib import colormaps

    cmap = colormaps[style.BEV_TIME_CMAP]
    return [cmap(v) for v in np.linspace(0.3, 1.0, n)]


def _draw_grid(ax: Any, occ: np.ndarray, preset: PlanningPreset, steps: Sequence[int] | None = None) -> None:
    """Shade the ignore cells, then the occupied cells of each step in ``steps`` (default all) in its colour."""
    from matplotlib.colors import ListedColormap

    ignore = occ == preset.ignore_value
    occupied = (occ != 0) & ~ignore
    lo, hi = preset.grid_lower, preset.grid_upper
    kw = {"origin": "lower", "extent": (lo, hi, lo, hi), "interpolation": "nearest", "vmin": 0, "vmax": 1}
    never = ignore.any(axis=0) & ~occupied.any(axis=0)
    ax.imshow(np.ma.masked_where(~never, never.astype(float)), cmap=ListedColormap([style.BEV_IGNORE_COLOR]),
              zorder=0, **kw)
    colors = time_colors(occ.shape[0])
    for t in range(occ.shape[0]) if steps is None else steps:
        layer = np.ma.masked_where(~occupied[t], occupied[t].astype(float))
        ax.imshow(layer, cmap=ListedColormap([colors[t]]), alpha=style.BEV_OBSTACLE_ALPHA, zorder=1 + t * 1e-3, **kw)


def _time_colorbar(axes: Any, preset: PlanningPreset) -> Any:
    """One colour bar naming the obstacle time steps, beside ``axes`` (an axes or a list of axes)."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm, ListedColormap

    n = preset.horizon
    norm = BoundaryNorm(np.arange(n + 1) + 0.5, n)
    sm = ScalarMappable(norm=norm, cmap=ListedColormap(time_colors(n)))
    first = axes[0] if isinstance(axes, (list, tuple)) else axes
    shrink = 0.8 if first is axes else 0.5
    cb = first.figure.colorbar(sm, ax=axes, fraction=0.046, pad=0.02, shrink=shrink, ticks=np.arange(1, n + 1))
    cb.ax.set_yticklabels([f"{(t + 1) * preset.dt:g} s" for t in range(n)])
    cb.set_label("obstacles at time t (s)")
    cb.ax.grid(False)
    return cb


def _draw_traj(ax: Any, traj: np.ndarray, color: str, label: str, preset: PlanningPreset, dashed: bool,
               steps: Sequence[int] | None = None) -> None:
    from matplotlib import patheffects
    from matplotlib.patches import Rectangle

    path = np.vstack([[0.0, 0.0], traj])
    z = 7 if dashed else 5  # the GT (dashed) on top of every method
    halo = [patheffects.Stroke(linewidth=3.6, foreground="white"), patheffects.Normal()]
    ax.plot(path[:, 0], path[:, 1], "--" if dashed else "-", color=color, lw=1.8, marker="o", ms=3.5,
            label=label, zorder=z, path_effects=halo)
    w, h = preset.ego_width, preset.ego_length
    for x, y in traj if steps is None else traj[list(steps)]:
        ax.add_patch(Rectangle((x - w / 2, y + preset.ego_forward_offset - h / 2), w, h, facecolor="none",
                               edgecolor=color, lw=style.BEV_FOOTPRINT_LW, ls=":" if dashed else "-",
                               alpha=style.BEV_FOOTPRINT_ALPHA, zorder=z - 1))


def _view(ax: Any, trajs: Sequence[np.ndarray], preset: PlanningPreset) -> None:
    pts = np.vstack([[0.0, 0.0], *trajs])
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    half = max(style.BEV_MIN_HALF_SPAN_M, float((pts.max(axis=0) - pts.min(axis=0)).max()) / 2 + style.BEV_MARGIN_M)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.grid(False)
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, forward)")


def summary_title(title: str | None, gt: np.ndarray, preds: Mapping[str, np.ndarray],
                  marks: Mapping[str, np.ndarray]) -> str:
    """``title`` plus one line per method: mean L2 over the steps (m) and colliding steps (of T)."""
    lines = [title] if title else []
    for name, traj in preds.items():
        l2 = float(np.linalg.norm(traj - gt, axis=-1).mean())
        hit = np.asarray(marks.get(name, np.zeros(len(gt), dtype=bool)))
        lines.append(f"{name}: L2 {l2:.2f} m, collision {int(hit.sum())}/{len(gt)} steps")
    return "\n".join(lines)


def _marks(occ: np.ndarray, gt: np.ndarray, preds: dict[str, np.ndarray], preset: PlanningPreset,
           collisions: Mapping[str, Any] | None) -> dict[str, np.ndarray]:
    if collisions is None:
        return _auto_collisions(occ, gt, preds, preset)
    return {k: np.asarray(v, dtype=bool).reshape(preset.horizon) for k, v in collisions.items()}


@style.styled
def plot_bev(occupancy_6: Any, gt: Any, preds: Mapping[str, Any], *,
             collisions: Mapping[str, Any] | None = None, ax: Any = None, title: str | None = None,
             convention: str | PlanningPreset = "uniad", colors: Mapping[str, str] | None = None,
             colorbar: bool = True, legend: bool = True) -> tuple[Any, Any]:
    """Draw one token's BEV: time-graded obstacles, GT and predicted trajectories, footprints, collision markers.

    Args:
        occupancy_6: ``(6, 200, 200)`` integer grid ``[row = y, col = x]`` (0 free, 255 past scene end).
        gt: ``(6, 2)`` GT waypoints (m, x right / y forward).
        preds: ``{label: (6, 2) waypoints}``, drawn in ``colors`` (stable per method).
        collisions: ``{label: (6,) bool}`` steps to mark; default: computed with the metric's GT-masked
            footprint test.
        ax: Existing matplotlib axes; a new Agg figure of ``style.BEV_FIG_SIZE_IN`` at ``style.DPI`` otherwise.
        title: First title line (the sample's name); the L2 / collision lines follow.
        convention: Preset supplying grid and ego box.
        colors: ``{label: colour}`` shared between figures; default ``style.method_colors(list(preds))``.
        colorbar: Add the time-step colour bar.
        legend: Add the legend below the map (a grid draws one figure legend instead).

    Returns:
        ``(fig, ax)``.
    """
    preset = get_planning_preset(convention)
    occ, gt_arr, pred_arr = _check(occupancy_6, gt, preds, preset)
    marks = _marks(occ, gt_arr, pred_arr, preset, collisions)
    if ax is None:
        ax = style.new_figure(style.BEV_FIG_SIZE_IN).add_subplot(1, 1, 1)
    _draw_grid(ax, occ, preset)
    _draw_methods(ax, gt_arr, pred_arr, marks, preset, colors)
    _view(ax, [gt_arr, *pred_arr.values()], preset)
    ax.set_title(summary_title(title, gt_arr, pred_arr, marks))
    if legend:
        style.legend_outside(ax, legend_handles(ax, occ, preset), where="below", ncol=2)
    if colorbar:
        _time_colorbar(ax, preset)
    return ax.figure, ax


def _draw_methods(ax: Any, gt: np.ndarray, preds: dict[str, np.ndarray], marks: Mapping[str, np.ndarray],
                  preset: PlanningPreset, colors: Mapping[str, str] | None, steps: Sequence[int] | None = None
                  ) -> None:
    colors = dict(colors) if colors is not None else style.method_colors(list(preds))
    _draw_traj(ax, gt, style.GT_COLOR, "GT", preset, dashed=True, steps=steps)
    for name, traj in preds.items():
        color = colors.get(name) or style.method_colors([*colors, name])[name]
        _draw_traj(ax, traj, color, str(name), preset, dashed=False, steps=steps)
        hit = marks.get(name, np.zeros(preset.horizon, dtype=bool)).copy()
        if steps is not None:
            hit &= np.isin(np.arange(preset.horizon), steps)
        if hit.any():
            ax.scatter(traj[hit, 0], traj[hit, 1], facecolors=style.COLLISION_COLOR, label=f"collision: {name}",
                       **style.BEV_COLLISION_MARKER)


def legend_handles(ax: Any, occ: np.ndarray, preset: PlanningPreset) -> list[Any]:
    """The axes' labelled lines and markers plus patches for the obstacles and (when present) past-scene-end."""
    from matplotlib.patches import Patch

    handles, _ = ax.get_legend_handles_labels()
    c = time_colors(preset.horizon)
    handles.append(Patch(facecolor=c[-1], alpha=style.BEV_OBSTACLE_ALPHA, label="obstacles (by time step)"))
    if (occ == preset.ignore_value).any():
        handles.append(Patch(facecolor=style.BEV_IGNORE_COLOR, label="past scene end"))
    return handles


@style.styled
def plot_bev_steps(occupancy_6: Any, gt: Any, preds: Mapping[str, Any], *,
                   collisions: Mapping[str, Any] | None = None, title: str | None = None,
                   convention: str | PlanningPreset = "uniad", colors: Mapping[str, str] | None = None
                   ) -> tuple[Any, np.ndarray]:
    """One panel per time step: the obstacles of that step and each trajectory's footprint at that step.

    Args: as :func:`plot_bev`.

    Returns:
        ``(fig, axes)`` with ``axes`` a ``(horizon,)`` object array; panel t is titled with its time.
    """
    preset = get_planning_preset(convention)
    occ, gt_arr, pred_arr = _check(occupancy_6, gt, preds, preset)
    marks = _marks(occ, gt_arr, pred_arr, preset, collisions)
    n = preset.horizon
    w, h = style.BEV_FIG_SIZE_IN
    ncols = min(3, n)
    fig = style.new_figure((w * ncols * 0.8, h * 0.8 * math.ceil(n / ncols) + 1.2))
    axes = np.array(fig.subplots(math.ceil(n / ncols), ncols, squeeze=False), dtype=object).reshape(-1)
    for t, ax in enumerate(axes):
        if t >= n:
            ax.set_visible(False)
            continue
        _draw_grid(ax, occ, preset, steps=[t])
        _draw_methods(ax, gt_arr, pred_arr, marks, preset, colors, steps=[t])
        _view(ax, [gt_arr, *pred_arr.values()], preset)
        ax.set_title(f"t = {(t + 1) * preset.dt:g} s")
    fig.suptitle(summary_title(title, gt_arr, pred_arr, marks))
    _figure_legend(fig, axes[:n], occ, preset)
    return fig, axes[:n]


def _figure_legend(fig: Any, axes: Sequence[Any], occ: np.ndarray, preset: PlanningPreset) -> None:
    """One legend below all panels: every distinct label of the panels, obstacles last."""
    seen: dict[str, Any] = {}
    for ax in axes:
        for h in legend_handles(ax, occ, preset):
            seen.setdefault(h.get_label(), h)
    fig.legend(handles=list(seen.values()), loc="outside lower center", ncol=min(4, len(seen)))


@style.styled
def plot_bev_grid(tokens: Sequence[str], occupancy: Mapping[str, Any], gt: Mapping[str, Any],
                  preds: Mapping[str, Mapping[str, Any]], *, ncols: int | None = None,
                  collisions: Mapping[str, Mapping[str, Any]] | None = None,
                  convention: str | PlanningPreset = "uniad", colors: Mapping[str, str] | None = None,
                  titles: Mapping[str, str] | None = None) -> tuple[Any, np.ndarray]:
    """A grid of :func:`plot_bev` panels, one per token, with one colour bar and one legend below.

    Args:
        tokens: Sample tokens to draw, in order.
        occupancy: ``{token: (6, 200, 200)}``.
        gt: ``{token: (6, 2)}``.
        preds: ``{label: {token: (6, 2)}}``; a label lacking a token is left out of that panel.
        ncols: Panels per row (default: 2 for 4 tokens, else up to 3).
        collisions: Optional ``{label: {token: (6,) bool}}``.
        convention: Preset supplying grid and ego box.
        colors: ``{label: colour}``; default ``style.method_colors(list(preds))`` (same in every panel).
        titles: ``{token: first title line}`` (default: the token).

    Returns:
        ``(fig, axes)`` with ``axes`` a ``(rows, ncols)`` object array (unused panels are hidden).
    """
    if ncols is None:
        ncols = 2 if len(tokens) == 4 else min(3, len(tokens))
    if not tokens or ncols < 1:
        raise ValueError("plot_bev_grid: need at least one token and ncols >= 1")
    for tok in tokens:
        missing = [name for name, m in (("occupancy", occupancy), ("gt", gt)) if tok not in m]
        if missing:
            raise KeyError(f"token {tok!r} missing from: {', '.join(missing)}")
    colors = dict(colors) if colors is not None else style.method_colors(list(preds))
    nrows = math.ceil(len(tokens) / ncols)
    w, h = style.BEV_FIG_SIZE_IN
    fig = style.new_figure((w * ncols, (h - 0.6) * nrows + 0.8))
    axes = np.array(fig.subplots(nrows, ncols, squeeze=False), dtype=object)
    for k, ax in enumerate(axes.flat):
        if k >= len(tokens):
            ax.set_visible(False)
            continue
        tok = tokens[k]
        marks = None if collisions is None else {n: c[tok] for n, c in collisions.items() if tok in c}
        plot_bev(occupancy[tok], gt[tok], {n: p[tok] for n, p in preds.items() if tok in p}, collisions=marks, ax=ax,
                 title=(titles or {}).get(tok, tok), convention=convention, colors=colors, colorbar=False,
                 legend=False)
    used = [ax for ax in axes.flat if ax.get_visible()]
    _time_colorbar(used, get_planning_preset(convention))
    occ_all = np.stack([np.asarray(occupancy[t]) for t in tokens])
    _figure_legend(fig, used, occ_all, get_planning_preset(convention))
    return fig, axes


def draw_camera(ax: Any, image: Any, camera: Any, gt: np.ndarray, preds: Mapping[str, np.ndarray],
                colors: Mapping[str, str]) -> dict[str, Any]:
    """Draw a front image with the GT (dashed, on top) and each method's waypoints projected onto it.

    Args:
        ax: The axes (its axis is turned off; the title names the camera and the dropped points).
        image: ``(H, W)`` or ``(H, W, 3 | 4)`` array.
        camera: A :class:`~rbencore_nav.datasets.nuscenes.camera.FrontCamera` (anything with ``project``).
        gt: ``(T, 2)`` GT waypoints (m, LiDAR frame). preds: ``{label: (T, 2)}``. colors: ``{label: colour}``.

    Returns:
        ``{"GT" | label: Projection}``; a dropped (behind the camera) point breaks its line.
    """
    from matplotlib import patheffects

    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)) or min(img.shape[:2]) < 1:
        raise ValueError(f"image: expected an (H, W) or (H, W, 3 | 4) array, got shape {img.shape}")
    height, width = img.shape[:2]
    ax.imshow(img, extent=(0, width, height, 0), interpolation="bilinear", zorder=0)
    halo = [patheffects.Stroke(linewidth=3.6, foreground="white"), patheffects.Normal()]
    out = {}
    for name, traj in [*preds.items(), ("GT", gt)]:  # the GT last: on top
        proj = camera.project(traj)
        out[name] = proj
        is_gt = name == "GT"
        ax.plot(proj.uv[:, 0], proj.uv[:, 1], "--" if is_gt else "-", marker="o", ms=3.5, lw=1.8, label=str(name),
                color=style.GT_COLOR if is_gt else colors[name], zorder=7 if is_gt else 5, path_effects=halo)
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_axis_off()
    n_pts = sum(len(p.in_front) for p in out.values())
    dropped = sum(p.n_dropped for p in out.values())
    note = f"{dropped} of {n_pts} waypoints behind the camera, not drawn" if dropped else \
        "waypoints on the ground plane, pinhole projection"
    ax.set_title(f"front camera ({width} x {height} px)\n{note}")
    return out


@style.styled
def plot_bev_camera(occupancy_6: Any, gt: Any, preds: Mapping[str, Any], image: Any, camera: Any, *,
                    collisions: Mapping[str, Any] | None = None, title: str | None = None,
                    convention: str | PlanningPreset = "uniad", colors: Mapping[str, str] | None = None
                    ) -> tuple[Any, np.ndarray, dict[str, Any]]:
    """The front camera image with the projected trajectories (left) beside :func:`plot_bev` (right), one legend
    below both.

    Args:
        occupancy_6, gt, preds, collisions, title, convention, colors: As :func:`plot_bev`.
        image: The sample's front image, ``(H, W)`` or ``(H, W, 3 | 4)``.
        camera: Its :class:`~rbencore_nav.datasets.nuscenes.camera.FrontCamera`.

    Returns:
        ``(fig, axes, projections)``: ``axes`` = ``[camera, bev]``; ``projections`` as :func:`draw_camera`.
    """
    preset = get_planning_preset(convention)
    occ, gt_arr, pred_arr = _check(occupancy_6, gt, preds, preset)
    colors = dict(colors) if colors is not None else style.method_colors(list(preds))
    colors = {n: colors.get(n) or style.method_colors([*colors, n])[n] for n in pred_arr}
    w, h = style.BEV_FIG_SIZE_IN
    fig = style.new_figure((w * 2.5, h))
    cam_ax, bev_ax = fig.subplots(1, 2, width_ratios=[1.5, 1.0])  # the image 2:1, the map square
    plot_bev(occ, gt_arr, pred_arr, collisions=collisions, ax=bev_ax, title=title, convention=preset, colors=colors,
             legend=False)
    projections = draw_camera(cam_ax, image, camera, gt_arr, pred_arr, colors)
    _figure_legend(fig, [bev_ax], occ, preset)
    return fig, np.array([cam_ax, bev_ax], dtype=object), projections
