"""The one table renderer serves the demo-style tables too: bare markdown (header, ``|---|`` rule, rows), number
cells without a bare ``nan``, and the tables the CLI builds (closed loop of the demo, the ablation cells)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from rbencore_nav.cli.ablate_cmd import format_table
from rbencore_nav.cli.demo_cmd import closed_loop_table
from rbencore_nav.evaluation.tables import TableData, format_number, render_markdown_plain


def test_plain_markdown_is_header_rule_rows_without_title_or_notes() -> None:
    data = TableData("ignored title", ("Method", "L2 1s", "a|b", ""), 1,
                     (("CV", "0.50", "x", "pass"), ("R&B", "-", "y|z", "")), ("ignored note",))
    assert render_markdown_plain(data) == ("| Method | L2 1s | a\\|b | |\n|---|---|---|---|\n| CV | 0.50 | x | pass |\n"
                                           "| R&B | - | y\\|z | |")


@pytest.mark.parametrize(("value", "kwargs", "text"), [
    (0.125, {"digits": 1}, "0.1"), (2, {}, "2.00"), (0.5, {"digits": 3, "sign": True}, "+0.500"),
    (-1.25, {"sign": True}, "-1.25"), (None, {}, "n/a"), (math.nan, {"missing": "-"}, "-"),
    (math.inf, {"digits": 0, "missing": "-"}, "-"), (12.6, {"digits": 0}, "13"),
])
def test_format_number(value, kwargs, text) -> None:
    assert format_number(value, **kwargs) == text


def test_demo_closed_loop_table_bytes() -> None:
    closed = {"Expert": {"summary": {"crash_rate": 1 / 3, "offroad_rate": 0.0, "progress_m": 102.14},
                         "counts": {"n_episodes": 3, "n_plans": 35}},
              "R&B-EnCoRe": {"summary": {"crash_rate": 2 / 3, "offroad_rate": 0.25, "progress_m": 95.94},
                             "counts": {"n_episodes": 3, "n_plans": 24, "n_fallback": 2}}}
    assert closed_loop_table(closed) == (
        "| Planner | episodes | crash % | off-road % | progress m | fallback plans |\n|---|---|---|---|---|---|\n"
        "| Expert | 3 | 33.3 | 0.0 | 102.1 | 0/35 |\n| R&B-EnCoRe | 3 | 66.7 | 25.0 | 95.9 | 2/24 |")


def test_ablation_table_columns_line_up_with_long_metric_names() -> None:
    metrics = ["uniad.l2.avg", "uniad.collision.avg"]
    cells = [{"value": v, "seed": 0, "reused": v == 1, "metrics": {"uniad.l2.avg": 1.23456, "uniad.collision.avg":
                                                                   None if v == 2 else 12.5},
              "counts": {"n_fallback": 1, "n_samples": 8}, "mean_ess": 2.5} for v in (1, 2)]
    text = format_table(SimpleNamespace(param="refine.k", cells=cells), metrics)
    rows = [ln.replace("┃", "│") for ln in text.splitlines() if ln[:1] in "│┃"]  # the header row, then the cells
    assert len({tuple(i for i, ch in enumerate(ln) if ch == "│") for ln in rows}) == 1  # one set of column borders
    cut = [[c.strip() for c in ln.split("│")[1:-1]] for ln in rows]
    assert cut == [["value", "seed", "reused", *metrics, "fallback", "ESS"],
                   ["1", "0", "yes", "1.235", "12.500", "1/8", "2.50"], ["2", "0", "no", "1.235", "-", "1/8", "2.50"]]
