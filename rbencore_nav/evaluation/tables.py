"""Table rendering, the one renderer of the package: the UniAD / ST-P3 planning table and the NaviTrace table.

Each table is first built as a :class:`TableData` (title, headers, cells, notes), then rendered by
:func:`render_rich` (console: cells and headers never wrap or truncate, the table is as wide as its content) or
:func:`render_markdown_table` (GitHub markdown); :func:`render_tables` and :func:`render_markdown` do that for
every metric of a list of reports (the console output of ``eval`` and ``summary.md``). Any other results table
(demo, ablation, closed loop) can be a :class:`TableData` too.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from rbencore_nav.evaluation.report import EvalReport, group_by_metric

_CONSOLE_WIDTH = 10_000  # rich tables do not expand by default, so this only lifts the wrap limit


@dataclass(frozen=True)
class TableData:
    """One results table before rendering.

    Attributes:
        title: Table title (metric preset, version, averaging rule).
        headers: Column headers.
        left: Number of leading left-aligned (label) columns; the others are right-aligned numbers.
        rows: Cell text, one tuple per row.
        notes: Caption lines (loader quirks, fallbacks).
    """

    title: str
    headers: tuple[str, ...]
    left: int
    rows: tuple[tuple[str, ...], ...]
    notes: tuple[str, ...] = ()


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{float(v):.{digits}f}"


def _esc(text: Any) -> str:
    from rich.markup import escape

    return escape(str(text))


def planning_table(reports: Sequence[EvalReport]) -> TableData:
    """UniAD / ST-P3 layout for reports of one planning metric: per method, rows ``L2 (m)`` and ``Col. (%)``,
    columns ``1s 2s 3s Avg.``, with the counts beside and the notes as caption."""
    spec = reports[0].spec
    labels = list(spec.preset.reported_labels)
    rows: list[tuple[str, ...]] = []
    notes: list[str] = []
    for r in reports:
        c = r.counts
        for k, (key, label) in enumerate((("l2", "L2 (m)"), ("collision", "Col. (%)"))):
            counts = [str(c.n_valid), str(c.n_fallback), str(c.n_invalid), str(c.n_missing),
                      str(c.n_gt_collision) if c.n_gt_collision is not None else "n/a"] if k == 0 else [""] * 5
            rows.append((r.pred_name if k == 0 else "", label, *[_fmt(r.value(key, lab)) for lab in labels],
                         _fmt(r.value(key, "avg")), *counts))
        notes += [n for n in r.notes if n not in notes]
    return TableData(f"{spec.name} (metric v{spec.version}): {spec.preset.to_dict().get('averaging_rule', '')}",
                     ("Method", "Metric", *labels, "Avg.", "n_valid", "n_fallback", "n_invalid", "n_missing",
                      "n_gt_col"), 2,
                     tuple(rows), tuple(notes))


def navitrace_table(reports: Sequence[EvalReport]) -> TableData:
    """NaviTrace layout for reports of one preset: rows = overall, each embodiment, each category; per method
    the mean score (invalid rows dropped) and ``n_valid/n_invalid``."""
    spec = reports[0].spec
    headers = ["Group"]
    for r in reports:
        headers += [r.pred_name, "valid/invalid"]
    groups: list[tuple[str, str, str]] = [("Overall", "overall", "")]
    for section, key in (("embodiment", "per_embodiment"), ("category", "per_category")):
        names: list[str] = []
        for r in reports:
            names += [n for n in getattr(r.result, key) if n not in names]
        groups += [(f"{section}: {n}", key, n) for n in names]
    rows = []
    for label, key, sub in groups:
        cells = [label]
        for r in reports:
            stats = getattr(r.result, key) if not sub else getattr(r.result, key).get(sub)
            cells += [_fmt(stats.mean), f"{stats.n_valid}/{stats.n_invalid}"] if stats else ["", ""]
        rows.append(tuple(cells))
    notes = tuple(f"{r.pred_name}: {n}" for r in reports for n in r.notes)
    title = (f"{spec.name} (metric v{spec.version}, reference "
             f"{spec.preset.to_dict().get('reference_commit', '?')}): score, invalid rows dropped")
    return TableData(title, tuple(headers), 1, tuple(rows), notes)


def tables(reports: Sequence[EvalReport]) -> list[TableData]:
    """One :class:`TableData` per metric, in report order (each drawn by its family's table)."""
    return [reps[0].spec.evaluation.table(reps) for reps in group_by_metric(reports).values()]


def terminal_width() -> int | None:
    """The width of the terminal stdout writes to, or None when stdout is not a terminal (a file, a pipe)."""
    import shutil
    import sys

    try:
        return shutil.get_terminal_size().columns if sys.stdout.isatty() else None
    except (AttributeError, ValueError, OSError):
        return None


def render_rich(data: TableData, width: int | None = None) -> str:
    """A table as rich box-drawing text that fits ``width`` columns; no header or cell is wrapped, truncated or
    ellipsised.

    ``width`` defaults to :func:`terminal_width`. Output that is not a terminal (a file, a log) gets the whole
    table. A table wider than the terminal is split into column groups drawn one below the other, each repeating
    the label columns (the title says "continued").
    """
    width = terminal_width() if width is None else width
    text = _render(data)
    if width is None or _text_width(text) <= width:
        return text
    parts = []
    groups = _column_groups(data, width)
    for k, cols in enumerate(groups):
        keep = list(range(data.left)) + cols
        part = TableData(data.title if k == 0 else f"{data.title} (continued)",
                         tuple(data.headers[i] for i in keep), data.left,
                         tuple(tuple(row[i] for i in keep) for row in data.rows),
                         data.notes if k == len(groups) - 1 else ())
        parts.append(_render(part))
    return "".join(parts)


def _text_width(text: str) -> int:
    return max(map(len, text.splitlines()), default=0)


def _column_groups(data: TableData, width: int) -> list[list[int]]:
    """The value columns split into groups that fit ``width`` beside the label columns (at least one each)."""
    def col_width(i: int) -> int:
        return max([len(data.headers[i]), *(len(r[i]) for r in data.rows)]) + 3  # padding and a border

    base = 1 + sum(col_width(i) for i in range(data.left))
    groups: list[list[int]] = [[]]
    used = base
    for i in range(data.left, len(data.headers)):
        if groups[-1] and used + col_width(i) > width:
            groups.append([])
            used = base
        groups[-1].append(i)
        used += col_width(i)
    return groups


def _render(data: TableData) -> str:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=_esc(data.title), title_justify="left", caption_justify="left",
                  caption=_esc("\n".join(data.notes)) if data.notes else None)
    for i, head in enumerate(data.headers):
        table.add_column(_esc(head), justify="left" if i < data.left else "right", no_wrap=True, overflow="fold",
                         min_width=len(head))
    for row in data.rows:
        table.add_row(*(_esc(c) for c in row))
    console = Console(file=io.StringIO(), width=_CONSOLE_WIDTH, color_system=None, force_terminal=False,
                      legacy_windows=False)
    console.print(table)
    return "\n".join(line.rstrip() for line in console.file.getvalue().splitlines()) + "\n"


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def render_markdown_table(data: TableData) -> str:
    """A table as GitHub markdown: bold title line, the table, then the notes as a list."""
    align = [":---" if i < data.left else "---:" for i in range(len(data.headers))]
    lines = [f"**{_md_cell(data.title)}**", "", "| " + " | ".join(_md_cell(h) for h in data.headers) + " |",
             "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in data.rows]
    if data.notes:
        lines += [""] + [f"- {_md_cell(n)}" for n in data.notes]
    return "\n".join(lines) + "\n"


def render_tables(reports: Sequence[EvalReport]) -> str:
    """Every metric's table as rich text, in report order."""
    return "\n".join(render_rich(t) for t in tables(reports))


def render_markdown(reports: Sequence[EvalReport]) -> str:
    """Every metric's table as markdown (the content of ``summary.md``)."""
    return "\n".join(render_markdown_table(t) for t in tables(reports))


def format_number(value: Any, digits: int = 2, *, missing: str = "n/a", sign: bool = False) -> str:
    """One numeric table cell: ``digits`` decimals (``sign``: with ``+`` or ``-`` always), ``missing`` for None,
    NaN or infinity (never a bare ``nan``)."""
    if value is None or not math.isfinite(float(value)):
        return missing
    return f"{float(value):{'+' if sign else ''}.{digits}f}"


def render_markdown_plain(data: TableData) -> str:
    """A table as bare GitHub markdown: the header row, a ``|---|`` rule and the rows, without the title line,
    column alignment or notes of :func:`render_markdown_table`, and without a final newline (the layout of the
    demo's, the miniature's and the closed-loop tables in ``miniature.md``, the README and on the console)."""
    lines = [_md_row(data.headers), "|" + "---|" * len(data.headers)]
    return "\n".join(lines + [_md_row(row) for row in data.rows])


def _md_row(cells: Sequence[Any]) -> str:
    """``| a | b |``; an empty cell is ``| |``."""
    return "|" + "|".join(f" {_md_cell(c)} " if str(c) else " " for c in cells) + "|"
