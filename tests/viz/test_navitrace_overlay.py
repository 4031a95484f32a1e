"""NaviTrace overlay renders a PNG of the expected size with the image, GT and prediction colours."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from rbencore_nav.metrics.navitrace.geometry import penalty_mask
from rbencore_nav.viz import style
from rbencore_nav.viz.navitrace_overlay import plot_trace_overlay

GREY = (200, 200, 200)


def _png(fig) -> Image.Image:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    buf.seek(0)
    return Image.open(buf).convert("RGB")


def _hex_rgb(color: str) -> tuple[int, int, int]:
    return tuple(int(color[i:i + 2], 16) for i in (1, 3, 5))


def test_overlay_png_pixels_on_full_figure_axes() -> None:
    from matplotlib.figure import Figure

    img = np.full((100, 200, 3), GREY, dtype=np.uint8)
    fig = Figure(figsize=(2.0, 1.0), dpi=100)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    gt = np.array([[150.0, 95.0], [150.0, 5.0]])
    out_fig, out_ax = plot_trace_overlay(img, [gt], {"model": np.array([[40, 95], [40, 5]])}, ax=ax)
    assert out_fig is fig and out_ax is ax
    png = _png(fig)
    assert png.size == (200, 100)
    assert png.getpixel((100, 50)) == GREY  # untouched image pixel
    gt_px = np.array(png.getpixel((150, 80)), dtype=int)  # below the legend (upper right)
    assert np.abs(gt_px - _hex_rgb(style.GT_TRACE_COLORS[0])).max() <= 40
    pred_px = np.array(png.getpixel((40, 50)), dtype=int)
    assert np.abs(pred_px - _hex_rgb(style.method_colors(["model"])["model"])).max() <= 40


def test_overlay_default_figure_with_mask_score_and_pil_image() -> None:
    img = Image.new("RGB", (160, 120), GREY)
    seg = np.full((120, 160), 13, dtype=np.int64)  # road: 320 for a human outside the band
    gt = np.array([[80.0, 115.0], [80.0, 10.0]])
    mask = penalty_mask(seg, gt, "Human")
    assert mask[60, 80] == 0.0 and mask[60, 0] == 320.0
    fig, ax = plot_trace_overlay(img, [gt, gt + [5, 0]], {"a": gt + [10, 0], "b": gt - [10, 0]},
                                 penalty_mask=mask, score={"a": 97.5, "b": float("nan")}, title="sample 7")
    assert ax.get_title() == "sample 7\nNaviTrace score (0-100, higher is better): a 97.50, b invalid"
    png = _png(fig)  # 6 in wide at the one DPI; the image's aspect plus the title and legend rows
    assert png.size == (int(style.NAVITRACE_FIG_WIDTH_IN * style.DPI),
                        int((style.NAVITRACE_FIG_WIDTH_IN * 120 / 160 + 1.3) * style.DPI))
    fig.canvas.draw()
    x, y = ax.transData.transform((5.0, 60.0))  # far left: inside the penalised (shaded magenta) region
    r, g, b = png.getpixel((int(x), int(png.size[1] - y)))
    assert r > g + 20 and r > b + 20


def test_overlay_rejects_bad_shapes() -> None:
    img = np.zeros((10, 10, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="penalty_mask shape"):
        plot_trace_overlay(img, [], {}, penalty_mask=np.zeros((5, 5)))
    with pytest.raises(ValueError, match="uint8"):
        plot_trace_overlay(np.zeros((10, 10)), [], {})
    with pytest.raises(ValueError, match="prediction 'p'"):
        plot_trace_overlay(img, [], {"p": np.zeros(4)})


def test_overlay_legend_markers_instruction_and_colours() -> None:
    img = np.full((120, 160, 3), GREY, dtype=np.uint8)
    gt = np.array([[80.0, 115.0], [80.0, 60.0], [80.0, 10.0]])
    mask = np.zeros((120, 160))
    mask[:, :40] = 320.0
    colors = style.method_colors(["a", "b"])
    _, ax = plot_trace_overlay(img, [gt, gt + [5, 0]], {"a": gt + [10, 0], "b": gt - [10, 0]}, penalty_mask=mask,
                               instruction="Walk to the bench, staying on the sidewalk.", colors=colors)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["GT 0", "GT 1", "start", "goal (end of GT 0)", "a", "b",
                      "penalty mask (darker: higher off-path cost), max 320"]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert lines["GT 0"].get_color() != lines["GT 1"].get_color()
    assert lines["GT 0"].get_linestyle() != lines["GT 1"].get_linestyle()
    assert lines["a"].get_color() == colors["a"] and lines["b"].get_color() == colors["b"]
    start, goal = (c for c in ax.collections if c.get_label() in ("start", "goal (end of GT 0)"))
    assert start.get_offsets().tolist() == [[80.0, 115.0]] and goal.get_offsets().tolist() == [[80.0, 10.0]]
    assert ax.get_title() == "task: Walk to the bench, staying on the sidewalk."
    # the same mapping keeps b's colour when it is drawn alone
    _, ax2 = plot_trace_overlay(img, [gt], {"b": gt}, colors=colors)
    assert {ln.get_label(): ln.get_color() for ln in ax2.get_lines()}["b"] == colors["b"]
    assert [t.get_text() for t in ax2.get_legend().get_texts()] == ["GT", "start", "goal", "b"]
