"""Plot style constants shared by the ``rbencore_nav.viz`` modules (one place, as NAVSIM's visualization config).

Each plotting module appends its own block; keep names prefixed by the plot they belong to.
"""

from __future__ import annotations

# --- NaviTrace image overlays (rbencore_nav.viz.navitrace_overlay) ---------------------------------------
NAVITRACE_GT_STYLE = {"lw": 2.5, "marker": "o", "ms": 3.5, "zorder": 3}  # colour: GT_TRACE_COLORS[j]
NAVITRACE_GT_LINESTYLES = ("-", "--", "-.", ":")
NAVITRACE_PRED_STYLE = {"lw": 2.0, "marker": "o", "ms": 3.0, "zorder": 4}
NAVITRACE_PENALTY_CMAP = "Reds"
NAVITRACE_PENALTY_ALPHA = 0.45
NAVITRACE_PENALTY_VMAX = 800.0  # largest mask value: 1000 (TSV) x 0.8
NAVITRACE_FIG_WIDTH_IN = 8.0
NAVITRACE_DPI = 100
NAVITRACE_INSTRUCTION_WRAP = 90  # characters per line of the instruction box

# --- generic + BEV planning overlays (rbencore_nav.viz.bev) -------------------------------------------------
GT_COLOR = "#00c853"
COLLISION_COLOR = "#d50000"
DPI = 100
BEV_TIME_CMAP = "Greys"  # obstacles of step t: light (0.5 s) to dark (3 s)
BEV_OBSTACLE_ALPHA = 0.8
BEV_IGNORE_COLOR = "#ffe0b2"  # cells that are 255 (past the scene end) in some frame and never occupied
BEV_FIG_SIZE_IN = (5.0, 5.0)
BEV_MARGIN_M = 8.0  # view margin around the trajectories
BEV_MIN_HALF_SPAN_M = 12.0
BEV_FOOTPRINT_ALPHA = 0.25
BEV_COLLISION_MARKER = {"marker": "x", "s": 90, "linewidths": 2.5, "zorder": 6}

# --- primitive-frequency bars (rbencore_nav.viz.primitives) ------------------------------------------------
PRIMITIVE_BAR_COLORS = ("#b0bec5", "#9aa5b1", "#1f77b4", "#ff7f0e", "#2ca02c")  # warm start, candidates, refined, answers

# --- methods: one colour per method in every figure and overlay ---------------------------------------------
METHOD_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf",
                  "#7f7f7f", "#aec7e8")
KNOWN_METHOD_COLORS = {"R&B-EnCoRe": "#d62728", "R&B-EnCoRe, action forcing": "#ff9896", "No reasoning": "#7f7f7f",
                       "All primitives": "#1f77b4", "Random primitives": "#ff7f0e", "Constant velocity": "#8c564b",
                       "Zero-shot": "#9467bd"}
GT_TRACE_COLORS = ("#00c853", "#00838f", "#aeea00", "#004d40")  # GT 0, GT 1, ...: distinct from every method
START_MARKER = {"marker": "o", "s": 80, "facecolor": "white", "edgecolor": "black", "linewidths": 1.5, "zorder": 7}
GOAL_MARKER = {"marker": "*", "s": 200, "facecolor": "gold", "edgecolor": "black", "linewidths": 1.0, "zorder": 7}


def method_colors(names: list[str] | tuple[str, ...]) -> dict[str, str]:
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


# --- study figures (rbencore_nav.viz.study, rbencore_nav.viz.scaling) ---------------------------------------
STUDY_DPI = 110
STUDY_PANEL_IN = (4.2, 3.2)
PRIMITIVE_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")
SEED_POINT_STYLE = {"s": 12, "alpha": 0.45, "zorder": 2}
SCALING_BAND_ALPHA = 0.3
PRESET_NAMES = {"uniad": "UniAD", "stp3": "ST-P3", "navitrace": "NaviTrace", "navitrace-strict": "NaviTrace strict"}
QUANTITY_NAMES = {"l2": "L2", "collision": "collision"}
UNIT_NAMES = {"percent": "%", "m": "m", "fraction": "fraction", "score": "0-100"}
