"""Tables fit the terminal: a wide table is split into column groups that repeat the label column; output that
is not a terminal keeps the whole table; no cell is ever wrapped or cut."""

from __future__ import annotations

from rbencore_nav.evaluation.tables import TableData, render_rich

HEADERS = ("planner", "episodes", "crash %", "off-road %", "survival s", "progress m", "speed m/s")
ROW = ("constant-velocity", "8", "100.0", "0.0", "12.3", "150.2", "25.0")


def _table() -> TableData:
    return TableData("closed loop", HEADERS, 1, (ROW,), ("rates in %",))


def test_whole_table_when_wide_enough() -> None:
    text = render_rich(_table(), width=200)
    assert text.count("closed loop") == 1 and all(h in text for h in HEADERS) and all(c in text for c in ROW)
    assert render_rich(_table(), width=200) == render_rich(_table(), width=10_000)


def test_split_into_groups_that_fit() -> None:
    text = render_rich(_table(), width=60)
    lines = text.splitlines()
    assert max(len(ln) for ln in lines) <= 60
    assert text.count("closed loop (continued)") >= 1
    assert text.count("constant-velocity") == text.count("closed loop")  # the label column in every group
    assert all(c in text for c in ROW) and all(h in text for h in HEADERS)  # every cell whole
    assert text.count("rates in %") == 1 and lines[-1] == "rates in %"  # the notes once, at the end
