"""NaviTrace evaluation: prediction sets scored against the parquet dataset, one :class:`EvalReport` each.

Entry point: :func:`evaluate_navitrace_sets` (bound as the NaviTrace family's evaluator; ``rbencore_nav.api.evaluate``,
``rbencore-nav eval`` and the studies score through it). The parquet reader is
:mod:`rbencore_nav.evaluation.navitrace_parquet`; the score itself is :mod:`rbencore_nav.metrics.navitrace`
(``docs/metrics.md``). The counting rules (including the ``sample_ids`` filter) are in the docstring of
:mod:`rbencore_nav.evaluation.planning`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from os import PathLike
from typing import Any

from rbencore_nav.evaluation.predictions import (
    NaviTracePrediction,
    load_navitrace_predictions,
    navitrace_predictions_from,
)
from rbencore_nav.evaluation.report import DEFAULT_OPTIONS, EvalCounts, EvalOptions, EvalReport, family_specs
from rbencore_nav.evaluation.results import navitrace_summary_rows
from rbencore_nav.evaluation.tables import navitrace_table
from rbencore_nav.metrics.navitrace.scoring import NAVITRACE_FAMILY
from rbencore_nav.metrics.registry import Evaluation, MetricSpec, as_list, bind_evaluation

logger = logging.getLogger(__name__)

NAV_COLUMNS = ("sample_id", "embodiment", "categories", "valid", "score", "cost", "dtw", "fde", "penalty",
               "best_gt", "error")


def evaluate_navitrace_sets(specs: Sequence[str | MetricSpec], preds: Mapping[str, Any], gt: Any,
                            options: EvalOptions = DEFAULT_OPTIONS) -> list[EvalReport]:
    """Score several NaviTrace presets x prediction sets in one pass over the dataset.

    Args:
        specs: NaviTrace metric names or specs (a list: a bare string is refused).
        preds: ``{name: predictions}``; each is a JSONL path of ``{"sample_id", "embodiment", "trace" | "text"}``
            rows, a loaded ``{(sample_id, embodiment): NaviTracePrediction}`` table, or ``{(sample_id, embodiment):
            (n, 2) trace}`` in normalised image coordinates.
        gt: NaviTrace parquet folder or file (:func:`rbencore_nav.evaluation.navitrace_parquet.iter_navitrace`).
        options: ``allow_missing`` (count rows without a prediction as invalid instead of failing), ``split``
            (``None``: every split; the hidden test split cannot be scored), ``sample_ids`` (score only these
            scenarios; every id must exist in ``gt``/``split``, ``ValueError`` otherwise; predictions for other
            samples count as ``n_extra``).

    Returns:
        One :class:`EvalReport` per (spec, prediction set), specs outer.

    Raises:
        TypeError: ``specs`` or ``options.sample_ids`` is a bare string, or ``preds`` is not a mapping.
        ValueError: A spec is not a NaviTrace metric; malformed inputs; unknown or empty ``sample_ids``.
    """
    from rbencore_nav.evaluation.navitrace_parquet import iter_navitrace

    resolved = family_specs(specs, NAVITRACE_FAMILY, preds)
    wanted = None if options.sample_ids is None else frozenset(as_list(options.sample_ids, "sample_ids"))
    if wanted is not None and not wanted:
        raise ValueError("sample_ids is empty: nothing to score (pass None to score every sample)")
    loaded = {n: _predictions(v, str(n)) for n, v in preds.items()}
    rows: dict[tuple[str, str], list[Any]] = {(s.name, n): [] for s in resolved for n in loaded}
    gt_keys: list[tuple[str, str]] = []
    seen: set[str] = set()
    for sample in iter_navitrace(gt, split=options.split):
        if wanted is not None and sample.sample_id not in wanted:
            continue
        seen.add(sample.sample_id)
        for emb in sample.embodiments:
            gt_keys.append((sample.sample_id, emb))
            for n, table in loaded.items():
                pred = table.get((sample.sample_id, emb))
                for s in resolved:
                    rows[(s.name, n)].append(_score_nav_row(s, pred, sample, emb))
    if wanted is not None and wanted - seen:
        raise ValueError(f"{gt} (split {options.split!r}): sample_ids not in the dataset: "
                         f"{sorted(wanted - seen)[:5]}")
    _check_missing(loaded, {n: _where(v, n) for n, v in preds.items()}, gt_keys, options.allow_missing)
    reports = []
    key_set = set(gt_keys)
    selected = None if wanted is None else sorted(wanted)
    for s in resolved:
        for n, table in loaded.items():
            n_extra = sum(1 for k in table if k not in key_set)
            reports.append(_nav_report(s, n, rows[(s.name, n)], n_extra, _where(preds[n], n), str(gt),
                                       options.split, selected))
    return reports


def _predictions(value: Any, name: str) -> Mapping[tuple[str, str], NaviTracePrediction]:
    if isinstance(value, (str, PathLike)):
        return load_navitrace_predictions(value)
    if not isinstance(value, Mapping):
        raise TypeError(f"predictions {name!r}: expected a JSONL path or a {{(sample_id, embodiment): trace}} dict, "
                        f"got {type(value).__name__}")
    if all(isinstance(v, NaviTracePrediction) for v in value.values()):
        return value
    return navitrace_predictions_from(value, f"predictions {name!r}")


def _where(value: Any, name: str) -> str:
    """A prediction set's source as text: its path, or ``<name> (in memory)``."""
    return str(value) if isinstance(value, (str, PathLike)) else f"{name} (in memory)"


