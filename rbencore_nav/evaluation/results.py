"""Result writing: ``summary.json`` (:func:`results_dict`), ``summary.csv`` (:func:`summary_csv`),
``summary.md`` and the per-sample CSVs (:func:`per_sample_csv`), staged and moved into place together.

The output layout is described in the docstring of :mod:`rbencore_nav.evaluation.planning`.

``summary.csv`` is tidy, one value per row, columns :data:`SUMMARY_COLUMNS`:

* ``metric``, ``kind``, ``method`` (the prediction-set name);
* ``group``: ``all`` for planning; ``overall``, ``embodiment:<name>`` or ``category:<name>`` for NaviTrace;
* ``horizon``: ``1s`` / ``2s`` / ``3s`` / ``avg`` for planning, empty for NaviTrace;
* ``quantity`` and ``value``: ``l2_m`` (metres) and ``collision_pct`` (percent) for planning, ``score`` for
  NaviTrace; ``value`` is empty where the aggregate is undefined (nothing scored);
* ``n_rows`` (GT rows of the group), ``n_scored`` (rows behind ``value``), ``n_fallback`` (scored rows whose
  prediction is a fallback for an answer that did not parse), ``n_unscored`` (invalid + missing).

The ``env.config_hash`` of ``summary.json`` hashes the config without :data:`OUTPUT_KEYS`, so the same
evaluation written to two folders hashes the same.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.provenance import env_block, json_text
from rbencore_nav.core.staging import StagedOutputs
from rbencore_nav.evaluation.report import EvalReport, clean_float
from rbencore_nav.evaluation.tables import render_markdown

RESULTS_FORMAT = "rbencore-eval"
RESULTS_VERSION = 2
OUTPUT_KEYS = ("out",)
SUMMARY_COLUMNS = ("metric", "kind", "method", "group", "horizon", "quantity", "value", "n_rows", "n_scored",
                   "n_fallback", "n_unscored")


def csv_name(report: EvalReport) -> str:
    """File name of a report's per-sample CSV."""
    return csv_file_name(report.metric, report.pred_name)


def csv_file_name(metric: str, pred_name: str) -> str:
    """``per_sample_<metric>_<pred>.csv`` with every run of other characters than ``[A-Za-z0-9_.-]`` as ``_``."""
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{metric}_{pred_name}")
    return f"per_sample_{safe}.csv"


def check_csv_names(pairs: Sequence[tuple[str, str]]) -> None:
    """Raise ``ValueError`` when two ``(metric, prediction name)`` pairs would write the same per-sample CSV."""
    names = [csv_file_name(m, p) for m, p in pairs]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        raise ValueError(f"per-sample CSV names clash: {clash} (prediction names that differ only in characters "
                         "replaced by '_'); rename the predictions with NAME=FILE")


