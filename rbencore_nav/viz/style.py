"""The one figure style of ``rbencore_nav.viz``: the style file, one DPI, method colours, figure creation and saving.

Every figure of the package is drawn under ``rbencore.mplstyle`` (package data next to this module: fonts, text
sizes, one resolution, the colour-blind-safe Okabe-Ito cycle) by the :func:`styled` decorator, created by
:func:`new_figure` (pyplot-free, Agg canvas) and written by :func:`save_figure` as PNG **and** PDF. A method keeps
one colour (and marker) in every figure (:func:`method_colors`). Legends go outside the data
(:func:`legend_outside`).

Plot-specific constants follow, prefixed by the plot they belong to.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

STYLE_FILE = Path(__file__).with_name("rbencore.mplstyle")
DPI = 150  # the one resolution of every figure (the style file's figure.dpi / savefig.dpi)
VECTOR_FORMAT = "pdf"  # written next to every PNG by save_figure

# --- colours: Okabe & Ito (2008), distinguishable under the common colour-vision deficiencies -----------------
OKABE_ITO = {"blue": "#0072B2", "orange": "#E69F00", "green": "#009E73", "vermillion": "#D55E00",
             "purple": "#CC79A7", "sky": "#56B4E9", "yellow": "#F0E442", "black": "#000000"}
GT_COLOR = "#000000"  # ground truth: black, drawn on top of the methods
COLLISION_COLOR = "#F0E442"  # collision marker face (black edge): visible on grey obstacles and every method
KNOWN_METHOD_COLORS = {
    "R&B-EnCoRe": OKABE_ITO["vermillion"],
    "R&B-EnCoRe, action forcing": OKABE_ITO["purple"],
    "All primitives": OKABE_ITO["blue"],
    "All primitives + no-reasoning post-training, forced": OKABE_ITO["sky"],
    "Random primitives": OKABE_ITO["orange"],
    "No reasoning": OKABE_ITO["green"],
    "Zero-shot": "#7F7F7F",
    "Zero-shot (base, native CoT)": "#7F7F7F",
    "Constant velocity": "#8C510A",
    "Expert": "#000000",
}
# unknown methods, in order (Tol's colour-blind-safe "muted" set; none equals a known method's colour)
METHOD_PALETTE = ("#332288", "#44AA99", "#999933", "#882255", "#88CCEE", "#DDCC77", "#117733", "#AA4499",
                  "#CC6677", "#661100")
METHOD_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h")
# a baseline drawn as a horizontal line: its own dash pattern, so coinciding lines stay visible
BASELINE_DASHES = ((0, (5, 2)), (0, (1, 1.5)), (0, (6, 2, 1, 2)), (0, (3, 1, 1, 1, 1, 1)), (0, (8, 3)),
                   (0, (2, 2)), (0, (4, 1, 1, 1)))

F = TypeVar("F", bound=Callable[..., Any])


def styled(func: F) -> F:
    """Run a plot function under the package style file (rcParams are read when artists are created)."""
    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from matplotlib import rc_context

        with rc_context(fname=str(STYLE_FILE)):
            return func(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def new_figure(size_in: tuple[float, float]) -> Any:
    """A pyplot-free figure of ``size_in`` inches at :data:`DPI` on an Agg canvas (thread-safe, no GUI), with
    the constrained layout, so that a legend or colour bar outside the axes stays inside the figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, dpi=DPI, layout="constrained")  # room for legends and colour bars outside
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Any, path: str | Path, *, vector: bool = True, tight: bool = True) -> list[Path]:
    """Write ``fig`` as PNG at :data:`DPI` and, with ``vector``, the same figure as PDF next to it.

    Args:
        fig: A matplotlib figure.
        path: The PNG path (a ``.pdf`` / ``.svg`` suffix is replaced by ``.png``); folders are created.
        vector: Also write ``<stem>.pdf``.
        tight: Crop to the drawn content (``bbox_inches="tight"``); False keeps the figure size exactly.

    Returns:
        The written paths, PNG first.
    """
    from matplotlib import rc_context

    png = Path(path).with_suffix(".png") if Path(path).suffix.lower() in (".pdf", ".svg") else Path(path)
    png.parent.mkdir(parents=True, exist_ok=True)
    out = [png]
    if vector:
        out.append(png.with_suffix(f".{VECTOR_FORMAT}"))
    kw = {"bbox_inches": "tight", "pad_inches": 0.05} if tight else {}
    with rc_context(fname=str(STYLE_FILE)):
        for p in out:
            fig.savefig(p, dpi=DPI, format=p.suffix[1:], **kw)
    return out


def method_colors(names: Sequence[str]) -> dict[str, str]:
    """A colour per method name: the fixed colour of a known method, else the next unused palette colour in the
    order given. The same name list gives the same colours in every figure of a command.

    Args:
        names: Method labels, in a stable order (e.g. the order of ``--pred`` options).

    Returns:
        ``{name: colour}``.
    """
    out = {n: KNOWN_METHOD_COLORS[n] for n in names if n in KNOWN_METHOD_COLORS}
    free = [c for c in METHOD_PALETTE if c not in out.values()]
    i = 0
    for n in names:
        if n not in out:
            out[n] = free[i % len(free)]
            i += 1
    return out


