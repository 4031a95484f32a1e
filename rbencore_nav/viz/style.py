"""Plot style constants shared by the ``rbencore_nav.viz`` modules (one place, as NAVSIM's visualization config).

Each plotting module appends its own block; keep names prefixed by the plot they belong to.
"""

from __future__ import annotations

# --- NaviTrace image overlays (rbencore_nav.viz.navitrace_overlay) ---------------------------------------
NAVITRACE_GT_STYLE = {"color": "#00c853", "lw": 2.5, "marker": "o", "ms": 3.5, "zorder": 3}
NAVITRACE_PRED_STYLE = {"lw": 2.0, "marker": "o", "ms": 3.0, "zorder": 4}
NAVITRACE_PRED_COLORS = ("#ff1744", "#2979ff", "#ffab00", "#d500f9", "#00e5ff", "#ff6d00")
NAVITRACE_PENALTY_CMAP = "Reds"
NAVITRACE_PENALTY_ALPHA = 0.45
NAVITRACE_PENALTY_VMAX = 800.0  # largest mask value: 1000 (TSV) x 0.8
NAVITRACE_FIG_WIDTH_IN = 8.0
NAVITRACE_DPI = 100

# --- generic + BEV planning overlays (rbencore_nav.viz.bev) -------------------------------------------------
COLORS = ("#2979ff", "#ff6d00", "#d500f9", "#00bfa5", "#ffab00", "#6d4c41")  # one per predicted trajectory
GT_COLOR = "#00c853"
COLLISION_COLOR = "#d50000"
DPI = 100
BEV_OCCUPIED_COLOR = "#616161"  # union of the 6 future frames
BEV_IGNORE_COLOR = "#ffe0b2"  # cells that are 255 (past the scene end) in some frame and never occupied
BEV_FIG_SIZE_IN = (5.0, 5.0)
BEV_MARGIN_M = 8.0  # view margin around the trajectories
BEV_MIN_HALF_SPAN_M = 12.0
BEV_FOOTPRINT_ALPHA = 0.25
BEV_COLLISION_MARKER = {"marker": "x", "s": 90, "linewidths": 2.5, "zorder": 6}

# --- primitive-frequency bars (rbencore_nav.viz.primitives) ------------------------------------------------
PRIMITIVE_BAR_COLORS = ("#b0bec5", "#9aa5b1", "#1f77b4", "#ff7f0e", "#2ca02c")  # warm start, candidates, refined, answers