def _check_missing(loaded: Mapping[str, Mapping[tuple[str, str], Any]], paths: Mapping[str, Any],
                   gt_keys: Sequence[tuple[str, str]], allow_missing: bool) -> None:
    if allow_missing:
        return
    for n, table in loaded.items():
        missing = [k for k in gt_keys if k not in table]
        if missing:
            raise ValueError(f"{paths[n]}: {len(missing)} of {len(gt_keys)} (sample_id, embodiment) rows have no "
                             f"prediction (first: {missing[:5]}); pass allow_missing (CLI: --allow-missing) to "
                             "count them as invalid")


def _invalid_score(reason: str) -> Any:
    from rbencore_nav.metrics.navitrace.summary import TraceScore

    nan = math.nan
    return TraceScore(nan, nan, nan, nan, nan, False, reason, -1)


def _score_nav_row(spec: MetricSpec, pred: NaviTracePrediction | None, sample: Any, emb: str) -> Any:
    """One (sample, embodiment) row; any exception becomes an invalid row naming its type (isolated here)."""
    from rbencore_nav.metrics.navitrace.parse import to_pixels
    from rbencore_nav.metrics.navitrace.scoring import score_response, score_trace
    from rbencore_nav.metrics.navitrace.summary import NaviTraceRow

    categories = tuple(sample.category)
    if pred is None:
        return NaviTraceRow(sample.sample_id, emb, categories, _invalid_score("missing"))
    try:
        gts = sample.gt_traces(emb)
        if pred.trace is not None:
            res = score_trace(to_pixels(pred.trace, sample.width, sample.height), gts, sample.segmentation_mask,
                              emb, spec.preset)
        elif pred.error is None and pred.text is not None:
            res = score_response(pred.text, gts, sample.segmentation_mask, emb, (sample.width, sample.height),
                                 spec.preset)
        else:
            res = _invalid_score(pred.error or "no trace")
    except Exception as exc:  # noqa: BLE001 - outermost per-row loop: isolate, record, count
        logger.warning("sample %s / %s: %s: %s", sample.sample_id, emb, type(exc).__name__, exc)
        res = _invalid_score(f"error: {type(exc).__name__}: {exc}")
    return NaviTraceRow(sample.sample_id, emb, categories, res)


def _nav_report(spec: MetricSpec, name: str, rows: Sequence[Any], n_extra: int, pred_path: str, gt_path: str,
                split: str | None, sample_ids: list[str] | None = None) -> EvalReport:
    from rbencore_nav.metrics.navitrace.summary import aggregate

    summary = aggregate(rows, spec.preset)
    n_missing = sum(1 for r in rows if r.result.reason == "missing")
    n_valid = sum(1 for r in rows if r.result.valid)
    counts = EvalCounts(len(rows), n_valid, len(rows) - n_valid - n_missing, n_missing, n_fallback=None,
                        n_extra=n_extra, n_scenarios=len({r.sample_id for r in rows}))
    table = []
    for r in rows:
        d = r.result.to_dict()
        table.append({"sample_id": r.sample_id, "embodiment": r.embodiment, "categories": "|".join(r.categories),
                      "valid": r.result.valid, **{k: _blank(d[k]) for k in ("score", "cost", "dtw", "fde", "penalty")},
                      "best_gt": d["best_gt"], "error": d["reason"]})
    notes = [] if n_missing == 0 else [f"{n_missing} rows had no prediction and count as invalid (NaN, dropped)"]
    inputs: dict[str, Any] = {"pred": pred_path, "gt": gt_path, "split": split}
    if sample_ids is not None:
        inputs["sample_ids"] = sample_ids
        notes.append(f"scored only the {len(sample_ids)} selected samples (sample_ids filter); predictions for "
                     f"other samples count as extra ({n_extra})")
    return EvalReport(spec, name, summary, counts, tuple(table), NAV_COLUMNS, inputs, tuple(notes))


def _blank(v: Any) -> Any:
    return "" if v is None else v


def navitrace_gt(gt: Any, options: EvalOptions = DEFAULT_OPTIONS) -> Any:
    """The NaviTrace GT source for repeated evaluations: the parquet path itself (each evaluation streams it)."""
    return gt


bind_evaluation(NAVITRACE_FAMILY, Evaluation(evaluate_navitrace_sets, navitrace_table, navitrace_summary_rows,
                                             navitrace_gt))
