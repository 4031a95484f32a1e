"""Tests for rbencore_nav.viz.bev: PNG size, time-graded obstacles, collision marks and legend, L2 / collision
numbers in the title, per-step panels, stable method colours."""

from __future__ import annotations

import io

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from rbencore_nav.datasets.nuscenes.camera import FrontCamera
from rbencore_nav.datasets.nuscenes.samples import calibrated_sensors
from rbencore_nav.viz import style
from rbencore_nav.viz.bev import plot_bev, plot_bev_camera, plot_bev_grid, plot_bev_steps, time_colors


def _sample() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    occ = np.zeros((6, 200, 200), dtype=np.uint8)
    occ[:, 120:140, 130:150] = 1  # a block at x in [15, 25), y in [10, 20) m
    occ[:, 110:114, 96:104] = 1  # a box ahead, y in [5, 7)
    gt = np.stack([np.full(6, 10.0), np.arange(1, 7, dtype=float)], axis=-1)
    pred = np.stack([np.zeros(6), np.arange(1, 7, dtype=float)], axis=-1)  # drives into the box ahead
    return occ, gt, pred


def _rgba(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())


def test_plot_bev_png_size_and_pixels():
    occ, gt, pred = _sample()
    fig, ax = plot_bev(occ, gt, {"model": pred}, title="token-0")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=style.DPI)
    w, h = style.BEV_FIG_SIZE_IN
    assert Image.open(io.BytesIO(buf.getvalue())).size == (int(w * style.DPI), int(h * style.DPI))
    img = _rgba(fig)
    assert img.shape == (int(h * style.DPI), int(w * style.DPI), 4)
    # view: centre (5, 3) m, half span 13 m; a free cell stays white (the obstacle layers: next tests)
    px, py = ax.transData.transform((-4.0, -6.0))
    assert (img[int(img.shape[0] - py), int(px), :3] > 250).all()
    assert ax.get_aspect() == 1.0
    # pred x = 0 vs GT x = 10 at every step: L2 10.00 m; steps 2..5 collide (see the next test)
    assert ax.get_title() == "token-0\nmodel: L2 10.00 m, collision 4/6 steps"
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["GT", "model", "collision: model", "obstacles (by time step)"]
    colorbar = [a for a in fig.axes if a is not ax]
    assert [t.get_text() for t in colorbar[0].get_yticklabels()] == ["0.5 s", "1 s", "1.5 s", "2 s", "2.5 s", "3 s"]


def test_collisions_are_marked_automatically():
    occ, gt, pred = _sample()
    _, ax = plot_bev(occ, gt, {"model": pred})
    # footprint rows trunc(2y + 97..104) reach the box rows 110..113 for y = 3, 4, 5, 6 (steps 2..5)
    marks = [c for c in ax.collections if c.get_offsets().shape[0] and
             np.allclose(c.get_facecolor()[0][:3], to_rgb(style.COLLISION_COLOR))]
    assert len(marks) == 1
    np.testing.assert_allclose(marks[0].get_offsets(), pred[2:])
    _, ax2 = plot_bev(occ, gt, {"model": pred}, collisions={"model": np.zeros(6, bool)})
    assert not [c for c in ax2.collections if c.get_offsets().shape[0]]


def test_obstacles_are_drawn_per_time_step():
    occ = np.zeros((6, 200, 200), dtype=np.uint8)
    for t in range(6):  # a box 2 m ahead of where the ego is at step t: moving away, never hit
        occ[t, 112 + 4 * t:116 + 4 * t, 96:104] = 1
    gt = np.stack([np.full(6, 10.0), np.arange(1, 7, dtype=float)], axis=-1)
    pred = np.stack([np.zeros(6), 0.5 * np.arange(1, 7, dtype=float)], axis=-1)
    fig, ax = plot_bev(occ, gt, {"model": pred}, colorbar=False)
    layers = [im for im in ax.get_images()][1:]  # the first image is the past-scene-end tint
    assert len(layers) == 6
    for t, im in enumerate(layers):  # step t's layer holds exactly step t's cells, in step t's colour
        shown = ~np.ma.getmaskarray(im.get_array())
        np.testing.assert_array_equal(shown, occ[t] == 1)
        np.testing.assert_allclose(im.get_cmap()(0.0), time_colors(6)[t])
    assert "collision 0/6 steps" in ax.get_title()
    fig, axes = plot_bev_steps(occ, gt, {"model": pred}, title="tok")
    assert [a.get_title() for a in axes] == ["t = 0.5 s", "t = 1 s", "t = 1.5 s", "t = 2 s", "t = 2.5 s", "t = 3 s"]
    for t, a in enumerate(axes):
        (im,) = a.get_images()[1:]
        np.testing.assert_array_equal(~np.ma.getmaskarray(im.get_array()), occ[t] == 1)
    assert fig._suptitle.get_text() == "tok\nmodel: L2 10.01 m, collision 0/6 steps".replace("10.01", _l2(pred, gt))


def _l2(pred, gt) -> str:
    return f"{np.linalg.norm(pred - gt, axis=-1).mean():.2f}"