def per_sample_csv(report: EvalReport) -> str:
    """The per-sample rows as CSV text (floats with repr precision, booleans as true/false)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(report.columns), lineterminator="\n")
    writer.writeheader()
    for row in report.rows:
        writer.writerow({k: (str(v).lower() if isinstance(v, bool) else v) for k, v in row.items()})
    return buf.getvalue()


def results_dict(reports: Sequence[EvalReport], config: Mapping[str, Any]) -> dict[str, Any]:
    """The ``summary.json`` content (format version :data:`RESULTS_VERSION`).

    Keys: ``format``, ``version``, ``config`` (resolved, paths as given), ``env`` (its config hash leaves out
    :data:`OUTPUT_KEYS`: where the results go is not what was computed), ``metrics`` (``{name:
    MetricSpec.to_dict()}``: every preset's parameters, stored once), ``records`` (the flat record of each
    (prediction, metric), :meth:`EvalReport.record`, documented in ``docs/metrics.md``) and ``results`` (the full
    result of each, in the same order: counts, aggregates, inputs, notes and its per-sample CSV name).
    """
    hashed = {k: v for k, v in config.items() if k not in OUTPUT_KEYS}
    metrics = {r.metric: r.spec.to_dict() for r in reports}
    results = []
    for r in reports:
        full = r.to_dict()
        full.pop("spec")
        results.append({**full, "per_sample_csv": csv_name(r)})
    return {"format": RESULTS_FORMAT, "version": RESULTS_VERSION, "config": dict(config),
            "env": env_block(hashed), "metrics": metrics, "records": [r.record() for r in reports],
            "results": results}


def planning_summary_rows(r: EvalReport) -> list[dict[str, Any]]:
    """The tidy ``summary.csv`` rows of a planning report: ``l2_m`` and ``collision_pct`` per horizon."""
    c = r.counts
    base = {"metric": r.metric, "kind": r.kind, "method": r.pred_name, "group": "all", "n_rows": c.n_samples,
            "n_scored": c.n_valid, "n_fallback": c.n_fallback, "n_unscored": c.n_invalid + c.n_missing}
    rows = []
    for h in (*r.spec.preset.reported_labels, "avg"):
        for key, quantity in (("l2", "l2_m"), ("collision", "collision_pct")):
            rows.append({**base, "horizon": h, "quantity": quantity, "value": clean_float(r.value(key, h))})
    return rows


def navitrace_summary_rows(r: EvalReport) -> list[dict[str, Any]]:
    """The tidy ``summary.csv`` rows of a NaviTrace report: ``score`` overall, per embodiment, per category."""
    s = r.result
    groups = [("overall", s.overall)]
    groups += [(f"embodiment:{name}", stats) for name, stats in s.per_embodiment.items()]
    groups += [(f"category:{name}", stats) for name, stats in s.per_category.items()]
    return [{"metric": r.metric, "kind": r.kind, "method": r.pred_name, "group": group, "horizon": "",
             "quantity": "score", "value": clean_float(stats.mean), "n_rows": stats.n_rows,
             "n_scored": stats.n_valid, "n_fallback": 0, "n_unscored": stats.n_invalid}
            for group, stats in groups if stats]


def summary_rows(reports: Sequence[EvalReport]) -> list[dict[str, Any]]:
    """The tidy ``summary.csv`` rows (module docstring), reports in order (each family's own rows)."""
    rows: list[dict[str, Any]] = []
    for r in reports:
        rows += r.spec.evaluation.summary_rows(r)
    return rows


def summary_csv(reports: Sequence[EvalReport]) -> str:
    """``summary.csv`` text (floats with repr precision, undefined values empty)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for row in summary_rows(reports):
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return buf.getvalue()


def output_names(out: str | Path) -> tuple[Path, str]:
    """``(folder, stem)`` of the summary files for ``--out DIR`` or ``--out FILE.json``."""
    out = Path(out)
    return (out.parent, out.stem) if out.suffix == ".json" else (out, "summary")


def write_results(reports: Sequence[EvalReport], out: str | Path, config: Mapping[str, Any]) -> Path:
    """Write ``summary.json``, ``summary.csv``, ``summary.md`` and the per-sample CSVs as one transaction.

    Args:
        reports: The reports to write.
        out: A folder (``summary.*`` inside) or a ``.json`` file path (``<stem>.csv``, ``<stem>.md`` and the
            per-sample CSVs next to it).
        config: The resolved config (paths, flags) echoed into the JSON.

    Returns:
        Path of the written JSON.

    Raises:
        OSError: A file could not be written; nothing of this call is left in ``out`` (old files restored).
    """
    folder, stem = output_names(out)
    check_csv_names([(r.metric, r.pred_name) for r in reports])
    text = json_text(_jsonable(results_dict(reports, config)), allow_nan=False)
    with StagedOutputs(folder) as stage:
        for r in reports:
            stage.write_text(csv_name(r), per_sample_csv(r))
        stage.write_text(f"{stem}.csv", summary_csv(reports))
        stage.write_text(f"{stem}.md", render_markdown(reports))
        json_path = stage.write_text(f"{stem}.json", text)
        stage.commit()
    return json_path


def _jsonable(obj: Any) -> Any:
    """Plain JSON values: numpy arrays / scalars converted, paths as text, non-finite floats as null."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return clean_float(obj)
