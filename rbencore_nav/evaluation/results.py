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
import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.provenance import env_block
from rbencore_nav.core.staging import StagedOutputs
from rbencore_nav.evaluation.report import EvalReport
from rbencore_nav.evaluation.tables import render_markdown

RESULTS_FORMAT = "rbencore-eval"
RESULTS_VERSION = 1
OUTPUT_KEYS = ("out",)
SUMMARY_COLUMNS = ("metric", "kind", "method", "group", "horizon", "quantity", "value", "n_rows", "n_scored",
                   "n_fallback", "n_unscored")


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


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
    """The ``summary.json`` content: format, resolved config, env block and every report.

    The env block's config hash leaves out :data:`OUTPUT_KEYS` (where the results go is not what was computed).
    """
    hashed = {k: v for k, v in config.items() if k not in OUTPUT_KEYS}
    return {"format": RESULTS_FORMAT, "version": RESULTS_VERSION, "config": dict(config),
            "env": env_block(hashed),
            "results": [{**r.to_dict(), "per_sample_csv": csv_name(r)} for r in reports]}


def _planning_summary_rows(r: EvalReport) -> list[dict[str, Any]]:
    params = r.spec["parameters"]
    horizons = [f"{(s + 1) * params['dt']:g}s" for s in params["reported_steps"]] + ["avg"]
    c = r.counts
    base = {"metric": r.metric, "kind": r.kind, "method": r.pred_name, "group": "all", "n_rows": c["n_samples"],
            "n_scored": c["n_valid"], "n_fallback": c.get("n_fallback", 0),
            "n_unscored": c["n_invalid"] + c["n_missing"]}
    rows = []
    for h in horizons:
        for key, quantity in (("l2", "l2_m"), ("collision", "collision_pct")):
            value = (r.summary.get(key) or {}).get(h)
            rows.append({**base, "horizon": h, "quantity": quantity, "value": _clean(value)})
    return rows


def _navitrace_summary_rows(r: EvalReport) -> list[dict[str, Any]]:
    groups = [("overall", r.summary.get("overall"))]
    for key, prefix in (("per_embodiment", "embodiment"), ("per_category", "category")):
        groups += [(f"{prefix}:{name}", stats) for name, stats in (r.summary.get(key) or {}).items()]
    return [{"metric": r.metric, "kind": r.kind, "method": r.pred_name, "group": group, "horizon": "",
             "quantity": "score", "value": _clean(stats.get("mean")), "n_rows": stats["n_rows"],
             "n_scored": stats["n_valid"], "n_fallback": 0, "n_unscored": stats["n_invalid"]}
            for group, stats in groups if stats]


def summary_rows(reports: Sequence[EvalReport]) -> list[dict[str, Any]]:
    """The tidy ``summary.csv`` rows (module docstring), reports in order."""
    rows: list[dict[str, Any]] = []
    for r in reports:
        rows += _planning_summary_rows(r) if r.kind == "planning" else _navitrace_summary_rows(r)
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
    text = json.dumps(_jsonable(results_dict(reports, config)), indent=2, allow_nan=False) + "\n"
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
    return _clean(obj)