def test_method_colours_are_stable_across_images():
    occ, gt, pred = _sample()
    colors = style.method_colors(["b", "R&B-EnCoRe", "a"])
    assert colors["R&B-EnCoRe"] == style.KNOWN_METHOD_COLORS["R&B-EnCoRe"]
    assert len(set(colors.values())) == 3
    _, ax1 = plot_bev(occ, gt, {"a": pred, "b": gt + 1}, colors=colors, colorbar=False)
    _, ax2 = plot_bev(occ, gt, {"b": gt + 1}, colors=colors, colorbar=False)
    c1 = {ln.get_label(): ln.get_color() for ln in ax1.get_lines()}
    c2 = {ln.get_label(): ln.get_color() for ln in ax2.get_lines()}
    assert c1["b"] == c2["b"] == colors["b"] and c1["a"] == colors["a"] and c1["GT"] == style.GT_COLOR


def test_plot_bev_grid_and_errors():
    occ, gt, pred = _sample()
    toks = ["a", "b", "c", "d"]
    fig, axes = plot_bev_grid(toks, dict.fromkeys(toks, occ), dict.fromkeys(toks, gt),
                              {"m1": dict.fromkeys(toks, pred), "m2": dict.fromkeys(toks, gt + 0.5)}, ncols=3)
    assert axes.shape == (2, 3) and not axes[1, 2].get_visible()
    assert [ax.get_title().split("\n")[0] for ax in axes.flat[:4]] == toks
    assert axes[0, 0].get_title().split("\n")[1:] == ["m1: L2 10.00 m, collision 4/6 steps",
                                                      "m2: L2 0.71 m, collision 0/6 steps"]  # |(0.5, 0.5)|
    w, h = style.BEV_FIG_SIZE_IN
    assert _rgba(fig).shape[:2] == (round(((h - 0.6) * 2 + 0.8) * style.DPI), round(3 * w * style.DPI))
    assert len([a for a in fig.axes if a.get_ylabel() == "obstacles at time t (s)"]) == 1  # one shared colour bar
    (legend,) = fig.legends  # one legend for all panels, none on the maps
    assert [t.get_text() for t in legend.get_texts()] == ["GT", "m1", "collision: m1", "m2",
                                                          "obstacles (by time step)"]
    assert all(ax.get_legend() is None for ax in axes.flat)
    fig, axes = plot_bev_grid(["a", "b"], {"a": occ, "b": occ}, {"a": gt, "b": gt}, {"m": {"a": pred}})
    assert axes.shape == (1, 2)
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["GT", "m", "collision: m",
                                                                  "obstacles (by time step)"]
    with pytest.raises(KeyError, match="'e'"):
        plot_bev_grid(["e"], {"a": occ}, {"a": gt}, {"m": {"a": pred}})
    with pytest.raises(ValueError, match="occupancy_6"):
        plot_bev(occ[:5], gt, {"m": pred})


def test_camera_panel_draws_the_projections_with_the_gt_on_top() -> None:
    """The lines on the image are the hand-checked projections (sample camera: f 32, principal point (32, 14.4),
    1.5 m high); a waypoint behind the camera breaks its line and is counted in the title."""
    occ, gt, pred = _sample()
    gt = np.stack([np.zeros(6), 5.0 * np.arange(1, 7)], axis=-1)  # straight ahead, 5 .. 30 m
    pred = np.stack([np.full(6, 2.0), np.array([-2.0, 4, 8, 12, 16, 20])], axis=-1)  # first waypoint behind
    cam = FrontCamera.from_calibrated_sensors(calibrated_sensors())
    image = np.zeros((32, 64, 3), np.uint8)
    fig, axes, proj = plot_bev_camera(occ, gt, {"m": pred}, image, cam, title="tok", colors={"m": "#0072B2"})
    cam_ax, bev_ax = axes
    lines = {ln.get_color(): ln for ln in cam_ax.get_lines()}
    gt_line, m_line = lines[style.GT_COLOR], lines["#0072B2"]
    assert np.allclose(gt_line.get_xydata(), [[32.0, 14.4 + 48.0 / y] for y in 5.0 * np.arange(1, 7)])
    assert np.isnan(m_line.get_xydata()[0]).all() and proj["m"].n_dropped == 1 and proj["GT"].n_dropped == 0
    assert np.allclose(m_line.get_xydata()[1:], [[32 + 64.0 / y, 14.4 + 48.0 / y] for y in pred[1:, 1]])
    assert gt_line.get_zorder() > m_line.get_zorder() and gt_line.get_linestyle() == "--"
    assert "1 of 12 waypoints behind the camera, not drawn" in cam_ax.get_title()
    assert cam_ax.get_xlim() == (0.0, 64.0) and cam_ax.get_ylim() == (32.0, 0.0)  # the image's pixels, v down
    assert len(cam_ax.get_images()) == 1 and bev_ax.get_title().startswith("tok\nm: L2 ")
    assert [t.get_text() for t in fig.legends[0].get_texts()][:2] == ["GT", "m"]  # one legend, below both
    with pytest.raises(ValueError, match="image: expected"):
        plot_bev_camera(occ, gt, {"m": pred}, np.zeros((4, 4, 2)), cam)