def method_markers(names: Sequence[str]) -> dict[str, str]:
    """A marker per method (in the order given), so lines stay apart in greyscale print too."""
    return {n: METHOD_MARKERS[i % len(METHOD_MARKERS)] for i, n in enumerate(dict.fromkeys(names))}


def legend_outside(target: Any, handles: Sequence[Any] | None = None, *, where: str = "right",
                   ncol: int = 1, title: str | None = None) -> Any:
    """Place a legend outside the data: to the right of the axes or below it (``where``: right | below).

    ``target`` is an axes (the legend is anchored to it) or a figure (a figure legend below / right of all
    axes, placed by the constrained layout). ``handles`` default to the target's labelled artists.

    Returns:
        The legend (None when there is nothing to label).
    """
    is_fig = hasattr(target, "axes") and not hasattr(target, "transData")
    if handles is None:
        handles = [h for ax in (target.axes if is_fig else [target]) for h in ax.get_legend_handles_labels()[0]]
    if not handles:
        return None
    if where not in ("right", "below"):
        raise ValueError(f"legend_outside: where must be 'right' or 'below', got {where!r}")
    if is_fig:
        loc = "outside right upper" if where == "right" else "outside lower center"
        return target.legend(handles=list(handles), ncol=ncol, title=title, loc=loc)
    kw = ({"loc": "upper left", "bbox_to_anchor": (1.02, 1.0)} if where == "right"
          else {"loc": "upper center", "bbox_to_anchor": (0.5, -0.16)})
    return target.legend(handles=list(handles), ncol=ncol, title=title, borderaxespad=0.0, **kw)


# --- NaviTrace image overlays (rbencore_nav.viz.navitrace_overlay) ---------------------------------------
NAVITRACE_GT_STYLE = {"lw": 2.2, "marker": "o", "ms": 3.0, "zorder": 5}  # colour: GT_TRACE_COLORS[j]
NAVITRACE_GT_LINESTYLES = ("-", "--", "-.", ":")
GT_TRACE_COLORS = ("#FFFFFF", "#F0E442", "#56B4E9", "#000000")  # GT 0 white, GT 1 yellow, ...: black halo
NAVITRACE_PRED_STYLE = {"lw": 2.0, "marker": "o", "ms": 2.5, "zorder": 6}
NAVITRACE_HALO = 3.8  # width of the dark outline drawn under every trace (visible on any image)
NAVITRACE_PENALTY_COLOR = "#CC79A7"  # penalty mask: magenta shading, darker where the penalty is higher
NAVITRACE_PENALTY_ALPHA = (0.25, 0.7)  # alpha at the smallest / largest penalty
NAVITRACE_FIG_WIDTH_IN = 6.0
NAVITRACE_INSTRUCTION_WRAP = 90  # characters per line of the instruction text
START_MARKER = {"marker": "o", "s": 70, "facecolor": "white", "edgecolor": "black", "linewidths": 1.5, "zorder": 8}
GOAL_MARKER = {"marker": "*", "s": 200, "facecolor": "#F0E442", "edgecolor": "black", "linewidths": 1.0,
               "zorder": 8}

# --- BEV planning overlays (rbencore_nav.viz.bev) -----------------------------------------------------------
BEV_TIME_CMAP = "Greys"  # obstacles of step t: light (0.5 s) to dark (3 s)
BEV_OBSTACLE_ALPHA = 0.85
BEV_IGNORE_COLOR = "#FDE0C5"  # cells that are 255 (past the scene end) in some frame and never occupied
BEV_FIG_SIZE_IN = (5.0, 5.6)  # one panel: the square map, the title lines above, the legend below
BEV_MARGIN_M = 8.0  # view margin around the trajectories
BEV_MIN_HALF_SPAN_M = 12.0
BEV_FOOTPRINT_LW = 0.7  # ego footprints are thin outlines only, so the lines and obstacles stay visible
BEV_FOOTPRINT_ALPHA = 0.6
BEV_COLLISION_MARKER = {"marker": "X", "s": 110, "edgecolors": "black", "linewidths": 1.2, "zorder": 9}

# --- primitive-frequency bars (rbencore_nav.viz.primitives) ------------------------------------------------
# warm start, posterior candidates, refined set, the policy's answers: light to dark, then a contrasting hue
PRIMITIVE_BAR_COLORS = ("#BBBBBB", "#56B4E9", "#0072B2", "#D55E00", "#009E73")
FREQ_YMAX = 1.12  # frequency axes end above 1.0 so that bars at 1.0 keep their interval caps

# --- study figures (rbencore_nav.viz.study, rbencore_nav.viz.scaling) ---------------------------------------
STUDY_PANEL_IN = (3.6, 2.8)
SEED_POINT_STYLE = {"s": 14, "alpha": 0.55, "zorder": 2, "linewidths": 0}
SCALING_BAND_ALPHA = 0.25
PRESET_NAMES = {"uniad": "UniAD", "stp3": "ST-P3", "navitrace": "NaviTrace", "navitrace-strict": "NaviTrace strict"}
QUANTITY_NAMES = {"l2": "L2", "collision": "collision rate", "score": "score"}
UNIT_NAMES = {"percent": "%", "m": "m", "fraction": "fraction", "score": "0-100"}
# the range a metric's values (and so every interval drawn for it) lie in, by unit
UNIT_RANGES = {"percent": (0.0, 100.0), "fraction": (0.0, 1.0), "score": (0.0, 100.0), "m": (0.0, float("inf"))}
